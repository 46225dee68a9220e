//! Forming one connection of the ring: the connector's and the acceptor's
//! sides of the handshake (its wire format is at the top of `ring.rs`, its
//! cryptography in `auth.rs`), and the acceptor's listener, which answers
//! every incoming handshake on its own thread.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use crate::CollectiveError;
use crate::auth;
use crate::ring::{RingAbort, WIRE_VERSION, form_err, io_err};

const MAGIC: &[u8; 4] = b"NTRG";

/// Bytes of the connector's hello: magic, wire version, generation, rank, flags, nonce.
const HELLO: usize = 4 + 4 + 8 + 4 + 4 + auth::NONCE;
/// Flag bit of the hello: frames carry MACs.
pub(crate) const FLAG_MACS: u32 = 1;
/// Handshakes the listener runs at once, at most (more connections wait to be accepted).
const MAX_HANDSHAKES: usize = 32;

/// What both ends of one connection agree on.
#[derive(Clone, Copy)]
pub(crate) struct Agreed {
    pub(crate) key_tok: [u8; 32],
    pub(crate) generation: u64,
    /// The connector's rank.
    pub(crate) rank: u32,
    pub(crate) flags: u32,
}

impl Agreed {
    fn hello(&self, nonce: &[u8; auth::NONCE]) -> [u8; HELLO] {
        let mut h = [0u8; HELLO];
        h[..4].copy_from_slice(MAGIC);
        h[4..8].copy_from_slice(&WIRE_VERSION.to_le_bytes());
        h[8..16].copy_from_slice(&self.generation.to_le_bytes());
        h[16..20].copy_from_slice(&self.rank.to_le_bytes());
        h[20..24].copy_from_slice(&self.flags.to_le_bytes());
        h[24..].copy_from_slice(nonce);
        h
    }

    /// The frame key of the connection whose handshake was `hello` and `nonce_a`.
    fn frame_key(&self, hello: &[u8], nonce_a: &[u8]) -> [u8; 32] {
        auth::proof(&self.key_tok, "frames", &[hello, nonce_a])
    }
}

/// Connect to the next rank and run the handshake as the connector:
/// hello with a fresh nonce → the acceptor's verdict, nonce and proof →
/// our proof → the acceptor's final verdict. Returns the stream and its frame key.
pub(crate) fn connect_next(
    next: SocketAddr,
    agreed: &Agreed,
    deadline: Instant,
    abort: &RingAbort,
) -> Result<(TcpStream, [u8; 32]), CollectiveError> {
    let mut last_err = String::from("no attempt");
    while Instant::now() < deadline {
        if abort.is_aborted() {
            return Err(CollectiveError::Aborted);
        }
        match TcpStream::connect_timeout(&next, Duration::from_secs(2)) {
            Ok(mut s) => {
                let _ = s.set_read_timeout(Some(Duration::from_secs(5)));
                let nonce_c = auth::nonce()
                    .map_err(|e| form_err(format!("no randomness for a nonce: {e}")))?;
                let hello = agreed.hello(&nonce_c);
                let mut verdict = [0u8; 1];
                match s.write_all(&hello).and_then(|_| s.read_exact(&mut verdict)) {
                    Ok(()) if verdict[0] == 1 => {}
                    Ok(()) => {
                        return Err(form_err(format!(
                            "the next rank at {next} refused the handshake (generation {}; a different wire version, rank or frame-MAC setting?)",
                            agreed.generation
                        )));
                    }
                    Err(e) => {
                        last_err = e.to_string();
                        std::thread::sleep(Duration::from_millis(20));
                        continue;
                    }
                }
                let mut reply = [0u8; auth::NONCE + auth::PROOF];
                if let Err(e) = s.read_exact(&mut reply) {
                    last_err = e.to_string();
                    continue;
                }
                let (nonce_a, proof_a) = reply.split_at(auth::NONCE);
                if !auth::same(
                    proof_a,
                    &auth::proof(&agreed.key_tok, "acceptor", &[&hello, nonce_a]),
                ) {
                    return Err(form_err(format!(
                        "the next rank at {next} did not prove it holds the job's token"
                    )));
                }
                let proof_c = auth::proof(&agreed.key_tok, "connector", &[&hello, nonce_a]);
                let mut fin = [0u8; 1];
                match s.write_all(&proof_c).and_then(|_| s.read_exact(&mut fin)) {
                    Ok(()) if fin[0] == 1 => return Ok((s, agreed.frame_key(&hello, nonce_a))),
                    Ok(()) => {
                        return Err(form_err(format!(
                            "the next rank at {next} refused this rank's proof of the token (a different token?)"
                        )));
                    }
                    Err(e) => last_err = e.to_string(),
                }
            }
            Err(e) => last_err = e.to_string(),
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Err(form_err(format!("could not connect to the next rank at {next}: {last_err}")))
}

/// The acceptor's side of one handshake, on its own thread: `Some` for the
/// previous rank of this generation holding the token.
fn answer_handshake(
    mut s: TcpStream,
    agreed: &Agreed,
    deadline: Instant,
) -> Option<(TcpStream, [u8; 32])> {
    let _ = s.set_nonblocking(false);
    let left = deadline
        .saturating_duration_since(Instant::now())
        .min(Duration::from_secs(5))
        .max(Duration::from_millis(10));
    let _ = s.set_read_timeout(Some(left));
    let mut hello = [0u8; HELLO];
    s.read_exact(&mut hello).ok()?;
    let u32_at =
        |i: usize| u32::from_le_bytes([hello[i], hello[i + 1], hello[i + 2], hello[i + 3]]);
    let u64_at = |i: usize| u64::from_le_bytes(hello[i..i + 8].try_into().unwrap_or([0; 8]));
    let ok = &hello[..4] == MAGIC
        && u32_at(4) == WIRE_VERSION
        && u64_at(8) == agreed.generation
        && u32_at(16) == agreed.rank
        && u32_at(20) == agreed.flags;
    if !ok {
        let _ = s.write_all(&[0]);
        return None;
    }
    let nonce_a = auth::nonce().ok()?;
    let proof_a = auth::proof(&agreed.key_tok, "acceptor", &[&hello, &nonce_a]);
    s.write_all(&[1])
        .and_then(|_| s.write_all(&nonce_a))
        .and_then(|_| s.write_all(&proof_a))
        .ok()?;
    let mut proof_c = [0u8; auth::PROOF];
    s.read_exact(&mut proof_c).ok()?;
    if !auth::same(&proof_c, &auth::proof(&agreed.key_tok, "connector", &[&hello, &nonce_a])) {
        tracing::warn!("ring: refused a connection that did not prove it holds the job's token");
        let _ = s.write_all(&[0]);
        return None;
    }
    s.write_all(&[1]).ok()?;
    Some((s, agreed.frame_key(&hello, &nonce_a)))
}

/// Accept the previous rank: every incoming connection's handshake runs on
/// its own thread (at most [`MAX_HANDSHAKES`] at once), so idle or slow
/// sockets delay nobody; the first that proves itself the previous rank wins.
pub(crate) fn accept_prev(
    listener: &TcpListener,
    agreed: &Agreed,
    deadline: Instant,
    abort: &RingAbort,
) -> Result<(TcpStream, [u8; 32]), CollectiveError> {
    listener.set_nonblocking(true).map_err(|e| io_err("listener", e))?;
    let (tx, rx) = std::sync::mpsc::channel();
    let in_flight = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let res = (|| {
        while Instant::now() < deadline {
            if abort.is_aborted() {
                return Err(CollectiveError::Aborted);
            }
            if let Ok(won) = rx.try_recv() {
                return Ok(won);
            }
            if in_flight.load(Ordering::SeqCst) >= MAX_HANDSHAKES {
                std::thread::sleep(Duration::from_millis(5));
                continue;
            }
            match listener.accept() {
                Ok((s, _)) => {
                    let (tx, in_flight) = (tx.clone(), in_flight.clone());
                    let agreed = *agreed;
                    in_flight.fetch_add(1, Ordering::SeqCst);
                    std::thread::spawn(move || {
                        if let Some(won) = answer_handshake(s, &agreed, deadline) {
                            // Nobody listens once another connection won (or the ring gave up): it is dropped.
                            let _ = tx.send(won);
                        }
                        in_flight.fetch_sub(1, Ordering::SeqCst);
                    });
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    std::thread::sleep(Duration::from_millis(5))
                }
                Err(e) => return Err(io_err("accepting the previous rank", e)),
            }
        }
        Err(form_err(format!("rank {} did not connect in time", agreed.rank)))
    })();
    let _ = listener.set_nonblocking(false);
    res
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What an eavesdropper recorded of a good handshake (the hello and the
    /// connector's proof) is refused when replayed: the acceptor's nonce is new.
    #[test]
    fn a_recorded_handshake_cannot_be_replayed() {
        let l = TcpListener::bind("127.0.0.1:0").expect("bind");
        let addr = l.local_addr().expect("addr");
        let agreed =
            Agreed { key_tok: auth::token_key("secret"), generation: 4, rank: 1, flags: FLAG_MACS };
        let acceptor = std::thread::spawn(move || {
            let deadline = Instant::now() + Duration::from_secs(5);
            let mut verdicts = Vec::new();
            for _ in 0..2 {
                let (s, _) = l.accept().expect("accept");
                verdicts.push(answer_handshake(s, &agreed, deadline).is_some());
            }
            verdicts
        });
        // The genuine connector, recorded.
        let mut s = TcpStream::connect(addr).expect("connect");
        let hello = agreed.hello(&auth::nonce().expect("nonce"));
        s.write_all(&hello).expect("hello");
        let mut reply = [0u8; 1 + auth::NONCE + auth::PROOF];
        s.read_exact(&mut reply).expect("reply");
        assert_eq!(reply[0], 1);
        let proof_c =
            auth::proof(&agreed.key_tok, "connector", &[&hello, &reply[1..1 + auth::NONCE]]);
        s.write_all(&proof_c).expect("proof");
        let mut fin = [0u8; 1];
        s.read_exact(&mut fin).expect("verdict");
        assert_eq!(fin[0], 1, "the genuine handshake is accepted");
        // The replay: the same bytes, without the token.
        let mut s = TcpStream::connect(addr).expect("connect");
        s.write_all(&hello).expect("hello");
        s.read_exact(&mut reply).expect("reply");
        s.write_all(&proof_c).expect("proof");
        let mut fin = [9u8; 1];
        s.read_exact(&mut fin).expect("verdict");
        assert_eq!(fin[0], 0, "the replayed proof is refused");
        assert_eq!(acceptor.join().expect("acceptor"), vec![true, false]);
    }
}
