//! An experiment's cells: point estimates with 95 % bootstrap intervals
//! (over episodes and seeds for navigation sets, over seeds for the world
//! model's), as Markdown and JSON beside the paper's values.

use std::fmt::Write as _;

use navthinker_env::{EpisodeRecord, Summary};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::spec::{Experiment, Metric, SetKind};

/// A navigation metric of a summary, as a fraction.
pub fn nav_value(s: &Summary, key: &str) -> Option<f64> {
    Some(match key {
        "sr" => s.sr,
        "spl" => s.spl,
        "psc" => s.psc,
        "h_coll" => s.h_coll,
        "t_sr" => s.t_sr,
        "t_spl" => s.t_spl,
        _ => return None,
    })
}

/// A world-model metric of `wm-eval`'s overall figures (its JSON object).
pub fn wm_value(all: &Value, key: &str) -> Option<f64> {
    all.get(key)?.as_f64().filter(|x| x.is_finite())
}

/// What one evaluation left: per-episode records, or a world model's figures.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Navigation {
        records: Vec<EpisodeRecord>,
    },
    /// `all`: wm-eval's overall metrics; `sr`: its policy's success rate on the same episodes.
    WorldModel {
        all: Value,
        sr: f64,
        episodes: usize,
    },
    /// The row cannot be measured on this set (a rule-based agent or a method without a world model).
    NotApplicable {
        why: String,
    },
}

/// A cell: the estimate, its interval, how much went into it, the paper's value (in the metric's own unit).
#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    pub value: f64,
    pub lo: f64,
    pub hi: f64,
    pub seeds: usize,
    pub episodes: usize,
    pub paper: Option<f64>,
}

/// The value of `key` pooled over every seed's episodes, and its 95 %
/// interval: each resample draws seeds with replacement, then each drawn
/// seed's episodes with replacement. One seed (a rule-based row) resamples
/// episodes only.
pub fn bootstrap_nav(
    samples: &[&[EpisodeRecord]],
    key: &str,
    resamples: usize,
    seed: u64,
) -> Option<(f64, f64, f64)> {
    if samples.is_empty() || samples.iter().any(|s| s.is_empty()) {
        return None;
    }
    let all: Vec<EpisodeRecord> = samples.iter().flat_map(|s| s.iter().cloned()).collect();
    let value = nav_value(&Summary::of(&all), key)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut stats = Vec::with_capacity(resamples);
    let mut draw: Vec<EpisodeRecord> = Vec::with_capacity(all.len());
    for _ in 0..resamples {
        draw.clear();
        for _ in 0..samples.len() {
            let s = samples[rng.random_range(0..samples.len())];
            for _ in 0..s.len() {
                draw.push(s[rng.random_range(0..s.len())].clone());
            }
        }
        stats.push(nav_value(&Summary::of(&draw), key)?);
    }
    let (lo, hi) = percentiles(&mut stats);
    Some((value, lo, hi))
}

/// The mean of per-seed values and its 95 % bootstrap interval over seeds.
pub fn bootstrap_seeds(values: &[f64], resamples: usize, seed: u64) -> Option<(f64, f64, f64)> {
    if values.is_empty() {
        return None;
    }
    let mean = |v: &mut dyn Iterator<Item = f64>, n: usize| v.sum::<f64>() / n as f64;
    let value = mean(&mut values.iter().copied(), values.len());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut stats: Vec<f64> = (0..resamples)
        .map(|_| {
            mean(
                &mut (0..values.len()).map(|_| values[rng.random_range(0..values.len())]),
                values.len(),
            )
        })
        .collect();
    let (lo, hi) = percentiles(&mut stats);
    Some((value, lo, hi))
}

fn percentiles(v: &mut [f64]) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((q * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)];
    (at(0.025), at(0.975))
}

/// The cell of one row on one set for one metric, from its evaluations (one per seed).
pub fn cell(
    outcomes: &[&Outcome],
    m: Metric,
    paper: Option<f64>,
    resamples: usize,
    seed: u64,
) -> Option<Cell> {
    let paper = paper.map(|p| if m.percent { p / 100.0 } else { p });
    match m.kind {
        SetKind::Navigation => {
            let recs: Vec<&[EpisodeRecord]> = outcomes
                .iter()
                .filter_map(|o| {
                    if let Outcome::Navigation { records } = o {
                        Some(records.as_slice())
                    } else {
                        None
                    }
                })
                .collect();
            if recs.len() != outcomes.len() {
                return None;
            }
            let (value, lo, hi) = bootstrap_nav(&recs, m.key, resamples, seed)?;
            Some(Cell {
                value,
                lo,
                hi,
                seeds: recs.len(),
                episodes: recs.iter().map(|r| r.len()).sum(),
                paper,
            })
        }
        SetKind::WorldModel => {
            let mut vals = Vec::new();
            let mut episodes = 0;
            for o in outcomes {
                let Outcome::WorldModel { all, episodes: n, .. } = o else { return None };
                vals.push(wm_value(all, m.key)?);
                episodes += n;
            }
            let (value, lo, hi) = bootstrap_seeds(&vals, resamples, seed)?;
            Some(Cell { value, lo, hi, seeds: vals.len(), episodes, paper })
        }
    }
}

/// A value in the metric's printed unit.
pub fn show(m: Metric, x: f64) -> String {
    if m.percent {
        format!("{:.1}", 100.0 * x)
    } else if m.key.starts_with("cos_sim")
        || m.key.starts_with("depth")
        || m.key.starts_with("latent")
    {
        format!("{x:.4}")
    } else {
        format!("{x:.2}")
    }
}

/// One table per set: rows × metric columns, each `ours [lo, hi]` and the paper's value.
pub fn markdown(e: &Experiment, cells: &[Vec<Vec<Option<Cell>>>], settings: &[String]) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "# {}\n", e.header.title);
    for s in settings {
        let _ = writeln!(out, "* {s}");
    }
    let _ = writeln!(out);
    for (si, set) in e.sets.iter().enumerate() {
        let cols = e.columns(set);
        let _ = writeln!(out, "## {}\n", set.name);
        let mut head = "| row |".to_string();
        let mut rule = "|---|".to_string();
        for m in &cols {
            let unit = if m.percent { " %" } else { "" };
            let arrow = if m.higher_is_better { "↑" } else { "↓" };
            let _ = write!(head, " {}{unit} {arrow} | paper |", m.label);
            rule.push_str("---|---|");
        }
        let _ = writeln!(out, "{head}\n{rule}");
        for (ri, row) in e.rows.iter().enumerate() {
            // A learned row measured on fewer seeds than planned says so (a table filling in over several runs).
            let seeds = cells[ri][si].iter().flatten().map(|c| c.seeds).max();
            let name = match seeds {
                Some(n) if row.agent.is_none() && (n as u64) < e.header.seeds => {
                    format!("{} ({n} of {} seeds)", row.name, e.header.seeds)
                }
                _ => row.name.clone(),
            };
            let mut line = format!("| {name} |");
            for (mi, m) in cols.iter().enumerate() {
                let c = cells[ri][si][mi].as_ref();
                let ours = match c {
                    Some(c) if c.seeds > 1 || set.kind == SetKind::Navigation => {
                        format!("{} [{}, {}]", show(*m, c.value), show(*m, c.lo), show(*m, c.hi))
                    }
                    Some(c) => show(*m, c.value),
                    None => "–".into(),
                };
                let paper = row.paper.get(&set.name).and_then(|p| p.get(m.key)).map_or(
                    "–".to_string(),
                    |p| {
                        if m.percent { format!("{p:.2}") } else { format!("{p}") }
                    },
                );
                let _ = write!(line, " {ours} | {paper} |");
            }
            let _ = writeln!(out, "{line}");
        }
        let _ = writeln!(out);
    }
    for n in &e.header.notes {
        let _ = writeln!(out, "{n}\n");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use navthinker_env::metrics::RobotRecord;

    fn ep(success: bool) -> EpisodeRecord {
        let r = RobotRecord {
            success,
            spl: if success { 0.5 } else { 0.0 },
            psc: 1.0,
            h_coll: false,
            steps: 10,
            path_length: 1.0,
            geodesic: 1.0,
            scene_collisions: 0,
            min_human_distance: 2.0,
            outcome: String::new(),
        };
        EpisodeRecord {
            episode_id: String::new(),
            scene_id: String::new(),
            humans: 1,
            robots: vec![r],
        }
    }

    #[test]
    fn the_interval_covers_the_estimate_and_narrows_with_episodes() {
        let small: Vec<EpisodeRecord> = (0..20).map(|i| ep(i % 2 == 0)).collect();
        let large: Vec<EpisodeRecord> = (0..500).map(|i| ep(i % 2 == 0)).collect();
        let (v, lo, hi) = bootstrap_nav(&[&small], "sr", 1000, 1).unwrap();
        assert!((v - 0.5).abs() < 1e-12 && lo < v && v < hi, "{lo} {v} {hi}");
        let (v2, lo2, hi2) = bootstrap_nav(&[&large], "sr", 1000, 1).unwrap();
        assert!((v2 - 0.5).abs() < 1e-12);
        assert!(hi2 - lo2 < 0.5 * (hi - lo), "{} vs {}", hi2 - lo2, hi - lo);
        // The binomial interval for n = 500, p = 0.5 is ±0.044.
        assert!(((hi2 - lo2) / 2.0 - 0.044).abs() < 0.01, "{lo2} {hi2}");
    }

    #[test]
    fn seeds_that_disagree_widen_the_interval() {
        let good: Vec<EpisodeRecord> = (0..200).map(|i| ep(i % 10 < 8)).collect();
        let bad: Vec<EpisodeRecord> = (0..200).map(|i| ep(i % 10 < 2)).collect();
        let (v, lo, hi) = bootstrap_nav(&[&good, &bad], "sr", 1000, 3).unwrap();
        assert!((v - 0.5).abs() < 1e-12);
        // Drawing both seeds the same way happens half the time: the interval reaches toward 0.2 and 0.8.
        assert!(lo < 0.3 && hi > 0.7, "{lo} {hi}");
        let same: Vec<EpisodeRecord> = (0..200).map(|i| ep(i % 2 == 0)).collect();
        let (_, lo, hi) = bootstrap_nav(&[&same, &same], "sr", 1000, 3).unwrap();
        assert!(lo > 0.4 && hi < 0.6, "{lo} {hi}");
        let (v, lo, hi) = bootstrap_seeds(&[0.9, 0.8], 1000, 1).unwrap();
        assert!((v - 0.85).abs() < 1e-12 && (lo - 0.8).abs() < 1e-12 && (hi - 0.9).abs() < 1e-12);
    }
}
