//! Ring all-reduce between workers, peer to peer over TCP.
//!
//! Every worker keeps one listening socket for its whole life. For each
//! generation the coordinator hands out ranks and the ring order; rank `r`
//! connects to rank `r + 1` and accepts one connection from rank `r − 1`.
//!
//! # Wire format (all integers little-endian)
//!
//! * Handshake (see [`crate::auth`]), connector → acceptor: `b"NTRG"`,
//!   `u32` wire version ([`WIRE_VERSION`]), `u64` generation, `u32` the
//!   connector's rank, `u32` flags (bit 0: frames carry MACs), 16-byte nonce.
//!   The acceptor answers `0` (refused: another version, generation, rank or
//!   flag; then it closes) or `1`, its own nonce and its proof of the token
//!   (a keyed BLAKE3 MAC over the hello and its nonce). The connector checks
//!   it and sends its proof; the acceptor answers `1` accepted or `0` refused.
//!   The token itself never crosses the wire.
//! * Data: frames of `u32` sequence number, `u32` payload length in bytes,
//!   payload, then (with [`RingOptions::frame_macs`]) a 16-byte MAC over a
//!   per-connection counter and the frame (under the connection's own key,
//!   derived from the token and both nonces). Both sides know the schedule, so a frame with an unexpected
//!   number or length is an error that names both, and one whose MAC is
//!   wrong (forged, altered, replayed, reordered) an error that says so.
//!   A broadcast's pieces are frames without the 8-byte header.
//!
//! # The all-reduce
//!
//! The buffer is cut into `n · m` chunks (`m` per segment, chunks of at most
//! [`RingOptions::chunk_floats`] floats). Reduce-scatter: at step `s` rank
//! `r` sends segment `r − s` and adds the segment `r − s − 1` it receives;
//! after `n − 1` steps it holds the full sum of segment `r + 1`. All-gather:
//! `n − 1` more steps pass the summed segments around. A sending thread and
//! the receiving thread run at once, chunk by chunk, so a chunk is forwarded
//! as soon as it has been added (pipelined). Every segment's sum is computed
//! on one rank and copied to the others, so all ranks end with bit-identical
//! buffers.
//!
//! Every read has a timeout, and [`RingAbort`] shuts the sockets from another
//! thread, so a dead peer or a new generation is an error, never a hang.

use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use crate::auth::{self, FrameError, FrameMac};
use crate::handshake::{Agreed, FLAG_MACS, accept_prev, connect_next};
use crate::{Collective, CollectiveError, weighted_mean};

#[cfg(not(target_endian = "little"))]
compile_error!(
    "the ring's wire format sends f32 in the machine's byte order, which must be little-endian"
);

/// Version of the peer wire format above.
pub const WIRE_VERSION: u32 = 2;

/// How a ring is formed and run.
#[derive(Debug, Clone)]
pub struct RingOptions {
    /// Limit on forming the ring (connect + accept + handshakes).
    pub connect_timeout: Duration,
    /// Limit on every single read and write.
    pub io_timeout: Duration,
    /// Floats per chunk (the pipelining grain).
    pub chunk_floats: usize,
    /// Every frame carries a MAC (`train.cluster.ring_macs`). Off by
    /// default: on loopback it halves the ring's bandwidth (`BENCHMARKS.md`).
    /// Both ends must agree (the handshake refuses a mismatch).
    pub frame_macs: bool,
}

impl Default for RingOptions {
    fn default() -> Self {
        RingOptions {
            connect_timeout: Duration::from_secs(30),
            io_timeout: Duration::from_secs(120),
            chunk_floats: 1 << 18,
            frame_macs: false,
        }
    }
}

/// Where this rank sits in the ring.
#[derive(Debug, Clone)]
pub struct RingPlace {
    pub rank: usize,
    pub world: usize,
    pub generation: u64,
    /// Address of rank `rank + 1` (unused when `world == 1`).
    pub next: Option<SocketAddr>,
    pub token: String,
}

/// Shuts a ring's sockets from another thread (a new generation, a stop).
#[derive(Debug, Clone, Default)]
pub struct RingAbort {
    streams: Arc<Mutex<Vec<TcpStream>>>,
    aborted: Arc<AtomicBool>,
}

impl RingAbort {
    pub fn abort(&self) {
        self.aborted.store(true, Ordering::SeqCst);
        if let Ok(v) = self.streams.lock() {
            for s in v.iter() {
                let _ = s.shutdown(Shutdown::Both);
            }
        }
    }
    pub fn is_aborted(&self) -> bool {
        self.aborted.load(Ordering::SeqCst)
    }
    fn register(&self, s: &TcpStream) {
        if let (Ok(c), Ok(mut v)) = (s.try_clone(), self.streams.lock()) {
            if self.is_aborted() {
                let _ = c.shutdown(Shutdown::Both);
            }
            v.push(c);
        }
    }
}

/// One formed ring.
#[derive(Debug)]
pub struct Ring {
    rank: usize,
    world: usize,
    to_next: Option<TcpStream>,
    from_prev: Option<TcpStream>,
    opts: RingOptions,
    abort: RingAbort,
    seq: u32,
    /// Frames to the next rank, and from the previous one.
    tx_mac: FrameMac,
    rx_mac: FrameMac,
}

fn err(msg: impl Into<String>) -> CollectiveError {
    CollectiveError::Protocol(msg.into())
}

pub(crate) fn form_err(msg: impl Into<String>) -> CollectiveError {
    CollectiveError::Form(msg.into())
}

pub(crate) fn io_err(what: &str, e: std::io::Error) -> CollectiveError {
    CollectiveError::io(what, e)
}

impl Ring {
    /// Form the ring: connect to the next rank and accept the previous one on
    /// `listener`. Connections of other generations or with a wrong token are refused.
    pub fn form(
        listener: &TcpListener,
        place: &RingPlace,
        opts: &RingOptions,
        abort: RingAbort,
    ) -> Result<Ring, CollectiveError> {
        let (rank, world) = (place.rank, place.world);
        if world == 0 || rank >= world {
            return Err(form_err(format!("rank {rank} outside a world of {world}")));
        }
        let mut ring = Ring {
            rank,
            world,
            to_next: None,
            from_prev: None,
            opts: opts.clone(),
            abort: abort.clone(),
            seq: 0,
            tx_mac: FrameMac::new(None),
            rx_mac: FrameMac::new(None),
        };
        if world == 1 {
            return Ok(ring);
        }
        let next = place.next.ok_or_else(|| form_err("no address for the next rank"))?;
        let deadline = Instant::now() + opts.connect_timeout;
        let key_tok = auth::token_key(&place.token);
        let flags = if opts.frame_macs { FLAG_MACS } else { 0 };
        let prev_rank = (rank + world - 1) % world;
        let mine = Agreed { key_tok, generation: place.generation, rank: rank as u32, flags };
        let theirs = Agreed { rank: prev_rank as u32, ..mine };
        let (out, inp) = std::thread::scope(|s| {
            let conn = s.spawn(|| connect_next(next, &mine, deadline, &abort));
            let acc = accept_prev(listener, &theirs, deadline, &abort);
            let conn = conn.join().unwrap_or_else(|_| Err(err("the connecting thread panicked")));
            (conn, acc)
        });
        let ((out, out_key), (inp, in_key)) =
            (out.map_err(|e| e.blame((rank + 1) % world))?, inp.map_err(|e| e.blame(prev_rank))?);
        ring.tx_mac = FrameMac::new(opts.frame_macs.then_some(out_key));
        ring.rx_mac = FrameMac::new(opts.frame_macs.then_some(in_key));
        for s in [&out, &inp] {
            s.set_read_timeout(Some(opts.io_timeout)).map_err(|e| io_err("socket option", e))?;
            s.set_write_timeout(Some(opts.io_timeout)).map_err(|e| io_err("socket option", e))?;
            let _ = s.set_nodelay(true);
            abort.register(s);
        }
        ring.to_next = Some(out);
        ring.from_prev = Some(inp);
        Ok(ring)
    }

    pub fn rank(&self) -> usize {
        self.rank
    }
    pub fn world(&self) -> usize {
        self.world
    }
    pub fn abort_handle(&self) -> RingAbort {
        self.abort.clone()
    }

    fn check_abort(&self) -> Result<(), CollectiveError> {
        if self.abort.is_aborted() { Err(CollectiveError::Aborted) } else { Ok(()) }
    }

    /// Sum `buf` over all ranks in place (bit-identical result on every rank).
    pub fn all_reduce_sum(&mut self, buf: &mut [f32]) -> Result<(), CollectiveError> {
        self.check_abort()?;
        let n = self.world;
        if n == 1 {
            return Ok(());
        }
        let (Some(out), Some(inp)) = (self.to_next.as_ref(), self.from_prev.as_ref()) else {
            return Err(err("ring not formed"));
        };
        let (txm, rxm) = (&mut self.tx_mac, &mut self.rx_mac);
        let plan = AllReduce::new(buf, n, self.rank, self.opts.chunk_floats, self.seq);
        let (base, items) = (plan.base, plan.items);
        let result = std::thread::scope(|scope| {
            let sender = scope.spawn(|| plan.send_all(out, txm));
            let recv = plan.recv_all(inp, rxm);
            if recv.is_err() {
                plan.failed.store(true, Ordering::SeqCst);
                plan.progress.1.notify_all();
                let _ = out.shutdown(Shutdown::Both);
            }
            let send = sender.join().unwrap_or_else(|_| Err(err("the sending thread panicked")));
            if send.is_err() {
                let _ = inp.shutdown(Shutdown::Both);
            }
            recv.and(send)
        });
        self.seq = base.wrapping_add(items as u32);
        if result.is_err() {
            self.check_abort()?;
        }
        result
    }

    /// Every rank's `mine` (same length everywhere), in rank order: a small
    /// all-gather for counters and weights (`n − 1` ring steps).
    pub fn all_gather(&mut self, mine: &[f64]) -> Result<Vec<Vec<f64>>, CollectiveError> {
        self.check_abort()?;
        let n = self.world;
        let mut all = vec![Vec::new(); n];
        all[self.rank] = mine.to_vec();
        if n == 1 {
            return Ok(all);
        }
        let (Some(out), Some(inp)) = (self.to_next.as_mut(), self.from_prev.as_mut()) else {
            return Err(err("ring not formed"));
        };
        let (txm, rxm) = (&mut self.tx_mac, &mut self.rx_mac);
        let r = self.rank;
        let want = mine.len() * 8;
        for s in 0..n - 1 {
            let send_rank = (r + n - s) % n;
            let recv_rank = (r + 2 * n - s - 1) % n;
            let mut frame = Vec::with_capacity(8 + want);
            frame.extend_from_slice(&self.seq.to_le_bytes());
            frame.extend_from_slice(&(want as u32).to_le_bytes());
            for v in &all[send_rank] {
                frame.extend_from_slice(&v.to_le_bytes());
            }
            txm.send(out, &[&frame]).map_err(|e| io_err("sending to the next rank", e))?;
            let mut head = [0u8; 8];
            inp.read_exact(&mut head).map_err(|e| io_err("receiving from the previous rank", e))?;
            let seq = u32::from_le_bytes([head[0], head[1], head[2], head[3]]);
            let nbytes = u32::from_le_bytes([head[4], head[5], head[6], head[7]]) as usize;
            if seq != self.seq || nbytes != want {
                return Err(err(format!(
                    "previous rank sent frame {seq} of {nbytes} bytes, expected frame {} of {want} bytes",
                    self.seq
                )));
            }
            let mut body = vec![0u8; want];
            inp.read_exact(&mut body).map_err(|e| io_err("receiving from the previous rank", e))?;
            rxm.check(inp, &[&head, &body]).map_err(frame_err)?;
            all[recv_rank] = body
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
                .collect();
            self.seq = self.seq.wrapping_add(1);
        }
        Ok(all)
    }

    /// The `data` of rank `root` on every rank, passed down the ring from
    /// `root` in 1 MiB pieces, each forwarded as soon as it arrives.
    pub fn broadcast(
        &mut self,
        root: usize,
        data: Option<Vec<u8>>,
    ) -> Result<Vec<u8>, CollectiveError> {
        self.check_abort()?;
        let n = self.world;
        if root >= n {
            return Err(err(format!("broadcast root {root} outside a world of {n}")));
        }
        if n == 1 {
            return data.ok_or_else(|| err("the broadcast root has nothing to send"));
        }
        let (Some(out), Some(inp)) = (self.to_next.as_mut(), self.from_prev.as_mut()) else {
            return Err(err("ring not formed"));
        };
        let (txm, rxm) = (&mut self.tx_mac, &mut self.rx_mac);
        let pos = (self.rank + n - root) % n;
        let last = pos == n - 1;
        const PIECE: usize = 1 << 20;
        let send = |txm: &mut FrameMac, out: &mut TcpStream, p: &[u8]| {
            txm.send(out, &[p]).map_err(|e| io_err("sending to the next rank", e))
        };
        if pos == 0 {
            let data = data.ok_or_else(|| err("the broadcast root has nothing to send"))?;
            send(txm, out, &(data.len() as u64).to_le_bytes())?;
            for p in data.chunks(PIECE) {
                send(txm, out, p)?;
            }
            return Ok(data);
        }
        let mut len = [0u8; 8];
        inp.read_exact(&mut len).map_err(|e| io_err("receiving from the previous rank", e))?;
        rxm.check(inp, &[&len]).map_err(frame_err)?;
        let len = u64::from_le_bytes(len) as usize;
        if len > (8usize << 30) {
            return Err(err(format!("broadcast of {len} bytes is over the 8 GiB limit")));
        }
        if !last {
            send(txm, out, &(len as u64).to_le_bytes())?;
        }
        let mut data = vec![0u8; len];
        for p in data.chunks_mut(PIECE) {
            inp.read_exact(p).map_err(|e| io_err("receiving from the previous rank", e))?;
            rxm.check(inp, &[p]).map_err(frame_err)?;
            if !last {
                send(txm, out, p)?;
            }
        }
        Ok(data)
    }
}

fn frame_err(e: FrameError) -> CollectiveError {
    match e {
        FrameError::Io(e) => io_err("receiving from the previous rank", e),
        FrameError::Forged(c) => err(format!(
            "frame {c} from the previous rank failed its MAC: altered, replayed, or not from a holder of the job's token"
        )),
    }
}
/// One [`Ring::all_reduce_sum`]: the buffer cut into chunks, the schedule,
/// and what the sending and receiving threads share.
struct AllReduce<'b> {
    /// World size, chunks per segment, this rank.
    n: usize,
    m: usize,
    r: usize,
    /// Frames each way (`2 (n − 1)` steps of `m` chunks), the first one's number.
    items: usize,
    base: u32,
    /// Chunk `c` is `buf[bounds[c]..bounds[c + 1]]`.
    bounds: Vec<usize>,
    chunks: Vec<Mutex<&'b mut [f32]>>,
    /// Items the receiver has finished, and its wake-up for the sender.
    progress: (Mutex<usize>, Condvar),
    failed: AtomicBool,
}

impl<'b> AllReduce<'b> {
    /// Cut `buf` into `n · m` chunks of at most `chunk_floats` floats for rank `r` of `n`.
    fn new(buf: &'b mut [f32], n: usize, r: usize, chunk_floats: usize, base: u32) -> Self {
        let len = buf.len();
        let per_seg = len.div_ceil(n);
        let m = per_seg.div_ceil(chunk_floats.max(1)).max(1);
        let total = n * m;
        let bounds: Vec<usize> = (0..=total).map(|c| c * len / total).collect();
        let mut chunks: Vec<Mutex<&mut [f32]>> = Vec::with_capacity(total);
        let mut rest = buf;
        for c in 0..total {
            let (a, b) = std::mem::take(&mut rest).split_at_mut(bounds[c + 1] - bounds[c]);
            chunks.push(Mutex::new(a));
            rest = b;
        }
        let steps = 2 * (n - 1);
        let items = steps * m;
        let progress = (Mutex::new(0usize), Condvar::new());
        let failed = AtomicBool::new(false);
        AllReduce { n, m, r, items, base, bounds, chunks, progress, failed }
    }

    /// Segment sent at step `s`.
    fn send_seg(&self, s: usize) -> usize {
        let (n, r) = (self.n, self.r);
        if s < n - 1 { (r + n - s) % n } else { (r + 1 + n - (s - (n - 1))) % n }
    }

    /// Segment received at step `s`.
    fn recv_seg(&self, s: usize) -> usize {
        let (n, r) = (self.n, self.r);
        if s < n - 1 { (r + 2 * n - s - 1) % n } else { (r + n - (s - (n - 1))) % n }
    }

    /// The sending thread: every item's chunk to the next rank, each once
    /// the receiver has finished the chunk it forwards.
    fn send_all(&self, out: &TcpStream, txm: &mut FrameMac) -> Result<(), CollectiveError> {
        let m = self.m;
        let mut w = out;
        for i in 0..self.items {
            let (s, c) = (i / m, i % m);
            if s > 0 {
                // The segment sent at step s is the one received at step s − 1.
                self.wait_received(i)?;
            }
            let chunk =
                self.chunks[self.send_seg(s) * m + c].lock().map_err(|_| err("poisoned"))?;
            let bytes: &[u8] = bytemuck::cast_slice(&chunk[..]);
            let mut head = [0u8; 8];
            head[..4].copy_from_slice(&self.base.wrapping_add(i as u32).to_le_bytes());
            head[4..].copy_from_slice(&(bytes.len() as u32).to_le_bytes());
            txm.send(&mut w, &[&head, bytes]).map_err(|e| io_err("sending to the next rank", e))?;
        }
        w.flush().map_err(|e| io_err("sending to the next rank", e))
    }

    /// Block until the receiver has finished item `i − m`, or failed.
    fn wait_received(&self, i: usize) -> Result<(), CollectiveError> {
        let (lock, cv) = &self.progress;
        let mut done = lock.lock().map_err(|_| err("poisoned"))?;
        while *done <= i - self.m {
            if self.failed.load(Ordering::SeqCst) {
                return Err(err("receiver failed"));
            }
            done =
                cv.wait_timeout(done, Duration::from_millis(200)).map_err(|_| err("poisoned"))?.0;
        }
        Ok(())
    }

    /// The receiving side: every item's chunk from the previous rank, added
    /// (reduce-scatter) or copied (all-gather), the sender told of each.
    fn recv_all(&self, inp: &TcpStream, rxm: &mut FrameMac) -> Result<(), CollectiveError> {
        let (n, m) = (self.n, self.m);
        let mut tmp: Vec<f32> = Vec::new();
        for i in 0..self.items {
            let (s, c) = (i / m, i % m);
            let idx = self.recv_seg(s) * m + c;
            self.recv_frame(inp, rxm, i, idx, &mut tmp)?;
            {
                let mut chunk = self.chunks[idx].lock().map_err(|_| err("poisoned"))?;
                if s < n - 1 {
                    for (d, x) in chunk.iter_mut().zip(&tmp) {
                        *d += *x;
                    }
                } else {
                    chunk.copy_from_slice(&tmp);
                }
            }
            let (lock, cv) = &self.progress;
            *lock.lock().map_err(|_| err("poisoned"))? = i + 1;
            cv.notify_all();
        }
        Ok(())
    }

    /// Read item `i`'s frame (chunk `idx`) into `tmp`: the header checked
    /// against the schedule, then the payload and its MAC.
    fn recv_frame(
        &self,
        inp: &TcpStream,
        rxm: &mut FrameMac,
        i: usize,
        idx: usize,
        tmp: &mut Vec<f32>,
    ) -> Result<(), CollectiveError> {
        let mut rd = inp;
        let mut head = [0u8; 8];
        rd.read_exact(&mut head).map_err(|e| io_err("receiving from the previous rank", e))?;
        let seq = u32::from_le_bytes([head[0], head[1], head[2], head[3]]);
        let nbytes = u32::from_le_bytes([head[4], head[5], head[6], head[7]]) as usize;
        let want = (self.bounds[idx + 1] - self.bounds[idx]) * 4;
        if seq != self.base.wrapping_add(i as u32) || nbytes != want {
            return Err(err(format!(
                "previous rank sent frame {seq} of {nbytes} bytes, expected frame {} of {want} bytes (different gradient layouts?)",
                self.base.wrapping_add(i as u32)
            )));
        }
        tmp.resize(want / 4, 0.0);
        rd.read_exact(bytemuck::cast_slice_mut(&mut tmp[..]))
            .map_err(|e| io_err("receiving from the previous rank", e))?;
        rxm.check(&mut rd, &[&head, bytemuck::cast_slice(&tmp[..])]).map_err(frame_err)?;
        Ok(())
    }
}

impl Collective for Ring {
    fn rank(&self) -> usize {
        self.rank
    }

    fn world_size(&self) -> usize {
        self.world
    }

    /// Weighted mean: the weights go round first (an all-gather, summed in
    /// rank order), then `gᵢ · wᵢ / W` is summed by the ring.
    fn all_reduce_mean(&mut self, flat: &mut [f32], weight: f32) -> Result<f32, CollectiveError> {
        if self.world == 1 {
            return Ok(weight);
        }
        let weights = Ring::all_gather(self, &[f64::from(weight)])?;
        weighted_mean(flat, weight, &weights, |scaled| self.all_reduce_sum(scaled))
    }

    fn all_gather(&mut self, mine: &[f64]) -> Result<Vec<Vec<f64>>, CollectiveError> {
        Ring::all_gather(self, mine)
    }

    fn broadcast(
        &mut self,
        root: usize,
        data: Option<Vec<u8>>,
    ) -> Result<Vec<u8>, CollectiveError> {
        Ring::broadcast(self, root, data)
    }
}
