//! An experiment file (`configs/experiments/table<N>.toml`): the rows of a
//! paper table, the training configuration they share, the evaluation sets
//! and the budget. Tables are data: this module reads and checks one; the
//! runner ([`super`]) turns it into training jobs and evaluations.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use navthinker_env::baselines::Baseline;
use serde::Deserialize;

/// The whole file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentFile {
    pub experiment: Header,
    #[serde(rename = "set", default)]
    pub sets: Vec<SetSpec>,
    #[serde(rename = "row", default)]
    pub rows: Vec<RowSpec>,
}

/// `[experiment]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Header {
    /// Output file stem: `DIR/<name>.md`, `.json`, `<name>-<metric>.png`.
    pub name: String,
    pub title: String,
    /// Training configuration layers every row shares (relative to this file).
    #[serde(default)]
    pub configs: Vec<String>,
    /// Robot-steps each learned row trains for, per seed.
    pub budget_steps: u64,
    #[serde(default = "two")]
    pub seeds: u64,
    #[serde(default = "one")]
    pub first_seed: u64,
    /// Worker processes per training job (default: the training config's `train.cluster.workers`).
    #[serde(default)]
    pub workers: Option<usize>,
    /// Columns, in order: navigation metrics (`sr spl psc h_coll t_sr t_spl`) and world-model metrics
    /// (`cos_sim depth_rmse ade fde`, their baselines `cos_sim_copy depth_rmse_copy ade_const_vel fde_const_vel`, `latent latent_copy`).
    pub metrics: Vec<String>,
    /// Learned rows act greedily instead of sampling.
    #[serde(default)]
    pub greedy: bool,
    /// Bootstrap resamples of each interval.
    #[serde(default = "resamples")]
    pub bootstrap: usize,
    /// Printed under the tables.
    #[serde(default)]
    pub notes: Vec<String>,
}

fn two() -> u64 {
    2
}
fn one() -> u64 {
    1
}
fn resamples() -> usize {
    1000
}

/// What a set measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum SetKind {
    /// Episodes to the goal: SR, SPL, PSC, H-Coll (T-SR, T-SPL).
    #[default]
    Navigation,
    /// The world model on its own policy's rollouts (the Table V protocol of `wm-eval`).
    WorldModel,
}

/// `[[set]]`: an evaluation set every row runs.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetSpec {
    pub name: String,
    #[serde(default)]
    pub kind: SetKind,
    /// `default:NAME` or an episode file (relative to this file). World-model sets
    /// default to the training configuration's validation set.
    #[serde(default)]
    pub episodes: Option<String>,
    pub count: usize,
    /// Geodesic filter of a `default:` set, metres (0: none). Default: the
    /// training configuration's `train.episodes.max_geodesic`, so policies are
    /// evaluated on the episodes they were trained for.
    #[serde(default)]
    pub max_geodesic: Option<f32>,
}

/// `[[row]]`: a rule-based agent (`agent`) or a learned row (training configuration layers).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RowSpec {
    pub name: String,
    #[serde(default)]
    pub agent: Option<String>,
    /// Configuration files layered on `[experiment] configs` (relative to this file).
    #[serde(default)]
    pub configs: Vec<String>,
    /// Keys layered last, e.g. `override.train.world_model.coupling_depth_weight = 1.0`.
    #[serde(rename = "override", default)]
    pub overrides: Option<toml::Table>,
    /// The paper's values: set name → metric → value (rates in percent, as printed in the paper).
    #[serde(default)]
    pub paper: BTreeMap<String, BTreeMap<String, f64>>,
}

/// One metric column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Metric {
    pub key: &'static str,
    pub label: &'static str,
    pub kind: SetKind,
    /// A rate shown in percent.
    pub percent: bool,
    pub higher_is_better: bool,
}

const METRICS: &[Metric] = &[
    Metric {
        key: "sr",
        label: "SR",
        kind: SetKind::Navigation,
        percent: true,
        higher_is_better: true,
    },
    Metric {
        key: "spl",
        label: "SPL",
        kind: SetKind::Navigation,
        percent: true,
        higher_is_better: true,
    },
    Metric {
        key: "psc",
        label: "PSC",
        kind: SetKind::Navigation,
        percent: true,
        higher_is_better: true,
    },
    Metric {
        key: "h_coll",
        label: "H-Coll",
        kind: SetKind::Navigation,
        percent: true,
        higher_is_better: false,
    },
    Metric {
        key: "t_sr",
        label: "T-SR",
        kind: SetKind::Navigation,
        percent: true,
        higher_is_better: true,
    },
    Metric {
        key: "t_spl",
        label: "T-SPL",
        kind: SetKind::Navigation,
        percent: true,
        higher_is_better: true,
    },
    Metric {
        key: "cos_sim",
        label: "CosSim",
        kind: SetKind::WorldModel,
        percent: false,
        higher_is_better: true,
    },
    Metric {
        key: "cos_sim_copy",
        label: "CosSim copy",
        kind: SetKind::WorldModel,
        percent: false,
        higher_is_better: true,
    },
    Metric {
        key: "depth_rmse",
        label: "depth RMSE",
        kind: SetKind::WorldModel,
        percent: false,
        higher_is_better: false,
    },
    Metric {
        key: "depth_rmse_copy",
        label: "depth RMSE copy",
        kind: SetKind::WorldModel,
        percent: false,
        higher_is_better: false,
    },
    Metric {
        key: "latent",
        label: "latent MSE",
        kind: SetKind::WorldModel,
        percent: false,
        higher_is_better: false,
    },
    Metric {
        key: "latent_copy",
        label: "latent MSE copy",
        kind: SetKind::WorldModel,
        percent: false,
        higher_is_better: false,
    },
    Metric {
        key: "ade",
        label: "ADE",
        kind: SetKind::WorldModel,
        percent: false,
        higher_is_better: false,
    },
    Metric {
        key: "fde",
        label: "FDE",
        kind: SetKind::WorldModel,
        percent: false,
        higher_is_better: false,
    },
    Metric {
        key: "ade_const_vel",
        label: "ADE const-vel",
        kind: SetKind::WorldModel,
        percent: false,
        higher_is_better: false,
    },
    Metric {
        key: "fde_const_vel",
        label: "FDE const-vel",
        kind: SetKind::WorldModel,
        percent: false,
        higher_is_better: false,
    },
];

pub fn metric(key: &str) -> Option<Metric> {
    METRICS.iter().copied().find(|m| m.key == key)
}

/// A name as a file-name piece: lowercase letters, digits and `-`.
pub fn slug(name: &str) -> String {
    let mut s = String::new();
    for c in name.chars() {
        if c.is_ascii_alphanumeric() {
            s.push(c.to_ascii_lowercase());
        } else if !s.ends_with('-') && !s.is_empty() {
            s.push('-');
        }
    }
    s.trim_end_matches('-').to_string()
}

/// `a/b/../c` as `a/c` (lexically, so printed paths read as the user would write them).
fn tidy(p: &Path) -> PathBuf {
    use std::path::Component;
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::ParentDir
                if matches!(out.components().next_back(), Some(Component::Normal(_))) =>
            {
                out.pop();
            }
            Component::CurDir => {}
            c => out.push(c),
        }
    }
    out
}

/// A checked experiment: the file's contents with paths resolved against its directory.
#[derive(Debug, Clone)]
pub struct Experiment {
    pub file: PathBuf,
    pub header: Header,
    pub configs: Vec<PathBuf>,
    pub sets: Vec<SetSpec>,
    pub rows: Vec<Row>,
    pub metrics: Vec<Metric>,
}

#[derive(Debug, Clone)]
pub struct Row {
    pub name: String,
    pub agent: Option<Baseline>,
    pub configs: Vec<PathBuf>,
    pub overrides: Option<String>,
    pub paper: BTreeMap<String, BTreeMap<String, f64>>,
}

impl Experiment {
    pub fn read(path: &Path) -> Result<Experiment> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading the experiment file {}", path.display()))?;
        Self::parse(&text, path)
    }

    /// An experiment file's text; `path` names it and anchors its relative paths.
    pub fn parse(text: &str, path: &Path) -> Result<Experiment> {
        let f: ExperimentFile = toml::from_str(text)
            .with_context(|| format!("{}: not an experiment file", path.display()))?;
        Self::check(path, f).with_context(|| format!("{}", path.display()))
    }

    fn check(path: &Path, f: ExperimentFile) -> Result<Experiment> {
        let base = path.parent().unwrap_or(Path::new("."));
        let resolve = |p: &String| -> PathBuf {
            if Path::new(p).is_absolute() { PathBuf::from(p) } else { tidy(&base.join(p)) }
        };
        let h = f.experiment;
        let metrics = check_header(&h)?;
        if f.sets.is_empty() {
            bail!("no [[set]]: an experiment needs at least one evaluation set");
        }
        if f.rows.is_empty() {
            bail!("no [[row]]: an experiment needs at least one row");
        }
        let sets = check_sets(f.sets, &metrics, &resolve)?;
        let rows = check_rows(f.rows, &sets, &resolve)?;
        let configs = h.configs.iter().map(resolve).collect();
        Ok(Experiment { file: path.to_path_buf(), header: h, configs, sets, rows, metrics })
    }

    /// The metric columns of one set.
    pub fn columns(&self, set: &SetSpec) -> Vec<Metric> {
        self.metrics.iter().copied().filter(|m| m.kind == set.kind).collect()
    }

    /// The seeds of every learned row.
    pub fn seeds(&self) -> Vec<u64> {
        (0..self.header.seeds).map(|i| self.header.first_seed + i).collect()
    }
}

/// `[experiment]`'s values, and its metrics.
fn check_header(h: &Header) -> Result<Vec<Metric>> {
    if slug(&h.name) != h.name || h.name.is_empty() {
        bail!(
            "experiment.name `{}`: use lowercase letters, digits and `-` (it names the output files)",
            h.name
        );
    }
    if h.budget_steps == 0 {
        bail!("experiment.budget_steps must be > 0");
    }
    if h.seeds == 0 {
        bail!("experiment.seeds must be >= 1");
    }
    if h.workers == Some(0) {
        bail!("experiment.workers must be >= 1");
    }
    if h.bootstrap < 100 {
        bail!("experiment.bootstrap must be >= 100 resamples (it is {})", h.bootstrap);
    }
    let metrics = h
        .metrics
        .iter()
        .map(|k| {
            metric(k).with_context(|| {
                format!(
                    "experiment.metrics: unknown metric `{k}` (known: {})",
                    METRICS.iter().map(|m| m.key).collect::<Vec<_>>().join(", ")
                )
            })
        })
        .collect::<Result<Vec<_>>>()?;
    if metrics.is_empty() {
        bail!("experiment.metrics: name at least one metric");
    }
    Ok(metrics)
}

/// The `[[set]]`s: named once each, with what their kind needs; episode
/// files resolved against the experiment file.
fn check_sets(
    specs: Vec<SetSpec>,
    metrics: &[Metric],
    resolve: &dyn Fn(&String) -> PathBuf,
) -> Result<Vec<SetSpec>> {
    let mut sets = Vec::new();
    for (i, s) in specs.into_iter().enumerate() {
        if s.name.trim().is_empty() {
            bail!("set[{i}].name is empty");
        }
        if sets.iter().any(|o: &SetSpec| slug(&o.name) == slug(&s.name)) {
            bail!("set[{i}]: the name `{}` is used twice", s.name);
        }
        if s.count == 0 {
            bail!("set[{i}] `{}`: count must be >= 1", s.name);
        }
        if s.kind == SetKind::Navigation && s.episodes.is_none() {
            bail!(
                "set[{i}] `{}`: a navigation set needs `episodes` (default:NAME or a file)",
                s.name
            );
        }
        if s.max_geodesic.is_some_and(|g| !(g >= 0.0 && g.is_finite())) {
            bail!("set[{i}] `{}`: max_geodesic must be a distance >= 0", s.name);
        }
        if !metrics.iter().any(|m| m.kind == s.kind) {
            bail!(
                "set[{i}] `{}`: none of experiment.metrics applies to a {:?} set",
                s.name,
                s.kind
            );
        }
        let episodes = s
            .episodes
            .map(|e| if e.starts_with("default:") { e } else { resolve(&e).display().to_string() });
        sets.push(SetSpec { episodes, ..s });
    }
    Ok(sets)
}

/// The `[[row]]`s: named once each, rule-based or trained, paper values
/// only for this experiment's sets and metrics.
fn check_rows(
    specs: Vec<RowSpec>,
    sets: &[SetSpec],
    resolve: &dyn Fn(&String) -> PathBuf,
) -> Result<Vec<Row>> {
    let mut rows: Vec<Row> = Vec::new();
    for (i, r) in specs.into_iter().enumerate() {
        if r.name.trim().is_empty() || slug(&r.name).is_empty() {
            bail!("row[{i}]: a row needs a name with a letter or digit");
        }
        if rows.iter().any(|o| slug(&o.name) == slug(&r.name)) {
            bail!("row[{i}]: the name `{}` is used twice", r.name);
        }
        let agent = match &r.agent {
            Some(a) => {
                if !r.configs.is_empty() || r.overrides.is_some() {
                    bail!(
                        "row[{i}] `{}`: a rule-based row (`agent`) takes no `configs` or `override`",
                        r.name
                    );
                }
                Some(
                    a.parse::<Baseline>()
                        .map_err(|e| anyhow::anyhow!("row[{i}] `{}`: {e}", r.name))?,
                )
            }
            None => None,
        };
        for (set, values) in &r.paper {
            if !sets.iter().any(|s| &s.name == set) {
                bail!(
                    "row[{i}] `{}`: paper values for `{set}`, which is not a [[set]] of this experiment",
                    r.name
                );
            }
            for k in values.keys() {
                if metric(k).is_none() {
                    bail!("row[{i}] `{}`: paper.{set}: unknown metric `{k}`", r.name);
                }
            }
        }
        let overrides = r
            .overrides
            .as_ref()
            .map(toml::to_string)
            .transpose()
            .with_context(|| format!("row[{i}] `{}`: override", r.name))?;
        rows.push(Row {
            name: r.name,
            agent,
            configs: r.configs.iter().map(resolve).collect(),
            overrides,
            paper: r.paper,
        });
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(text: &str) -> Result<Experiment> {
        let f: ExperimentFile = toml::from_str(text)?;
        Experiment::check(Path::new("configs/experiments/x.toml"), f)
    }

    const OK: &str = r#"
[experiment]
name = "t"
title = "T"
configs = ["../test-2core.toml"]
budget_steps = 1000
metrics = ["sr", "h_coll"]

[[set]]
name = "hm3d-like"
episodes = "default:hm3d-like/val"
count = 10

[[row]]
name = "A*"
agent = "astar"
paper.hm3d-like = { sr = 44.81 }

[[row]]
name = "PPO"
configs = ["../methods/ppo.toml"]
override.train.ppo.lr = 1e-4
"#;

    #[test]
    fn a_good_file_resolves_paths_against_itself() {
        let e = check(OK).unwrap();
        assert_eq!(e.configs, vec![PathBuf::from("configs/test-2core.toml")]);
        assert_eq!(e.rows[1].configs, vec![PathBuf::from("configs/methods/ppo.toml")]);
        assert_eq!(tidy(Path::new("../a/./b/../c")), PathBuf::from("../a/c"));
        assert!(e.rows[1].overrides.as_deref().unwrap().contains("lr = 0.0001"));
        assert_eq!(e.rows[0].agent, Some(Baseline::Astar));
        assert_eq!(e.seeds(), vec![1, 2]);
        assert_eq!(e.columns(&e.sets[0]).len(), 2);
    }

    #[test]
    fn mistakes_are_named() {
        let cases = [
            (
                OK.replace("metrics = [\"sr\", \"h_coll\"]", "metrics = [\"sr\", \"srr\"]"),
                "unknown metric `srr`",
            ),
            (
                OK.replace("agent = \"astar\"", "agent = \"astar\"\nconfigs = [\"a.toml\"]"),
                "takes no `configs`",
            ),
            (OK.replace("agent = \"astar\"", "agent = \"dijkstra\""), "unknown agent `dijkstra`"),
            (OK.replace("paper.hm3d-like", "paper.mp3d-like"), "not a [[set]]"),
            (OK.replace("count = 10", "count = 0"), "count must be >= 1"),
            (OK.replace("name = \"PPO\"", "name = \"a*\""), "used twice"),
            (OK.replace("budget_steps = 1000", "budget_steps = 0"), "budget_steps"),
            (OK.replace("name = \"t\"", "name = \"Table 1\""), "experiment.name"),
        ];
        for (text, want) in cases {
            let e = format!("{:#}", check(&text).unwrap_err());
            assert!(e.contains(want), "{want}: {e}");
        }
        let e = format!(
            "{:#}",
            toml::from_str::<ExperimentFile>(&OK.replace("budget_steps", "budget_step"))
                .unwrap_err()
        );
        assert!(e.contains("budget_step"), "{e}");
    }

    #[test]
    fn slugs_are_file_names() {
        assert_eq!(slug("Habitat-official (DD-PPO)"), "habitat-official-dd-ppo");
        assert_eq!(slug("A*"), "a");
        assert_eq!(slug("LookH ✓ TrajR ×"), "lookh-trajr");
    }
}
