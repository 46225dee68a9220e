//! Where a configuration comes from: the embedded defaults, then `--config`
//! files in order, then `--set section.key=value` settings in order, then
//! `NAVTHINKER__SECTION__KEY` environment variables. [`ConfigLayers`] holds
//! the command line's part; [`AppConfig::resolve`] applies them all,
//! [`explain`] says which layer each resolved value came from, and an error
//! names the layer that caused it (the file, the `--set`, the variable).

use std::collections::BTreeMap;
use std::path::PathBuf;

use crate::TrainError;
use crate::config::{AppConfig, DEFAULT_TOML};

/// The prefix of the environment variables that override single values.
pub const ENV_PREFIX: &str = "NAVTHINKER__";

/// The command line's configuration layers, in the order they apply.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ConfigLayers {
    /// `--config FILE`, each layered on the ones before.
    pub files: Vec<PathBuf>,
    /// `--set section.key=value`, after every file.
    pub sets: Vec<String>,
    /// `--scene-dir`: where this machine finds scene files. It is
    /// `env.scenes.dir` over every layer, and over every configuration this
    /// process loads that another run or machine wrote ([`ConfigLayers::stored`]).
    pub scene_dir: Option<PathBuf>,
}

impl ConfigLayers {
    pub fn files(files: &[PathBuf]) -> ConfigLayers {
        ConfigLayers { files: files.to_vec(), ..ConfigLayers::default() }
    }

    /// A configuration a run stored (its `config.toml`, a checkpoint's, a
    /// coordinator's), with this machine's paths.
    pub fn stored(&self, text: &str, origin: &str) -> Result<AppConfig, TrainError> {
        let mut cfg = AppConfig::from_toml(text, origin)?;
        self.localize(&mut cfg);
        Ok(cfg)
    }

    /// This machine's paths over `cfg`'s.
    pub fn localize(&self, cfg: &mut AppConfig) {
        if let Some(d) = &self.scene_dir {
            cfg.env.scenes.dir = d.clone();
        }
    }

    /// The `--set` settings as `(origin, TOML text)` layers.
    pub fn set_texts(&self) -> Result<Vec<(String, String)>, TrainError> {
        self.sets.iter().map(|s| Ok((format!("--set {s}"), set_toml(s)?))).collect()
    }

    /// The command-line arguments that give these layers to a child process.
    pub fn args(&self) -> Vec<String> {
        let mut a = Vec::new();
        for f in &self.files {
            a.extend(["--config".to_string(), f.display().to_string()]);
        }
        for s in &self.sets {
            a.extend(["--set".to_string(), s.clone()]);
        }
        if let Some(d) = &self.scene_dir {
            a.extend(["--scene-dir".to_string(), d.display().to_string()]);
        }
        a
    }
}

/// `section.key=value` as a TOML text: the value is read as TOML (a number,
/// a boolean, a quoted string, an array) and otherwise taken as a string,
/// so `--set train.method=ppo` and `--set train.method='"ppo"'` agree.
pub fn set_toml(setting: &str) -> Result<String, TrainError> {
    let bad = |message: String| TrainError::Config { origin: format!("--set {setting}"), message };
    let (key, raw) = setting
        .split_once('=')
        .ok_or_else(|| bad("expected section.key=value (e.g. train.ppo.lr=1e-4)".into()))?;
    let path: Vec<&str> = key.trim().split('.').collect();
    if path.len() < 2
        || path.iter().any(|p| {
            p.is_empty() || !p.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        })
    {
        return Err(bad(format!("`{key}` is not a dotted key such as train.ppo.lr")));
    }
    let raw = raw.trim();
    let value = match format!("v = {raw}").parse::<toml::Table>() {
        Ok(mut t) => t.remove("v").unwrap_or_else(|| toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let mut table = toml::Table::new();
    let (last, parents) = path.split_last().ok_or_else(|| bad("empty key".into()))?;
    let mut at = &mut table;
    for p in parents {
        at = at
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| bad(format!("`{p}` is a value, not a section")))?;
    }
    at.insert(last.to_string(), value);
    toml::to_string(&table).map_err(|e| bad(e.to_string()))
}

/// The `NAVTHINKER__*` variables of this process, as `(variable, dotted key)`.
pub fn env_settings() -> Vec<(String, String)> {
    let mut v: Vec<(String, String)> = std::env::vars()
        .filter_map(|(k, _)| {
            let key = k.strip_prefix(ENV_PREFIX)?.to_lowercase().replace("__", ".");
            Some((k, key))
        })
        .collect();
    v.sort();
    v
}

impl AppConfig {
    /// The configuration of the command line's layers (see the module doc).
    pub fn resolve(layers: &ConfigLayers) -> Result<AppConfig, TrainError> {
        let mut cfg = AppConfig::load_layers(&layers.files, &layers.set_texts()?)?;
        layers.localize(&mut cfg);
        Ok(cfg)
    }
}

/// Every leaf of the resolved configuration as `(dotted key, TOML value,
/// origin)`: the last layer that sets it, or `default` for a value only the
/// code gives (the embedded `configs/default.toml` is a layer of its own).
pub fn explain(layers: &ConfigLayers) -> Result<Vec<(String, String, String)>, TrainError> {
    let cfg = AppConfig::resolve(layers)?;
    let mut origins: BTreeMap<String, String> = BTreeMap::new();
    let mut mark = |text: &str, origin: &str| -> Result<(), TrainError> {
        let t: toml::Table = text.parse().map_err(|e: toml::de::Error| TrainError::Config {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        for key in leaf_keys(&t, "") {
            origins.insert(key, origin.to_string());
        }
        Ok(())
    };
    mark(DEFAULT_TOML, "configs/default.toml (embedded)")?;
    for f in &layers.files {
        let text = std::fs::read_to_string(f).map_err(|e| TrainError::Config {
            origin: f.display().to_string(),
            message: e.to_string(),
        })?;
        mark(&text, &f.display().to_string())?;
    }
    for (origin, text) in layers.set_texts()? {
        mark(&text, &origin)?;
    }
    for (var, key) in env_settings() {
        origins.insert(key, format!("${var}"));
    }
    if layers.scene_dir.is_some() {
        origins.insert("env.scenes.dir".into(), "--scene-dir".into());
    }
    let resolved: toml::Table = cfg.to_toml()?.parse().map_err(|e: toml::de::Error| {
        TrainError::Config { origin: "the resolved configuration".into(), message: e.to_string() }
    })?;
    let mut out = Vec::new();
    for (key, value) in leaves(&resolved, "") {
        // A key set inside a table value (e.g. a whole `[env.scenes.aliases]`) counts for its leaves.
        let origin = ancestors(&key)
            .find_map(|k| origins.get(k))
            .cloned()
            .unwrap_or_else(|| "default".to_string());
        out.push((key, value.to_string(), origin));
    }
    Ok(out)
}

/// `a.b.c`, `a.b`, `a`.
fn ancestors(key: &str) -> impl Iterator<Item = &str> {
    std::iter::successors(Some(key), |k| k.rsplit_once('.').map(|(p, _)| p))
}

fn leaf_keys(t: &toml::Table, prefix: &str) -> Vec<String> {
    leaves(t, prefix).into_iter().map(|(k, _)| k).collect()
}

fn leaves(t: &toml::Table, prefix: &str) -> Vec<(String, toml::Value)> {
    let mut out = Vec::new();
    for (k, v) in t {
        let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        match v {
            toml::Value::Table(sub) => out.extend(leaves(sub, &key)),
            other => out.push((key, other.clone())),
        }
    }
    out
}

/// Why a set of layers does not resolve: it cannot be read into the tree, or a value is out of range.
#[derive(Debug, thiserror::Error)]
pub(crate) enum Unresolved {
    #[error(transparent)]
    Read(#[from] config::ConfigError),
    #[error(transparent)]
    Invalid(#[from] TrainError),
}

/// Whether the defaults, these files and texts (and, with the flag, the environment) resolve.
pub(crate) type Resolves = dyn Fn(&[PathBuf], &[(String, String)], bool) -> bool;

/// The layer to blame for a configuration that does not resolve: the first
/// `--config` file or `--set` after which it fails, else the environment
/// (named by its variable when only one is set).
pub(crate) fn blame(
    files: &[PathBuf],
    texts: &[(String, String)],
    resolves: &Resolves,
) -> Option<String> {
    for k in 1..=files.len() {
        if !resolves(&files[..k], &[], false) {
            return Some(files[k - 1].display().to_string());
        }
    }
    for k in 1..=texts.len() {
        if !resolves(files, &texts[..k], false) {
            return Some(texts[k - 1].0.clone());
        }
    }
    if !resolves(files, texts, false) {
        return None;
    }
    // Only with the environment: its variable, or all of them when several are set.
    let vars: Vec<String> = env_settings().into_iter().map(|(v, _)| format!("${v}")).collect();
    Some(match vars.as_slice() {
        [one] => one.clone(),
        _ => format!("the environment ({})", vars.join(", ")),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_values_are_toml_or_strings() {
        assert_eq!(set_toml("train.ppo.lr=1e-4").unwrap(), "[train.ppo]\nlr = 0.0001\n");
        assert_eq!(set_toml("train.method=ppo").unwrap(), "[train]\nmethod = \"ppo\"\n");
        assert_eq!(set_toml("train.method=\"ppo\"").unwrap(), "[train]\nmethod = \"ppo\"\n");
        assert_eq!(set_toml("episodes.humans=[1, 3]").unwrap(), "[episodes]\nhumans = [1, 3]\n");
        assert_eq!(
            set_toml("env.humans.react_to_robot=true").unwrap(),
            "[env.humans]\nreact_to_robot = true\n"
        );
        for bad in ["train", "lr=1", "train..lr=1", "train.p p=1", "=3"] {
            let e = set_toml(bad).unwrap_err().to_string();
            assert!(e.contains(&format!("--set {bad}")), "{e}");
        }
    }

    #[test]
    fn sets_layer_after_files_and_unknown_keys_name_the_setting() {
        let sets = |s: &[&str]| ConfigLayers {
            sets: s.iter().map(|s| s.to_string()).collect(),
            ..ConfigLayers::default()
        };
        let layers = sets(&["train.ppo.lr=1e-4", "train.ppo.lr=3e-4"]);
        assert_eq!(AppConfig::resolve(&layers).unwrap().train.ppo.lr, 3e-4);
        let bad = sets(&["train.seed=2", "train.ppo.lrr=1"]);
        let e = AppConfig::resolve(&bad).unwrap_err().to_string();
        assert!(
            e.contains("--set train.ppo.lrr=1")
                && !e.contains("--set train.seed=2")
                && e.contains("lrr"),
            "{e}"
        );
        let range = sets(&["train.num_envs=0"]);
        let e = AppConfig::resolve(&range).unwrap_err().to_string();
        assert!(e.contains("--set train.num_envs=0"), "{e}");
    }

    #[test]
    fn explain_names_the_layer_of_each_value() {
        let layers = ConfigLayers {
            sets: vec!["train.ppo.lr=1e-4".into()],
            scene_dir: Some("/data/scenes".into()),
            ..ConfigLayers::default()
        };
        let rows = explain(&layers).unwrap();
        let get = |k: &str| rows.iter().find(|(key, _, _)| key == k).cloned().unwrap();
        assert_eq!(get("train.ppo.lr").2, "--set train.ppo.lr=1e-4");
        assert_eq!(get("train.ppo.lr").1, "0.0001");
        assert_eq!(get("train.ppo.epochs").2, "configs/default.toml (embedded)");
        assert_eq!(
            get("env.scenes.dir"),
            ("env.scenes.dir".into(), "\"/data/scenes\"".into(), "--scene-dir".into())
        );
    }

    /// `--scene-dir` is this machine's: over the layers, over a stored
    /// configuration, and handed to child processes.
    #[test]
    fn the_scene_directory_is_over_every_configuration() {
        let layers =
            ConfigLayers { scene_dir: Some("/data/scenes".into()), ..ConfigLayers::default() };
        let dir = std::path::PathBuf::from("/data/scenes");
        assert_eq!(AppConfig::resolve(&layers).unwrap().env.scenes.dir, dir);
        let mut other = AppConfig::default();
        other.env.scenes.dir = "/elsewhere".into();
        let stored = layers.stored(&other.to_toml().unwrap(), "a run's config.toml").unwrap();
        assert_eq!(stored.env.scenes.dir, dir);
        assert_eq!(layers.args(), ["--scene-dir", "/data/scenes"]);
        let none = ConfigLayers::default().stored(&other.to_toml().unwrap(), "t").unwrap();
        assert_eq!(none.env.scenes.dir, std::path::PathBuf::from("/elsewhere"));
    }

    #[test]
    fn ancestors_go_up_to_the_section() {
        assert_eq!(ancestors("a.b.c").collect::<Vec<_>>(), vec!["a.b.c", "a.b", "a"]);
    }
}
