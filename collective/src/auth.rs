//! The ring's authentication: a challenge–response handshake keyed by the
//! job's token, and a keyed MAC on every frame after it (keyed BLAKE3).
//!
//! The token never crosses the wire, not even hashed: each side proves it
//! holds it by a MAC over both sides' fresh nonces, so a recorded handshake
//! cannot be replayed. With frame MACs on (`train.cluster.ring_macs`), each
//! connection gets its own frame key (derived from the token and both
//! nonces), and every frame's MAC covers a per-connection counter, so frames
//! can be neither forged, altered, replayed nor reordered by anyone without
//! the token. Nothing is encrypted: gradients are sent in clear (see the
//! README's trust model).

use std::io::{Read, Write};

/// Bytes of a nonce.
pub(crate) const NONCE: usize = 16;
/// Bytes of a proof (a full BLAKE3 output).
pub(crate) const PROOF: usize = 32;
/// Bytes of a frame's MAC.
pub(crate) const TAG: usize = 16;

/// The token's key: what both sides derive and never send.
pub(crate) fn token_key(token: &str) -> [u8; 32] {
    blake3::derive_key("navthinker ring v2 token", token.as_bytes())
}

/// A fresh random nonce.
pub(crate) fn nonce() -> Result<[u8; NONCE], getrandom::Error> {
    let mut n = [0u8; NONCE];
    getrandom::fill(&mut n)?;
    Ok(n)
}

/// The MAC, under `key`, of `label` and `parts` (each length-prefixed, so no two inputs collide).
pub(crate) fn proof(key: &[u8; 32], label: &str, parts: &[&[u8]]) -> [u8; PROOF] {
    let mut h = blake3::Hasher::new_keyed(key);
    for p in std::iter::once(label.as_bytes()).chain(parts.iter().copied()) {
        h.update(&(p.len() as u64).to_le_bytes());
        h.update(p);
    }
    *h.finalize().as_bytes()
}

/// Equality in time independent of where the bytes differ.
pub(crate) fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// One direction of a connection's frames: the frame key and the frame counter.
#[derive(Debug, Clone)]
pub(crate) struct FrameMac {
    key: Option<[u8; 32]>,
    counter: u64,
}

impl FrameMac {
    /// `None`: frames carry no MAC (the default; `train.cluster.ring_macs` turns them on).
    pub(crate) fn new(key: Option<[u8; 32]>) -> FrameMac {
        FrameMac { key, counter: 0 }
    }

    fn tag(&mut self, parts: &[&[u8]]) -> Option<[u8; TAG]> {
        let key = self.key.as_ref()?;
        let mut h = blake3::Hasher::new_keyed(key);
        h.update(&self.counter.to_le_bytes());
        for p in parts {
            h.update(p);
        }
        self.counter += 1;
        let mut t = [0u8; TAG];
        t.copy_from_slice(&h.finalize().as_bytes()[..TAG]);
        Some(t)
    }

    /// Write `parts` as one frame, then its MAC.
    pub(crate) fn send(&mut self, w: &mut impl Write, parts: &[&[u8]]) -> std::io::Result<()> {
        for p in parts {
            w.write_all(p)?;
        }
        if let Some(t) = self.tag(parts) {
            w.write_all(&t)?;
        }
        Ok(())
    }

    /// Read the MAC of the frame whose bytes `parts` were just read, and check it.
    pub(crate) fn check(&mut self, r: &mut impl Read, parts: &[&[u8]]) -> Result<(), FrameError> {
        let Some(want) = self.tag(parts) else { return Ok(()) };
        let mut got = [0u8; TAG];
        r.read_exact(&mut got).map_err(FrameError::Io)?;
        if same(&got, &want) { Ok(()) } else { Err(FrameError::Forged(self.counter - 1)) }
    }
}

/// A frame that did not arrive, or arrived altered.
#[derive(Debug)]
pub(crate) enum FrameError {
    Io(std::io::Error),
    /// The MAC of this frame (by counter) is wrong.
    Forged(u64),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_is_checked_and_an_altered_or_replayed_one_is_refused() {
        let key = proof(&token_key("t"), "frames", &[b"n"]);
        let (mut tx, mut rx) = (FrameMac::new(Some(key)), FrameMac::new(Some(key)));
        let mut wire = Vec::new();
        tx.send(&mut wire, &[b"head", b"payload"]).expect("send");
        let first = wire.clone();
        let mut r = &wire[11..];
        rx.check(&mut r, &[b"head", b"payload"]).expect("the frame as sent");
        // The same bytes again: the counter has moved on.
        let mut r = &first[11..];
        assert!(matches!(rx.check(&mut r, &[b"head", b"payload"]), Err(FrameError::Forged(1))));
        // An altered payload.
        let (mut tx, mut rx) = (FrameMac::new(Some(key)), FrameMac::new(Some(key)));
        let mut wire = Vec::new();
        tx.send(&mut wire, &[b"head", b"payload"]).expect("send");
        let mut r = &wire[11..];
        assert!(matches!(rx.check(&mut r, &[b"head", b"pAyload"]), Err(FrameError::Forged(0))));
        // Another token's key.
        let other = proof(&token_key("u"), "frames", &[b"n"]);
        assert!(!same(&key, &other));
    }
}
