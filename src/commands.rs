//! The subcommands: argument structs and thin bodies over the libraries.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use navthinker_env::baselines::Baseline;
use navthinker_env::episode::{DefaultSet, generate};
use navthinker_train::{AppConfig, load_dataset};
use navthinker_env::eval::evaluate;
use navthinker_env::render::RenderScratch;
use navthinker_env::scene::{Family, PrismKind, Scene, SceneId, Split};
use navthinker_env::{AssetCache, Dataset, Summary, Vec2, export, orca};
use serde_json::json;

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Controllers, comma separated: astar, orca, random, checkpoint:PATH (a training checkpoint; its own config decides networks and simulator settings).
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
    /// Also write the per-episode records as JSON to this file.
    #[arg(long)]
    records: Option<PathBuf>,
    /// Checkpoint agents: deal the episodes to this many worker processes through a coordinator
    /// (the same records as one process).
    #[arg(long)]
    workers: Option<usize>,
}

fn load_episodes(cfg: &AppConfig, assets: &AssetCache, spec: &str) -> Result<Dataset> {
    Ok(load_dataset(assets, &cfg.episodes, spec, 0.0, 0)?)
}

fn bar(len: usize, quiet: bool, what: &str) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(len as u64);
    b.set_style(ProgressStyle::with_template("{prefix:>8} [{bar:30}] {pos}/{len} episodes {elapsed_precise} (eta {eta})").unwrap_or_else(|_| ProgressStyle::default_bar()));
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
}

pub fn eval(cfg: &AppConfig, a: EvalArgs) -> Result<()> {
    let agents: Vec<AgentSpec> = a
        .agent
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
    let assets = AssetCache::new(cfg.env.clone());
    let data = load_episodes(cfg, &assets, &a.episodes).with_context(|| format!("loading episodes `{}`", a.episodes))?;
    if data.episodes.is_empty() {
        bail!("{}: no episodes", a.episodes);
    }
    let multi = data.episodes.iter().any(|e| e.robots.len() > 1);
    let mut rows = Vec::new();
    let mut all_records = serde_json::Map::new();
    for agent in agents {
        let name = agent.name();
        let b = bar(data.episodes.len(), a.json, if matches!(agent, AgentSpec::Checkpoint(_)) { "policy" } else { &name });
        let recs = match &agent {
            AgentSpec::Baseline(bl) => {
                let viz = a.viz.as_ref().map(|d| d.join(bl.name()));
                evaluate(&assets, &data, &|| bl.make(), viz.as_deref(), &|| b.inc(1))?
            }
            AgentSpec::Checkpoint(p) => match a.workers {
                Some(n) if n >= 1 => crate::cluster::eval_local(p, &data, a.greedy, n)?,
                Some(_) => bail!("--workers must be >= 1"),
                None => crate::train::eval_checkpoint(p, &data, a.greedy, &|| b.inc(1))?,
            },
        };
        b.finish_and_clear();
        all_records.insert(name.clone(), serde_json::to_value(&recs)?);
        rows.push((name, Summary::of(&recs)));
    }
    if let Some(p) = &a.records {
        let text = serde_json::to_string_pretty(&all_records)?;
        export::write_atomic(p, |w| std::io::Write::write_all(w, text.as_bytes()))?;
    }
    if a.json {
        let objs: Vec<_> = rows
            .iter()
            .map(|(ag, s)| json!({"agent": ag, "sr": s.sr, "spl": s.spl, "psc": s.psc, "h_coll": s.h_coll, "t_sr": s.t_sr, "t_spl": s.t_spl, "episodes": s.episodes}))
            .collect();
        let v = if objs.len() == 1 { objs.into_iter().next().unwrap_or_default() } else { serde_json::Value::Array(objs) };
        println!("{v}");
        return Ok(());
    }
    println!("episodes: {} ({} episodes, {} robot(s) each)", a.episodes, data.episodes.len(), data.episodes[0].robots.len());
    if multi {
        println!("{:<8} {:>6} {:>6} {:>6} {:>7} {:>6} {:>6}", "agent", "SR", "SPL", "PSC", "H-Coll", "T-SR", "T-SPL");
    } else {
        println!("{:<8} {:>6} {:>6} {:>6} {:>7}", "agent", "SR", "SPL", "PSC", "H-Coll");
    }
    for (ag, s) in rows {
        let pct = |x: f64| format!("{:.1}", 100.0 * x);
        if multi {
            println!("{:<8} {:>6} {:>6} {:>6} {:>7} {:>6} {:>6}", ag, pct(s.sr), pct(s.spl), pct(s.psc), pct(s.h_coll), pct(s.t_sr), pct(s.t_spl));
        } else {
            println!("{:<8} {:>6} {:>6} {:>6} {:>7}", ag, pct(s.sr), pct(s.spl), pct(s.psc), pct(s.h_coll));
        }
    }
    println!("(percent; SR, SPL, PSC higher is better, H-Coll lower is better)");
    Ok(())
}

#[derive(Debug, Subcommand)]
pub enum EpisodesCmd {
    /// Generate a dataset (Habitat PointNav layout + humans + robots) to a .json.gz file.
    Generate {
        #[arg(long)]
        family: Option<String>,
        #[arg(long)]
        split: Option<String>,
        #[arg(long)]
        count: Option<usize>,
        #[arg(long, default_value_t = 1)]
        robots: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Generate a default set by name instead (e.g. hm3d-like/val).
        #[arg(long, conflicts_with_all = ["family", "split", "count"])]
        default: Option<String>,
        #[arg(long)]
        out: PathBuf,
    },
}

pub fn episodes(cfg: &AppConfig, c: EpisodesCmd) -> Result<()> {
    let EpisodesCmd::Generate { family, split, count, robots, seed, default, out } = c;
    let assets = AssetCache::new(cfg.env.clone());
    let data = if let Some(name) = default {
        DefaultSet::find(&name)?.generate(&assets, &cfg.episodes)?
    } else {
        let (Some(f), Some(s), Some(n)) = (family, split, count) else {
            bail!("give --family, --split and --count (or --default NAME)");
        };
        generate(&assets, f.parse()?, s.parse()?, n, robots, seed, &cfg.episodes)?
    };
    data.write(&out)?;
    eprintln!("wrote {} episodes to {}", data.episodes.len(), out.display());
    Ok(())
}

#[derive(Debug, Args)]
pub struct SceneArgs {
    #[arg(long)]
    family: String,
    #[arg(long)]
    split: String,
    #[arg(long)]
    index: u32,
}

impl SceneArgs {
    fn id(&self) -> Result<SceneId> {
        Ok(SceneId { family: self.family.parse()?, split: self.split.parse()?, index: self.index })
    }
}

#[derive(Debug, Subcommand)]
pub enum SceneCmd {
    /// Write a scene as a Wavefront OBJ mesh and/or a ROS map_server map (.yaml + .pgm).
    Export {
        #[command(flatten)]
        scene: SceneArgs,
        #[arg(long)]
        obj: Option<PathBuf>,
        /// The map's YAML path; the PGM is written next to it.
        #[arg(long)]
        map: Option<PathBuf>,
        /// Map resolution, metres per pixel.
        #[arg(long, default_value_t = 0.05)]
        resolution: f32,
    },
    /// Measure a family's distributions over many scenes.
    Stats {
        #[arg(long)]
        family: String,
        #[arg(long, default_value = "train")]
        split: String,
        #[arg(long, default_value_t = 100)]
        count: u32,
        #[arg(long)]
        json: bool,
    },
}

pub fn scene(cfg: &AppConfig, c: SceneCmd) -> Result<()> {
    match c {
        SceneCmd::Export { scene, obj, map, resolution } => {
            if obj.is_none() && map.is_none() {
                bail!("give --obj FILE and/or --map FILE.yaml");
            }
            if !(resolution > 0.0 && resolution <= 1.0) {
                bail!("--resolution {resolution} must be in (0, 1] m");
            }
            let s = Scene::generate(scene.id()?);
            if let Some(p) = obj {
                export::write_obj(&s, &p)?;
            }
            if let Some(p) = map {
                export::write_ros_map(&s, &p, resolution)?;
            }
            Ok(())
        }
        SceneCmd::Stats { family, split, count, json } => scene_stats(cfg, family.parse()?, split.parse()?, count, json),
    }
}

fn scene_stats(cfg: &AppConfig, family: Family, split: Split, count: u32, as_json: bool) -> Result<()> {
    let mut cols: Vec<(&str, Vec<f64>)> = ["extent_x_m", "extent_y_m", "area_m2", "rooms", "door_width_m", "furniture_per_m2", "furniture_cover", "low_furniture_frac", "ceiling_m", "navigable_m2"].iter().map(|n| (*n, Vec::new())).collect();
    for i in 0..count {
        let s = Scene::generate(SceneId { family, split, index: i });
        let e = s.extent();
        let area = (e.x * e.y) as f64;
        let furn: Vec<_> = s.prisms.iter().filter(|p| p.kind == PrismKind::Furniture).collect();
        let cover: f64 = furn.iter().map(|p| poly_area(&p.footprint)).sum();
        let low = furn.iter().filter(|p| p.height < cfg.env.depth.height).count() as f64 / furn.len().max(1) as f64;
        let free = navigable_area(&s, cfg);
        let vals = [e.x as f64, e.y as f64, area, s.rooms.len() as f64, f64::NAN, furn.len() as f64 / area, cover / area, low, s.ceiling_height as f64, free];
        for (c, v) in cols.iter_mut().zip(vals) {
            if !v.is_nan() {
                c.1.push(v);
            }
        }
        cols[4].1.extend(s.doors.iter().map(|&d| d as f64));
    }
    let stat = |v: &Vec<f64>| {
        let mut s = v.clone();
        s.sort_by(f64::total_cmp);
        let mean = s.iter().sum::<f64>() / s.len().max(1) as f64;
        (mean, s.first().copied().unwrap_or(0.0), s.get(s.len() / 2).copied().unwrap_or(0.0), s.last().copied().unwrap_or(0.0))
    };
    if as_json {
        let m: serde_json::Map<_, _> = cols.iter().map(|(n, v)| { let (mean, min, med, max) = stat(v); (n.to_string(), json!({"mean": mean, "min": min, "median": med, "max": max})) }).collect();
        println!("{}", json!({"family": family.name(), "split": split.name(), "scenes": count, "stats": m}));
    } else {
        println!("{family} / {split}, {count} scenes");
        println!("| quantity | mean | min | median | max |\n|---|---|---|---|---|");
        for (n, v) in &cols {
            let (mean, min, med, max) = stat(v);
            println!("| {n} | {mean:.2} | {min:.2} | {med:.2} | {max:.2} |");
        }
    }
    Ok(())
}

fn poly_area(p: &[Vec2]) -> f64 {
    (0..p.len()).map(|i| p[i].perp_dot(p[(i + 1) % p.len()]) as f64).sum::<f64>().abs() * 0.5
}

fn navigable_area(s: &Scene, cfg: &AppConfig) -> f64 {
    let m = navthinker_env::grid::FreeMask::new(s, cfg.env.grid_resolution, cfg.env.robot.radius);
    let c = m.components();
    c.first().map_or(0, Vec::len) as f64 * (m.grid.resolution as f64).powi(2)
}

#[derive(Debug, Args)]
pub struct RenderArgs {
    #[command(flatten)]
    scene: SceneArgs,
    /// Camera pose X,Y,YAW (world metres, radians; yaw 0 looks along +x, counter-clockwise positive).
    #[arg(long, allow_hyphen_values = true)]
    pose: String,
    /// Image side in pixels (default: the config's env.depth.resolution).
    #[arg(long)]
    resolution: Option<usize>,
    #[arg(long)]
    npy: Option<PathBuf>,
    #[arg(long)]
    png: Option<PathBuf>,
}

pub fn render(cfg: &AppConfig, a: RenderArgs) -> Result<()> {
    if a.npy.is_none() && a.png.is_none() {
        bail!("give --npy FILE and/or --png FILE");
    }
    let parts: Vec<f32> = a.pose.split(',').map(|s| s.trim().parse::<f32>()).collect::<Result<_, _>>().with_context(|| format!("--pose `{}`: expected X,Y,YAW numbers", a.pose))?;
    let [x, y, yaw] = parts[..] else { bail!("--pose `{}`: expected three numbers X,Y,YAW", a.pose) };
    if !(x.is_finite() && y.is_finite() && yaw.is_finite()) {
        bail!("--pose `{}`: non-finite value", a.pose);
    }
    let mut env = cfg.env.clone();
    if let Some(n) = a.resolution {
        env.depth.resolution = n;
    }
    env.validate().context("--resolution")?;
    let id = a.scene.id()?;
    let assets = navthinker_env::SceneAssets::build(id, &env);
    let s = &assets.scene;
    let p = Vec2::new(x, y);
    if p.x <= s.min.x || p.y <= s.min.y || p.x >= s.max.x || p.y >= s.max.y {
        bail!("--pose: ({x}, {y}) is outside the map of {id} (x in ({}, {}), y in ({}, {}))", s.min.x, s.max.x, s.min.y, s.max.y);
    }
    if s.prisms.iter().any(|q| q.contains(p)) {
        bail!("--pose: ({x}, {y}) is inside a wall or piece of furniture of {id}");
    }
    let n = env.depth.resolution;
    let mut out = vec![0.0; n * n];
    assets.renderer.render(p, yaw, &[], &mut RenderScratch::new(), &mut out);
    if let Some(f) = &a.npy {
        export::write_depth_npy(f, &out, n)?;
    }
    if let Some(f) = &a.png {
        export::write_depth_png(f, &out, n, env.depth.max_depth)?;
    }
    Ok(())
}

#[derive(Debug, Subcommand)]
pub enum BenchCmd {
    /// Robot-steps/s of the vectorized environment (depth, humans, resets).
    Env {
        #[arg(long, default_value_t = 1)]
        threads: usize,
        #[arg(long, default_value_t = 6)]
        humans: usize,
        /// Environments in the VecEnv (default: 4 per thread).
        #[arg(long)]
        envs: Option<usize>,
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        #[arg(long)]
        json: bool,
    },
    /// Policy, encoder and world-model timings, and the PyTorch-comparable reference net.
    Model {
        /// Backend: flex (default), tch, tch-cuda[:N], cuda[:N] (the last three need their cargo feature).
        #[arg(long, default_value = "flex")]
        backend: String,
        /// Timed repetitions per figure (medians are reported).
        #[arg(long, default_value_t = 10)]
        iters: usize,
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        #[arg(long)]
        json: bool,
    },
    /// Ring all-reduce throughput between real processes on loopback.
    Allreduce {
        #[arg(long, default_value_t = 2)]
        workers: usize,
        #[arg(long, default_value_t = 16_000_000)]
        floats: usize,
        /// Timed all-reduces (the median is reported).
        #[arg(long, default_value_t = 20)]
        iters: usize,
        #[arg(long)]
        json: bool,
    },
    /// One peer of `bench allreduce` (started by it).
    #[command(hide = true)]
    AllreducePeer {
        #[arg(long)]
        rank: usize,
        #[arg(long)]
        world: usize,
        #[arg(long)]
        floats: usize,
        #[arg(long)]
        iters: usize,
    },
    /// RVO2's Circle example through our ORCA.
    OrcaCircle {
        #[arg(long, default_value_t = 250)]
        agents: usize,
        #[arg(long, default_value_t = 20000)]
        max_steps: usize,
        #[arg(long)]
        json: bool,
    },
}

pub fn bench(cfg: &AppConfig, c: BenchCmd) -> Result<()> {
    match c {
        BenchCmd::Allreduce { workers, floats, iters, json } => crate::cluster::bench_allreduce(workers, floats, iters, json),
        BenchCmd::AllreducePeer { rank, world, floats, iters } => crate::cluster::bench_allreduce_peer(rank, world, floats, iters),
        BenchCmd::Env { threads, humans, envs, steps, repeats, json } => {
            if threads == 0 || steps == 0 || repeats == 0 {
                bail!("--threads, --steps and --repeats must be >= 1");
            }
            let envs = envs.unwrap_or(4 * threads);
            let r = navthinker_env::bench::bench_env(&cfg.env, threads, envs, humans, steps, repeats)?;
            if json {
                println!("{}", json!({"robot_steps_per_s": r.robot_steps_per_s, "threads": r.threads, "humans": r.humans, "resolution": r.resolution, "envs": r.envs, "cold_reset_ms": r.cold_reset_ms}));
            } else {
                println!("{:.0} robot-steps/s ({} thread(s), {} envs, {} humans, {}² depth; median of {}); a reset into a new episode costs {:.1} ms", r.robot_steps_per_s, r.threads, r.envs, r.humans, r.resolution, r.repeats, r.cold_reset_ms);
            }
            Ok(())
        }
        BenchCmd::Model { backend, iters, warmup, json } => {
            if iters == 0 {
                bail!("--iters must be >= 1");
            }
            let backend: navthinker_model::Backend = backend.parse()?;
            let opts = navthinker_model::bench::BenchOptions { backend, iters, warmup, ..Default::default() };
            let r = navthinker_model::bench::bench_model(&opts)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!("backend {} ({} threads), medians of {} (ms):", r.backend, r.threads, r.iters);
                for (name, v) in [
                    ("policy inference, batch 8", r.policy_infer_ms_b8),
                    ("policy inference, batch 32", r.policy_infer_ms_b32),
                    ("policy PPO step, batch 256", r.policy_train_ms_b256),
                    ("imagine 4 actions, batch 8", r.wm_imagine_ms_b8),
                    ("world-model step", r.wm_train_ms),
                    ("patch encoder, batch 8", r.encoder_ms_b8),
                    ("reference PPO step, batch 256", r.ref_train_ms_b256),
                    ("reference inference, batch 256", r.ref_infer_ms_b256),
                ] {
                    println!("  {name:32} {v:9.2}");
                }
            }
            Ok(())
        }
        BenchCmd::OrcaCircle { agents, max_steps, json } => {
            if agents == 0 {
                bail!("--agents must be >= 1");
            }
            let r = orca::circle_benchmark(agents, max_steps);
            if json {
                println!("{}", json!({"agents": r.agents, "steps_to_finish": r.steps_to_finish, "agent_steps_per_s": r.agent_steps_per_s, "min_center_distance": r.min_center_distance}));
            } else {
                let steps = r.steps_to_finish.map_or("did not finish".to_string(), |s| format!("{s} steps"));
                println!("circle of {} agents: {steps}, {:.0} agent-steps/s, min centre distance {:.3}", r.agents, r.agent_steps_per_s, r.min_center_distance);
            }
            Ok(())
        }
    }
}

