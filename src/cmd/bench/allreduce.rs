//! `navthinker bench allreduce`: the ring all-reduce between worker processes on loopback.

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{Context, Result, anyhow, bail};
use serde_json::json;

/// `navthinker bench allreduce`: `workers` processes on loopback form a ring and all-reduce `floats` floats.
pub fn bench_allreduce(
    workers: usize,
    floats: usize,
    iters: usize,
    macs: bool,
    json: bool,
) -> Result<()> {
    if workers < 2 || floats == 0 || iters == 0 {
        bail!("--workers must be >= 2, --floats and --iters >= 1");
    }
    let mut kids = spawn_peers(workers, floats, iters, macs)?;
    let (readers, ports) = peer_ports(&mut kids)?;
    let peers = ports.iter().map(|p| format!("127.0.0.1:{p}")).collect::<Vec<_>>().join(",");
    for k in &mut kids {
        let mut i = k.stdin.take().ok_or_else(|| anyhow!("no peer stdin"))?;
        writeln!(i, "{peers}")?;
    }
    let results = peer_results(kids, readers)?;
    // Each all-reduce ends when the slowest rank has all the data: take the slowest rank's median.
    let secs = results.iter().filter_map(|v| v["median_s"].as_f64()).fold(0.0, f64::max);
    let alg = floats as f64 * 4.0 / secs / 1e9;
    let bus = alg * 2.0 * (workers as f64 - 1.0) / workers as f64;
    if json {
        println!(
            "{}",
            json!({"workers": workers, "floats": floats, "alg_gbps": alg, "bus_gbps": bus, "median_ms": secs * 1e3, "iters": iters, "frame_macs": macs})
        );
    } else {
        let mac = if macs { "frame MACs" } else { "no frame MACs" };
        println!(
            "{workers} processes, {floats} floats, {mac}: {:.2} ms per all-reduce (median of {iters}), algorithm {alg:.2} GB/s, bus {bus:.2} GB/s",
            secs * 1e3
        );
    }
    Ok(())
}

/// Starts the `workers` peer processes (`bench allreduce-peer`), stdin and stdout piped.
fn spawn_peers(
    workers: usize,
    floats: usize,
    iters: usize,
    macs: bool,
) -> Result<Vec<std::process::Child>> {
    let exe = std::env::current_exe()?;
    let mut kids = Vec::new();
    for r in 0..workers {
        let mut c = Command::new(&exe);
        c.args([
            "bench",
            "allreduce-peer",
            "--rank",
            &r.to_string(),
            "--world",
            &workers.to_string(),
            "--floats",
            &floats.to_string(),
            "--iters",
            &iters.to_string(),
        ]);
        if macs {
            c.arg("--macs");
        }
        let c = c
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .context("starting a bench peer")?;
        kids.push(c);
    }
    Ok(kids)
}

/// Each peer's first line, `port P`: the readers of their stdout, and their ports.
fn peer_ports(
    kids: &mut [std::process::Child],
) -> Result<(Vec<BufReader<std::process::ChildStdout>>, Vec<String>)> {
    let mut readers = Vec::new();
    let mut ports = Vec::new();
    for k in kids {
        let mut rd = BufReader::new(k.stdout.take().ok_or_else(|| anyhow!("no peer stdout"))?);
        let mut line = String::new();
        rd.read_line(&mut line)?;
        ports.push(
            line.trim()
                .strip_prefix("port ")
                .ok_or_else(|| anyhow!("a bench peer said `{}`", line.trim()))?
                .to_string(),
        );
        readers.push(rd);
    }
    Ok((readers, ports))
}

/// Each peer's result line (JSON), once the peer has exited successfully.
fn peer_results(
    kids: Vec<std::process::Child>,
    readers: Vec<BufReader<std::process::ChildStdout>>,
) -> Result<Vec<serde_json::Value>> {
    let mut results = Vec::new();
    for (k, mut rd) in kids.into_iter().zip(readers) {
        let mut line = String::new();
        rd.read_line(&mut line)?;
        let mut k = k;
        let st = k.wait()?;
        if !st.success() {
            bail!("a bench peer failed ({st})");
        }
        let v: serde_json::Value = serde_json::from_str(line.trim())
            .with_context(|| format!("a bench peer said `{}`", line.trim()))?;
        results.push(v);
    }
    Ok(results)
}

/// One peer of the all-reduce benchmark (started by `bench allreduce`).
pub fn bench_allreduce_peer(
    rank: usize,
    world: usize,
    floats: usize,
    iters: usize,
    macs: bool,
) -> Result<()> {
    use navthinker_collective::{Ring, RingAbort, RingOptions, RingPlace};
    let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
    println!("port {}", listener.local_addr()?.port());
    std::io::stdout().flush()?;
    let mut line = String::new();
    std::io::stdin().read_line(&mut line)?;
    let peers: Vec<&str> = line.trim().split(',').collect();
    let next = peers.get((rank + 1) % world).ok_or_else(|| anyhow!("no peer list"))?.parse()?;
    let place = RingPlace { rank, world, generation: 1, next: Some(next), token: "bench".into() };
    let opts = RingOptions { frame_macs: macs, ..RingOptions::default() };
    let mut ring = Ring::form(&listener, &place, &opts, RingAbort::default())?;
    let mut buf: Vec<f32> = (0..floats).map(|i| (i % 1000) as f32 * 1e-3 + rank as f32).collect();
    for _ in 0..2 {
        ring.all_reduce_sum(&mut buf)?;
    }
    let mut times = Vec::with_capacity(iters);
    for _ in 0..iters {
        // A barrier first, so each timing starts together on every rank.
        ring.all_gather(&[0.0])?;
        let t = Instant::now();
        ring.all_reduce_sum(&mut buf)?;
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    println!("{}", json!({"rank": rank, "median_s": times[times.len() / 2]}));
    Ok(())
}
