//! Layered configuration: the embedded `configs/default.toml`, then the
//! `--config` file, then `NAVTHINKER__SECTION__KEY` environment variables;
//! validated before use and printable as the resolved TOML.

use anyhow::{Context, Result};
use config::{Config, Environment, File, FileFormat};
use navthinker_env::EnvConfig;
use navthinker_env::episode::GenerateConfig;
use serde::{Deserialize, Serialize};

/// The embedded default configuration.
pub const DEFAULT_TOML: &str = include_str!("../configs/default.toml");

/// The resolved configuration tree.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AppConfig {
    pub env: EnvConfig,
    pub episodes: GenerateConfig,
}

impl AppConfig {
    /// Loads the layers; `file` is an optional TOML file on top of the defaults.
    pub fn load(file: Option<&std::path::Path>) -> Result<AppConfig> {
        let mut b = Config::builder().add_source(File::from_str(DEFAULT_TOML, FileFormat::Toml));
        if let Some(p) = file {
            if !p.exists() {
                anyhow::bail!("config file {} does not exist", p.display());
            }
            b = b.add_source(File::from(p).format(FileFormat::Toml));
        }
        b = b.add_source(
            Environment::with_prefix("NAVTHINKER")
                .prefix_separator("__")
                .separator("__")
                .try_parsing(true)
                .list_separator(",")
                .with_list_parse_key("env.humans.speed_scale")
                .with_list_parse_key("episodes.humans"),
        );
        let where_ = file.map(|p| p.display().to_string()).unwrap_or_else(|| "the embedded defaults".into());
        let cfg: AppConfig = b
            .build()
            .with_context(|| format!("reading configuration ({where_})"))?
            .try_deserialize()
            .with_context(|| format!("invalid configuration ({where_})"))?;
        cfg.env.validate().with_context(|| format!("invalid configuration ({where_})"))?;
        cfg.episodes.validate().with_context(|| format!("invalid configuration ({where_})"))?;
        Ok(cfg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_defaults_equal_the_code_defaults() {
        // Guards against the TOML and the Rust defaults drifting apart.
        let cfg = AppConfig::load(None).unwrap();
        assert_eq!(cfg, AppConfig::default());
    }

    #[test]
    fn unknown_keys_and_bad_values_are_errors() {
        let dir = std::env::temp_dir().join(format!("navthinker-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("bad.toml");
        std::fs::write(&p, "[env.robot]\nradius_m = 0.3\n").unwrap();
        let e = format!("{:#}", AppConfig::load(Some(&p)).unwrap_err());
        assert!(e.contains("radius_m"), "{e}");
        std::fs::write(&p, "[env.depth]\nresolution = 1000\n").unwrap();
        let e = format!("{:#}", AppConfig::load(Some(&p)).unwrap_err());
        assert!(e.contains("env.depth.resolution") && e.contains("bad.toml"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
        let small = AppConfig::load(Some(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/test-2core.toml")))).unwrap();
        assert_eq!(small.env.depth.resolution, 64);
    }
}
