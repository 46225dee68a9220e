//! `navthinker wm-eval` (the paper's Table V protocol on a checkpoint) and
//! `navthinker imagine` (what the world model imagines, as a picture).

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use navthinker_env::{AssetCache, Dataset, Summary, export};
use navthinker_learner::ActionChoice;
use navthinker_learner::config::TrajectoryTargets;
use navthinker_learner::probe::{WmMetrics, WmReport};
use navthinker_train::imagine::imagine_at;
use navthinker_train::{AppConfig, load_checkpoint_agent, load_dataset, wm_eval};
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
    #[arg(long)]
    trajectory_targets: Option<String>,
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

fn episodes(cfg: &AppConfig, spec: Option<&str>, count: usize) -> Result<(String, Dataset)> {
    let assets = AssetCache::new(cfg.env.clone());
    let e = &cfg.train.episodes;
    let (spec, geo) = match spec {
        Some(s) => (s.to_string(), if s.starts_with("default:") { e.max_geodesic } else { 0.0 }),
        None => (e.val.clone(), e.max_geodesic),
    };
    let data = load_dataset(&assets, &cfg.episodes, &spec, geo, count).with_context(|| format!("loading episodes `{spec}`"))?;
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
        "action", "windows", "CosSim/copy", "dCos", "latent/copy", "RMSE/copy", "ratio", "AE", "ADE/constvel", "FDE/cv", "spread", "sprdD"
    );
    let _ = writeln!(t, "{}", row("all", &r.all));
    for (a, m) in &r.per_action {
        let _ = writeln!(t, "{}", row(a, m));
    }
    t
}

pub fn wm_eval_cmd(a: WmEvalArgs) -> Result<()> {
    let (nets, mut cfg) = load_checkpoint_agent(&a.checkpoint).with_context(|| format!("loading {}", a.checkpoint.display()))?;
    if let Some(t) = &a.trajectory_targets {
        cfg.train.world_model.trajectory_targets = match t.as_str() {
            "visible" => TrajectoryTargets::Visible,
            "all" => TrajectoryTargets::All,
            other => bail!("--trajectory-targets: `{other}` is neither `visible` nor `all`"),
        };
    }
    let (what, data) = episodes(&cfg, a.episodes.as_deref(), a.episodes_count)?;
    let assets = AssetCache::new(cfg.env.clone());
    let choice = if a.greedy { ActionChoice::Greedy } else { ActionChoice::Sample };
    let bar = if a.json { ProgressBar::hidden() } else { ProgressBar::new(data.episodes.len() as u64) };
    bar.set_style(ProgressStyle::with_template("wm-eval [{bar:30}] {pos}/{len} episodes {elapsed_precise} (eta {eta})").unwrap_or_else(|_| ProgressStyle::default_bar()));
    let wm = &cfg.train.world_model;
    let ev = wm_eval(&nets, &cfg, &assets, &data, cfg.train.num_envs.max(8), choice, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let s = Summary::of(&ev.records);
    let settings = json!({
        "episodes": what,
        "max_steps": cfg.env.robot.max_steps,
        "actions": if a.greedy { "greedy" } else { "sampled" },
        "transition": wm.transition,
        "decoder_input": wm.decoder_input,
        "trajectory_targets": wm.trajectory_targets,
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
        "world model of {} on {what}, {} steps max, {} actions; transition {:?}, decoders on {:?}, trajectory targets {:?}",
        a.checkpoint.display(),
        cfg.env.robot.max_steps,
        if a.greedy { "greedy" } else { "sampled" },
        wm.transition,
        wm.decoder_input,
        wm.trajectory_targets
    );
    println!("policy SR {:.3} over {} episodes; a window is one step whose next frame continued the episode", s.sr, s.episodes);
    print!("{}", table(&ev.report));
    println!(
        "copy: the current frame as the guess of the next; ratio: RMSE/copy RMSE (depth, normalized); AE: depth decoded from the true next features;\nspread: mean per-patch squared distance (latent) and RMS depth difference between imaginations of two moving actions"
    );
    Ok(())
}

pub fn imagine_cmd(a: ImagineArgs) -> Result<()> {
    let (nets, cfg) = load_checkpoint_agent(&a.checkpoint).with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let (what, data) = episodes(&cfg, a.episodes.as_deref(), a.episode + 1)?;
    let assets = AssetCache::new(cfg.env.clone());
    let choice = if a.greedy { ActionChoice::Greedy } else { ActionChoice::Sample };
    let (panel, at) = imagine_at(&nets, &assets, &data, a.episode, a.step, choice, cfg.train.seed)?;
    export::write_gray_png(&a.png, &panel.pixels, panel.width, panel.height, a.scale)?;
    if a.json {
        println!("{}", json!({"episode": a.episode, "step": at, "chosen": panel.chosen, "actions": panel.errors, "png": a.png}));
        return Ok(());
    }
    println!("episode {} of {what}, step {at} (the policy chose {}): wrote {}", a.episode, navthinker_learner::probe::ACTION_NAMES.get(panel.chosen).unwrap_or(&"?"), a.png.display());
    println!("top: current depth, true next depth after stop / forward / left / right; bottom: decoded current features, imagined next depth per action");
    for e in &panel.errors {
        println!("  {:<8} RMSE imagined {:.4}   copy-last {:.4}", e.action, e.rmse_imagined, e.rmse_copy);
    }
    Ok(())
}
