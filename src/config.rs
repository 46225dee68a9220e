//! Layered configuration: the embedded `configs/default.toml`, then the
//! `--config` file, then `NAVTHINKER__SECTION__KEY` environment variables;
//! validated before use and printable as the resolved TOML.

use anyhow::{Context, Result};
use config::{Config, Environment, File, FileFormat};
use navthinker_env::EnvConfig;
use navthinker_env::episode::GenerateConfig;
use navthinker_learner::TrainConfig;
use serde::{Deserialize, Serialize};

/// The embedded default configuration.
pub const DEFAULT_TOML: &str = include_str!("../configs/default.toml");

/// The resolved configuration tree.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AppConfig {
    pub env: EnvConfig,
    pub episodes: GenerateConfig,
    pub train: TrainConfig,
}

impl AppConfig {
    /// Loads the layers; `files` are TOML files applied in order on top of the defaults.
    pub fn load(files: &[std::path::PathBuf]) -> Result<AppConfig> {
        let mut b = Config::builder().add_source(File::from_str(DEFAULT_TOML, FileFormat::Toml));
        for p in files {
            if !p.exists() {
                anyhow::bail!("config file {} does not exist", p.display());
            }
            b = b.add_source(File::from(p.as_path()).format(FileFormat::Toml));
        }
        let where_ = if files.is_empty() {
            "the embedded defaults".to_string()
        } else {
            files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" + ")
        };
        Self::finish(b, &where_)
    }

    /// Loads a resolved configuration text (a run's `config.toml`) over the defaults.
    pub fn from_toml(text: &str, origin: &str) -> Result<AppConfig> {
        let b = Config::builder().add_source(File::from_str(DEFAULT_TOML, FileFormat::Toml)).add_source(File::from_str(text, FileFormat::Toml));
        Self::finish(b, origin)
    }

    fn finish(b: config::ConfigBuilder<config::builder::DefaultState>, where_: &str) -> Result<AppConfig> {
        let b = b.add_source(
            Environment::with_prefix("NAVTHINKER")
                .prefix_separator("__")
                .separator("__")
                .try_parsing(true)
                .list_separator(",")
                .with_list_parse_key("env.humans.speed_scale")
                .with_list_parse_key("episodes.humans"),
        );
        let cfg: AppConfig = b
            .build()
            .with_context(|| format!("reading configuration ({where_})"))?
            .try_deserialize()
            .with_context(|| format!("invalid configuration ({where_})"))?;
        cfg.env.validate().with_context(|| format!("invalid configuration ({where_})"))?;
        cfg.episodes.validate().with_context(|| format!("invalid configuration ({where_})"))?;
        cfg.train.validate().with_context(|| format!("invalid configuration ({where_})"))?;
        Ok(cfg)
    }

    /// The resolved configuration as TOML.
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string(self).context("serializing the configuration")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_defaults_equal_the_code_defaults() {
        // Guards against the TOML and the Rust defaults drifting apart.
        let cfg = AppConfig::load(&[]).unwrap();
        assert_eq!(cfg, AppConfig::default());
    }

    #[test]
    fn unknown_keys_and_bad_values_are_errors() {
        let dir = std::env::temp_dir().join(format!("navthinker-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("bad.toml");
        std::fs::write(&p, "[env.robot]\nradius_m = 0.3\n").unwrap();
        let e = format!("{:#}", AppConfig::load(std::slice::from_ref(&p)).unwrap_err());
        assert!(e.contains("radius_m"), "{e}");
        std::fs::write(&p, "[env.depth]\nresolution = 1000\n").unwrap();
        let e = format!("{:#}", AppConfig::load(std::slice::from_ref(&p)).unwrap_err());
        assert!(e.contains("env.depth.resolution") && e.contains("bad.toml"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
        let small = AppConfig::load(&[std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/test-2core.toml"))]).unwrap();
        assert_eq!(small.env.depth.resolution, 64);
    }

    #[test]
    fn resolved_toml_reads_back_identically() {
        let mut cfg = AppConfig::load(&[]).unwrap();
        cfg.train.method = navthinker_learner::Method::Falcon;
        cfg.train.ppo.num_steps = 17;
        let text = cfg.to_toml().unwrap();
        assert_eq!(AppConfig::from_toml(&text, "test").unwrap(), cfg);
    }

    #[test]
    fn method_files_layer_on_the_base() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        for m in navthinker_learner::Method::ALL {
            let files = [root.join("configs/test-2core.toml"), root.join(format!("configs/methods/{}.toml", m.name()))];
            let cfg = AppConfig::load(&files).unwrap();
            assert_eq!(cfg.train.method, m);
            assert_eq!(cfg.env.depth.resolution, 64, "the base is kept");
        }
    }
}
