//! `navthinker bench serve`: the policy server's acts/s and latency under N closed-loop sessions.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use navthinker_proto::policy as pb;
use navthinker_serve::{PolicyService, ServeOptions};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `navthinker bench serve`: the server in this process on loopback, `n`
/// sessions per measurement, the policy's own camera, a fixed frame and
/// goal. Each session is closed loop (it sends its next act when its last
/// reply arrives), as fast as replies come or, with `rate` > 0, on its own
/// clock of `rate` Hz from a random phase, as a robot's control loop is.
#[allow(clippy::too_many_arguments)]
pub fn bench_serve(
    checkpoint: &std::path::Path,
    sessions: &[usize],
    seconds: f32,
    stream: bool,
    batch_window_ms: f32,
    summary: bool,
    rate: f32,
    as_json: bool,
) -> Result<()> {
    if sessions.is_empty() || sessions.contains(&0) || !seconds.is_finite() || seconds <= 0.0 {
        bail!("--sessions must list counts >= 1 and --seconds be > 0");
    }
    if !(rate.is_finite() && (0.0..=1000.0).contains(&rate)) {
        bail!("--rate {rate}: give acts per second per session in [0, 1000] (0: closed loop)");
    }
    let period = (rate > 0.0).then(|| Duration::from_secs_f64(1.0 / rate as f64));
    let (nets, desc) = navthinker_serve::load(checkpoint)
        .with_context(|| format!("loading {}", checkpoint.display()))?;
    let info = desc.info.clone();
    let max = sessions.iter().copied().max().unwrap_or(1);
    let opts = ServeOptions {
        max_sessions: max.max(1),
        batch_window: Duration::from_secs_f32(batch_window_ms / 1000.0),
        max_batch: max.max(1),
        ..ServeOptions::default()
    };
    let svc = PolicyService::start(nets, desc, opts);
    let rt = crate::async_rt::runtime()?;
    let pace = Pace { seconds, period, stream };
    let results = rt.block_on(measure_all(svc, &info, sessions, summary, pace))?;
    if as_json {
        println!(
            "{}",
            serde_json::json!({"checkpoint": checkpoint.display().to_string(), "method": info.method, "side": info.side, "stream": stream, "lookahead_summary": summary, "batch_window_ms": batch_window_ms, "rate_hz": rate, "results": results})
        );
    } else {
        print_table(checkpoint, &info, stream, batch_window_ms, rate, &results);
    }
    Ok(())
}

/// How every session of a measurement sends its acts.
#[derive(Debug, Clone, Copy)]
struct Pace {
    /// Seconds measured (after one second's warm-up).
    seconds: f32,
    /// One act per period (`--rate`), or closed loop.
    period: Option<Duration>,
    /// One stream per session instead of unary calls.
    stream: bool,
}

/// Serves `svc` on loopback and measures each count of `sessions` in turn:
/// one row each.
async fn measure_all(
    svc: PolicyService,
    info: &pb::PolicyInfo,
    sessions: &[usize],
    summary: bool,
    pace: Pace,
) -> Result<Vec<serde_json::Value>> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?.to_string();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(navthinker_serve::serve(svc, listener, None, async move {
        let _ = stop_rx.await;
    }));
    let client = navthinker_proto::connect_policy(&addr, None)?;
    let side = info.side as usize;
    let depth: Vec<u8> =
        (0..side * side).flat_map(|i| (0.5 + (i % 97) as f32 * 0.05).to_le_bytes()).collect();
    let mut rows = Vec::new();
    for &n in sessions {
        rows.push(measure(&client, n, info, &depth, summary, pace).await?);
    }
    let _ = stop_tx.send(());
    let _ = server.await;
    anyhow::Ok(rows)
}

/// One measurement: `n` sessions opened, acting together for a second's
/// warm-up and `pace.seconds` more, then closed; its row.
async fn measure(
    client: &navthinker_proto::PolicyClient,
    n: usize,
    info: &pb::PolicyInfo,
    depth: &[u8],
    summary: bool,
    pace: Pace,
) -> Result<serde_json::Value> {
    let side = info.side as usize;
    let mut ids = Vec::new();
    for _ in 0..n {
        let mut c = client.clone();
        let open = pb::OpenRequest {
            sensor: Some(pb::Sensor {
                width: side as u32,
                height: side as u32,
                hfov_degrees: info.hfov_degrees,
                unit: pb::DepthUnit::MetresF32 as i32,
                ..Default::default()
            }),
            greedy: true,
            lookahead_summary: summary,
            ..Default::default()
        };
        ids.push(c.open(open).await?.into_inner().session_id);
    }
    let t0 = Instant::now();
    let tasks: Vec<_> = ids
        .iter()
        .enumerate()
        .map(|(i, id)| session_task(client.clone(), id.clone(), depth.to_vec(), i, t0, pace))
        .collect();
    let (mut lat, mut late) = (Vec::new(), 0);
    for t in tasks {
        let (l, k) = t.await??;
        lat.extend(l);
        late += k;
    }
    for id in ids {
        let mut c = client.clone();
        let _ = c.close(pb::CloseRequest { session_id: id }).await;
    }
    lat.sort_by(f64::total_cmp);
    let q = |x: f64| {
        lat.get(((lat.len() as f64 - 1.0) * x).round() as usize).copied().unwrap_or(f64::NAN)
    };
    Ok(
        serde_json::json!({"sessions": n, "acts_per_s": lat.len() as f64 / pace.seconds as f64, "p50_ms": q(0.5), "p99_ms": q(0.99), "acts": lat.len(), "late": late}),
    )
}

/// Session `i` (`id`) of a measurement started at `t0`, acting on its own
/// task: the latencies of its measured acts (ms) and how many came late.
fn session_task(
    mut c: navthinker_proto::PolicyClient,
    id: String,
    depth: Vec<u8>,
    i: usize,
    t0: Instant,
    pace: Pace,
) -> tokio::task::JoinHandle<Result<(Vec<f64>, usize)>> {
    let (warm, run) = (Duration::from_secs(1), Duration::from_secs_f32(pace.seconds));
    let (period, stream) = (pace.period, pace.stream);
    // Each session's clock starts at its own phase within one period.
    let phase = period.map(|p| p.mul_f64(ChaCha8Rng::seed_from_u64(i as u64).random::<f64>()));
    tokio::spawn(async move {
        let (mut lat, mut late) = (Vec::new(), 0usize);
        let req = |seq| pb::ActRequest {
            session_id: id.clone(),
            depth: depth.clone(),
            goal: Some(pb::act_request::Goal::Polar(pb::PolarGoal { rho: 3.0, phi: 0.4 })),
            seq,
        };
        let mut seq = 0u64;
        let mut tick = t0 + phase.unwrap_or_default();
        let mut stream_io = None;
        if stream {
            let (tx, rx) = tokio::sync::mpsc::channel(4);
            let inbound =
                c.act_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await?.into_inner();
            stream_io = Some((tx, inbound));
        }
        while t0.elapsed() < warm + run {
            if period.is_some() {
                tokio::time::sleep_until(tick.into()).await;
            }
            let t = Instant::now();
            match stream_io.as_mut() {
                Some((tx, inbound)) => {
                    tx.send(req(seq)).await.map_err(|_| anyhow::anyhow!("stream closed"))?;
                    inbound.message().await?.context("stream ended")?;
                }
                None => {
                    c.act(req(seq)).await?;
                }
            }
            let counted = t0.elapsed() > warm;
            if counted {
                lat.push(t.elapsed().as_secs_f64() * 1000.0);
            }
            if let Some(p) = period {
                // The robot's next tick; a reply past it makes the next act go now.
                tick = t.max(tick) + p;
                if Instant::now() > tick {
                    late += usize::from(counted);
                    tick = Instant::now();
                }
            }
            seq += 1;
        }
        anyhow::Ok((lat, late))
    })
}

/// The results as a markdown table under a line on what was measured.
fn print_table(
    checkpoint: &std::path::Path,
    info: &pb::PolicyInfo,
    stream: bool,
    batch_window_ms: f32,
    rate: f32,
    results: &[serde_json::Value],
) {
    let pace =
        if rate > 0.0 { format!("each session at {rate} Hz") } else { "closed loop".to_string() };
    println!(
        "{} ({}, {}×{} depth), {}, {pace}, batch window {batch_window_ms} ms:",
        checkpoint.display(),
        info.method,
        info.side,
        info.side,
        if stream { "stream" } else { "unary calls" }
    );
    println!("| sessions | acts/s | p50 ms | p99 ms | late |\n|---|---|---|---|---|");
    for r in results {
        println!(
            "| {} | {:.1} | {:.2} | {:.2} | {} |",
            r["sessions"],
            r["acts_per_s"].as_f64().unwrap_or(0.0),
            r["p50_ms"].as_f64().unwrap_or(0.0),
            r["p99_ms"].as_f64().unwrap_or(0.0),
            r["late"]
        );
    }
}
