//! `navthinker serve` (a checkpoint as a policy server for robots) and
//! `navthinker robot` (our simulator as a robot of that server: it renders
//! depth, sends it and the goal over the network, executes the returned
//! action and reports the same metrics as `eval`).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use navthinker_env::render::RenderScratch;
use navthinker_env::sim::{Action, StepResult};
use navthinker_env::{AssetCache, Env, EpisodeRecord, Summary, export};
use navthinker_proto::policy as pb;
use navthinker_serve::{PolicyService, ServeOptions};
use navthinker_train::{AppConfig, load_dataset};

use crate::summary;
use navthinker_proto::job_token;

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// The training checkpoint to serve; its own configuration decides the networks and the camera.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Address to listen on (port 0: any free port; the chosen address is printed first).
    #[arg(long, default_value = "127.0.0.1:50061")]
    listen: String,
    /// The token robots must send (or NAVTHINKER_TOKEN); required unless --insecure-loopback.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Serve without a token; only on a loopback address.
    #[arg(long)]
    insecure_loopback: bool,
    /// Most sessions open at once.
    #[arg(long, default_value_t = 64)]
    max_sessions: usize,
    /// Close a session that sends nothing for this many seconds.
    #[arg(long, default_value_t = 30.0)]
    idle_timeout_s: f32,
    /// Acts arriving within this many milliseconds of the first run in one forward pass.
    #[arg(long, default_value_t = 2.0)]
    batch_window_ms: f32,
    /// Most acts in one forward pass.
    #[arg(long, default_value_t = 64)]
    max_batch: usize,
    /// Log every session to DIR/session-<id>.mcap (depth in, action out, latency, the lookahead summary).
    #[arg(long)]
    log_dir: Option<PathBuf>,
}

/// `navthinker serve`.
pub fn serve(a: ServeArgs) -> Result<()> {
    let addr: std::net::SocketAddr = a.listen.parse().with_context(|| {
        format!("--listen `{}`: expected HOST:PORT with a numeric host", a.listen)
    })?;
    let token = job_token(
        a.token_file.as_deref(),
        a.insecure_loopback,
        addr.ip().is_loopback(),
        &format!("listening on {}", a.listen),
    )?;
    if !(a.idle_timeout_s > 0.0
        && a.idle_timeout_s.is_finite()
        && a.batch_window_ms >= 0.0
        && a.batch_window_ms <= 1000.0)
        || a.max_batch == 0
        || a.max_sessions == 0
    {
        bail!(
            "--idle-timeout-s must be > 0, --batch-window-ms in [0, 1000], --max-batch and --max-sessions >= 1"
        );
    }
    let (nets, desc) = navthinker_serve::load(&a.checkpoint)
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let opts = ServeOptions {
        max_sessions: a.max_sessions,
        idle_timeout: Duration::from_secs_f32(a.idle_timeout_s),
        batch_window: Duration::from_secs_f32(a.batch_window_ms / 1000.0),
        max_batch: a.max_batch,
        log_dir: a.log_dir.clone(),
    };
    let info = desc.info.clone();
    let svc = PolicyService::start(nets, desc, opts);
    let handle = svc.clone();
    crate::async_rt::runtime()?.block_on(async move {
        let listener = tokio::net::TcpListener::bind(addr).await.with_context(|| format!("binding {addr}"))?;
        let local = listener.local_addr()?;
        println!("policy server listening on {local}");
        eprintln!("serving {} (method {}, update {}): {}×{} depth, {}° fov, camera {} m, max {} m", info.checkpoint, info.method, info.update, info.side, info.side, info.hfov_degrees, info.camera_height_m, info.max_depth_m);
        let engine = handle.clone();
        let shutdown = async move {
            let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = async { match term.as_mut() { Some(t) => { t.recv().await; } None => std::future::pending::<()>().await } } => {}
            }
            // Close every session (finishing its log) first: an open act stream then ends with
            // UNAVAILABLE instead of holding the graceful shutdown open for as long as its robot runs.
            eprintln!("policy server stopping: closing every session");
            let _ = engine.shutdown().await;
        };
        navthinker_serve::serve(svc, listener, token, shutdown).await.context("serving")?;
        // Every session's log finished before the process ends (a no-op after a signal).
        let _ = handle.shutdown().await;
        eprintln!("policy server stopped");
        Ok(())
    })
}

#[derive(Debug, Args)]
pub struct RobotArgs {
    /// The policy server's address.
    #[arg(long, default_value = "127.0.0.1:50061")]
    server: String,
    /// Episode file (.json.gz), or `default:NAME`.
    #[arg(long)]
    episodes: String,
    /// Ask for the most likely action instead of a sample.
    #[arg(long)]
    greedy: bool,
    /// Wait this many milliseconds before every act (a slower link).
    #[arg(long, default_value_t = 0.0)]
    latency_ms: f32,
    /// The humans walk on during each round trip (its measured time, injected latency included)
    /// while the robot stands waiting, as around a real robot; default: the episode's clock waits.
    #[arg(long)]
    humans_walk: bool,
    /// Send millimetres as uint16 (a RealSense's format) instead of float32 metres.
    #[arg(long)]
    uint16: bool,
    /// Step budget per episode (default: the configuration's `env.robot.max_steps`).
    #[arg(long)]
    max_steps: Option<u32>,
    /// The sampling seed of the sessions (sampled actions).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Act through the bidirectional stream instead of one call per act.
    #[arg(long)]
    stream: bool,
    /// Ask for the per-action lookahead summary (world-model methods; costs server time).
    #[arg(long)]
    lookahead_summary: bool,
    #[arg(long)]
    token_file: Option<PathBuf>,
    #[arg(long)]
    json: bool,
    /// Also write the per-episode records as JSON to this file (the layout of `eval --records`).
    #[arg(long)]
    records: Option<PathBuf>,
}

/// `navthinker robot`: every episode's robots driven by the server, one session per robot.
pub fn robot(cfg: &AppConfig, a: RobotArgs) -> Result<()> {
    let token = navthinker_proto::read_token(a.token_file.as_deref())?;
    let rt = crate::async_rt::runtime()?;
    let _in_runtime = rt.enter();
    let mut client = navthinker_proto::connect_policy(&a.server, token)
        .with_context(|| format!("--server {}", a.server))?;
    let info = rt
        .block_on(client.describe(pb::DescribeRequest {}))
        .with_context(|| format!("asking {} for its policy", a.server))?
        .into_inner();
    let env_cfg = robot_env_config(cfg, &info, &a)?;
    let assets = AssetCache::new(env_cfg.clone());
    let data = load_dataset(&assets, &cfg.episodes, &a.episodes, 0.0, 0)
        .with_context(|| format!("loading episodes `{}`", a.episodes))?;
    let Some(first) = data.episodes.first() else { bail!("{}: no episodes to run", a.episodes) };
    let k = first.robots.len();
    let sessions = open_sessions(&rt, &mut client, k, (info.side, info.hfov_degrees), &a)?;
    let stream = open_stream(&rt, &client, a.stream)?;
    let cfg_arc = Arc::new(env_cfg.clone());
    let mut drive = Drive {
        rt: &rt,
        client,
        stream,
        sessions,
        a: &a,
        px: (info.side * info.side) as usize,
        acts: 0,
        rtt: Vec::new(),
    };
    let mut records: Vec<EpisodeRecord> = Vec::with_capacity(data.episodes.len());
    let started = Instant::now();
    for ep in &data.episodes {
        if ep.robots.len() != k {
            bail!("episode {} has {} robots, the first has {k}", ep.episode_id, ep.robots.len());
        }
        let env = Env::new(cfg_arc.clone(), assets.get(&ep.scene)?, ep.clone())?;
        records.push(drive.episode(env)?);
    }
    for s in std::mem::take(&mut drive.sessions) {
        let _ = rt.block_on(drive.client.close(pb::CloseRequest { session_id: s }));
    }
    let wall = started.elapsed().as_secs_f64();
    let (acts, mut rtt) = (drive.acts, drive.rtt);
    rtt.sort_by(f64::total_cmp);
    report_robot(&a, &info, &records, k, (acts, &rtt[..], wall))
}

/// The environment configuration the robot runs in (`--max-steps` applied).
fn robot_env_config(
    cfg: &AppConfig,
    info: &pb::PolicyInfo,
    a: &RobotArgs,
) -> Result<navthinker_env::EnvConfig> {
    // The robot's world is this configuration's, its camera the policy's own.
    let mut env_cfg = cfg.env.clone();
    env_cfg.depth.resolution = info.side as usize;
    env_cfg.depth.hfov_degrees = info.hfov_degrees;
    env_cfg.depth.height = info.camera_height_m;
    env_cfg.depth.max_depth = info.max_depth_m;
    if let Some(m) = a.max_steps {
        env_cfg.robot.max_steps = m;
    }
    env_cfg.validate()?;
    Ok(env_cfg)
}

/// The act stream of the whole run, when `on` (`--stream`).
fn open_stream(
    rt: &tokio::runtime::Runtime,
    client: &navthinker_proto::PolicyClient,
    on: bool,
) -> Result<Option<(tokio::sync::mpsc::Sender<pb::ActRequest>, tonic::Streaming<pb::ActReply>)>> {
    // One stream for the whole run (the lowest-latency form), or one call per act.
    let stream = if on {
        let (tx, rx) = tokio::sync::mpsc::channel::<pb::ActRequest>(64);
        let mut c = client.clone();
        let inbound = rt
            .block_on(c.act_stream(tokio_stream::wrappers::ReceiverStream::new(rx)))
            .context("opening the act stream")?
            .into_inner();
        Some((tx, inbound))
    } else {
        None
    };
    Ok(stream)
}

/// Writes `--records` and prints the run's summary (JSON with `--json`, else
/// a line and a table); `(acts, rtt, wall)`: acts sent, their sorted round
/// trips (ms) and the run's seconds.
fn report_robot(
    a: &RobotArgs,
    info: &pb::PolicyInfo,
    records: &[EpisodeRecord],
    k: usize,
    (acts, rtt, wall): (u64, &[f64], f64),
) -> Result<()> {
    let pct =
        |q: f64| rtt.get(((rtt.len() as f64 - 1.0) * q).round() as usize).copied().unwrap_or(0.0);
    if let Some(p) = &a.records {
        let text = serde_json::to_string_pretty(&serde_json::json!({ "robot": records }))?;
        export::write_atomic(p, |w| std::io::Write::write_all(w, text.as_bytes()))?;
    }
    let s = Summary::of(records);
    let clock =
        if a.humans_walk { "humans walk during each round trip" } else { "waits for the action" };
    let net = serde_json::json!({"server": a.server, "acts": acts, "round_trip_ms_p50": pct(0.5), "round_trip_ms_p99": pct(0.99), "latency_ms": a.latency_ms, "clock": clock, "stream": a.stream, "wall_s": wall});
    if a.json {
        let mut v = summary::agent_json("robot", &s);
        if let serde_json::Value::Object(o) = &mut v {
            o.insert("network".into(), net);
            o.insert("episodes_file".into(), a.episodes.clone().into());
        }
        println!("{v}");
    } else {
        println!(
            "episodes: {} ({} episodes, {k} robot(s) each); policy {} (update {}) at {}; {} acts, round trip p50 {:.2} ms, p99 {:.2} ms{}; {}",
            a.episodes,
            records.len(),
            info.method,
            info.update,
            a.server,
            acts,
            pct(0.5),
            pct(0.99),
            if a.latency_ms > 0.0 {
                format!(" (+{} ms injected)", a.latency_ms)
            } else {
                String::new()
            },
            if a.humans_walk {
                "the humans walk on during each round trip"
            } else {
                "the episode clock waits for each action"
            }
        );
        print!("{}", summary::table(&[("robot".to_string(), s)], k > 1));
    }
    Ok(())
}

/// One session per robot of an episode, with the simulator's camera as its sensor.
fn open_sessions(
    rt: &tokio::runtime::Runtime,
    client: &mut navthinker_proto::PolicyClient,
    robots: usize,
    (side, hfov_degrees): (u32, f32),
    a: &RobotArgs,
) -> Result<Vec<String>> {
    let sensor = pb::Sensor {
        width: side,
        height: side,
        hfov_degrees,
        unit: if a.uint16 { pb::DepthUnit::MillimetresU16 } else { pb::DepthUnit::MetresF32 }
            as i32,
        ..Default::default()
    };
    let mut sessions = Vec::with_capacity(robots);
    for j in 0..robots {
        let open = pb::OpenRequest {
            sensor: Some(sensor),
            greedy: a.greedy,
            seed: a.seed.wrapping_add(j as u64),
            control_period_s: 0.0,
            robot: format!("simulated robot {j}"),
            lookahead_summary: a.lookahead_summary,
        };
        let r = rt.block_on(client.open(open)).context("opening a session")?.into_inner();
        for w in &r.warnings {
            eprintln!("server: {w}");
        }
        sessions.push(r.session_id);
    }
    Ok(sessions)
}

/// The simulated robots of one run, each driven through its session.
struct Drive<'a> {
    rt: &'a tokio::runtime::Runtime,
    client: navthinker_proto::PolicyClient,
    stream: Option<(tokio::sync::mpsc::Sender<pb::ActRequest>, tonic::Streaming<pb::ActReply>)>,
    sessions: Vec<String>,
    a: &'a RobotArgs,
    px: usize,
    /// Acts so far, and each round trip's milliseconds.
    acts: u64,
    rtt: Vec<f64>,
}

impl Drive<'_> {
    /// One episode to its end, every step's actions asked of the server.
    fn episode(&mut self, mut env: Env) -> Result<EpisodeRecord> {
        let (rt, a) = (self.rt, self.a);
        let k = self.sessions.len();
        for s in &self.sessions {
            rt.block_on(self.client.reset(pb::ResetRequest { session_id: s.clone() }))
                .context("resetting a session")?;
        }
        let (mut scratch, mut depth, mut out) =
            (RenderScratch::new(), vec![0.0f32; self.px], vec![StepResult::default(); k]);
        while !env.done() {
            let mut reqs = Vec::with_capacity(k);
            for (j, s) in self.sessions.iter().enumerate() {
                env.render_depth(j, &mut scratch, &mut depth);
                let [rho, phi] = env.gps_compass(j);
                reqs.push(pb::ActRequest {
                    session_id: s.clone(),
                    depth: depth_bytes(&depth, a.uint16),
                    goal: Some(pb::act_request::Goal::Polar(pb::PolarGoal { rho, phi })),
                    seq: self.acts,
                });
            }
            if a.latency_ms > 0.0 {
                std::thread::sleep(Duration::from_secs_f32(a.latency_ms / 1000.0));
            }
            let t = Instant::now();
            let replies = match self.stream.as_mut() {
                Some((tx, inbound)) => rt.block_on(act_streamed(tx, inbound, reqs))?,
                None => rt.block_on(act_all(&self.client, reqs))?,
            };
            self.rtt.push(t.elapsed().as_secs_f64() * 1000.0);
            if a.humans_walk {
                env.humans_walk(t.elapsed().as_secs_f32() + a.latency_ms / 1000.0);
                if env.done() {
                    break;
                }
            }
            self.acts += k as u64;
            let actions: Vec<Action> = replies
                .iter()
                .enumerate()
                .map(|(j, r)| {
                    if env.robots()[j].active {
                        Action::from_index(r.action as usize).unwrap_or(Action::Stop)
                    } else {
                        Action::Stop
                    }
                })
                .collect();
            env.step(&actions, None, &mut out);
        }
        Ok(env.record())
    }
}

/// A depth frame as the wire carries it: metres as f32, or millimetres as u16.
fn depth_bytes(depth: &[f32], uint16: bool) -> Vec<u8> {
    if uint16 {
        depth
            .iter()
            .flat_map(|d| ((d * 1000.0).round().clamp(0.0, 65535.0) as u16).to_le_bytes())
            .collect()
    } else {
        depth.iter().flat_map(|d| d.to_le_bytes()).collect()
    }
}

/// The requests sent on the run's stream, and their replies (in order).
async fn act_streamed(
    tx: &tokio::sync::mpsc::Sender<pb::ActRequest>,
    inbound: &mut tonic::Streaming<pb::ActReply>,
    reqs: Vec<pb::ActRequest>,
) -> Result<Vec<pb::ActReply>> {
    let n = reqs.len();
    for r in reqs {
        tx.send(r).await.map_err(|_| anyhow::anyhow!("the act stream is closed"))?;
    }
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        out.push(
            inbound
                .message()
                .await
                .context("act stream")?
                .context("the server ended the act stream")?,
        );
    }
    Ok(out)
}

/// One unary act per request, all at once.
async fn act_all(
    client: &navthinker_proto::PolicyClient,
    reqs: Vec<pb::ActRequest>,
) -> Result<Vec<pb::ActReply>> {
    let calls = reqs.into_iter().map(|r| {
        let mut c = client.clone();
        async move { c.act(r).await.map(|x| x.into_inner()) }
    });
    let mut out = Vec::new();
    for h in calls.map(tokio::spawn).collect::<Vec<_>>() {
        out.push(h.await.context("an act task")?.context("act")?);
    }
    Ok(out)
}
