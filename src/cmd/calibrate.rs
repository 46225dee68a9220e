//! `navthinker calibrate`: A* and ORCA on episode sets, beside the paper's
//! rule-based rows (Tables I and II) with the calibration's tolerances.

use std::fmt::Write as _;

use anyhow::{Context, Result, bail};
use clap::Args;
use navthinker_env::baselines::Baseline;
use navthinker_env::calibrate::{TOL_PSC, TOL_SR_HCOLL, compare, targets};
use navthinker_env::episode::DefaultSet;
use navthinker_env::eval::evaluate;
use navthinker_env::{AssetCache, Dataset, Summary};
use navthinker_train::{AppConfig, load_dataset};
use serde_json::{Value, json};

#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// Episode sets, comma separated: files (.json.gz) or `default:NAME` (default: the three sets of the paper's rows).
    #[arg(
        long,
        default_value = "default:hm3d-like/val,default:mp3d-like/val,default:hm3d-like/val-multi"
    )]
    episodes: String,
    /// Regenerate default sets with this seed instead of their own (a fresh draw of the same generator).
    #[arg(long)]
    seed: Option<u64>,
    /// Use N episodes of each set (0: all): a default set is generated with N, a file cut to its first N.
    #[arg(long, default_value_t = 0)]
    count: usize,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

fn load(
    cfg: &AppConfig,
    assets: &AssetCache,
    spec: &str,
    seed: Option<u64>,
    count: usize,
) -> Result<Dataset> {
    match (spec.strip_prefix("default:"), seed) {
        (Some(name), Some(seed)) => {
            let mut set = DefaultSet::find(name)?;
            set.seed = seed;
            if count > 0 {
                set.count = count;
            }
            Ok(set.generate(assets, &cfg.episodes)?)
        }
        _ => Ok(load_dataset(assets, &cfg.episodes, spec, 0.0, count)?),
    }
}

pub fn calibrate(cfg: &AppConfig, a: CalibrateArgs) -> Result<()> {
    let specs: Vec<&str> = a.episodes.split(',').map(str::trim).filter(|s| !s.is_empty()).collect();
    if specs.is_empty() {
        bail!("--episodes: give at least one episode set");
    }
    let assets = AssetCache::new(cfg.env.clone());
    let mut rows = Vec::new();
    let mut text = String::new();
    let _ = writeln!(
        text,
        "{:<28} {:<6} {:>20} {:>20} {:>20} {:>20} {:>20}  within",
        "set", "agent", "SR ours/paper/diff", "SPL", "PSC", "H-Coll", "T-SR"
    );
    let (mut inside, mut with_target) = (0, 0);
    for spec in specs {
        let set = load_set(cfg, &assets, spec, &a)?;
        for agent in [Baseline::Astar, Baseline::Orca] {
            let (row, within) = agent_row(&assets, &set, agent, a.seed, &mut text)?;
            if let Some(within) = within {
                with_target += 1;
                inside += usize::from(within);
            }
            rows.push(row);
        }
    }
    if a.json {
        println!(
            "{}",
            json!({"rows": Value::Array(rows), "max_steps": cfg.env.robot.max_steps, "within": inside, "rows_with_paper": with_target, "tolerance": {"sr": TOL_SR_HCOLL, "h_coll": TOL_SR_HCOLL, "psc": TOL_PSC}})
        );
    } else {
        println!(
            "{} steps max per episode (env.robot.max_steps); each set keeps its own geodesic range",
            cfg.env.robot.max_steps
        );
        print!("{text}");
        println!(
            "{inside} of {with_target} rows within tolerance (SR and H-Coll ±{:.0}, PSC ±{:.0} points; percent)",
            100.0 * TOL_SR_HCOLL,
            100.0 * TOL_PSC
        );
    }
    Ok(())
}

/// One episode set to calibrate on: one procedural family, one robot count.
struct Set<'a> {
    spec: &'a str,
    data: Dataset,
    family: navthinker_env::scene::Family,
    robots: usize,
}

/// The episode set `spec`, checked to be of one procedural family and one robot count.
fn load_set<'a>(
    cfg: &AppConfig,
    assets: &AssetCache,
    spec: &'a str,
    a: &CalibrateArgs,
) -> Result<Set<'a>> {
    let data = load(cfg, assets, spec, a.seed, a.count)
        .with_context(|| format!("loading episodes `{spec}`"))?;
    let Some(first) = data.episodes.first() else { bail!("{spec}: no episodes") };
    let (family, robots) = (first.scene.family(), first.robots.len());
    if data.episodes.iter().any(|e| e.scene.family() != family || e.robots.len() != robots) {
        bail!(
            "{spec}: the episodes mix scene families or robot counts; calibrate one kind of set at a time"
        );
    }
    let Some(family) = family else {
        bail!(
            "{spec}: calibration compares procedural families with the paper's tables; these episodes are on scene files"
        )
    };
    Ok(Set { spec, data, family, robots })
}

/// `agent` on `set` beside the paper's row: its line appended to `text`,
/// its JSON row, and whether it is within tolerance (`None` without a paper row).
fn agent_row(
    assets: &AssetCache,
    set: &Set<'_>,
    agent: Baseline,
    seed: Option<u64>,
    text: &mut String,
) -> Result<(Value, Option<bool>)> {
    let (spec, data, family, robots) = (set.spec, &set.data, set.family, set.robots);
    let pct = |x: f64| format!("{:.1}", 100.0 * x);
    let signed = |x: f64| format!("{:+.1}", 100.0 * x);
    let recs = evaluate(assets, data, &|| agent.make(), None, &|| {})?;
    let c = compare(Summary::of(&recs), targets(family, robots, agent));
    let o = &c.ours;
    let cell = |ours: f64, paper: Option<f64>, diff: Option<f64>| match (paper, diff) {
        (Some(p), Some(d)) => format!("{}/{}/{}", pct(ours), pct(p), signed(d)),
        _ => pct(ours),
    };
    let (p, d) = (c.paper, c.diff);
    let t_sr = if robots > 1 {
        cell(o.t_sr, p.and_then(|p| p.t_sr), d.and_then(|d| d.t_sr))
    } else {
        String::new()
    };
    let verdict = match (&p, c.within) {
        (None, _) => "no paper row".to_string(),
        (Some(_), true) => "yes".to_string(),
        (Some(_), false) => format!("no ({})", c.outside.join(", ")),
    };
    let within = p.is_some().then_some(c.within);
    let _ = writeln!(
        text,
        "{:<28} {:<6} {:>20} {:>20} {:>20} {:>20} {:>20}  {verdict}",
        spec,
        agent.name(),
        cell(o.sr, p.map(|p| p.sr), d.map(|d| d.sr)),
        cell(o.spl, p.map(|p| p.spl), d.map(|d| d.spl)),
        cell(o.psc, p.map(|p| p.psc), d.map(|d| d.psc)),
        cell(o.h_coll, p.map(|p| p.h_coll), d.map(|d| d.h_coll)),
        t_sr,
    );
    let row = json!({
        "set": spec,
        "seed": seed,
        "family": family.to_string(),
        "robots": robots,
        "agent": agent.name(),
        "episodes": data.episodes.len(),
        "ours": o.rates_json(),
        "paper": c.paper,
        "diff": c.diff,
        "within": c.within,
        "outside": c.outside,
    });
    Ok((row, within))
}
