//! Where a training job's configuration and directory come from.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use navthinker_train::{AppConfig, ConfigLayers};

/// The configuration and run directory of a training job: `--resume DIR`
/// takes the run's own `config.toml`; otherwise the `--config` / `--set` layers, and
/// `--run-dir` or `runs/<train.run_name>`. The flag says whether it resumes.
pub fn resolve_run(
    layers: &ConfigLayers,
    run_dir: Option<&Path>,
    resume: Option<&Path>,
) -> Result<(AppConfig, PathBuf, bool)> {
    match resume {
        Some(dir) => {
            if !layers.files.is_empty() || !layers.sets.is_empty() {
                bail!("--resume takes the run's own config.toml; do not pass --config or --set");
            }
            let p = dir.join("config.toml");
            let text =
                std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
            Ok((layers.stored(&text, &p.display().to_string())?, dir.to_path_buf(), true))
        }
        None => {
            let cfg = AppConfig::resolve(layers)?;
            let dir = run_dir
                .map(Path::to_path_buf)
                .unwrap_or_else(|| Path::new("runs").join(&cfg.train.run_name));
            Ok((cfg, dir, false))
        }
    }
}
