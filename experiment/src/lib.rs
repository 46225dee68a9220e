//! `navthinker experiment`: a paper table as one resumable job. Every learned
//! row trains for the same robot-step budget and seeds through the normal
//! `train` path (a coordinator and workers on loopback); every final
//! checkpoint and every rule-based row is evaluated on the same episode
//! sets under the same step budget; the cells get bootstrap intervals and
//! go to `DIR/<name>.md`, `.json` and one PNG per metric.
//!
//! Each learned (row, seed) is a run directory named by its method, seed and
//! the hash of its resolved configuration, under `--runs`; each evaluation
//! is a record file under `OUT/records/`, named by the hash of what it
//! measured (the configuration, the set's definition, the step budget). A
//! row whose records are all present is done, with or without its run
//! directory, so the records (small, kept with the tables) carry an
//! experiment across machines and interruptions; tables that share a row (the
//! same configuration and seed) share its training; a killed experiment
//! goes on where it stopped (`--resume` continues a run from its last
//! checkpoint).

pub mod builds;
pub mod chart;
mod job;
pub mod report;
pub mod spec;

pub use job::run;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use navthinker_env::episode::DefaultSet;
use navthinker_env::{AssetCache, Dataset, EpisodeRecord, Summary};
use navthinker_learner::ActionChoice;
use navthinker_runfiles::{BuildInfo, list_checkpoints, write_atomic};
use navthinker_train::{AppConfig, ConfigLayers, load_dataset};
use serde_json::{Value, json};

use builds::Builds;
use report::{Cell, Outcome};
use spec::{Experiment, SetSpec, slug};

/// What an experiment needs from the program that runs it: training jobs and
/// checkpoint evaluations on a cluster (the `navthinker` binary starts a
/// coordinator and workers on loopback), and that program's build, which
/// every record the experiment writes carries.
pub trait Cluster {
    /// The build that trains and evaluates.
    fn build(&self) -> BuildInfo;
    /// Train one run to its last update.
    fn train(&self, run: TrainRun<'_>) -> Result<()>;
    /// Every episode of `data` run by `checkpoint` on `workers` workers, in file order.
    fn evaluate(
        &self,
        checkpoint: &Path,
        layers: &ConfigLayers,
        data: &Dataset,
        choice: ActionChoice,
        workers: usize,
    ) -> Result<Vec<EpisodeRecord>>;
}

/// One training job: a new run in `run_dir` configured by `layers`, or a
/// stopped run continued from its own configuration (`resume`).
#[derive(Debug)]
pub struct TrainRun<'a> {
    pub layers: ConfigLayers,
    pub run_dir: Option<&'a Path>,
    pub resume: Option<&'a Path>,
    pub workers: usize,
}

/// What the command line may change in the file.
#[derive(Debug, Clone, Default)]
pub struct Options {
    pub seeds: Option<u64>,
    pub first_seed: Option<u64>,
    pub budget_steps: Option<u64>,
    pub workers: Option<usize>,
    /// Tables go here.
    pub out: PathBuf,
    /// Run directories and evaluation records go here.
    pub runs: PathBuf,
    /// Continue runs that stopped at a checkpoint before their last update.
    pub resume: bool,
    /// Print the plan (rows, seeds, updates, what is done) and stop.
    pub plan_only: bool,
    /// Write the tables from the records present, training and evaluating nothing.
    pub report_only: bool,
    /// Refuse to use records or runs of another build than this binary's.
    pub require_one_build: bool,
}

/// One learned row at one seed.
#[derive(Debug, Clone)]
struct Planned {
    row: usize,
    seed: u64,
    toml: String,
    hash: String,
    dir: PathBuf,
    updates: u64,
    steps_per_update: u64,
}

impl Planned {
    fn final_checkpoint(&self) -> PathBuf {
        self.dir.join("checkpoints").join(format!("ckpt-{}.mcap", self.updates))
    }

    /// Where the run stands. A run directory whose `config.toml` resolves to
    /// another configuration is an error, so a run moved in from elsewhere
    /// (`navthinker train` with the same configuration) is taken only if it is this row.
    fn state(&self) -> Result<RunState> {
        let saved = self.dir.join("config.toml");
        if let Ok(text) = std::fs::read_to_string(&saved) {
            let cfg = AppConfig::from_toml(&text, &saved.display().to_string())?;
            let h = config_hash(&cfg)?;
            if h != self.hash {
                bail!(
                    "{}: this run directory holds another configuration (hash {h}, not {}); move it away or use another --runs",
                    self.dir.display(),
                    self.hash
                );
            }
        }
        if self.final_checkpoint().exists() {
            return Ok(RunState::Done);
        }
        let last = list_checkpoints(&self.dir.join("checkpoints"))?.last().map(|(u, _)| *u);
        Ok(match last {
            Some(u) => RunState::Stopped(u),
            None => RunState::New,
        })
    }
}

/// The order the learned (row, seed) jobs are taken in (`None`: evaluated): the evaluated ones
/// first, so the first table written already has every measured row; then the trained ones, so
/// their evaluations do not wait behind the training of others; then those to train.
fn run_order(states: &[Option<RunState>]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..states.len()).collect();
    order.sort_by_key(|&k| match states[k] {
        None => 0,
        Some(RunState::Done) => 1,
        Some(RunState::Stopped(_) | RunState::New) => 2,
    });
    order
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RunState {
    Done,
    /// Checkpoints up to this update, not the last one.
    Stopped(u64),
    New,
}

/// The hash that names a run: its resolved configuration, less `train.run_name`
/// (a default directory name, which changes nothing that is trained).
pub fn config_hash(cfg: &AppConfig) -> Result<String> {
    let mut c = cfg.clone();
    c.train.run_name = String::new();
    Ok(short_hash(&c.to_toml()?))
}

/// The first 12 hex digits of the BLAKE3 hash of `text`.
fn short_hash(text: &str) -> String {
    blake3::hash(text.as_bytes()).to_hex()[..12].to_string()
}

/// Robots per episode of a training set.
fn robots_of(cfg: &AppConfig) -> Result<usize> {
    let spec = &cfg.train.episodes.train;
    if let Some(name) = spec.strip_prefix("default:") {
        return Ok(DefaultSet::find(name)?.robots);
    }
    let d = Dataset::read_limited(Path::new(spec), cfg.episodes.max_file_mib << 20)?;
    Ok(d.episodes.first().with_context(|| format!("{spec}: no episodes"))?.robots.len())
}

/// The training jobs: every learned row × seed, its configuration resolved and hashed.
fn plan(e: &Experiment, runs: &Path, workers: Option<usize>) -> Result<Vec<Planned>> {
    let mut out = Vec::new();
    for (ri, row) in e.rows.iter().enumerate() {
        if row.agent.is_some() {
            continue;
        }
        let mut files = e.configs.clone();
        files.extend(row.configs.iter().cloned());
        let texts: Vec<(String, String)> = row
            .overrides
            .iter()
            .map(|t| (format!("row `{}` override", row.name), t.clone()))
            .collect();
        for seed in e.seeds() {
            let mut cfg = AppConfig::load_layers(&files, &texts)
                .with_context(|| format!("row `{}`", row.name))?;
            if let Some(w) = workers.or(e.header.workers) {
                cfg.train.cluster.workers = w;
            }
            let tc = &cfg.train;
            let steps_per_update =
                (tc.num_envs * robots_of(&cfg)? * tc.ppo.num_steps * tc.cluster.workers) as u64;
            let updates = e.header.budget_steps.div_ceil(steps_per_update);
            cfg.train.seed = seed;
            cfg.train.updates = updates;
            cfg.train.run_name = format!("{}-s{seed}", cfg.train.method.name());
            cfg.validate().with_context(|| format!("row `{}`", row.name))?;
            let toml = cfg.to_toml()?;
            let hash = config_hash(&cfg)?;
            let dir = runs.join(format!("{}-{hash}", cfg.train.run_name));
            out.push(Planned { row: ri, seed, toml, hash, dir, updates, steps_per_update });
        }
    }
    Ok(out)
}

/// An evaluation set: what names it (without loading it) and, once needed, its episodes.
struct EvalSet {
    /// `default:NAME` or a file.
    spec: String,
    max_geodesic: f32,
    /// What an evaluation's hash covers: the set's definition, the generator's settings (a default
    /// set regenerates bit-identically from them) or the file's bytes, the step budget.
    key: Value,
    loaded: Option<Dataset>,
}

fn eval_set(base: &AppConfig, s: &SetSpec) -> Result<EvalSet> {
    let spec = s.episodes.clone().unwrap_or_else(|| base.train.episodes.val.clone());
    let geo = s.max_geodesic.unwrap_or(if spec.starts_with("default:") {
        base.train.episodes.max_geodesic
    } else {
        0.0
    });
    let source = if spec.starts_with("default:") {
        short_hash(&toml::to_string(&base.episodes)?)
    } else {
        let bytes =
            std::fs::read(&spec).with_context(|| format!("set `{}`: reading {spec}", s.name))?;
        blake3::hash(&bytes).to_hex()[..12].to_string()
    };
    let key = json!({"kind": format!("{:?}", s.kind), "episodes": spec, "count": s.count, "max_geodesic": geo, "source": source, "max_steps": base.env.robot.max_steps});
    Ok(EvalSet { spec, max_geodesic: geo, key, loaded: None })
}

impl EvalSet {
    /// The episodes, generated or read the first time they are needed.
    fn load(&mut self, base: &AppConfig, assets: &AssetCache, s: &SetSpec) -> Result<&Dataset> {
        if self.loaded.is_none() {
            let data = load_dataset(assets, &base.episodes, &self.spec, self.max_geodesic, s.count)
                .with_context(|| format!("set `{}`: loading episodes `{}`", s.name, self.spec))?;
            if data.episodes.is_empty() {
                bail!("set `{}`: `{}` has no episodes", s.name, self.spec);
            }
            self.loaded = Some(data);
        }
        self.loaded.as_ref().context("the set is loaded")
    }

    /// `default:NAME (N episodes, geodesic <= G m)`: the count loaded, or the one asked for.
    fn describe(&self, s: &SetSpec) -> String {
        let n = self.loaded.as_ref().map_or(s.count, |d| d.episodes.len());
        let filter = if self.max_geodesic > 0.0 {
            format!(", geodesic <= {} m", self.max_geodesic)
        } else {
            String::new()
        };
        format!("{} ({n} episodes{filter})", self.spec)
    }
}

/// A cached evaluation and its provenance: `path` holds `{"key": .., "provenance": .., "outcome": ..}`.
fn cached(path: &Path, key: &Value) -> Option<(Outcome, Value)> {
    let text = std::fs::read_to_string(path).ok()?;
    let v: Value = serde_json::from_str(&text).ok()?;
    if &v["key"] != key {
        return None;
    }
    Some((serde_json::from_value(v["outcome"].clone()).ok()?, v["provenance"].clone()))
}

fn store(path: &Path, key: &Value, provenance: &Value, o: &Outcome) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let text = serde_json::to_string(&json!({"key": key, "provenance": provenance, "outcome": o}))?;
    write_atomic(path, text.as_bytes())?;
    Ok(())
}

fn hms(s: f64) -> String {
    let s = s.max(0.0) as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// Where the evaluations of a (row, seed) or a rule-based row live: `OUT/records/<subject>/<set>-<hash>.json`.
fn record_path(out: &Path, subject: &str, set: &SetSpec, key: &Value) -> PathBuf {
    out.join("records").join(subject).join(format!(
        "{}-{}.json",
        slug(&set.name),
        short_hash(&key.to_string())
    ))
}

/// The cells `[row][set][metric]` of what is measured so far.
fn cells_of(e: &Experiment, outcomes: &[Vec<Vec<(u64, Outcome)>>]) -> Vec<Vec<Vec<Option<Cell>>>> {
    let resamples = e.header.bootstrap;
    e.rows
        .iter()
        .enumerate()
        .map(|(ri, row)| {
            e.sets
                .iter()
                .enumerate()
                .map(|(si, s)| {
                    let got: Vec<&Outcome> = outcomes[ri][si].iter().map(|(_, o)| o).collect();
                    e.columns(s)
                        .iter()
                        .enumerate()
                        .map(|(mi, m)| {
                            let paper = row.paper.get(&s.name).and_then(|p| p.get(m.key)).copied();
                            let seed = (ri * 1000 + si * 100 + mi) as u64;
                            if got.is_empty() {
                                None
                            } else {
                                report::cell(&got, *m, paper, resamples, seed)
                            }
                        })
                        .collect()
                })
                .collect()
        })
        .collect()
}

/// The lines under a table: files, budget, how rows act, the sets, the builds.
fn settings_of(
    e: &Experiment,
    sets: &[EvalSet],
    workers: usize,
    builds: Vec<String>,
) -> Vec<String> {
    let mut settings = vec![
        format!(
            "experiment file `{}`; training configuration `{}`",
            e.file.display(),
            e.configs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join("` + `")
        ),
        format!(
            "budget: {} robot-steps per learned row and seed; seeds {}; {} worker(s) per training job",
            e.header.budget_steps,
            e.seeds().iter().map(u64::to_string).collect::<Vec<_>>().join(", "),
            workers
        ),
        format!(
            "learned rows act {}; intervals: 95 % bootstrap ({} resamples) over seeds and episodes (world-model cells: over seeds)",
            if e.header.greedy { "greedily" } else { "by sampling" },
            e.header.bootstrap
        ),
    ];
    for (s, l) in e.sets.iter().zip(sets) {
        settings.push(format!("set {}: {}", s.name, l.describe(s)));
    }
    settings.extend(builds);
    settings
}

/// One row of the table's JSON: its runs, builds, and per set its cells and per-seed figures.
fn row_json(
    e: &Experiment,
    ri: usize,
    planned: &[Planned],
    cells: &[Vec<Vec<Option<Cell>>>],
    outcomes: &[Vec<Vec<(u64, Outcome)>>],
    builds: &BTreeSet<String>,
) -> Result<Value> {
    let row = &e.rows[ri];
    let runs: Vec<Value> = planned
        .iter()
        .filter(|p| p.row == ri)
        .map(|p| json!({"seed": p.seed, "run_dir": p.dir.display().to_string(), "config_hash": p.hash, "updates": p.updates, "robot_steps": p.updates * p.steps_per_update}))
        .collect();
    let mut by_set = serde_json::Map::new();
    for (si, s) in e.sets.iter().enumerate() {
        let mut cols = serde_json::Map::new();
        for (mi, m) in e.columns(s).iter().enumerate() {
            cols.insert(m.key.into(), serde_json::to_value(&cells[ri][si][mi])?);
        }
        let per_seed: Vec<Value> = outcomes[ri][si]
            .iter()
            .map(|(seed, o)| match o {
                Outcome::Navigation { records } => {
                    json!({"seed": seed, "summary": Summary::of(records).rates_json()})
                }
                Outcome::WorldModel { all, sr, episodes } => {
                    json!({"seed": seed, "world_model": all, "sr": sr, "episodes": episodes})
                }
                Outcome::NotApplicable { why } => json!({"seed": seed, "not_applicable": why}),
            })
            .collect();
        by_set.insert(s.name.clone(), json!({"cells": cols, "per_seed": per_seed}));
    }
    Ok(json!({
        "name": row.name,
        "kind": if row.agent.is_some() { "rule-based" } else { "learned" },
        "agent": row.agent.map(|a| a.name()),
        "configs": row.configs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "runs": runs,
        "builds": builds,
        "sets": by_set,
    }))
}

/// Rewrite the tables from what is measured so far: `<name>.md`, `.json`, one PNG per metric.
fn write_report(
    e: &Experiment,
    sets: &[EvalSet],
    planned: &[Planned],
    outcomes: &[Vec<Vec<(u64, Outcome)>>],
    builds: (&[BTreeSet<String>], &Builds),
    out: &Path,
    workers: usize,
) -> Result<()> {
    let (row_builds, known) = builds;
    let named: Vec<(String, BTreeSet<String>)> =
        e.rows.iter().zip(row_builds).map(|(r, b)| (r.name.clone(), b.clone())).collect();
    let (build_lines, one_build) = builds::summary(&named, known);
    let cells = cells_of(e, outcomes);
    let md = report::markdown(e, &cells, &settings_of(e, sets, workers, build_lines));
    write_atomic(&out.join(format!("{}.md", e.header.name)), md.as_bytes())?;
    let rows = (0..e.rows.len())
        .map(|ri| row_json(e, ri, planned, &cells, outcomes, &row_builds[ri]))
        .collect::<Result<Vec<_>>>()?;
    let sets_json: Vec<Value> = e.sets.iter().zip(sets).map(|(s, l)| json!({"name": s.name, "kind": format!("{:?}", s.kind), "what": l.describe(s), "key": l.key})).collect();
    let used: Vec<Value> = known
        .described
        .iter()
        .filter(|(id, _)| row_builds.iter().any(|b| b.contains(*id)))
        .map(|(id, d)| json!({"id": id, "describe": d}))
        .collect();
    let j = json!({
        "experiment": e.header.name,
        "title": e.header.title,
        "file": e.file.display().to_string(),
        "budget_steps": e.header.budget_steps,
        "seeds": e.seeds(),
        "workers": workers,
        "greedy": e.header.greedy,
        "bootstrap": e.header.bootstrap,
        "units": "rates as fractions in [0, 1]; paper values converted to the same unit",
        "sets": sets_json,
        "one_build": one_build,
        "builds": used,
        "rows": rows,
    });
    write_atomic(
        &out.join(format!("{}.json", e.header.name)),
        serde_json::to_string_pretty(&j)?.as_bytes(),
    )?;
    let mut drawn: BTreeMap<&str, ()> = BTreeMap::new();
    for m in &e.metrics {
        if drawn.insert(m.key, ()).is_none() {
            let png = out.join(format!("{}-{}.png", e.header.name, m.key.replace('_', "-")));
            chart::bar_chart(e, &cells, *m, &png)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evaluated_jobs_come_first_then_trained_then_the_rest_each_in_plan_order() {
        let states = [
            Some(RunState::New),
            None,
            Some(RunState::Done),
            Some(RunState::Stopped(4)),
            None,
            Some(RunState::Done),
        ];
        assert_eq!(run_order(&states), vec![1, 4, 2, 5, 0, 3]);
    }
}
