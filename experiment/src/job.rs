//! One `navthinker experiment` run, step by step: read the table and apply
//! the command line, plan the training jobs and name every evaluation's
//! record, print the plan, evaluate the rule-based rows, then train and
//! evaluate each learned (row, seed), rewriting the tables after each.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use navthinker_analysis::wm_eval;
use navthinker_env::eval::evaluate;
use navthinker_env::{AssetCache, Dataset, Summary};
use navthinker_learner::ActionChoice;
use navthinker_runfiles::{BuildInfo, write_atomic};
use navthinker_train::{AppConfig, CheckpointEval, ConfigLayers, load_checkpoint_agent};
use serde_json::{Value, json};

use super::builds::Builds;
use super::report::Outcome;
use super::spec::{Experiment, SetKind};
use super::{
    Cluster, EvalSet, Options, Planned, RunState, TrainRun, cached, eval_set, hms, plan,
    record_path, run_order, short_hash, store, write_report,
};

/// An evaluation's record file and the key it must hold.
type Record = (PathBuf, Value);

/// Everything one run of the command works on.
struct Job<'o> {
    o: &'o Options,
    cluster: &'o dyn Cluster,
    e: Experiment,
    /// The experiment's shared configuration (what the rule-based rows run under).
    base: AppConfig,
    planned: Vec<Planned>,
    sets: Vec<EvalSet>,
    /// `[row][set]` for rule-based rows (empty for learned ones).
    agent_records: Vec<Vec<Record>>,
    /// `[planned][set]`.
    run_records: Vec<Vec<Record>>,
    /// Per planned job; `None`: every record present.
    states: Vec<Option<RunState>>,
    workers: usize,
    choice: ActionChoice,
    current: BuildInfo,
    known: Builds,
    /// `[row][set]`: one outcome per seed (one for a rule-based row).
    outcomes: Vec<Vec<Vec<(u64, Outcome)>>>,
    /// The builds each row's cells come from.
    row_builds: Vec<BTreeSet<String>>,
}

/// Runs the experiment `file`: trains its learned rows and evaluates its checkpoints on `cluster`.
pub fn run(file: &Path, o: &Options, cluster: &dyn Cluster) -> Result<()> {
    let mut job = Job::plan(file, o, cluster)?;
    job.print_plan()?;
    if o.require_one_build {
        job.require_one_build()?;
    }
    if o.plan_only {
        return Ok(());
    }
    job.refuse_stopped_without_resume()?;
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    let stop = stop_on_signals()?;
    let assets = AssetCache::new(job.base.env.clone());
    job.rule_based_rows(&assets, &stop)?;
    job.write_report()?;
    job.learned_rows(&assets, &stop)?;
    job.write_report()?;
    let md = std::fs::read_to_string(o.out.join(format!("{}.md", job.e.header.name)))?;
    println!("\n{md}");
    Ok(())
}

/// The experiment file with the command line's seeds, first seed and budget.
fn read(file: &Path, o: &Options) -> Result<Experiment> {
    let mut e = Experiment::read(file)?;
    if let Some(s) = o.seeds {
        if s == 0 {
            bail!("--seeds must be >= 1");
        }
        e.header.seeds = s;
    }
    if let Some(s) = o.first_seed {
        e.header.first_seed = s;
    }
    if let Some(b) = o.budget_steps {
        if b == 0 {
            bail!("--budget-steps must be > 0");
        }
        e.header.budget_steps = b;
    }
    if o.workers == Some(0) {
        bail!("--workers must be >= 1");
    }
    Ok(e)
}

/// SIGINT / SIGTERM: stop after the running step; a second signal ends the process at once.
fn stop_on_signals() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register_conditional_shutdown(sig, 130, stop.clone())
            .context("installing signal handlers")?;
        signal_hook::flag::register(sig, stop.clone()).context("installing signal handlers")?;
    }
    Ok(stop)
}

fn interrupted(stop: &AtomicBool) -> Result<()> {
    if stop.load(Ordering::SeqCst) {
        bail!("interrupted: run the same command again (with --resume) to go on from here");
    }
    Ok(())
}

/// From a progress callback: a pending stop ends the process now (nothing of the running step is written).
fn check_stop(stop: &AtomicBool) {
    if stop.load(Ordering::SeqCst) {
        eprintln!("interrupted: run the same command again (with --resume) to go on from here");
        std::process::exit(130);
    }
}

impl<'o> Job<'o> {
    fn plan(file: &Path, o: &'o Options, cluster: &'o dyn Cluster) -> Result<Job<'o>> {
        let e = read(file, o)?;
        let base = AppConfig::load(&e.configs)
            .with_context(|| format!("{}: experiment.configs", e.file.display()))?;
        let planned = plan(&e, &o.runs, o.workers)?;
        // Like with like: every row is judged under the step budget the rule-based rows get.
        for p in &planned {
            let cfg = AppConfig::from_toml(&p.toml, "a planned run")?;
            if cfg.env.robot.max_steps != base.env.robot.max_steps {
                bail!(
                    "row `{}` sets env.robot.max_steps = {} but the experiment's configs give {}: every row of a table is evaluated under one step budget",
                    e.rows[p.row].name,
                    cfg.env.robot.max_steps,
                    base.env.robot.max_steps
                );
            }
        }
        let workers = o.workers.or(e.header.workers).unwrap_or(base.train.cluster.workers);
        let choice = if e.header.greedy { ActionChoice::Greedy } else { ActionChoice::Sample };
        let sets = e.sets.iter().map(|s| eval_set(&base, s)).collect::<Result<Vec<_>>>()?;
        let agent_records = agent_records(&e, &sets, &base, &o.out)?;
        let run_records = run_records(&e, &sets, &planned, &o.out);
        let (rows, n_sets) = (e.rows.len(), e.sets.len());
        Ok(Job {
            o,
            cluster,
            e,
            base,
            planned,
            sets,
            agent_records,
            run_records,
            states: Vec::new(),
            workers,
            choice,
            current: cluster.build(),
            known: Builds::default(),
            outcomes: vec![vec![Vec::new(); n_sets]; rows],
            row_builds: vec![BTreeSet::new(); rows],
        })
    }

    fn evaluated(&self, k: usize) -> bool {
        self.run_records[k].iter().all(|(path, key)| cached(path, key).is_some())
    }

    /// What is trained, evaluated or still to do (and the states the rest goes by).
    fn print_plan(&mut self) -> Result<()> {
        let (e, o) = (&self.e, self.o);
        println!("experiment {} ({}): {}", e.header.name, e.file.display(), e.header.title);
        println!("build {}", self.current.describe());
        println!(
            "{} robot-steps per learned row and seed, seeds {:?}, {} worker(s) per job; runs in {}, records in {}",
            e.header.budget_steps,
            e.seeds(),
            self.workers,
            o.runs.display(),
            o.out.join("records").display()
        );
        let mut states = Vec::new();
        for (k, p) in self.planned.iter().enumerate() {
            let state = if self.evaluated(k) { None } else { Some(p.state()?) };
            let what = match state {
                None => "evaluated".to_string(),
                Some(RunState::Done) => "trained, to evaluate".to_string(),
                Some(RunState::Stopped(u)) => {
                    format!("stopped at update {u} (continue with --resume)")
                }
                Some(RunState::New) => "to train".to_string(),
            };
            println!(
                "  {:<28} seed {:<3} {:>5} updates x {:>6} robot-steps  config {}  {}  {}",
                e.rows[p.row].name,
                p.seed,
                p.updates,
                p.steps_per_update,
                p.hash,
                p.dir.display(),
                what
            );
            states.push(state);
        }
        self.states = states;
        Ok(())
    }

    fn refuse_stopped_without_resume(&self) -> Result<()> {
        for (p, st) in self.planned.iter().zip(&self.states) {
            if let Some(RunState::Stopped(u)) = st
                && !self.o.resume
                && !self.o.report_only
            {
                bail!(
                    "{}: row `{}` seed {} stopped at update {u} of {}: continue it with --resume",
                    p.dir.display(),
                    self.e.rows[p.row].name,
                    p.seed,
                    p.updates
                );
            }
        }
        Ok(())
    }

    /// `--require-one-build`: every record the table would use and every run it
    /// would continue or evaluate must come from this binary's build.
    fn require_one_build(&mut self) -> Result<()> {
        let id = self.current.id();
        let mut other = Vec::new();
        for (path, key) in
            self.agent_records.iter().flatten().chain(self.run_records.iter().flatten())
        {
            if let Some((_, prov)) = cached(path, key) {
                let ids = self.known.of_record(&prov);
                if ids.iter().any(|b| *b != id) {
                    other.push(format!("{} ({})", path.display(), join(ids)));
                }
            }
        }
        for (p, st) in self.planned.iter().zip(&self.states) {
            let ck = match st {
                Some(RunState::Done) => p.final_checkpoint(),
                Some(RunState::Stopped(u)) => {
                    navthinker_runfiles::checkpoint_path(&p.dir.join("checkpoints"), *u)
                }
                _ => continue,
            };
            let (_, ids) = self.known.of_checkpoint(&ck)?;
            if ids.iter().any(|b| *b != id) {
                other.push(format!("{} (trained by {})", ck.display(), join(ids)));
            }
        }
        if !other.is_empty() {
            bail!(
                "--require-one-build: this binary is build {id}, but {} record(s) or run(s) come from others:\n  {}\nmove them away (or give other --out / --runs directories), or run with the build that made them",
                other.len(),
                other.join("\n  ")
            );
        }
        Ok(())
    }

    fn write_report(&self) -> Result<()> {
        write_report(
            &self.e,
            &self.sets,
            &self.planned,
            &self.outcomes,
            (&self.row_builds, &self.known),
            &self.o.out,
            self.workers,
        )
    }

    /// Every rule-based row on every set: from its record, or evaluated now.
    fn rule_based_rows(&mut self, assets: &AssetCache, stop: &AtomicBool) -> Result<()> {
        for ri in 0..self.e.rows.len() {
            if self.e.rows[ri].agent.is_none() {
                continue;
            }
            for si in 0..self.e.sets.len() {
                if let Some(outcome) = self.rule_based_cell(ri, si, assets, stop)? {
                    self.outcomes[ri][si].push((0, outcome));
                }
                interrupted(stop)?;
            }
        }
        Ok(())
    }

    /// One rule-based row on one set (`None`: no record, and `--report` evaluates nothing).
    fn rule_based_cell(
        &mut self,
        ri: usize,
        si: usize,
        assets: &AssetCache,
        stop: &AtomicBool,
    ) -> Result<Option<Outcome>> {
        let (row, s) = (&self.e.rows[ri], &self.e.sets[si]);
        let Some(agent) = row.agent else { return Ok(None) };
        let (path, key) = &self.agent_records[ri][si];
        if let Some((c, prov)) = cached(path, key) {
            self.row_builds[ri].extend(self.known.of_record(&prov));
            return Ok(Some(c));
        }
        if self.o.report_only {
            return Ok(None);
        }
        let oc = if s.kind == SetKind::WorldModel {
            Outcome::NotApplicable { why: "a rule-based agent has no world model".into() }
        } else {
            self.sets[si].load(&self.base, assets, s)?;
            println!("[{}] evaluating on {}", row.name, self.sets[si].describe(s));
            let data = self.sets[si].load(&self.base, assets, s)?;
            let records = evaluate(assets, data, &|| agent.make(), None, &|| check_stop(stop))?;
            Outcome::Navigation { records }
        };
        let prov = self.known.provenance(&self.current, json!({"agent": agent.name()}), None);
        store(path, key, &prov, &oc)?;
        self.row_builds[ri].insert(self.current.id());
        Ok(Some(oc))
    }

    /// The learned rows: train, then evaluate, one (row, seed) at a time, in [`run_order`].
    fn learned_rows(&mut self, assets: &AssetCache, stop: &AtomicBool) -> Result<()> {
        let order = run_order(&self.states);
        let mut clock = TrainingClock::default();
        for (n, &k) in order.iter().enumerate() {
            if self.o.report_only {
                // The tables from the records present: nothing trained or evaluated.
                self.take_cached(k);
                continue;
            }
            self.train_if_needed(n, k, &order, &mut clock, stop)?;
            for si in 0..self.e.sets.len() {
                let outcome = self.learned_cell(k, si, assets, stop)?;
                let p = &self.planned[k];
                self.outcomes[p.row][si].push((p.seed, outcome));
                interrupted(stop)?;
            }
            self.write_report()?;
        }
        Ok(())
    }

    /// The outcomes of job `k` whose records are present.
    fn take_cached(&mut self, k: usize) {
        let p = &self.planned[k];
        for (si, (path, key)) in self.run_records[k].iter().enumerate() {
            if let Some((c, prov)) = cached(path, key) {
                self.row_builds[p.row].extend(self.known.of_record(&prov));
                self.outcomes[p.row][si].push((p.seed, c));
            }
        }
    }

    /// Say where job `k` (the `n`-th in `order`) stands, and train it when it still has updates to go.
    fn train_if_needed(
        &self,
        n: usize,
        k: usize,
        order: &[usize],
        clock: &mut TrainingClock,
        stop: &AtomicBool,
    ) -> Result<()> {
        let p = &self.planned[k];
        let head = format!(
            "[{}/{}] {} seed {}",
            n + 1,
            self.planned.len(),
            self.e.rows[p.row].name,
            p.seed
        );
        let state = match self.states[k] {
            None => {
                let dir = self.run_records[k][0].0.parent().map(|d| d.display().to_string());
                println!("{head}: evaluated (records in {})", dir.unwrap_or_default());
                return Ok(());
            }
            Some(RunState::Done) => {
                println!("{head}: trained ({})", p.dir.display());
                return Ok(());
            }
            Some(s) => s,
        };
        let remaining: u64 = order[n..]
            .iter()
            .filter(|&&q| matches!(self.states[q], Some(RunState::Stopped(_) | RunState::New)))
            .map(|&q| self.planned[q].updates * self.planned[q].steps_per_update)
            .sum();
        println!(
            "{head}: training {} updates ({} robot-steps) in {}; {}",
            p.updates,
            p.updates * p.steps_per_update,
            p.dir.display(),
            clock.eta(remaining)
        );
        let t = Instant::now();
        let done_before = if let RunState::Stopped(u) = state { u } else { 0 };
        train(self.cluster, p, state, self.workers)?;
        interrupted(stop)?;
        if !p.final_checkpoint().exists() {
            bail!(
                "{}: training stopped before update {} (interrupted?): run again with --resume",
                p.dir.display(),
                p.updates
            );
        }
        clock.add((p.updates - done_before) * p.steps_per_update, t.elapsed().as_secs_f64());
        Ok(())
    }

    /// Job `k`'s final checkpoint on set `si`: from its record, or evaluated now.
    fn learned_cell(
        &mut self,
        k: usize,
        si: usize,
        assets: &AssetCache,
        stop: &AtomicBool,
    ) -> Result<Outcome> {
        let (p, s) = (&self.planned[k], &self.e.sets[si]);
        let (path, key) = &self.run_records[k][si];
        if let Some((c, prov)) = cached(path, key) {
            self.row_builds[p.row].extend(self.known.of_record(&prov));
            return Ok(c);
        }
        let ck = p.final_checkpoint();
        let (trained_by, ids) = self.known.of_checkpoint(&ck)?;
        let bytes = std::fs::read(&ck).with_context(|| format!("reading {}", ck.display()))?;
        let ck_hash = blake3::hash(&bytes).to_hex()[..12].to_string();
        self.sets[si].load(&self.base, assets, s)?;
        let row = &self.e.rows[p.row].name;
        println!("[{row}] seed {}: evaluating on {}", p.seed, self.sets[si].describe(s));
        let data = self.sets[si].load(&self.base, assets, s)?;
        let oc =
            evaluate_checkpoint(self.cluster, &ck, s.kind, data, self.choice, self.workers, stop)?;
        let prov = json!({"run_dir": p.dir.display().to_string(), "checkpoint": ck.display().to_string(), "checkpoint_blake3": ck_hash});
        store(path, key, &self.known.provenance(&self.current, prov, Some(&trained_by)), &oc)?;
        self.row_builds[p.row].extend(ids);
        self.row_builds[p.row].insert(self.current.id());
        Ok(oc)
    }
}

fn join(ids: BTreeSet<String>) -> String {
    ids.into_iter().collect::<Vec<_>>().join(", ")
}

/// Every rule-based row's record per set, named by the agent and the shared configuration.
fn agent_records(
    e: &Experiment,
    sets: &[EvalSet],
    base: &AppConfig,
    out: &Path,
) -> Result<Vec<Vec<Record>>> {
    let base_hash =
        short_hash(&format!("{}{}", toml::to_string(&base.env)?, toml::to_string(&base.episodes)?));
    Ok(e.rows
        .iter()
        .map(|row| match row.agent {
            Some(a) => e
                .sets
                .iter()
                .zip(sets)
                .map(|(s, l)| {
                    let key = json!({"agent": a.name(), "config": base_hash, "set": l.key});
                    (record_path(out, &format!("{}-{base_hash}", a.name()), s, &key), key)
                })
                .collect(),
            None => Vec::new(),
        })
        .collect())
}

/// Every learned job's record per set, named by its run directory and keyed by its configuration.
fn run_records(
    e: &Experiment,
    sets: &[EvalSet],
    planned: &[Planned],
    out: &Path,
) -> Vec<Vec<Record>> {
    planned
        .iter()
        .map(|p| {
            let name =
                p.dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            e.sets
                .iter()
                .zip(sets)
                .map(|(s, l)| {
                    let key = json!({"run": p.hash, "greedy": e.header.greedy, "set": l.key});
                    (record_path(out, &name, s, &key), key)
                })
                .collect()
        })
        .collect()
}

/// Robot-steps trained and seconds taken so far, for the ETA of the rest.
#[derive(Debug, Default)]
struct TrainingClock {
    steps: u64,
    seconds: f64,
}

impl TrainingClock {
    fn add(&mut self, steps: u64, seconds: f64) {
        self.steps += steps;
        self.seconds += seconds;
    }

    fn eta(&self, remaining: u64) -> String {
        if self.steps > 0 {
            let s = remaining as f64 * self.seconds / self.steps as f64;
            format!("ETA {} for the remaining training", hms(s))
        } else {
            "ETA after the first row trains".into()
        }
    }
}

fn train(cluster: &dyn Cluster, p: &Planned, state: RunState, workers: usize) -> Result<()> {
    std::fs::create_dir_all(&p.dir).with_context(|| format!("creating {}", p.dir.display()))?;
    let file = p.dir.join("experiment.toml");
    write_atomic(&file, p.toml.as_bytes())?;
    let (layers, run_dir, resume) = match state {
        RunState::Stopped(_) => (ConfigLayers::default(), None, Some(p.dir.as_path())),
        _ => (ConfigLayers::files(&[file]), Some(p.dir.as_path()), None),
    };
    let run = TrainRun { layers, run_dir, resume, workers };
    cluster.train(run).with_context(|| format!("training {}", p.dir.display()))
}

/// An experiment's checkpoints are evaluated with their own configuration
/// (an experiment takes no `--set` or `--scene-dir`).
const NO_LAYERS: ConfigLayers =
    ConfigLayers { files: Vec::new(), sets: Vec::new(), scene_dir: None };

fn evaluate_checkpoint(
    cluster: &dyn Cluster,
    ck: &Path,
    kind: SetKind,
    data: &Dataset,
    choice: ActionChoice,
    workers: usize,
    stop: &AtomicBool,
) -> Result<Outcome> {
    match kind {
        SetKind::Navigation => {
            let records = if workers > 1 {
                cluster.evaluate(ck, &NO_LAYERS, data, choice, workers)?
            } else {
                let greedy = choice == ActionChoice::Greedy;
                let ev = CheckpointEval { path: ck, layers: &NO_LAYERS, greedy, max_steps: None };
                ev.run(data, &|| check_stop(stop))?
            };
            Ok(Outcome::Navigation { records })
        }
        SetKind::WorldModel => {
            let (nets, cfg) = load_checkpoint_agent(ck, &NO_LAYERS)
                .with_context(|| format!("loading {}", ck.display()))?;
            if nets.world.is_none() {
                return Ok(Outcome::NotApplicable {
                    why: format!("method {} has no world model", cfg.train.method.name()),
                });
            }
            let assets = AssetCache::new(cfg.env.clone());
            let ev =
                wm_eval(&nets, &cfg, &assets, data, cfg.train.num_envs.max(8), choice, &|| {
                    check_stop(stop)
                })?;
            let s = Summary::of(&ev.records);
            Ok(Outcome::WorldModel {
                all: serde_json::to_value(ev.report.all)?,
                sr: s.sr,
                episodes: s.episodes,
            })
        }
    }
}
