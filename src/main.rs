//! `navthinker`: the command-line front end. `main` parses and dispatches;
//! each subcommand is a module of [`cmd`] (its arguments and a thin body over
//! the crates), results are printed through [`summary`], and [`launcher`]
//! starts a coordinator and workers on loopback.

mod async_rt;
mod build_info;
mod cmd;
mod curves;
mod launcher;
mod run_dir;
mod scene_args;
mod summary;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use navthinker_train::{AppConfig, ConfigLayers};

#[derive(Debug, Parser)]
#[command(name = "navthinker", version = env!("NAVTHINKER_BUILD_VERSION"), about = "Social-navigation training and evaluation (DD-PPO + action-conditioned world model)")]
struct Cli {
    /// TOML config layered on the embedded defaults; repeat to layer several in order
    /// (e.g. a base then configs/methods/ppo.toml); then NAVTHINKER__SECTION__KEY variables.
    #[arg(long, global = true)]
    config: Vec<PathBuf>,
    /// One value over the --config layers, before NAVTHINKER__ variables: `section.key=value`
    /// (repeatable; the value is TOML, or a string), e.g. `--set train.ppo.lr=1e-4`.
    #[arg(long, global = true, value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Where episode files' `scene_id` paths are found (habitat-lab's scene
    /// directory; config `env.scenes.dir`, default `.`). It is part of the
    /// job's configuration, so the workers of a training job get it.
    #[arg(long, global = true)]
    scene_dir: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Evaluate controllers on an episode set and print SR, SPL, PSC, H-Coll (T-SR, T-SPL).
    Eval(cmd::eval::EvalArgs),
    /// The rule-based rows (A*, ORCA) on the default sets, or on given episode sets, beside the paper's Tables I and II.
    Calibrate(cmd::calibrate::CalibrateArgs),
    /// Generate episode datasets.
    #[command(subcommand)]
    Episodes(cmd::episodes::EpisodesCmd),
    /// Export or describe procedural scenes.
    #[command(subcommand)]
    Scene(cmd::scene::SceneCmd),
    /// Render one depth frame of a static scene to .npy and .png.
    Render(cmd::render::RenderArgs),
    /// Train a policy (and world model): encoder pre-training, world model, PPO; MCAP metrics and checkpoints.
    Train(cmd::train::TrainArgs),
    /// Serve a job's coordinator: membership, generations, scene shards, rollout counts, metrics, checkpoints.
    Coordinator(cmd::coordinator::CoordinatorArgs),
    /// Join a coordinator's job as a rollout worker.
    Worker(cmd::worker::WorkerArgs),
    /// A checkpoint's world model on its own policy's held-out rollouts (the paper's Table V protocol),
    /// beside the copy-last-frame and constant-velocity baselines, overall and per action.
    WmEval(cmd::wm::WmEvalArgs),
    /// Train a world model offline on a checkpoint's own rollouts and report how it learns (schedules, loss variants).
    WmFit(cmd::wm::WmFitArgs),
    /// Draw what a checkpoint's world model imagines for each action at one step of an episode, beside what happens.
    Imagine(cmd::wm::ImagineArgs),
    /// A paper table end to end: train every learned row for one budget and seeds, evaluate every row
    /// on the same sets, write Markdown, JSON and bar charts with 95 % intervals beside the paper's values.
    Experiment(cmd::experiment::ExperimentArgs),
    /// Serve a checkpoint to robots over gRPC (navthinker/policy/v1/policy.proto): sessions, batching, the camera rule.
    Serve(cmd::serve::ServeArgs),
    /// Our simulator as a robot of a policy server: episodes driven over the network, with eval's metrics.
    Robot(cmd::serve::RobotArgs),
    /// A checkpoint's networks as safetensors with PyTorch's names and layouts (scripts/torch_policy.py loads them).
    Export(cmd::export::ExportArgs),
    /// Learning curves of runs as a PNG.
    Plot(cmd::plot::PlotArgs),
    /// One self-contained HTML page of runs: learning curves, held-out evaluations, the world model, configs; CSV / JSONL of /train/stats.
    Report(cmd::report::ReportArgs),
    /// Throughput benchmarks.
    #[command(subcommand)]
    Bench(cmd::bench::BenchCmd),
    /// The resolved configuration (`config show [--explain]`).
    #[command(subcommand)]
    Config(cmd::config::ConfigCmd),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(
            |_| "warn,navthinker_coordinator=info,navthinker::progress=info".into(),
        ))
        .with_writer(std::io::stderr)
        // Colour only for a person at a terminal: not in files, Slurm logs or pipes, nor under NO_COLOR.
        .with_ansi(
            std::io::IsTerminal::is_terminal(&std::io::stderr())
                && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty()),
        )
        .init();
    let cli = Cli::parse();
    let scene_dir = match cli.scene_dir.as_deref().map(local_dir).transpose() {
        Ok(d) => d,
        Err(e) => return finish(Err(e)),
    };
    let layers = ConfigLayers { files: cli.config, sets: cli.set, scene_dir };
    let cfg = || AppConfig::resolve(&layers);
    finish(match cli.command {
        Command::Train(a) => cmd::train::run(&layers, a),
        Command::Coordinator(a) => cmd::coordinator::coordinator(&layers, a),
        Command::Worker(a) => cmd::worker::worker(&layers, a),
        Command::Experiment(a) => cmd::experiment::experiment(&layers, a),
        Command::Config(c) => cmd::config::config(&layers, c),
        Command::Plot(a) => cmd::plot::run(a),
        Command::WmEval(a) => cmd::wm::wm_eval_cmd(&layers, a),
        Command::Imagine(a) => cmd::wm::imagine_cmd(&layers, a),
        Command::WmFit(a) => cmd::wm::wm_fit_cmd(&layers, a),
        Command::Serve(a) => cmd::serve::serve(a),
        Command::Export(a) => cmd::export::export(a),
        Command::Report(a) => cmd::report::report(a),
        Command::Eval(a) => cmd::eval::eval(&layers, a),
        Command::Calibrate(a) => {
            cfg().map_err(Into::into).and_then(|c| cmd::calibrate::calibrate(&c, a))
        }
        Command::Episodes(e) => {
            cfg().map_err(Into::into).and_then(|c| cmd::episodes::episodes(&c, e))
        }
        Command::Scene(e) => cfg().map_err(Into::into).and_then(|c| cmd::scene::scene(&c, e)),
        Command::Render(a) => cfg().map_err(Into::into).and_then(|c| cmd::render::render(&c, a)),
        Command::Bench(b) => cfg().map_err(Into::into).and_then(|c| cmd::bench::bench(&c, b)),
        Command::Robot(a) => cfg().map_err(Into::into).and_then(|c| cmd::serve::robot(&c, a)),
    })
}

/// `--scene-dir`, absolute, so that workers started elsewhere resolve the same files.
fn local_dir(dir: &std::path::Path) -> anyhow::Result<std::path::PathBuf> {
    if !dir.is_dir() {
        anyhow::bail!("--scene-dir {}: not a directory", dir.display());
    }
    Ok(std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf()))
}

fn finish(result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
