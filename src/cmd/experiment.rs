//! `navthinker experiment`: a paper table (`configs/experiments/table<N>.toml`) trained, evaluated and written out.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;
use navthinker_train::ConfigLayers;

use navthinker_experiment::{Options, run};

#[derive(Debug, Args)]
pub struct ExperimentArgs {
    /// The paper's table N: `configs/experiments/table<N>.toml` (from the repository root).
    /// Or give the experiment file with `--config FILE`.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=5))]
    table: Option<u8>,
    /// Seeds per learned row (overrides the file's `seeds`).
    #[arg(long)]
    seeds: Option<u64>,
    /// The first seed (overrides the file's `first_seed`; the seeds are S, S+1, …).
    #[arg(long)]
    first_seed: Option<u64>,
    /// Robot-steps per learned row and seed (overrides the file's `budget_steps`).
    #[arg(long)]
    budget_steps: Option<u64>,
    /// Worker processes per training job (and checkpoint evaluation).
    #[arg(long)]
    workers: Option<usize>,
    /// Where the tables go (`<name>.md`, `<name>.json`, `<name>-<metric>.png`) and the evaluation
    /// records (`records/`) that make a row done.
    #[arg(long, default_value = "results")]
    out: PathBuf,
    /// Where the run directories go (checkpoints: keep them out of version control).
    #[arg(long, default_value = "runs/experiments")]
    runs: PathBuf,
    /// Continue learned rows that stopped at a checkpoint before their last update.
    #[arg(long)]
    resume: bool,
    /// Print the plan (rows, seeds, updates, run directories, what is done) and stop.
    #[arg(long)]
    plan: bool,
    /// Write the tables from the evaluation records present (missing cells stay empty), training and evaluating nothing.
    #[arg(long, conflicts_with = "plan")]
    report: bool,
    /// Refuse to use evaluation records or runs made by another build than this binary
    /// (a pinned campaign: every cell of the table from one build).
    #[arg(long)]
    require_one_build: bool,
}

pub fn experiment(layers: &ConfigLayers, a: ExperimentArgs) -> Result<()> {
    if !layers.sets.is_empty() {
        bail!(
            "experiment takes no --set: a table's rows are configured in its experiment file (`override`)"
        );
    }
    if layers.scene_dir.is_some() {
        bail!(
            "experiment takes no --scene-dir: every row of a table reads the same files, so set env.scenes.dir in the experiment's configuration"
        );
    }
    let files = layers.files.as_slice();
    let file = match (a.table, files) {
        (Some(_), [_, ..]) => bail!("give either --table N or --config FILE, not both"),
        (Some(n), []) => {
            let p = PathBuf::from(format!("configs/experiments/table{n}.toml"));
            if !p.exists() {
                bail!(
                    "{}: not found (run from the repository root, or give the file with --config)",
                    p.display()
                );
            }
            p
        }
        (None, [f]) => f.clone(),
        (None, []) => bail!("give --table N (1-5) or --config FILE (an experiment file)"),
        (None, _) => {
            bail!("experiment takes one experiment file (--config FILE), not {}", files.len())
        }
    };
    let o = Options {
        seeds: a.seeds,
        first_seed: a.first_seed,
        budget_steps: a.budget_steps,
        workers: a.workers,
        out: a.out,
        runs: a.runs,
        resume: a.resume,
        plan_only: a.plan,
        report_only: a.report,
        require_one_build: a.require_one_build,
    };
    run(&file, &o, &crate::launcher::Loopback)
}
