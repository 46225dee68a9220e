//! `navthinker wm-eval` (the paper's Table V protocol on a checkpoint) and
//! `navthinker imagine` (what the world model imagines, as a picture) and
//! `navthinker wm-fit` (a world model trained offline on a checkpoint's rollouts).

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use navthinker_analysis::wm_eval;
use navthinker_analysis::wm_fit::{
    FitData, FitInit, FitPoint, FitReport, FitSettings, collect_fit_data, wm_fit,
};
use navthinker_env::{AssetCache, Dataset, Summary, export};
use navthinker_learner::ActionChoice;
use navthinker_learner::config::{DecoderInput, TrajectoryTargets, TransitionKind};
use navthinker_learner::wm_score::{WmMetrics, WmReport};
use navthinker_train::imagine::{GAP, imagine_at};
use navthinker_train::{AppConfig, ConfigLayers, load_checkpoint_agent, load_dataset};
use serde_json::json;

#[derive(Debug, Args)]
pub struct WmEvalArgs {
    /// A training checkpoint of a world-model method; its own config decides networks, simulator and targets.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Episode file (.json.gz) or `default:NAME` (default: the checkpoint's validation set, with its geodesic filter).
    #[arg(long)]
    episodes: Option<String>,
    /// Episodes to run (a default set is generated with this many, a file cut to its first N).
    #[arg(long, default_value_t = 200)]
    episodes_count: usize,
    /// Take the most likely action instead of sampling.
    #[arg(long)]
    greedy: bool,
    /// Score the trajectory head against `visible` humans (nearest first) or `all` humans in their fixed
    /// slots (default: the checkpoint's `train.world_model.trajectory_targets`).
    #[arg(long, value_enum)]
    trajectory_targets: Option<TrajectoryTargets>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct ImagineArgs {
    /// A training checkpoint of a world-model method.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Episode file (.json.gz) or `default:NAME` (default: the checkpoint's validation set, with its geodesic filter).
    #[arg(long)]
    episodes: Option<String>,
    /// Index of the episode in the set.
    #[arg(long, default_value_t = 0)]
    episode: usize,
    /// Step at which to draw (the last step before the episode ends, if it ends earlier).
    #[arg(long, default_value_t = 10)]
    step: usize,
    /// Output PNG: top row the current depth, then the true next depth after STOP, FORWARD, LEFT, RIGHT;
    /// bottom row the depth decoded from the current features, then from the imagination of each action.
    #[arg(long)]
    png: PathBuf,
    /// Pixel repetition of each tile in the PNG.
    #[arg(long, default_value_t = 4)]
    scale: usize,
    /// Take the most likely action instead of sampling.
    #[arg(long)]
    greedy: bool,
    /// Print the per-action figures as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct WmFitArgs {
    /// A training checkpoint of a world-model method: its policy makes the data, its config the rest.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Training episodes the policy runs for the replay (the checkpoint's training set and filter).
    #[arg(long, default_value_t = 200)]
    train_episodes: usize,
    /// Validation episodes for the held-out windows and the final wm-eval report.
    #[arg(long, default_value_t = 50)]
    eval_episodes: usize,
    /// World-model steps.
    #[arg(long, default_value_t = 2000)]
    steps: usize,
    /// Held-out metrics every this many steps.
    #[arg(long, default_value_t = 250)]
    eval_every: usize,
    /// Start from the checkpoint's world model (`checkpoint`), its decoders and a fresh transition
    /// (`fresh-transition`), or nothing (`fresh`).
    #[arg(long, value_enum, default_value_t = FitInit::Checkpoint)]
    init: FitInit,
    /// Windows per step (default: the checkpoint's train.world_model.batch).
    #[arg(long)]
    batch: Option<usize>,
    /// Learning rate (default: the checkpoint's).
    #[arg(long)]
    lr: Option<f64>,
    /// `encoder` (Eq. 7: heads on the real features) or `predicted` (heads on the prediction).
    #[arg(long, value_enum)]
    decoder_input: Option<DecoderInput>,
    /// `learned` or `copy-last`.
    #[arg(long, value_enum)]
    transition: Option<TransitionKind>,
    /// `visible` or `all`.
    #[arg(long, value_enum)]
    trajectory_targets: Option<TrajectoryTargets>,
    /// Loss weights (default: the checkpoint's).
    #[arg(long)]
    depth_weight: Option<f32>,
    #[arg(long)]
    traj_weight: Option<f32>,
    /// The paper's Table V: three fits on the same rollouts, the transition trained by the latent loss
    /// alone, then with the depth loss on its prediction, then with the depth and trajectory losses
    /// (coupling weights from --depth-weight / --traj-weight), beside the paper's values.
    #[arg(long)]
    table5: bool,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// The paper's Table V rows as `configs/experiments/table5.toml` holds them (the one
/// place its numbers are written): each row's name and (CosSim, depth RMSE, ADE, FDE),
/// NaN where the paper gives none.
fn paper_table5() -> Result<Vec<(String, [f32; 4])>> {
    let path = std::path::Path::new("configs/experiments/table5.toml");
    let e = navthinker_experiment::spec::Experiment::parse(
        include_str!("../../configs/experiments/table5.toml"),
        path,
    )?;
    let set = e.sets.first().map(|s| s.name.clone()).unwrap_or_default();
    Ok(e.rows
        .iter()
        .map(|r| {
            let p = r.paper.get(&set);
            let get = |k: &str| p.and_then(|m| m.get(k)).map_or(f32::NAN, |&v| v as f32);
            (r.name.clone(), [get("cos_sim"), get("depth_rmse"), get("ade"), get("fde")])
        })
        .collect())
}

pub fn wm_fit_cmd(layers: &ConfigLayers, a: WmFitArgs) -> Result<()> {
    let (nets, mut cfg) = load_checkpoint_agent(&a.checkpoint, layers)
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    fit_overrides(&mut cfg.train.world_model, &a)?;
    if a.eval_every == 0 {
        bail!("--eval-every must be >= 1");
    }
    let assets = AssetCache::new(cfg.env.clone());
    let e = &cfg.train.episodes;
    let train = load_dataset(&assets, &cfg.episodes, &e.train, e.max_geodesic, a.train_episodes)
        .with_context(|| format!("loading `{}`", e.train))?;
    let (what, val) = episodes(&cfg, None, a.eval_episodes)?;
    let settings = FitSettings {
        init: a.init,
        steps: a.steps,
        eval_every: a.eval_every,
        eval_windows: 4096,
        batch_episodes: cfg.train.num_envs.max(8),
    };
    let bar = rollout_bar(a.json, train.episodes.len(), val.episodes.len());
    if !a.json {
        println!("{}", fit_header(&a, &cfg, train.episodes.len(), &what));
    }
    let quiet = a.json;
    let mut on_point = |p: &FitPoint| {
        if !quiet {
            bar.suspend(|| print_fit_point(p));
        }
    };
    let mut nets = nets;
    let data =
        collect_fit_data(&nets, &a.checkpoint, &cfg, &assets, &train, &val, &settings, &|| {
            bar.inc(1)
        })?;
    let mut fit = |c: &AppConfig| {
        let tick = || bar.inc(1);
        wm_fit(&mut nets, &data, &a.checkpoint, c, &assets, &val, &settings, &tick, &mut on_point)
    };
    if a.table5 {
        return fit_table5(&cfg, &a, &bar, &data, &what, &mut fit);
    }
    let r = fit(&cfg)?;
    bar.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    println!(
        "{} training windows, {} held-out; rollouts {:.0} s, {} world-model steps {:.0} s ({:.3} s/step)",
        r.train_windows,
        r.eval_windows,
        r.collect_seconds,
        a.steps,
        r.fit_seconds,
        r.fit_seconds / a.steps.max(1) as f64
    );
    println!("after the fit, on the validation episodes' rollouts:");
    print!("{}", table(&r.report));
    Ok(())
}

/// The rollouts' progress bar (hidden with `--json`): every training
/// episode once, every validation episode twice.
fn rollout_bar(json: bool, train_episodes: usize, val_episodes: usize) -> ProgressBar {
    let bar = if json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new((train_episodes + 2 * val_episodes) as u64)
    };
    bar.set_style(
        ProgressStyle::with_template("rollouts [{bar:30}] {pos}/{len} episodes {elapsed_precise}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// `--table5`: each of Table V's rows fitted with `fit` on `data`, then
/// printed beside the paper's numbers.
fn fit_table5(
    cfg: &AppConfig,
    a: &WmFitArgs,
    bar: &ProgressBar,
    data: &FitData,
    what: &str,
    fit: &mut dyn FnMut(&AppConfig) -> Result<FitReport, navthinker_train::TrainError>,
) -> Result<()> {
    let quiet = a.json;
    // Table V's rows: the decoders on the encoder's features, then coupled to the predicted ones.
    let (dw, tw) = (cfg.train.world_model.depth_weight, cfg.train.world_model.traj_weight);
    let mut rows = Vec::new();
    for (i, (name, paper)) in paper_table5()?.into_iter().enumerate() {
        let mut c = cfg.clone();
        c.train.world_model.coupling_depth_weight = if i >= 1 { dw } else { 0.0 };
        c.train.world_model.coupling_traj_weight = if i >= 2 { tw } else { 0.0 };
        if !quiet {
            let wm = &c.train.world_model;
            let (d, t) = (wm.coupling_depth_weight, wm.coupling_traj_weight);
            bar.suspend(|| println!("row {}: {name} (coupling weights depth {d} traj {t})", i + 1));
        }
        rows.push((name, paper, fit(&c)?));
    }
    bar.finish_and_clear();
    if a.json {
        let v: Vec<serde_json::Value> = rows.iter().map(|(n, p, r)| json!({"row": n, "paper": {"cos_sim": p[0], "depth_rmse": p[1], "ade": p[2], "fde": p[3]}, "fit": r})).collect();
        println!("{}", serde_json::Value::Array(v));
    } else {
        print_table5(&rows, data.replay.all_targets(usize::MAX).len(), what);
    }
    Ok(())
}

/// `wm-fit`'s options over the checkpoint's `train.world_model`.
fn fit_overrides(
    w: &mut navthinker_learner::config::WorldModelConfig,
    a: &WmFitArgs,
) -> Result<()> {
    if let Some(b) = a.batch {
        if b == 0 {
            bail!("--batch must be >= 1");
        }
        w.batch = b;
    }
    if let Some(lr) = a.lr {
        if !(lr > 0.0 && lr < 1.0) {
            bail!("--lr must be in (0, 1)");
        }
        w.lr = lr;
    }
    if let Some(d) = a.decoder_input {
        w.decoder_input = d;
    }
    if let Some(t) = a.transition {
        w.transition = t;
    }
    if let Some(t) = a.trajectory_targets {
        w.trajectory_targets = t;
    }
    for (v, name) in [(a.depth_weight, "--depth-weight"), (a.traj_weight, "--traj-weight")] {
        if v.is_some_and(|x| !(0.0..=1000.0).contains(&x)) {
            bail!("{name} must be in [0, 1000]");
        }
    }
    if let Some(x) = a.depth_weight {
        w.depth_weight = x;
    }
    if let Some(x) = a.traj_weight {
        w.traj_weight = x;
    }
    Ok(())
}

/// The line that says what is fitted, on what, how.
fn fit_header(a: &WmFitArgs, cfg: &AppConfig, train_episodes: usize, what: &str) -> String {
    let w = &cfg.train.world_model;
    format!(
        "wm-fit of {}: {train_episodes} training episodes, held-out {what}; init {}, batch {}, lr {}, transition {:?}, decoders on {:?}, targets {:?}, weights depth {} traj {}",
        a.checkpoint.display(),
        a.init.to_possible_value().map(|v| v.get_name().to_string()).unwrap_or_default(),
        w.batch,
        w.lr,
        w.transition,
        w.decoder_input,
        w.trajectory_targets,
        w.depth_weight,
        w.traj_weight
    )
}

/// One point of the fit's curve (a header before the first).
fn print_fit_point(p: &FitPoint) {
    if p.step == 0 {
        println!(
            "{:>6} {:>8} {:>15} {:>7} {:>15} {:>15} {:>7} {:>7}",
            "step", "seconds", "CosSim/copy", "dCos", "latent/copy", "RMSE/copy", "AE", "ADE"
        );
    }
    let v = &p.eval;
    println!(
        "{:>6} {:>8.1} {:>7.4}/{:<7.4} {:>7.3} {:>7.3}/{:<7.3} {:>7.4}/{:<7.4} {:>7.4} {:>7.3}",
        p.step,
        p.seconds,
        v.cos_sim,
        v.cos_sim_copy,
        v.cos_sim_delta,
        v.latent,
        v.latent_copy,
        v.depth_rmse,
        v.depth_rmse_copy,
        v.depth_rmse_autoencode,
        v.ade
    );
}

/// Table V: each row's fit beside the paper's figures.
fn print_table5(rows: &[(String, [f32; 4], FitReport)], windows: usize, what: &str) {
    let f = |x: f32, d: usize| if x.is_finite() { format!("{x:.d$}") } else { "-".into() };
    println!(
        "Table V on {} training windows, judged on the validation rollouts ({what}); ours | paper",
        windows
    );
    println!(
        "{:<27} {:>17} {:>17} {:>15} {:>13} {:>13} {:>13}",
        "row", "CosSim", "depth RMSE", "RMSE copy/AE", "latent/copy", "ADE", "FDE"
    );
    for (n, p, r) in rows {
        let m = &r.report.all;
        println!(
            "{n:<27} {:>8}|{:<8} {:>8}|{:<8} {:>7}/{:<7} {:>6}/{:<6} {:>6}|{:<6} {:>6}|{:<6}",
            f(m.cos_sim, 4),
            f(p[0], 4),
            f(m.depth_rmse, 4),
            f(p[1], 4),
            f(m.depth_rmse_copy, 4),
            f(m.depth_rmse_autoencode, 4),
            f(m.latent, 3),
            f(m.latent_copy, 3),
            f(m.ade, 2),
            f(p[2], 2),
            f(m.fde, 2),
            f(p[3], 2)
        );
    }
    println!(
        "copy: the current frame as the guess of the next; AE: depth decoded from the true next features; the paper's CosSim is on its own encoder's features"
    );
}

fn episodes(cfg: &AppConfig, spec: Option<&str>, count: usize) -> Result<(String, Dataset)> {
    let assets = AssetCache::new(cfg.env.clone());
    let e = &cfg.train.episodes;
    let (spec, geo) = match spec {
        Some(s) => (s.to_string(), if s.starts_with("default:") { e.max_geodesic } else { 0.0 }),
        None => (e.val.clone(), e.max_geodesic),
    };
    let data = load_dataset(&assets, &cfg.episodes, &spec, geo, count)
        .with_context(|| format!("loading episodes `{spec}`"))?;
    if data.episodes.is_empty() {
        bail!("{spec}: no episodes");
    }
    let filter = if geo > 0.0 { format!(", geodesic <= {geo} m") } else { String::new() };
    Ok((format!("{spec} ({} episodes{filter})", data.episodes.len()), data))
}

fn row(name: &str, m: &WmMetrics) -> String {
    let f3 = |x: f32| if x.is_finite() { format!("{x:.3}") } else { "-".into() };
    let f4 = |x: f32| if x.is_finite() { format!("{x:.4}") } else { "-".into() };
    format!(
        "{name:<8} {:>7} {:>7}/{:<7} {:>7} {:>8}/{:<8} {:>6}/{:<6} {:>6} {:>6} {:>6}/{:<6} {:>5}/{:<5} {:>6} {:>6}",
        m.windows,
        f4(m.cos_sim),
        f4(m.cos_sim_copy),
        f3(m.cos_sim_delta),
        f3(m.latent),
        f3(m.latent_copy),
        f4(m.depth_rmse),
        f4(m.depth_rmse_copy),
        f3(m.depth_ratio),
        f4(m.depth_rmse_autoencode),
        f3(m.ade),
        f3(m.ade_const_vel),
        f3(m.fde),
        f3(m.fde_const_vel),
        f3(m.action_spread_latent),
        f4(m.action_spread_depth),
    )
}

/// The report as a text table: overall, then per action taken.
pub fn table(r: &WmReport) -> String {
    let mut t = String::new();
    let _ = writeln!(
        t,
        "{:<8} {:>7} {:>15} {:>7} {:>17} {:>13} {:>6} {:>6} {:>13} {:>11} {:>6} {:>6}",
        "action",
        "windows",
        "CosSim/copy",
        "dCos",
        "latent/copy",
        "RMSE/copy",
        "ratio",
        "AE",
        "ADE/constvel",
        "FDE/cv",
        "spread",
        "sprdD"
    );
    let _ = writeln!(t, "{}", row("all", &r.all));
    for (a, m) in &r.per_action {
        let _ = writeln!(t, "{}", row(a, m));
    }
    t
}

pub fn wm_eval_cmd(layers: &ConfigLayers, a: WmEvalArgs) -> Result<()> {
    let (nets, mut cfg) = load_checkpoint_agent(&a.checkpoint, layers)
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    if let Some(t) = a.trajectory_targets {
        cfg.train.world_model.trajectory_targets = t;
    }
    let (what, data) = episodes(&cfg, a.episodes.as_deref(), a.episodes_count)?;
    let assets = AssetCache::new(cfg.env.clone());
    let choice = if a.greedy { ActionChoice::Greedy } else { ActionChoice::Sample };
    let bar =
        if a.json { ProgressBar::hidden() } else { ProgressBar::new(data.episodes.len() as u64) };
    bar.set_style(
        ProgressStyle::with_template(
            "wm-eval [{bar:30}] {pos}/{len} episodes {elapsed_precise} (eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let wm = &cfg.train.world_model;
    let ev =
        wm_eval(&nets, &cfg, &assets, &data, cfg.train.num_envs.max(8), choice, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let s = Summary::of(&ev.records);
    let settings = json!({
        "episodes": what,
        "max_steps": cfg.env.robot.max_steps,
        "actions": if a.greedy { "greedy" } else { "sampled" },
        "transition": wm.transition,
        "decoder_input": wm.decoder_input,
        "trajectory_targets": wm.trajectory_targets,
        "trajectory_conditioning": wm.trajectory_conditioning,
    });
    if a.json {
        let mut v = serde_json::to_value(&ev.report)?;
        if let serde_json::Value::Object(o) = &mut v {
            o.insert("settings".into(), settings);
            o.insert("sr".into(), json!(s.sr));
            o.insert("episodes".into(), json!(s.episodes));
        }
        println!("{v}");
        return Ok(());
    }
    println!(
        "world model of {} on {what}, {} steps max, {} actions; transition {:?}, decoders on {:?}, trajectory targets {:?}, trajectory head conditioned on {:?}",
        a.checkpoint.display(),
        cfg.env.robot.max_steps,
        if a.greedy { "greedy" } else { "sampled" },
        wm.transition,
        wm.decoder_input,
        wm.trajectory_targets,
        wm.trajectory_conditioning
    );
    println!(
        "policy SR {:.3} over {} episodes; a window is one step whose next frame continued the episode",
        s.sr, s.episodes
    );
    print!("{}", table(&ev.report));
    println!(
        "copy: the current frame as the guess of the next; ratio: RMSE/copy RMSE (depth, normalized); AE: depth decoded from the true next features;\nspread: mean per-patch squared distance (latent) and RMS depth difference between imaginations of two moving actions"
    );
    Ok(())
}

pub fn imagine_cmd(layers: &ConfigLayers, a: ImagineArgs) -> Result<()> {
    let (nets, cfg) = load_checkpoint_agent(&a.checkpoint, layers)
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let (what, data) = episodes(&cfg, a.episodes.as_deref(), a.episode + 1)?;
    let assets = AssetCache::new(cfg.env.clone());
    let choice = if a.greedy { ActionChoice::Greedy } else { ActionChoice::Sample };
    let (panel, at) = imagine_at(&nets, &assets, &data, a.episode, a.step, choice, cfg.train.seed)?;
    // Shown on the panel's own range (black 0 m, white its farthest depth); the gaps stay white.
    let side = cfg.env.depth.resolution;
    let tiles = |i: usize| {
        (i % panel.width) % (side + GAP) < side && (i / panel.width) % (side + GAP) < side
    };
    let top = panel
        .pixels
        .iter()
        .enumerate()
        .filter(|&(i, _)| tiles(i))
        .map(|(_, &v)| v)
        .fold(0.0f32, f32::max)
        .max(1e-6);
    let shown: Vec<f32> = panel
        .pixels
        .iter()
        .enumerate()
        .map(|(i, &v)| if tiles(i) { v / top } else { 1.0 })
        .collect();
    export::write_gray_png(&a.png, &shown, panel.width, panel.height, a.scale)?;
    if a.json {
        println!(
            "{}",
            json!({"episode": a.episode, "step": at, "chosen": panel.chosen, "actions": panel.errors, "png": a.png})
        );
        return Ok(());
    }
    println!(
        "episode {} of {what}, step {at} (the policy chose {}): wrote {}",
        a.episode,
        navthinker_learner::wm_score::ACTION_NAMES.get(panel.chosen).unwrap_or(&"?"),
        a.png.display()
    );
    println!(
        "top: current depth, true next depth after stop / forward / left / right; bottom: decoded current features, imagined next depth per action"
    );
    println!(
        "shown from black (0 m) to white ({:.2} m, the farthest depth in the panel)",
        top * cfg.env.depth.max_depth
    );
    for e in &panel.errors {
        println!(
            "  {:<8} RMSE imagined {:.4}   copy-last {:.4}",
            e.action, e.rmse_imagined, e.rmse_copy
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_paper_table5_rows_come_from_the_experiment_file() {
        let rows = super::paper_table5().expect("table5.toml parses");
        assert_eq!(rows.len(), 3);
        assert_eq!(rows[0].1[1], 0.0406);
        assert!(rows[0].1[2].is_nan(), "the paper gives no ADE without the trajectory loss");
        assert_eq!((rows[2].1[2], rows[2].1[3]), (1.74, 1.93));
    }
}
