//! `navthinker worker`: join a coordinator's job.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use navthinker_train::ConfigLayers;
use navthinker_worker::{Faults, WorkerOptions, run as run_worker};

#[derive(Debug, Args)]
pub struct WorkerArgs {
    /// The coordinator's address (host:port).
    #[arg(long)]
    coordinator: String,
    /// File with the job's shared secret (else NAVTHINKER_TOKEN).
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Join without a token: only a coordinator on loopback started with --insecure-loopback.
    #[arg(long)]
    insecure_loopback: bool,
    /// Talk TLS to the coordinator, whose certificate must chain to this CA (PEM).
    #[arg(long, value_name = "PEM")]
    tls_ca: Option<PathBuf>,
    /// The name the coordinator's certificate must carry (default: the host of --coordinator).
    #[arg(long, requires = "tls_ca")]
    tls_domain: Option<String>,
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
    /// Test knob: from update UPDATE on, every gradient of this worker is NaN.
    #[arg(long, hide = true, value_name = "UPDATE")]
    nan_from: Option<u64>,
    /// Test knob: heartbeat, but never join a ring.
    #[arg(long, hide = true)]
    no_ring: bool,
}

/// `navthinker worker`.
pub fn worker(layers: &ConfigLayers, a: WorkerArgs) -> Result<()> {
    let loopback = a.coordinator.starts_with("127.")
        || a.coordinator.starts_with("localhost")
        || a.coordinator.starts_with("[::1]");
    let token = navthinker_proto::job_token(
        a.token_file.as_deref(),
        a.insecure_loopback,
        loopback,
        &format!("the coordinator at {}", a.coordinator),
    )?;
    let ring_bind = a
        .ring_bind
        .clone()
        .unwrap_or_else(|| if loopback { "127.0.0.1:0".into() } else { "0.0.0.0:0".into() });
    let host = std::env::var("HOSTNAME").unwrap_or_else(|_| "worker".into());
    let opts = WorkerOptions {
        coordinator: a.coordinator.clone(),
        token,
        name: a.name.clone().unwrap_or_else(|| format!("{host}-{}", std::process::id())),
        ring_bind,
        ring_host: a.ring_host.clone(),
        // Until the job's configuration arrives: train.cluster.reconnect_s's default.
        reconnect: Duration::from_secs_f32(navthinker_train::ClusterConfig::default().reconnect_s),
        tls: match &a.tls_ca {
            Some(p) => Some(navthinker_proto::ClientTls {
                ca_pem: navthinker_proto::read_pem(p, "--tls-ca")?,
                domain: a.tls_domain.clone(),
            }),
            None => None,
        },
        build: crate::build_info::current(),
        // Only this machine's paths: the job's configuration is the coordinator's.
        local: ConfigLayers { scene_dir: layers.scene_dir.clone(), ..ConfigLayers::default() },
        faults: Faults {
            slowdown: a.slowdown,
            die_at: parse_die_at(a.die_at.as_deref())?,
            nan_from: a.nan_from,
            no_ring: a.no_ring,
        },
    };
    if !navthinker_worker::FAULTS
        && (opts.faults.slowdown > 1.0
            || opts.faults.die_at.is_some()
            || opts.faults.nan_from.is_some()
            || opts.faults.no_ring)
    {
        bail!(
            "--slowdown, --die-at, --nan-from and --no-ring are fault-test knobs: build with `--features faults` (the test build has it)"
        );
    }
    let (signals, usr1) = install_signals()?;
    let out = run_worker(opts, signals, usr1)?;
    tracing::info!(
        "worker done at update {} ({} env steps): {}",
        out.update,
        out.env_steps,
        out.reason
    );
    Ok(())
}

/// `--die-at UPDATE:rollout|allreduce`, parsed.
fn parse_die_at(die_at: Option<&str>) -> Result<Option<(u64, navthinker_worker::DieAt)>> {
    Ok(match die_at {
        None => None,
        Some(s) => {
            let (u, w) = s
                .split_once(':')
                .ok_or_else(|| anyhow!("--die-at takes UPDATE:rollout or UPDATE:allreduce"))?;
            let u: u64 = u.parse().with_context(|| format!("--die-at: bad update `{u}`"))?;
            let w = match w {
                "rollout" => navthinker_worker::DieAt::Rollout,
                "allreduce" => navthinker_worker::DieAt::AllReduce,
                other => bail!("--die-at: `{other}` is not rollout or allreduce"),
            };
            Some((u, w))
        }
    })
}

/// The signal flags: any of SIGINT/SIGTERM/SIGUSR1 seen, and SIGUSR1 seen.
fn install_signals() -> Result<(Arc<AtomicBool>, Arc<AtomicBool>)> {
    // The first SIGINT/SIGTERM/SIGUSR1 asks the coordinator to stop the job (it checkpoints;
    // USR1 also asks for a requeue); a second one exits at once.
    let signals = Arc::new(AtomicBool::new(false));
    let usr1 = Arc::new(AtomicBool::new(false));
    for sig in
        [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM, signal_hook::consts::SIGUSR1]
    {
        signal_hook::flag::register_conditional_shutdown(sig, 130, signals.clone())
            .context("installing signal handlers")?;
        signal_hook::flag::register(sig, signals.clone()).context("installing signal handlers")?;
    }
    signal_hook::flag::register(signal_hook::consts::SIGUSR1, usr1.clone())
        .context("installing signal handlers")?;
    Ok((signals, usr1))
}
