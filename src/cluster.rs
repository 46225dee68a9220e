//! `navthinker coordinator`, `navthinker worker`, the local launcher behind
//! `navthinker train` and `navthinker eval --workers N`, and
//! `navthinker bench allreduce`.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use navthinker_coordinator::{CoordinatorSpec, Job, resume_point};
use navthinker_env::{AssetCache, Dataset, EpisodeRecord};
use navthinker_proto::pb;
use navthinker_runs::{list_checkpoints, read_checkpoint, write_atomic};
use navthinker_train::{AppConfig, load_splits};
use navthinker_worker::{Faults, WorkerOptions, run as run_worker};
use serde_json::json;

use crate::run_dir::resolve_run;

/// The line a coordinator prints first on stdout.
const ADDR_LINE: &str = "coordinator listening on ";

#[derive(Debug, Args)]
pub struct CoordinatorArgs {
    /// Address to serve on (port 0: any free port; the chosen one is printed first on stdout).
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: String,
    /// Run directory (default: runs/<train.run_name>); shared by all workers.
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Number of PPO updates (overrides train.updates).
    #[arg(long)]
    updates: Option<u64>,
    /// Workers to wait for before the first generation (overrides train.cluster.workers).
    #[arg(long)]
    workers: Option<usize>,
    /// Continue the run in DIR from its newest readable checkpoint (its config.toml is the configuration).
    #[arg(long, value_name = "DIR", conflicts_with = "run_dir")]
    resume: Option<PathBuf>,
    /// File with the shared secret (else NAVTHINKER_TOKEN); required unless listening on loopback.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// An eval job instead of training: run this checkpoint's networks on --episodes.
    #[arg(long, value_name = "CHECKPOINT", requires = "episodes")]
    eval: Option<PathBuf>,
    /// Eval jobs: an episode file.
    #[arg(long)]
    episodes: Option<PathBuf>,
    /// Eval jobs: greedy actions instead of sampled ones.
    #[arg(long)]
    greedy: bool,
    /// Print the outcome as one JSON object (eval jobs: with every episode's record).
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct WorkerArgs {
    /// The coordinator's address (host:port).
    #[arg(long)]
    coordinator: String,
    /// File with the shared secret (else NAVTHINKER_TOKEN).
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// A name for logs (default: host-pid).
    #[arg(long)]
    name: Option<String>,
    /// Where the ring listener binds (default: 127.0.0.1:0 for a loopback coordinator, else 0.0.0.0:0).
    #[arg(long)]
    ring_bind: Option<String>,
    /// Host that peers reach this worker at (default: the address the coordinator sees).
    #[arg(long, default_value = "")]
    ring_host: String,
    /// Test knob: make every environment step this many times slower.
    #[arg(long, default_value_t = 1.0, hide = true)]
    slowdown: f32,
    /// Test knob: SIGKILL this worker at UPDATE:rollout or UPDATE:allreduce.
    #[arg(long, hide = true)]
    die_at: Option<String>,
}

fn read_token(file: Option<&Path>) -> Result<Option<String>> {
    if let Some(f) = file {
        let t = std::fs::read_to_string(f).with_context(|| format!("reading the token file {}", f.display()))?;
        let t = t.trim().to_string();
        if t.is_empty() {
            bail!("the token file {} is empty", f.display());
        }
        return Ok(Some(t));
    }
    Ok(std::env::var("NAVTHINKER_TOKEN").ok().filter(|t| !t.is_empty()))
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().context("starting the async runtime")
}

/// `navthinker coordinator`.
pub fn coordinator(files: &[PathBuf], a: CoordinatorArgs) -> Result<()> {
    let token = read_token(a.token_file.as_deref())?;
    let spec = if let Some(ck_path) = &a.eval {
        eval_spec(ck_path, &a)?
    } else {
        train_spec(files, &a)?
    };
    let spec = CoordinatorSpec { token, ..spec };
    let rt = runtime()?;
    let listener = rt.block_on(tokio::net::TcpListener::bind(&a.listen)).with_context(|| format!("binding {}", a.listen))?;
    let addr = listener.local_addr()?;
    {
        let mut out = std::io::stdout().lock();
        writeln!(out, "{ADDR_LINE}{addr}")?;
        out.flush()?;
    }
    let stop = Arc::new(tokio::sync::Notify::new());
    let requeue = Arc::new(AtomicBool::new(false));
    let (s2, r2) = (stop.clone(), requeue.clone());
    rt.spawn(async move {
        use tokio::signal::unix::{SignalKind, signal};
        let (Ok(mut int), Ok(mut term), Ok(mut usr1)) = (signal(SignalKind::interrupt()), signal(SignalKind::terminate()), signal(SignalKind::user_defined1())) else { return };
        loop {
            tokio::select! {
                _ = int.recv() => {}
                _ = term.recv() => {}
                _ = usr1.recv() => r2.store(true, Ordering::SeqCst),
            }
            s2.notify_one();
        }
    });
    let eval_job = matches!(spec.job, Job::Eval { .. });
    let run_dir = spec.run_dir.clone();
    let out = rt.block_on(navthinker_coordinator::serve(spec, listener, stop, requeue))?;
    rt.shutdown_timeout(Duration::from_secs(1));
    if let Some(f) = &out.failed {
        bail!("the job failed: {f}");
    }
    if eval_job {
        println!("{}", serde_json::to_string(&json!({"records": out.records}))?);
        return Ok(());
    }
    let ev = out.last_eval.map(|s| json!({"sr": s.sr, "spl": s.spl, "psc": s.psc, "h_coll": s.h_coll, "episodes": s.episodes}));
    // Updates per second: the median interval between merged updates (the first interval, after warm-up, counts too).
    let mut dts = out.update_seconds.clone();
    dts.sort_by(f64::total_cmp);
    let ups = dts.get(dts.len() / 2).map(|d| 1.0 / d.max(1e-9));
    if a.json {
        println!(
            "{}",
            json!({"run_dir": run_dir.display().to_string(), "updates": out.updates, "env_steps": out.env_steps, "interrupted": out.interrupted, "generations": out.generations, "checkpoint": out.last_checkpoint, "eval": ev, "updates_per_s_median": ups})
        );
    } else {
        println!("run {}: {} updates, {} env steps, {} generation(s){}", run_dir.display(), out.updates, out.env_steps, out.generations, if out.interrupted { " (interrupted)" } else { "" });
        if let Some(c) = &out.last_checkpoint {
            println!("checkpoint: {c}");
        }
        if let Some(s) = out.last_eval {
            println!("held-out eval: SR {:.1} SPL {:.1} PSC {:.1} H-Coll {:.1} ({} episodes)", 100.0 * s.sr, 100.0 * s.spl, 100.0 * s.psc, 100.0 * s.h_coll, s.episodes);
        }
    }
    if out.requeue {
        // Stopped by SIGUSR1 (Slurm's warning before the time limit): the checkpoint is written, requeue the job.
        std::io::stdout().flush()?;
        std::process::exit(REQUEUE_EXIT);
    }
    Ok(())
}

/// Exit status of a coordinator stopped by SIGUSR1 (the job should be requeued).
pub const REQUEUE_EXIT: i32 = 3;

fn train_spec(files: &[PathBuf], a: &CoordinatorArgs) -> Result<CoordinatorSpec> {
    let (mut cfg, run_dir, resume) = resolve_run(files, a.run_dir.as_deref(), a.resume.as_deref())?;
    if let Some(u) = a.updates {
        cfg.train.updates = u;
    }
    if let Some(w) = a.workers {
        cfg.train.cluster.workers = w;
    }
    cfg.train.validate()?;
    let resume_at = if resume {
        Some(resume_point(&run_dir)?.ok_or_else(|| anyhow!("{}: no readable checkpoint to resume from", run_dir.join("checkpoints").display()))?)
    } else {
        if !list_checkpoints(&run_dir.join("checkpoints"))?.is_empty() {
            bail!("{}: the run directory already has checkpoints: use --resume to continue it, or another --run-dir", run_dir.display());
        }
        None
    };
    let text = cfg.to_toml()?;
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    write_atomic(&run_dir.join("config.toml"), text.as_bytes())?;
    let assets = AssetCache::new(cfg.env.clone());
    let (train, val) = load_splits(&cfg, &assets)?;
    let mut scenes: BTreeMap<String, usize> = BTreeMap::new();
    for e in &train.episodes {
        *scenes.entry(e.scene.to_string()).or_default() += 1;
    }
    let c = &cfg.train.cluster;
    Ok(CoordinatorSpec {
        config_toml: text,
        run_dir: std::path::absolute(&run_dir).unwrap_or(run_dir),
        job: Job::Train { updates: cfg.train.updates, val_episodes: val.episodes.len() },
        expected_workers: c.workers,
        heartbeat_timeout: Duration::from_secs_f32(c.heartbeat_timeout_s),
        heartbeat_interval: Duration::from_millis(u64::from(c.heartbeat_interval_ms)),
        scenes: scenes.into_iter().collect(),
        token: None,
        resume: resume_at,
        idle_timeout: Duration::from_secs_f32(c.reconnect_s),
    })
}

fn eval_spec(ck_path: &Path, a: &CoordinatorArgs) -> Result<CoordinatorSpec> {
    let ck = read_checkpoint(ck_path)?;
    let text = ck.resume.get("config").with_context(|| format!("{}: the `resume` record has no config", ck_path.display()))?.clone();
    let cfg = AppConfig::from_toml(&text, &format!("{} (stored config)", ck_path.display()))?;
    let episodes = a.episodes.clone().ok_or_else(|| anyhow!("--eval needs --episodes FILE"))?;
    let data = Dataset::read(&episodes)?;
    if data.episodes.is_empty() {
        bail!("{}: no episodes", episodes.display());
    }
    let task = pb::EvalTask {
        checkpoint: std::path::absolute(ck_path).unwrap_or(ck_path.to_path_buf()).display().to_string(),
        episodes: std::path::absolute(&episodes).unwrap_or(episodes.clone()).display().to_string(),
        indices: Vec::new(),
        greedy: a.greedy,
        seed: cfg.train.seed,
        batch: cfg.train.num_envs.max(8) as u32,
        count: 0,
    };
    let c = &cfg.train.cluster;
    Ok(CoordinatorSpec {
        config_toml: text,
        run_dir: std::env::temp_dir(),
        job: Job::Eval { task, episodes: data.episodes.len() },
        expected_workers: a.workers.unwrap_or(c.workers),
        heartbeat_timeout: Duration::from_secs_f32(c.heartbeat_timeout_s),
        heartbeat_interval: Duration::from_millis(u64::from(c.heartbeat_interval_ms)),
        scenes: Vec::new(),
        token: None,
        resume: None,
        idle_timeout: Duration::from_secs_f32(c.reconnect_s),
    })
}

/// `navthinker worker`.
pub fn worker(a: WorkerArgs) -> Result<()> {
    let token = read_token(a.token_file.as_deref())?;
    let loopback = a.coordinator.starts_with("127.") || a.coordinator.starts_with("localhost") || a.coordinator.starts_with("[::1]");
    let ring_bind = a.ring_bind.clone().unwrap_or_else(|| if loopback { "127.0.0.1:0".into() } else { "0.0.0.0:0".into() });
    let host = std::env::var("HOSTNAME").unwrap_or_else(|_| "worker".into());
    let opts = WorkerOptions {
        coordinator: a.coordinator.clone(),
        token,
        name: a.name.clone().unwrap_or_else(|| format!("{host}-{}", std::process::id())),
        ring_bind,
        ring_host: a.ring_host.clone(),
        // Until the job's configuration arrives: train.cluster.reconnect_s's default.
        reconnect: Duration::from_secs_f32(navthinker_train::ClusterConfig::default().reconnect_s),
        faults: Faults { slowdown: a.slowdown, die_at: match a.die_at.as_deref() {
            None => None,
            Some(s) => {
                let (u, w) = s.split_once(':').ok_or_else(|| anyhow!("--die-at takes UPDATE:rollout or UPDATE:allreduce"))?;
                let u: u64 = u.parse().with_context(|| format!("--die-at: bad update `{u}`"))?;
                let w = match w {
                    "rollout" => navthinker_worker::DieAt::Rollout,
                    "allreduce" => navthinker_worker::DieAt::AllReduce,
                    other => bail!("--die-at: `{other}` is not rollout or allreduce"),
                };
                Some((u, w))
            }
        } },
    };
    if !navthinker_worker::FAULTS && (opts.faults.slowdown > 1.0 || opts.faults.die_at.is_some()) {
        bail!("--slowdown and --die-at are fault-test knobs: this binary was built without the worker's `faults` feature");
    }
    // The first SIGINT/SIGTERM/SIGUSR1 asks the coordinator to stop the job (it checkpoints;
    // USR1 also asks for a requeue); a second one exits at once.
    let signals = Arc::new(AtomicBool::new(false));
    let usr1 = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM, signal_hook::consts::SIGUSR1] {
        signal_hook::flag::register_conditional_shutdown(sig, 130, signals.clone()).context("installing signal handlers")?;
        signal_hook::flag::register(sig, signals.clone()).context("installing signal handlers")?;
    }
    signal_hook::flag::register(signal_hook::consts::SIGUSR1, usr1.clone()).context("installing signal handlers")?;
    let out = run_worker(opts, signals, usr1)?;
    tracing::info!("worker done at update {} ({} env steps): {}", out.update, out.env_steps, out.reason);
    Ok(())
}

/// Children of a local launch: the coordinator first, then the workers.
struct Local {
    coordinator: Child,
    workers: Vec<Child>,
    addr: String,
    stdout: Option<std::thread::JoinHandle<Vec<String>>>,
}

impl Local {
    /// Start `navthinker [--config ..] coordinator ARGS` and `workers` workers on loopback.
    fn start(files: &[PathBuf], coordinator_args: &[String], workers: usize, slowdown: Option<f32>, capture: bool) -> Result<Local> {
        let exe = std::env::current_exe().context("locating the navthinker binary")?;
        let mut c = Command::new(&exe);
        for f in files {
            c.arg("--config").arg(f);
        }
        c.arg("coordinator").arg("--listen").arg("127.0.0.1:0").args(coordinator_args).stdout(Stdio::piped());
        let mut coordinator = c.spawn().context("starting the coordinator")?;
        let out = coordinator.stdout.take().ok_or_else(|| anyhow!("no coordinator stdout"))?;
        let mut rd = BufReader::new(out);
        let mut first = String::new();
        rd.read_line(&mut first)?;
        let Some(addr) = first.trim().strip_prefix(ADDR_LINE).map(str::to_string) else {
            let status = coordinator.wait()?;
            bail!("the coordinator did not start ({status})");
        };
        // Relay (or keep) the rest of the coordinator's stdout.
        let stdout = std::thread::spawn(move || {
            let mut kept = Vec::new();
            for line in rd.lines().map_while(Result::ok) {
                if capture {
                    kept.push(line);
                } else {
                    println!("{line}");
                }
            }
            kept
        });
        let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2);
        let threads = (cores / workers.max(1)).max(1);
        let mut ws = Vec::new();
        for i in 0..workers {
            let mut w = Command::new(&exe);
            w.arg("worker").arg("--coordinator").arg(&addr).arg("--name").arg(format!("worker-{i}"));
            if let (Some(s), true) = (slowdown, i + 1 == workers) {
                w.arg("--slowdown").arg(s.to_string());
            }
            if std::env::var_os("RAYON_NUM_THREADS").is_none() {
                w.env("RAYON_NUM_THREADS", threads.to_string());
            }
            ws.push(w.stdout(Stdio::null()).spawn().context("starting a worker")?);
        }
        Ok(Local { coordinator, workers: ws, addr, stdout: Some(stdout) })
    }

    /// Wait for the coordinator (forwarding SIGINT/SIGTERM to it), then for the workers.
    fn wait(mut self, signal: &AtomicBool) -> Result<(std::process::ExitStatus, Vec<String>)> {
        let mut forwarded = false;
        let status = loop {
            if let Some(s) = self.coordinator.try_wait()? {
                break s;
            }
            if signal.load(Ordering::SeqCst) && !forwarded {
                forwarded = true;
                let pid = nix::unistd::Pid::from_raw(self.coordinator.id() as i32);
                let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
            }
            std::thread::sleep(Duration::from_millis(100));
        };
        let deadline = Instant::now() + Duration::from_secs(30);
        for w in &mut self.workers {
            loop {
                match w.try_wait()? {
                    Some(_) => break,
                    None if Instant::now() > deadline => {
                        let _ = w.kill();
                        let _ = w.wait();
                        break;
                    }
                    None => std::thread::sleep(Duration::from_millis(50)),
                }
            }
        }
        let lines = self.stdout.take().and_then(|h| h.join().ok()).unwrap_or_default();
        Ok((status, lines))
    }
}

/// `navthinker train` (cluster mode): a coordinator and N workers on loopback.
pub fn train_local(files: &[PathBuf], run_dir: Option<&Path>, updates: Option<u64>, resume: Option<&Path>, workers: Option<usize>, json: bool, slowdown: Option<f32>) -> Result<()> {
    let n = match (workers, resume) {
        (Some(n), _) => n,
        (None, Some(dir)) => {
            let p = dir.join("config.toml");
            let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
            AppConfig::from_toml(&text, &p.display().to_string())?.train.cluster.workers
        }
        (None, None) => AppConfig::load(files)?.train.cluster.workers,
    };
    if n == 0 {
        bail!("--workers must be >= 1");
    }
    let mut args = vec!["--workers".to_string(), n.to_string()];
    if let Some(d) = run_dir {
        args.extend(["--run-dir".to_string(), d.display().to_string()]);
    }
    if let Some(u) = updates {
        args.extend(["--updates".to_string(), u.to_string()]);
    }
    if let Some(d) = resume {
        args.extend(["--resume".to_string(), d.display().to_string()]);
    }
    if json {
        args.push("--json".into());
    }
    let signal = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, signal.clone()).context("installing signal handlers")?;
    }
    let local = Local::start(files, &args, n, slowdown, false)?;
    tracing::info!("coordinator at {} with {n} workers", local.addr);
    let (status, _) = local.wait(&signal)?;
    if !status.success() {
        bail!("the coordinator exited with {status}");
    }
    Ok(())
}

/// `navthinker eval --agent checkpoint:PATH --workers N`: the episodes dealt to N workers through a coordinator.
pub fn eval_local(checkpoint: &Path, data: &Dataset, greedy: bool, workers: usize) -> Result<Vec<EpisodeRecord>> {
    // The exact episodes the caller loaded, so the result matches a single-process evaluation.
    let file = std::env::temp_dir().join(format!("navthinker-eval-{}.json.gz", std::process::id()));
    data.write(&file)?;
    let mut args = vec!["--workers".to_string(), workers.to_string(), "--eval".into(), checkpoint.display().to_string(), "--episodes".into(), file.display().to_string()];
    if greedy {
        args.push("--greedy".into());
    }
    let signal = Arc::new(AtomicBool::new(false));
    let res = (|| {
        let local = Local::start(&[], &args, workers, None, true)?;
        let (status, lines) = local.wait(&signal)?;
        if !status.success() {
            bail!("the eval coordinator exited with {status}");
        }
        let last = lines.last().ok_or_else(|| anyhow!("the eval coordinator printed no result"))?;
        let v: serde_json::Value = serde_json::from_str(last).context("the eval coordinator's result")?;
        let recs: Vec<EpisodeRecord> = serde_json::from_value(v["records"].clone()).context("the eval coordinator's records")?;
        if recs.len() != data.episodes.len() {
            bail!("the eval job returned {} of {} episodes", recs.len(), data.episodes.len());
        }
        Ok(recs)
    })();
    let _ = std::fs::remove_file(&file);
    res
}

/// `navthinker bench allreduce`: `workers` processes on loopback form a ring and all-reduce `floats` floats.
pub fn bench_allreduce(workers: usize, floats: usize, iters: usize, json: bool) -> Result<()> {
    if workers < 2 || floats == 0 || iters == 0 {
        bail!("--workers must be >= 2, --floats and --iters >= 1");
    }
    let exe = std::env::current_exe()?;
    let mut kids = Vec::new();
    for r in 0..workers {
        let c = Command::new(&exe)
            .args(["bench", "allreduce-peer", "--rank", &r.to_string(), "--world", &workers.to_string(), "--floats", &floats.to_string(), "--iters", &iters.to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .context("starting a bench peer")?;
        kids.push(c);
    }
    let mut readers = Vec::new();
    let mut ports = Vec::new();
    for k in &mut kids {
        let mut rd = BufReader::new(k.stdout.take().ok_or_else(|| anyhow!("no peer stdout"))?);
        let mut line = String::new();
        rd.read_line(&mut line)?;
        ports.push(line.trim().strip_prefix("port ").ok_or_else(|| anyhow!("a bench peer said `{}`", line.trim()))?.to_string());
        readers.push(rd);
    }
    let peers = ports.iter().map(|p| format!("127.0.0.1:{p}")).collect::<Vec<_>>().join(",");
    for k in &mut kids {
        let mut i = k.stdin.take().ok_or_else(|| anyhow!("no peer stdin"))?;
        writeln!(i, "{peers}")?;
    }
    let mut results = Vec::new();
    for (k, mut rd) in kids.into_iter().zip(readers) {
        let mut line = String::new();
        rd.read_line(&mut line)?;
        let mut k = k;
        let st = k.wait()?;
        if !st.success() {
            bail!("a bench peer failed ({st})");
        }
        let v: serde_json::Value = serde_json::from_str(line.trim()).with_context(|| format!("a bench peer said `{}`", line.trim()))?;
        results.push(v);
    }
    // Each all-reduce ends when the slowest rank has all the data: take the slowest rank's median.
    let secs = results.iter().filter_map(|v| v["median_s"].as_f64()).fold(0.0, f64::max);
    let alg = floats as f64 * 4.0 / secs / 1e9;
    let bus = alg * 2.0 * (workers as f64 - 1.0) / workers as f64;
    if json {
        println!("{}", json!({"workers": workers, "floats": floats, "alg_gbps": alg, "bus_gbps": bus, "median_ms": secs * 1e3, "iters": iters}));
    } else {
        println!("{workers} processes, {floats} floats: {:.2} ms per all-reduce (median of {iters}), algorithm {alg:.2} GB/s, bus {bus:.2} GB/s", secs * 1e3);
    }
    Ok(())
}

/// One peer of the all-reduce benchmark (started by `bench allreduce`).
pub fn bench_allreduce_peer(rank: usize, world: usize, floats: usize, iters: usize) -> Result<()> {
    use navthinker_collective::{Ring, RingAbort, RingOptions, RingPlace};
    let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
    println!("port {}", listener.local_addr()?.port());
    std::io::stdout().flush()?;
    let mut line = String::new();
    std::io::stdin().read_line(&mut line)?;
    let peers: Vec<&str> = line.trim().split(',').collect();
    let next = peers.get((rank + 1) % world).ok_or_else(|| anyhow!("no peer list"))?.parse()?;
    let place = RingPlace { rank, world, generation: 1, next: Some(next), token: String::new() };
    let mut ring = Ring::form(&listener, &place, &RingOptions::default(), RingAbort::default())?;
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
