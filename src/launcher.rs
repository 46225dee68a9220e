//! The local launcher: a coordinator and N workers as child processes of
//! this one on loopback (`navthinker train`, `navthinker eval --workers N`).

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use navthinker_env::{Dataset, EpisodeRecord};
use navthinker_train::{AppConfig, ConfigLayers};

/// The line a coordinator prints first on stdout.
pub const ADDR_LINE: &str = "coordinator listening on ";

/// What becomes of the coordinator's stdout after its first line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stdout {
    /// Printed on this process's stdout as it comes.
    Relay,
    /// Read and dropped (the caller prints its own result; the coordinator's
    /// comes back in a file).
    Drop,
}

/// Children of a local launch: the coordinator first, then the workers.
struct Local {
    coordinator: Child,
    workers: Vec<Child>,
    addr: String,
    stdout: Option<std::thread::JoinHandle<()>>,
}

impl Local {
    /// Start `navthinker [--config ..] [--set ..] coordinator ARGS` and `workers` workers on loopback.
    fn start(
        layers: &ConfigLayers,
        coordinator_args: &[String],
        workers: usize,
        slowdown: Option<f32>,
        output: Stdout,
    ) -> Result<Local> {
        let exe = std::env::current_exe().context("locating the navthinker binary")?;
        // One token per job, handed to the coordinator and the workers through their
        // environment (not their command lines, which every local user can read).
        let token = navthinker_proto::new_token()?;
        let mut c = Command::new(&exe);
        c.env("NAVTHINKER_TOKEN", &token);
        c.args(layers.args());
        c.arg("coordinator")
            .arg("--listen")
            .arg("127.0.0.1:0")
            .args(coordinator_args)
            .stdout(Stdio::piped());
        let mut coordinator = c.spawn().context("starting the coordinator")?;
        let out = coordinator.stdout.take().ok_or_else(|| anyhow!("no coordinator stdout"))?;
        let mut rd = BufReader::new(out);
        let mut first = String::new();
        rd.read_line(&mut first)?;
        let Some(addr) = first.trim().strip_prefix(ADDR_LINE).map(str::to_string) else {
            let status = coordinator.wait()?;
            bail!("the coordinator did not start ({status})");
        };
        // Relay (or drop) the rest of the coordinator's stdout.
        let stdout = std::thread::spawn(move || {
            for line in rd.lines().map_while(Result::ok) {
                if output == Stdout::Relay {
                    println!("{line}");
                }
            }
        });
        let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2);
        let threads = (cores / workers.max(1)).max(1);
        let mut ws = Vec::new();
        for i in 0..workers {
            let mut w = Command::new(&exe);
            w.env("NAVTHINKER_TOKEN", &token);
            if let Some(d) = &layers.scene_dir {
                // This machine's scene files, for the job's configuration (the coordinator's).
                w.arg("--scene-dir").arg(d);
            }
            w.arg("worker")
                .arg("--coordinator")
                .arg(&addr)
                .arg("--name")
                .arg(format!("worker-{i}"));
            if let (Some(s), true) = (slowdown, i + 1 == workers) {
                w.arg("--slowdown").arg(s.to_string());
            }
            // A share of the cores each: rayon's pool for flex, OpenMP's for libtorch (tch).
            for var in ["RAYON_NUM_THREADS", "OMP_NUM_THREADS"] {
                if std::env::var_os(var).is_none() {
                    w.env(var, threads.to_string());
                }
            }
            ws.push(w.stdout(Stdio::null()).spawn().context("starting a worker")?);
        }
        Ok(Local { coordinator, workers: ws, addr, stdout: Some(stdout) })
    }

    /// Wait for the coordinator (forwarding SIGINT/SIGTERM to it), then for the workers.
    fn wait(mut self, signal: &AtomicBool) -> Result<std::process::ExitStatus> {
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
        if let Some(h) = self.stdout.take() {
            let _ = h.join();
        }
        Ok(status)
    }
}

/// A training job on loopback: what `navthinker train` (and `experiment`) asks the launcher for.
#[derive(Debug, Default)]
pub struct LocalTrain<'a> {
    pub layers: ConfigLayers,
    /// `--run-dir` (default: `runs/<train.run_name>`).
    pub run_dir: Option<&'a Path>,
    /// `--updates`: overrides `train.updates`.
    pub updates: Option<u64>,
    /// `--resume DIR`: the run's own configuration, from its newest checkpoint.
    pub resume: Option<&'a Path>,
    /// Workers (default: `train.cluster.workers`).
    pub workers: Option<usize>,
    /// The coordinator prints its outcome as one JSON object.
    pub json: bool,
    /// Test knob: the last worker's environment steps take this many times as long.
    pub slowdown: Option<f32>,
}

/// `navthinker train` (the cluster on loopback): a coordinator and N workers.
pub fn train_local(job: &LocalTrain) -> Result<()> {
    let LocalTrain { ref layers, run_dir, updates, resume, workers, json, slowdown } = *job;
    let n = match (workers, resume) {
        (Some(n), _) => n,
        (None, Some(dir)) => {
            let p = dir.join("config.toml");
            let text =
                std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
            AppConfig::from_toml(&text, &p.display().to_string())?.train.cluster.workers
        }
        (None, None) => AppConfig::resolve(layers)?.train.cluster.workers,
    };
    if n == 0 {
        bail!("--workers must be >= 1");
    }
    if slowdown.is_some() && !navthinker_worker::FAULTS {
        bail!(
            "--slow-worker is a fault-test knob: build with `--features faults` (the test build has it)"
        );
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
    let local = Local::start(layers, &args, n, slowdown, Stdout::Relay)?;
    tracing::info!("coordinator at {} with {n} workers", local.addr);
    let status = local.wait(&signal)?;
    if !status.success() {
        bail!("the coordinator exited with {status}");
    }
    Ok(())
}

/// `navthinker eval --agent checkpoint:PATH --workers N`: the episodes dealt to N workers through a coordinator.
pub fn eval_local(
    checkpoint: &Path,
    layers: &ConfigLayers,
    data: &Dataset,
    greedy: bool,
    workers: usize,
) -> Result<Vec<EpisodeRecord>> {
    // The exact episodes the caller loaded, so the result matches a single-process evaluation.
    let tmp = std::env::temp_dir();
    let file = tmp.join(format!("navthinker-eval-{}.json.gz", std::process::id()));
    let out = tmp.join(format!("navthinker-eval-{}-records.json", std::process::id()));
    data.write(&file)?;
    let mut args = vec![
        "--workers".to_string(),
        workers.to_string(),
        "--eval".into(),
        checkpoint.display().to_string(),
        "--episodes".into(),
        file.display().to_string(),
        "--records".into(),
        out.display().to_string(),
    ];
    if greedy {
        args.push("--greedy".into());
    }
    let signal = Arc::new(AtomicBool::new(false));
    let res = (|| {
        // The checkpoint's configuration is the job's: of the caller's layers, only this machine's paths.
        let local_paths =
            ConfigLayers { scene_dir: layers.scene_dir.clone(), ..Default::default() };
        let local = Local::start(&local_paths, &args, workers, None, Stdout::Drop)?;
        let status = local.wait(&signal)?;
        if !status.success() {
            bail!("the eval coordinator exited with {status}");
        }
        let text = std::fs::read_to_string(&out)
            .with_context(|| format!("reading the eval coordinator's records {}", out.display()))?;
        let recs: Vec<EpisodeRecord> =
            serde_json::from_str(&text).context("the eval coordinator's records")?;
        if recs.len() != data.episodes.len() {
            bail!("the eval job returned {} of {} episodes", recs.len(), data.episodes.len());
        }
        Ok(recs)
    })();
    let _ = std::fs::remove_file(&file);
    let _ = std::fs::remove_file(&out);
    res
}

/// The cluster an experiment runs on: this binary's coordinator and workers on loopback.
pub struct Loopback;

impl navthinker_experiment::Cluster for Loopback {
    fn build(&self) -> navthinker_runfiles::BuildInfo {
        crate::build_info::current()
    }

    fn train(&self, run: navthinker_experiment::TrainRun<'_>) -> Result<()> {
        let navthinker_experiment::TrainRun { layers, run_dir, resume, workers } = run;
        train_local(&LocalTrain {
            layers,
            run_dir,
            resume,
            workers: Some(workers),
            ..Default::default()
        })
    }

    fn evaluate(
        &self,
        checkpoint: &Path,
        layers: &ConfigLayers,
        data: &Dataset,
        choice: navthinker_learner::ActionChoice,
        workers: usize,
    ) -> Result<Vec<EpisodeRecord>> {
        eval_local(
            checkpoint,
            layers,
            data,
            choice == navthinker_learner::ActionChoice::Greedy,
            workers,
        )
    }
}
