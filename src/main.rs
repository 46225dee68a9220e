//! `navthinker`: the command-line front end. Parses arguments and calls the
//! libraries; all behaviour lives in the crates.

mod cluster;
mod commands;
mod plot;
mod run_dir;
mod train;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "navthinker", version, about = "Social-navigation training and evaluation (DD-PPO + action-conditioned world model)")]
struct Cli {
    /// TOML config layered on the embedded defaults; repeat to layer several in order
    /// (e.g. a base then configs/methods/ppo.toml); then NAVTHINKER__SECTION__KEY variables.
    #[arg(long, global = true)]
    config: Vec<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Evaluate controllers on an episode set and print SR, SPL, PSC, H-Coll (T-SR, T-SPL).
    Eval(commands::EvalArgs),
    /// Generate episode datasets.
    #[command(subcommand)]
    Episodes(commands::EpisodesCmd),
    /// Export or describe procedural scenes.
    #[command(subcommand)]
    Scene(commands::SceneCmd),
    /// Render one depth frame of a static scene to .npy and .png.
    Render(commands::RenderArgs),
    /// Train a policy (and world model): encoder pre-training, world model, PPO; MCAP metrics and checkpoints.
    Train(train::TrainArgs),
    /// Serve a job's coordinator: membership, generations, scene shards, rollout counts, metrics, checkpoints.
    Coordinator(cluster::CoordinatorArgs),
    /// Join a coordinator's job as a rollout worker.
    Worker(cluster::WorkerArgs),
    /// Learning curves of runs as a PNG.
    Plot(plot::PlotArgs),
    /// Throughput benchmarks.
    #[command(subcommand)]
    Bench(commands::BenchCmd),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn,navthinker_coordinator=info".into()))
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let cmd = match cli.command {
        Command::Train(a) => return finish(train::run(&cli.config, a)),
        Command::Plot(a) => return finish(plot::run(a)),
        Command::Coordinator(a) => return finish(cluster::coordinator(&cli.config, a)),
        Command::Worker(a) => return finish(cluster::worker(a)),
        other => other,
    };
    let result = navthinker_train::AppConfig::load(&cli.config).map_err(anyhow::Error::from).and_then(|cfg| match cmd {
        Command::Eval(a) => commands::eval(&cfg, a),
        Command::Episodes(c) => commands::episodes(&cfg, c),
        Command::Scene(c) => commands::scene(&cfg, c),
        Command::Render(a) => commands::render(&cfg, a),
        Command::Bench(c) => commands::bench(&cfg, c),
        Command::Train(_) | Command::Plot(_) | Command::Coordinator(_) | Command::Worker(_) => Ok(()), // returned above
    });
    finish(result)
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
