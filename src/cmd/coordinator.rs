//! `navthinker coordinator`: serve a training or eval job's coordinator.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use navthinker_coordinator::{CoordinatorSpec, EvalRequest, Job, Outcome, Timing, start_point};
use navthinker_env::{AssetCache, Dataset};
use navthinker_proto::{job_token, read_pem};
use navthinker_runfiles::{read_checkpoint, write_atomic};
use navthinker_train::{ClusterConfig, ConfigLayers, episode_counts};
use serde_json::json;

use crate::launcher::ADDR_LINE;
use crate::run_dir::resolve_run;
use crate::summary::{TrainOutcome, table};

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
    /// File with the job's shared secret (else NAVTHINKER_TOKEN); every worker needs the same.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Serve without a token. Only on a loopback address, and only where every
    /// local user is trusted: any local process could then join or report.
    #[arg(long)]
    insecure_loopback: bool,
    /// Serve over TLS with this certificate chain (PEM; workers need --tls-ca).
    #[arg(long, requires = "tls_key", value_name = "PEM")]
    tls_cert: Option<PathBuf>,
    /// The TLS certificate's private key (PEM).
    #[arg(long, requires = "tls_cert", value_name = "PEM")]
    tls_key: Option<PathBuf>,
    /// An eval job instead of training: run this checkpoint's networks on --episodes.
    #[arg(long, value_name = "CHECKPOINT", requires = "episodes")]
    eval: Option<PathBuf>,
    /// Eval jobs: an episode file.
    #[arg(long)]
    episodes: Option<PathBuf>,
    /// Eval jobs: greedy actions instead of sampled ones.
    #[arg(long)]
    greedy: bool,
    /// Eval jobs: write every episode's record to this file (a JSON array of
    /// records, in the episode file's order; written atomically once all are in).
    #[arg(long, value_name = "FILE", requires = "eval")]
    records: Option<PathBuf>,
    /// Print the outcome as one JSON object (eval jobs: with every episode's record).
    #[arg(long)]
    json: bool,
}

/// `navthinker coordinator`.
pub fn coordinator(layers: &ConfigLayers, a: CoordinatorArgs) -> Result<()> {
    // The token and TLS files first: a refused job writes nothing.
    let (token, tls) = security(&a)?;
    let spec = CoordinatorSpec { token, tls, ..job_spec(layers, &a)? };
    let rt = crate::async_rt::runtime()?;
    let listener = rt
        .block_on(tokio::net::TcpListener::bind(&a.listen))
        .with_context(|| format!("binding {}", a.listen))?;
    let addr = listener.local_addr()?;
    {
        let mut out = std::io::stdout().lock();
        writeln!(out, "{ADDR_LINE}{addr}")?;
        out.flush()?;
    }
    let stop = Arc::new(tokio::sync::Notify::new());
    let requeue = Arc::new(AtomicBool::new(false));
    rt.spawn(stop_on_signals(stop.clone(), requeue.clone()));
    let eval_job = matches!(spec.job, Job::Eval { .. });
    let traj_reward = !eval_job
        && navthinker_train::AppConfig::from_toml(&spec.config_toml, "the job's configuration")
            .is_ok_and(|c| c.train.method.uses_traj_reward());
    let run_dir = spec.run_dir.clone();
    let out = rt.block_on(navthinker_coordinator::serve(spec, listener, stop, requeue))?;
    rt.shutdown_timeout(Duration::from_secs(1));
    if let Some(f) = &out.failed {
        bail!("the job failed: {f}");
    }
    if eval_job {
        return print_eval(&out, &a);
    }
    print_train(&out, &run_dir, traj_reward, a.json);
    if out.requeue {
        // Stopped by SIGUSR1 (Slurm's warning before the time limit): the checkpoint is written, requeue the job.
        std::io::stdout().flush()?;
        std::process::exit(REQUEUE_EXIT);
    }
    Ok(())
}

/// The job the arguments ask for: an evaluation (`--eval`) or a training run.
fn job_spec(layers: &ConfigLayers, a: &CoordinatorArgs) -> Result<CoordinatorSpec> {
    match &a.eval {
        Some(ck_path) => eval_spec(layers, ck_path, a),
        None => train_spec(layers, a),
    }
}

/// The job's token (required off loopback) and TLS identity.
fn security(a: &CoordinatorArgs) -> Result<(Option<String>, Option<navthinker_proto::ServerTls>)> {
    let loopback = a.listen.parse::<std::net::SocketAddr>().is_ok_and(|s| s.ip().is_loopback())
        || a.listen.starts_with("localhost:");
    let token = job_token(
        a.token_file.as_deref(),
        a.insecure_loopback,
        loopback,
        &format!("listening on {}", a.listen),
    )?;
    let tls = match (&a.tls_cert, &a.tls_key) {
        (Some(c), Some(k)) => Some(navthinker_proto::ServerTls {
            cert_pem: read_pem(c, "--tls-cert")?,
            key_pem: read_pem(k, "--tls-key")?,
        }),
        _ => None,
    };
    Ok((token, tls))
}

/// SIGINT and SIGTERM stop the job; SIGUSR1 stops it for a requeue.
async fn stop_on_signals(stop: Arc<tokio::sync::Notify>, requeue: Arc<AtomicBool>) {
    use tokio::signal::unix::{SignalKind, signal};
    let (Ok(mut int), Ok(mut term), Ok(mut usr1)) = (
        signal(SignalKind::interrupt()),
        signal(SignalKind::terminate()),
        signal(SignalKind::user_defined1()),
    ) else {
        return;
    };
    loop {
        tokio::select! {
            _ = int.recv() => {}
            _ = term.recv() => {}
            _ = usr1.recv() => requeue.store(true, Ordering::SeqCst),
        }
        stop.notify_one();
    }
}

/// An eval job's records (to `--records`) and their summary.
fn print_eval(out: &Outcome, a: &CoordinatorArgs) -> Result<()> {
    if let Some(p) = &a.records {
        write_atomic(p, serde_json::to_string_pretty(&out.records)?.as_bytes())?;
    }
    let s = navthinker_env::Summary::of(&out.records);
    if a.json {
        println!(
            "{}",
            serde_json::to_string(&json!({"summary": s.rates_json(), "records": out.records}))?
        );
    } else {
        println!("{}", table(&[("checkpoint".to_string(), s)], s.robot_episodes > s.episodes));
    }
    Ok(())
}

/// A training job's outcome.
fn print_train(out: &Outcome, run_dir: &Path, traj_reward: bool, json: bool) {
    // Updates per second: the median interval between merged updates (the first interval, after warm-up, counts too).
    let mut dts = out.update_seconds.clone();
    dts.sort_by(f64::total_cmp);
    TrainOutcome {
        run_dir: run_dir.display().to_string(),
        method: None,
        updates: out.updates,
        env_steps: out.env_steps,
        interrupted: out.interrupted,
        generations: Some(out.generations),
        checkpoint: out.last_checkpoint.clone(),
        eval: out.last_eval,
        updates_per_s_median: dts.get(dts.len() / 2).map(|d| 1.0 / d.max(1e-9)),
        traj_reward: traj_reward.then_some((out.traj_reward_nonzero, out.merged_updates)),
    }
    .print(json);
}

/// Exit status of a coordinator stopped by SIGUSR1 (the job should be requeued).
pub const REQUEUE_EXIT: i32 = 3;

fn train_spec(layers: &ConfigLayers, a: &CoordinatorArgs) -> Result<CoordinatorSpec> {
    let (mut cfg, run_dir, resume) =
        resolve_run(layers, a.run_dir.as_deref(), a.resume.as_deref())?;
    if let Some(u) = a.updates {
        cfg.train.updates = u;
    }
    if let Some(w) = a.workers {
        cfg.train.cluster.workers = w;
    }
    cfg.train.validate()?;
    // Refused before anything is written: a new run in a directory with checkpoints.
    let resume = start_point(&run_dir, resume)?;
    let text = cfg.to_toml()?;
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let header = crate::build_info::current().config_header(&cfg.train.backend);
    write_atomic(&run_dir.join("config.toml"), format!("{header}{text}").as_bytes())?;
    // What to deal: the episodes per scene (counted, not drawn, for a default set).
    let assets = AssetCache::new(cfg.env.clone());
    let (scenes, val_episodes) = episode_counts(&cfg, &assets)?;
    let job = Job::Train { updates: cfg.train.updates, val_episodes };
    let c = &cfg.train.cluster;
    let spec = CoordinatorSpec::new(text, run_dir, job, c.workers, timing(c));
    Ok(CoordinatorSpec { scenes, resume, ..spec })
}

fn eval_spec(
    layers: &ConfigLayers,
    ck_path: &Path,
    a: &CoordinatorArgs,
) -> Result<CoordinatorSpec> {
    let ck = read_checkpoint(ck_path)?;
    let text = ck
        .resume
        .get("config")
        .with_context(|| format!("{}: the `resume` record has no config", ck_path.display()))?
        .clone();
    let cfg = layers.stored(&text, &format!("{} (stored config)", ck_path.display()))?;
    let episodes = a.episodes.clone().ok_or_else(|| anyhow!("--eval needs --episodes FILE"))?;
    let data = Dataset::read_limited(&episodes, cfg.episodes.max_file_mib << 20)?;
    if data.episodes.is_empty() {
        bail!("{}: no episodes", episodes.display());
    }
    let job = Job::eval(EvalRequest {
        checkpoint: ck_path,
        episodes: &episodes,
        count: data.episodes.len(),
        greedy: a.greedy,
        seed: cfg.train.seed,
        batch: cfg.train.num_envs.max(8),
    });
    let c = &cfg.train.cluster;
    // An evaluation writes no run files.
    Ok(CoordinatorSpec::new(
        text,
        std::env::temp_dir(),
        job,
        a.workers.unwrap_or(c.workers),
        timing(c),
    ))
}

/// The job's heartbeat and reconnect times, from `train.cluster`.
fn timing(c: &ClusterConfig) -> Timing {
    Timing {
        heartbeat_timeout: Duration::from_secs_f32(c.heartbeat_timeout_s),
        heartbeat_interval: Duration::from_millis(u64::from(c.heartbeat_interval_ms)),
        idle_timeout: Duration::from_secs_f32(c.reconnect_s),
    }
}
