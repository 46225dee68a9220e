//! The one loader of episode sets: `default:NAME` sets regenerated from
//! their seeds (optionally shorter episodes, fewer of them) or episode files.

use std::collections::BTreeSet;
use std::path::Path;

use navthinker_env::episode::{DefaultSet, GenerateConfig};
use navthinker_env::scene::SceneId;
use navthinker_env::{AssetCache, Dataset};

use crate::{AppConfig, TrainError};

/// `default:NAME` (with start–goal pairs at most `max_geodesic` metres
/// apart when > 0, and `count` episodes when > 0) or an episode file (its
/// first `count` episodes when > 0).
pub fn load_dataset(
    assets: &AssetCache,
    gcfg: &GenerateConfig,
    spec: &str,
    max_geodesic: f32,
    count: usize,
) -> Result<Dataset, TrainError> {
    load_dataset_where(assets, gcfg, spec, max_geodesic, count, &|_| true)
}

/// The episodes of [`load_dataset`] on the scenes `keep` accepts (a
/// worker's shard), in the set's order. A `default:` set draws only those;
/// a file is read (and admitted) whole, then filtered.
pub fn load_dataset_where(
    assets: &AssetCache,
    gcfg: &GenerateConfig,
    spec: &str,
    max_geodesic: f32,
    count: usize,
    keep: &dyn Fn(&SceneId) -> bool,
) -> Result<Dataset, TrainError> {
    if let Some(name) = spec.strip_prefix("default:") {
        let (set, g) = default_set(name, gcfg, max_geodesic, count)?;
        Ok(set.generate_where(assets, &g, keep)?)
    } else {
        let mut d = load_file(assets, gcfg, spec, count)?;
        d.episodes.retain(|e| keep(&e.scene));
        Ok(d)
    }
}

/// A default set cut to `count` episodes (> 0) and the generation settings
/// for its `max_geodesic` (> 0).
fn default_set(
    name: &str,
    gcfg: &GenerateConfig,
    max_geodesic: f32,
    count: usize,
) -> Result<(DefaultSet, GenerateConfig), TrainError> {
    let mut set = DefaultSet::find(name)?;
    if count > 0 {
        set.count = count;
    }
    let mut g = gcfg.clone();
    if max_geodesic > 0.0 {
        g.max_geodesic = max_geodesic;
        g.min_geodesic = g.min_geodesic.min(max_geodesic * 0.5);
    }
    Ok((set, g))
}

/// An episode file: the episodes that can run here (the rest skipped, with
/// reasons), its first `count` when > 0.
fn load_file(
    assets: &AssetCache,
    gcfg: &GenerateConfig,
    spec: &str,
    count: usize,
) -> Result<Dataset, TrainError> {
    let d = Dataset::read_limited(Path::new(spec), gcfg.max_file_mib << 20)?;
    // Episodes on scene files run where their scene's floor allows; the rest are skipped, with reasons.
    let mut d = assets.admit(d)?;
    if d.episodes.is_empty() && !d.skipped.is_empty() {
        let why: Vec<String> = d
            .skipped
            .iter()
            .take(3)
            .map(|s| format!("episode {} ({})", s.episode_id, s.reason))
            .collect();
        return Err(navthinker_env::EnvError::Episode {
            path: spec.into(),
            field: "(file)".into(),
            message: format!(
                "none of its {} episodes can run here: {}{}",
                d.skipped.len(),
                why.join("; "),
                if d.skipped.len() > 3 { "; ..." } else { "" }
            ),
        }
        .into());
    }
    if !d.skipped.is_empty() {
        let names: Vec<String> = d
            .skipped
            .iter()
            .take(3)
            .map(|s| format!("episode {} ({})", s.episode_id, s.reason))
            .collect();
        tracing::warn!(
            "{spec}: {} episode(s) skipped: {}{}",
            d.skipped.len(),
            names.join("; "),
            if d.skipped.len() > 3 { "; ... (eval --json lists them all)" } else { "" }
        );
    }
    if count > 0 {
        d.episodes.truncate(count);
    }
    Ok(d)
}

/// The training and validation episodes of a run (`[train.episodes]`; the
/// validation set cut to `train.eval.episodes`).
pub fn load_splits(cfg: &AppConfig, assets: &AssetCache) -> Result<(Dataset, Dataset), TrainError> {
    let train = load_train_where(cfg, assets, &|_| true)?;
    if train.episodes.is_empty() {
        return Err(TrainError::field("train.episodes.train", "no training episodes"));
    }
    Ok((train, load_val(cfg, assets)?))
}

/// The training episodes on the scenes `keep` accepts.
pub fn load_train_where(
    cfg: &AppConfig,
    assets: &AssetCache,
    keep: &dyn Fn(&SceneId) -> bool,
) -> Result<Dataset, TrainError> {
    let e = &cfg.train.episodes;
    load_dataset_where(assets, &cfg.episodes, &e.train, e.max_geodesic, e.train_count, keep)
}

/// The validation episodes of a run, cut to `train.eval.episodes`.
pub fn load_val(cfg: &AppConfig, assets: &AssetCache) -> Result<Dataset, TrainError> {
    let e = &cfg.train.episodes;
    let mut val = load_dataset(assets, &cfg.episodes, &e.val, e.max_geodesic, e.val_count)?;
    if cfg.train.eval.episodes > 0 {
        val.episodes.truncate(cfg.train.eval.episodes);
    }
    Ok(val)
}

/// What the coordinator deals: the training episodes per scene and the
/// size of the validation set. For `default:` sets these are counted
/// without drawing an episode; files are read.
pub fn episode_counts(
    cfg: &AppConfig,
    assets: &AssetCache,
) -> Result<(Vec<(String, usize)>, usize), TrainError> {
    let e = &cfg.train.episodes;
    let per_scene: Vec<(String, usize)> = match e.train.strip_prefix("default:") {
        Some(name) => {
            let (set, _) = default_set(name, &cfg.episodes, e.max_geodesic, e.train_count)?;
            set.scene_counts().into_iter().map(|(id, n)| (id.to_string(), n)).collect()
        }
        None => {
            let train = load_train_where(cfg, assets, &|_| true)?;
            let mut scenes: std::collections::BTreeMap<String, usize> = Default::default();
            for ep in &train.episodes {
                *scenes.entry(ep.scene.to_string()).or_default() += 1;
            }
            scenes.into_iter().collect()
        }
    };
    if per_scene.is_empty() {
        return Err(TrainError::field("train.episodes.train", "no training episodes"));
    }
    let val = match e.val.strip_prefix("default:") {
        Some(name) => default_set(name, &cfg.episodes, e.max_geodesic, e.val_count)?.0.count,
        None => {
            load_dataset(assets, &cfg.episodes, &e.val, e.max_geodesic, e.val_count)?.episodes.len()
        }
    };
    let eval = cfg.train.eval.episodes;
    Ok((per_scene, if eval > 0 { val.min(eval) } else { val }))
}

/// The scenes of a shard (`family/split/index`, or a file scene's name) as a filter.
pub fn scene_filter(scenes: &[String]) -> impl Fn(&SceneId) -> bool {
    let set: BTreeSet<String> = scenes.iter().cloned().collect();
    move |id| set.contains(&id.to_string())
}
