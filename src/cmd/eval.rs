//! `navthinker eval`: controllers (baselines, checkpoints) on an episode set.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use navthinker_analysis::foxglove::{self, BaselineReplay};
use navthinker_env::baselines::Baseline;
use navthinker_env::eval::{StepWatch, evaluate, evaluate_watched};
use navthinker_env::{AssetCache, Dataset, EpisodeRecord, Summary, export};
use navthinker_train::{AppConfig, CheckpointEval, ConfigLayers, load_dataset};

use crate::summary;

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Controllers, comma separated: astar, orca (Falcon's heuristic), orca-rvo2, random, checkpoint:PATH (a training checkpoint; its own config decides networks and simulator settings).
    #[arg(long, default_value = "astar,orca")]
    agent: String,
    /// Checkpoint agents take the most likely action instead of sampling.
    #[arg(long)]
    greedy: bool,
    /// Episode file (.json.gz), or `default:NAME` for a default set (hm3d-like/val, mp3d-like/val, hm3d-like/val-multi, …).
    #[arg(long, default_value = "default:hm3d-like/val")]
    episodes: String,
    /// Print one JSON object (one per agent, as a JSON array when several).
    #[arg(long)]
    json: bool,
    /// Write a top-down PNG per episode into this directory (one sub-directory per agent).
    #[arg(long)]
    viz: Option<PathBuf>,
    /// Write Foxglove 3D replays into this directory: one MCAP per episode, one sub-directory
    /// per agent (the scene, frames world → robot → camera, robots, humans and their tracks, the
    /// goal, depth with its camera calibration; for lookahead methods the predicted humans and
    /// the imagined lookahead). The records are those of an evaluation without it.
    #[arg(long)]
    mcap: Option<PathBuf>,
    /// With --mcap: replay the first N episodes of the set (0: every episode).
    #[arg(long, default_value_t = 10, requires = "mcap")]
    mcap_episodes: usize,
    /// Also write the per-episode records as JSON to this file.
    #[arg(long)]
    records: Option<PathBuf>,
    /// Checkpoint agents: deal the episodes to this many worker processes through a coordinator
    /// (the same records as one process).
    #[arg(long)]
    workers: Option<usize>,
    /// Step budget of every agent's episodes. Default: the checkpoints' own (`env.robot.max_steps`
    /// of their training) when every checkpoint agrees, else the configuration's.
    #[arg(long)]
    max_steps: Option<u32>,
    /// Longest start–goal geodesic of a `default:` set's episodes, metres (0: the set's own range).
    /// Default: the checkpoints' training filter (`train.episodes.max_geodesic`) when every checkpoint agrees.
    #[arg(long)]
    max_geodesic: Option<f32>,
}

fn load_episodes(
    cfg: &AppConfig,
    assets: &AssetCache,
    spec: &str,
    max_geodesic: f32,
) -> Result<Dataset> {
    Ok(load_dataset(assets, &cfg.episodes, spec, max_geodesic, 0)?)
}

/// What a checkpoint was trained for: its step budget and its episodes' geodesic filter (0: none).
fn trained_for(path: &Path, layers: &ConfigLayers) -> Result<(u32, f32)> {
    let ck = navthinker_runfiles::read_checkpoint(path)?;
    let text = ck
        .resume
        .get("config")
        .with_context(|| format!("{}: the `resume` record has no config", path.display()))?;
    let cfg = layers.stored(text, &format!("{} (stored config)", path.display()))?;
    Ok((cfg.env.robot.max_steps, cfg.train.episodes.max_geodesic))
}

/// The one value every checkpoint agrees on, if they do.
fn agreed<T: PartialEq + Copy>(xs: impl Iterator<Item = T>) -> Option<T> {
    let mut it = xs;
    let first = it.next()?;
    it.all(|x| x == first).then_some(first)
}

fn bar(len: usize, quiet: bool, what: &str) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(len as u64);
    b.set_style(
        ProgressStyle::with_template(
            "{prefix:>8} [{bar:30}] {pos}/{len} episodes {elapsed_precise} (eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    b.set_prefix(what.to_string());
    b
}

enum AgentSpec {
    Baseline(Baseline),
    Checkpoint(PathBuf),
}

impl AgentSpec {
    fn name(&self) -> String {
        match self {
            AgentSpec::Baseline(b) => b.name().to_string(),
            AgentSpec::Checkpoint(p) => format!("checkpoint:{}", p.display()),
        }
    }

    /// The agent's replay directory: the baseline's name, or
    /// `checkpoint-<run>-<file>` for `<run>/checkpoints/<file>.mcap`.
    fn dir_name(&self) -> String {
        match self {
            AgentSpec::Baseline(b) => b.name().to_string(),
            AgentSpec::Checkpoint(p) => {
                let stem =
                    p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
                let run = p
                    .parent()
                    .filter(|d| d.file_name().is_some_and(|n| n == "checkpoints"))
                    .and_then(|d| d.parent())
                    .and_then(|r| r.file_name())
                    .map(|n| n.to_string_lossy().into_owned());
                match run {
                    Some(r) => format!("checkpoint-{r}-{stem}"),
                    None => format!("checkpoint-{stem}"),
                }
            }
        }
    }
}

pub fn eval(layers: &ConfigLayers, a: EvalArgs) -> Result<()> {
    let cfg = &AppConfig::resolve(layers)?;
    let agents = parse_agents(&a.agent)?;
    // Like with like: every agent runs the same episodes under the same step budget, by default the
    // ones the checkpoints were trained for.
    let mut trained = Vec::new();
    for ag in &agents {
        if let AgentSpec::Checkpoint(p) = ag {
            trained.push((
                p.clone(),
                trained_for(p, layers).with_context(|| format!("reading {}", p.display()))?,
            ));
        }
    }
    if a.max_steps == Some(0) {
        bail!("--max-steps must be >= 1");
    }
    if a.max_geodesic.is_some_and(|g| !(g >= 0.0 && g.is_finite())) {
        bail!("--max-geodesic must be a distance >= 0");
    }
    let max_steps = a
        .max_steps
        .or_else(|| agreed(trained.iter().map(|t| t.1.0)))
        .unwrap_or(cfg.env.robot.max_steps);
    let max_geodesic =
        a.max_geodesic.or_else(|| agreed(trained.iter().map(|t| t.1.1))).unwrap_or(0.0);
    let mut env = cfg.env.clone();
    env.robot.max_steps = max_steps;
    let assets = AssetCache::new(env);
    let data = eval_set(cfg, &assets, &a.episodes, max_geodesic)?;
    let longest = data
        .episodes
        .iter()
        .flat_map(|e| e.robots.iter().map(|r| r.geodesic))
        .fold(0.0f32, f32::max);
    let settings = settings_line(&a, &data, max_steps, max_geodesic, longest);
    warn_mismatches(&trained, max_steps, longest);
    if a.workers.is_some() && a.mcap.is_some() && !trained.is_empty() {
        bail!("--mcap replays a checkpoint's episodes from this process; drop --workers");
    }
    if a.workers.is_some() && trained.iter().any(|t| t.1.0 != max_steps) {
        bail!(
            "--workers runs a checkpoint under its own training step budget; drop --workers to evaluate under {max_steps} steps"
        );
    }
    let run = EvalRun { a: &a, layers, assets: &assets, data: &data, max_steps };
    let mut rows = Vec::new();
    let mut all_records = serde_json::Map::new();
    let mut replay_dirs: Vec<PathBuf> = Vec::new();
    for agent in agents {
        let name = agent.name();
        let replay_dir = a.mcap.as_ref().map(|d| unique_dir(d, &agent, &mut replay_dirs));
        let recs = run.agent(&agent, replay_dir.as_deref())?;
        all_records.insert(name.clone(), serde_json::to_value(&recs)?);
        rows.push((name, Summary::of(&recs)));
    }
    if let Some(p) = &a.records {
        let text = serde_json::to_string_pretty(&all_records)?;
        export::write_atomic(p, |w| std::io::Write::write_all(w, text.as_bytes()))?;
    }
    if a.json {
        print_json(&a, &data, &rows, (max_geodesic, longest, max_steps));
        return Ok(());
    }
    println!("{settings}");
    let multi = data.episodes.iter().any(|e| e.robots.len() > 1);
    print!("{}", summary::table(&rows, multi));
    Ok(())
}

/// The `--json` output: one object per agent (an array when several),
/// each with the set's settings `(max_geodesic, longest, max_steps)`.
fn print_json(a: &EvalArgs, data: &Dataset, rows: &[(String, Summary)], set: (f32, f32, u32)) {
    let (max_geodesic, longest, max_steps) = set;
    let actions = if a.greedy { "greedy" } else { "sampled" };
    let skipped: Vec<serde_json::Value> = data
        .skipped
        .iter()
        .map(|s| serde_json::json!({"episode_id": s.episode_id, "reason": s.reason}))
        .collect();
    let set = serde_json::json!({"episodes": a.episodes, "count": data.episodes.len(), "skipped": skipped, "max_geodesic": max_geodesic, "longest_geodesic": longest, "max_steps": max_steps, "actions": actions});
    let objs: Vec<serde_json::Value> = rows
        .iter()
        .map(|(ag, s)| {
            let mut v = summary::agent_json(ag, s);
            if let serde_json::Value::Object(o) = &mut v {
                o.insert("settings".into(), set.clone());
            }
            v
        })
        .collect();
    let v = if objs.len() == 1 {
        objs.into_iter().next().unwrap_or_default()
    } else {
        serde_json::Value::Array(objs)
    };
    println!("{v}");
}

/// `--agent`: the controllers, comma separated.
fn parse_agents(list: &str) -> Result<Vec<AgentSpec>> {
    let agents: Vec<AgentSpec> = list
        .split(',')
        .map(|s| s.trim())
        .filter(|s| !s.is_empty())
        .map(|s| match s.strip_prefix("checkpoint:") {
            Some(p) => Ok(AgentSpec::Checkpoint(PathBuf::from(p))),
            None => s.parse().map(AgentSpec::Baseline),
        })
        .collect::<Result<_, _>>()?;
    if agents.is_empty() {
        bail!("--agent: give at least one controller");
    }
    Ok(agents)
}

/// The episodes every agent runs; where each scene file came from is said.
fn eval_set(
    cfg: &AppConfig,
    assets: &AssetCache,
    episodes: &str,
    max_geodesic: f32,
) -> Result<Dataset> {
    let data = load_episodes(cfg, assets, episodes, max_geodesic)
        .with_context(|| format!("loading episodes `{episodes}`"))?;
    if data.episodes.is_empty() {
        let why: Vec<String> = data
            .skipped
            .iter()
            .take(5)
            .map(|s| format!("{}: {}", s.episode_id, s.reason))
            .collect();
        bail!(
            "{episodes}: no episodes to run{}",
            if why.is_empty() {
                String::new()
            } else {
                format!(" ({} skipped: {})", data.skipped.len(), why.join("; "))
            }
        );
    }
    // Say where each scene file came from and which level of it runs.
    let mut files: Vec<&navthinker_env::scene::SceneId> =
        data.episodes.iter().map(|e| &e.scene).filter(|s| s.procedural().is_none()).collect();
    files.sort_by_key(|s| (s.to_string(), s.floor().map(|f| (f * 1000.0) as i64)));
    files.dedup();
    for id in files {
        let n = data.episodes.iter().filter(|e| &e.scene == id).count();
        eprintln!(
            "scene {id}, {n} episode(s) from height {:.2} m: {}",
            id.floor().unwrap_or(0.0),
            assets.get(id)?.source
        );
    }
    Ok(data)
}

/// The first line of the table: the set, its filter, the step budget.
fn settings_line(
    a: &EvalArgs,
    data: &Dataset,
    max_steps: u32,
    max_geodesic: f32,
    longest: f32,
) -> String {
    let filter = if max_geodesic > 0.0 && a.episodes.starts_with("default:") {
        format!("geodesic <= {max_geodesic} m")
    } else {
        format!("geodesic up to {longest:.1} m")
    };
    let actions = if a.greedy { "greedy" } else { "sampled" };
    let skipped = if data.skipped.is_empty() {
        String::new()
    } else {
        format!(", {} skipped", data.skipped.len())
    };
    format!(
        "episodes: {} ({} episodes{skipped}, {} robot(s) each, {filter}); {max_steps} steps max for every agent; checkpoint actions {actions}",
        a.episodes,
        data.episodes.len(),
        data.episodes[0].robots.len()
    )
}

/// A checkpoint evaluated under another budget or on longer episodes than
/// it was trained for gets a WARNING.
fn warn_mismatches(trained: &[(PathBuf, (u32, f32))], max_steps: u32, longest: f32) {
    for (p, (steps, geo)) in trained {
        let mut differs = Vec::new();
        if *steps != max_steps {
            differs.push(format!(
                "it was trained with {steps} steps per episode, this evaluation gives {max_steps}"
            ));
        }
        if *geo > 0.0 && longest > *geo + 1e-3 {
            differs.push(format!("it was trained on episodes of at most {geo} m, this set has episodes up to {longest:.1} m"));
        }
        if !differs.is_empty() {
            eprintln!(
                "WARNING: checkpoint {}: {}; its figures here are not comparable with its training's held-out ones",
                p.display(),
                differs.join("; ")
            );
        }
    }
}

/// The agent's replay directory under `root`, made unique among `taken`.
fn unique_dir(root: &Path, agent: &AgentSpec, taken: &mut Vec<PathBuf>) -> PathBuf {
    let base = root.join(foxglove::file_stem(&agent.dir_name()));
    let mut dir = base.clone();
    let mut i = 2;
    while taken.contains(&dir) {
        dir = PathBuf::from(format!("{}-{i}", base.display()));
        i += 1;
    }
    taken.push(dir.clone());
    dir
}

/// What every agent of one `eval` shares.
struct EvalRun<'a> {
    a: &'a EvalArgs,
    layers: &'a ConfigLayers,
    assets: &'a AssetCache,
    data: &'a Dataset,
    max_steps: u32,
}

impl EvalRun<'_> {
    /// The records of `agent` on the set (its Foxglove replays into `replay_dir`).
    fn agent(&self, agent: &AgentSpec, replay_dir: Option<&Path>) -> Result<Vec<EpisodeRecord>> {
        let (a, data) = (self.a, self.data);
        let name = agent.name();
        let replayed = if a.mcap_episodes == 0 {
            data.episodes.len()
        } else {
            a.mcap_episodes.min(data.episodes.len())
        };
        let what = if matches!(agent, AgentSpec::Checkpoint(_)) { "policy" } else { &name };
        let b = bar(data.episodes.len(), a.json, what);
        let recs = match agent {
            AgentSpec::Baseline(bl) => self.baseline(bl, replay_dir, replayed, &|| b.inc(1))?,
            AgentSpec::Checkpoint(p) => {
                self.checkpoint(p, &name, replay_dir, replayed, &|| b.inc(1))?
            }
        };
        if let Some(dir) = replay_dir {
            eprintln!("{name}: {} Foxglove replay(s) in {}", replayed, dir.display());
        }
        b.finish_and_clear();
        Ok(recs)
    }

    fn baseline(
        &self,
        bl: &Baseline,
        replay_dir: Option<&Path>,
        replayed: usize,
        tick: &(dyn Fn() + Sync),
    ) -> Result<Vec<EpisodeRecord>> {
        let (a, data, assets) = (self.a, self.data, self.assets);
        let viz = a.viz.as_ref().map(|d| d.join(bl.name()));
        let Some(dir) = replay_dir else {
            return Ok(evaluate(assets, data, &|| bl.make(), viz.as_deref(), tick)?);
        };
        let ids: Vec<&str> =
            data.episodes.iter().take(replayed).map(|e| e.episode_id.as_str()).collect();
        let make = |ep: &navthinker_env::Episode| -> Result<
            Option<Box<dyn StepWatch>>,
            navthinker_env::EnvError,
        > {
            Ok(ids.contains(&ep.episode_id.as_str()).then(|| {
                Box::new(BaselineReplay::new(dir, bl.name(), &ep.episode_id)) as Box<dyn StepWatch>
            }))
        };
        Ok(evaluate_watched(assets, data, &|| bl.make(), viz.as_deref(), Some(&make), tick)?)
    }

    fn checkpoint(
        &self,
        p: &Path,
        name: &str,
        replay_dir: Option<&Path>,
        replayed: usize,
        tick: &(dyn Fn() + Sync),
    ) -> Result<Vec<EpisodeRecord>> {
        let (a, data, layers) = (self.a, self.data, self.layers);
        match (a.workers, replay_dir) {
            (Some(n), _) if n >= 1 => crate::launcher::eval_local(p, layers, data, a.greedy, n),
            (Some(_), _) => bail!("--workers must be >= 1"),
            (None, dir) => {
                let max_steps = Some(self.max_steps);
                let ev = CheckpointEval { path: p, layers, greedy: a.greedy, max_steps };
                Ok(match dir {
                    Some(dir) => {
                        navthinker_analysis::run_replayed(&ev, data, dir, name, replayed, tick)?
                    }
                    None => ev.run(data, tick)?,
                })
            }
        }
    }
}
