//! Which builds made a table: each evaluation record names the build that
//! evaluated and, for a learned row, the builds that trained its checkpoint.
//! A table whose cells come from more than one build (or from records
//! written before builds were recorded) is marked, and `--require-one-build`
//! refuses to add to it.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use anyhow::{Context, Result};
use navthinker_runfiles::{BuildInfo, ResumeRecord, read_checkpoint};
use serde_json::{Value, json};

/// The id of an unrecorded build (records written before builds were recorded).
pub const UNKNOWN: &str = "unknown";

/// The builds seen so far: id → one line describing it.
#[derive(Debug, Default)]
pub struct Builds {
    pub described: BTreeMap<String, String>,
}

impl Builds {
    fn note(&mut self, b: &BuildInfo) -> String {
        let id = b.id();
        self.described.entry(id.clone()).or_insert_with(|| b.describe());
        id
    }

    /// The builds a stored record names: its evaluator's and, for a learned
    /// row, those that trained the checkpoint (`unknown` where it names none).
    pub fn of_record(&mut self, provenance: &Value) -> BTreeSet<String> {
        let mut ids = BTreeSet::new();
        match serde_json::from_value::<BuildInfo>(provenance["build"].clone()) {
            Ok(b) => ids.insert(self.note(&b)),
            Err(_) => ids.insert(UNKNOWN.to_string()),
        };
        if provenance.get("run_dir").is_some() {
            match serde_json::from_value::<Vec<BuildInfo>>(provenance["trained_by"].clone()) {
                Ok(list) if !list.is_empty() => ids.extend(list.iter().map(|b| self.note(b))),
                _ => {
                    ids.insert(UNKNOWN.to_string());
                }
            }
        }
        ids
    }

    /// The builds that trained a checkpoint, as its `resume` record lists them.
    pub fn of_checkpoint(&mut self, ck: &Path) -> Result<(Vec<BuildInfo>, BTreeSet<String>)> {
        let c = read_checkpoint(ck)?;
        let list =
            ResumeRecord::of(&c, ck).with_context(|| format!("reading {}", ck.display()))?.builds;
        let mut ids: BTreeSet<String> = list.iter().map(|b| self.note(b)).collect();
        if ids.is_empty() {
            ids.insert(UNKNOWN.to_string());
        }
        Ok((list, ids))
    }

    /// The provenance stored with a new record: the evaluating build, and
    /// for a learned row the builds that trained it.
    pub fn provenance(
        &mut self,
        current: &BuildInfo,
        mut base: Value,
        trained_by: Option<&[BuildInfo]>,
    ) -> Value {
        self.note(current);
        base["build"] = json!(current);
        if let Some(t) = trained_by {
            base["trained_by"] = json!(t);
        }
        base
    }
}

/// The lines a table's settings carry about its builds, and whether it is one build.
pub fn summary(rows: &[(String, BTreeSet<String>)], known: &Builds) -> (Vec<String>, bool) {
    let all: BTreeSet<&String> = rows.iter().flat_map(|(_, b)| b).collect();
    let one = all.len() == 1 && !all.contains(&UNKNOWN.to_string());
    let mut lines = Vec::new();
    if all.is_empty() {
        return (lines, true);
    }
    if one {
        let id = all.iter().next().map(|s| s.as_str()).unwrap_or(UNKNOWN);
        lines.push(format!(
            "build: every cell from one build, {}",
            known.described.get(id).map_or(id, String::as_str)
        ));
    } else {
        lines.push(format!(
            "**MIXED BUILDS**: the cells come from {} builds ({}); compare rows with care",
            all.len(),
            all.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
        ));
        for (row, ids) in rows {
            if !ids.is_empty() {
                lines.push(format!(
                    "build of `{row}`: {}",
                    ids.iter().map(String::as_str).collect::<Vec<_>>().join(", ")
                ));
            }
        }
        for (id, d) in &known.described {
            if all.contains(id) {
                lines.push(format!("build {d}"));
            }
        }
        if all.contains(&UNKNOWN.to_string()) {
            lines.push(format!("build `{UNKNOWN}`: records written before builds were recorded"));
        }
    }
    (lines, one)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn b(c: char) -> BuildInfo {
        BuildInfo {
            commit: c.to_string().repeat(40),
            dirty: false,
            diff: String::new(),
            cargo_lock: "0".repeat(16),
            rustc: "rustc".into(),
            profile: "release".into(),
            features: vec![],
        }
    }

    #[test]
    fn a_learned_record_names_its_evaluator_and_its_trainers() {
        let mut k = Builds::default();
        let p = k.provenance(&b('a'), json!({"run_dir": "r"}), Some(&[b('b'), b('a')]));
        let ids = k.of_record(&p);
        assert_eq!(ids, BTreeSet::from([b('a').id(), b('b').id()]));
        // A record from before builds were recorded, learned or rule-based.
        assert_eq!(k.of_record(&json!({"run_dir": "r"})), BTreeSet::from([UNKNOWN.to_string()]));
        assert_eq!(k.of_record(&json!({"agent": "astar"})), BTreeSet::from([UNKNOWN.to_string()]));
        let rule = k.provenance(&b('a'), json!({"agent": "astar"}), None);
        assert_eq!(k.of_record(&rule), BTreeSet::from([b('a').id()]));
    }

    #[test]
    fn a_table_is_one_build_only_when_every_cell_names_the_same_known_build() {
        let mut k = Builds::default();
        let a = k.note(&b('a'));
        let c = k.note(&b('c'));
        let (lines, one) = summary(
            &[
                ("A*".into(), BTreeSet::from([a.clone()])),
                ("PPO".into(), BTreeSet::from([a.clone()])),
            ],
            &k,
        );
        assert!(one && lines[0].starts_with("build: every cell from one build"), "{lines:?}");
        let (lines, one) = summary(
            &[
                ("A*".into(), BTreeSet::from([a.clone()])),
                ("PPO".into(), BTreeSet::from([a.clone(), c.clone()])),
            ],
            &k,
        );
        assert!(
            !one && lines[0].contains("MIXED BUILDS")
                && lines.iter().any(|l| l.contains("`PPO`") && l.contains(&c)),
            "{lines:?}"
        );
        let (_, one) = summary(&[("A*".into(), BTreeSet::from([UNKNOWN.to_string()]))], &k);
        assert!(!one, "an unknown build is never one build");
    }
}
