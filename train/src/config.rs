//! The one configuration tree of a run, validated once: the embedded
//! `configs/default.toml`, then `--config` files in order, then
//! `NAVTHINKER__SECTION__KEY` environment variables, into [`AppConfig`]
//! (`[env]`, `[episodes]`, `[train]`). Unknown keys and out-of-range values
//! are errors that name the field (and the files they came from).

use std::path::PathBuf;

use config::{Config, Environment, File, FileFormat};
use navthinker_env::EnvConfig;
use navthinker_env::episode::GenerateConfig;
use navthinker_learner::config::{
    EncoderConfig, FalconConfig, ModelConfig, PpoConfig, TrajRewardConfig, WorldModelConfig,
};
use navthinker_learner::{LearnerConfig, Method, ObsShape};
use serde::{Deserialize, Serialize};

use crate::TrainError;

/// The embedded default configuration.
pub const DEFAULT_TOML: &str = include_str!("../../configs/default.toml");

/// The resolved configuration tree.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AppConfig {
    pub env: EnvConfig,
    pub episodes: GenerateConfig,
    pub train: TrainConfig,
}

impl AppConfig {
    /// Load the layers: the defaults, then `files` in order, then the environment.
    pub fn load(files: &[PathBuf]) -> Result<AppConfig, TrainError> {
        Self::load_layers(files, &[])
    }

    /// [`AppConfig::load`] with TOML texts layered after the files, each
    /// `(origin, text)` (`--set` settings, an experiment row's overrides, its
    /// seed and budget). An error names the layer that causes it
    /// ([`crate::layers`]).
    pub fn load_layers(
        files: &[PathBuf],
        texts: &[(String, String)],
    ) -> Result<AppConfig, TrainError> {
        for p in files {
            if !p.exists() {
                return Err(TrainError::Config {
                    origin: p.display().to_string(),
                    message: "the config file does not exist".into(),
                });
            }
        }
        Self::build(files, texts, true).map_err(|e| {
            let origin =
                crate::layers::blame(files, texts, &|f, t, env| Self::build(f, t, env).is_ok())
                    .unwrap_or_else(|| {
                        let mut names: Vec<String> =
                            files.iter().map(|p| p.display().to_string()).collect();
                        names.extend(texts.iter().map(|(o, _)| o.clone()));
                        if names.is_empty() {
                            "the embedded defaults".to_string()
                        } else {
                            names.join(" + ")
                        }
                    });
            TrainError::Config { origin, message: e.to_string() }
        })
    }

    /// Load a resolved configuration text (a run's `config.toml`) over the defaults.
    pub fn from_toml(text: &str, origin: &str) -> Result<AppConfig, TrainError> {
        Self::load_layers(&[], &[(origin.to_string(), text.to_string())])
    }

    /// The defaults, `files`, `texts` and (with `env`) the environment, deserialized and validated.
    fn build(
        files: &[PathBuf],
        texts: &[(String, String)],
        env: bool,
    ) -> Result<AppConfig, crate::layers::Unresolved> {
        let mut b = Config::builder().add_source(File::from_str(DEFAULT_TOML, FileFormat::Toml));
        for p in files {
            b = b.add_source(File::from(p.as_path()).format(FileFormat::Toml));
        }
        for (_, t) in texts {
            b = b.add_source(File::from_str(t, FileFormat::Toml));
        }
        if env {
            b = b.add_source(
                Environment::with_prefix("NAVTHINKER")
                    .prefix_separator("__")
                    .separator("__")
                    .try_parsing(true)
                    .list_separator(",")
                    .with_list_parse_key("env.humans.speed_scale")
                    .with_list_parse_key("episodes.humans"),
            );
        }
        let mut cfg: AppConfig = b.build()?.try_deserialize()?;
        // Configurations (and checkpoints) written before the preemption rule moved to [train.cluster].
        let ppo = &mut cfg.train.ppo;
        if let Some(v) = ppo.sync_frac.take() {
            cfg.train.cluster.sync_frac = v;
        }
        if let Some(v) = ppo.min_fraction.take() {
            cfg.train.cluster.min_fraction = v;
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// Every range check of the tree; each error names its field.
    pub fn validate(&self) -> Result<(), TrainError> {
        self.env.validate()?;
        self.episodes.validate()?;
        self.train.validate()
    }

    /// The resolved configuration as TOML (what a run saves as `config.toml`).
    pub fn to_toml(&self) -> Result<String, TrainError> {
        toml::to_string(self).map_err(|e| TrainError::Config {
            origin: "the resolved configuration".into(),
            message: e.to_string(),
        })
    }

    /// The observation sizes the networks are built for.
    pub fn obs_shape(&self) -> ObsShape {
        ObsShape {
            side: self.env.depth.resolution,
            humans: self.env.humans.max_count,
            horizon: self.env.humans.future_steps,
        }
    }
}

/// The whole `[train]` section: the method and its algorithm sections (the
/// learner's), and the plumbing around them (episodes, checkpoints, logs,
/// evaluation, the cluster).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub method: Method,
    /// Seed of everything random in a run (environments, sampling, initial weights).
    pub seed: u64,
    /// Compute backend: `flex`, `tch`, `tch-cuda:N`, `cuda:N`.
    pub backend: String,
    /// Environments in the rollout VecEnv.
    pub num_envs: usize,
    /// PPO updates of a run (`navthinker train --updates` overrides it).
    pub updates: u64,
    /// Run name under `runs/` when `--run-dir` is not given.
    pub run_name: String,
    /// A non-finite gradient on any rank skips that optimizer step on every
    /// rank; after this many updates in a row with a skipped step the run
    /// stops (it is diverging), naming its last checkpoint.
    pub max_nonfinite_updates: u32,
    pub episodes: EpisodesConfig,
    pub ppo: PpoConfig,
    pub model: ModelConfig,
    pub encoder: EncoderConfig,
    pub world_model: WorldModelConfig,
    pub traj_reward: TrajRewardConfig,
    pub falcon: FalconConfig,
    pub checkpoint: CheckpointConfig,
    pub log: LogConfig,
    pub eval: EvalConfig,
    pub cluster: ClusterConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            method: Method::Navthinker,
            seed: 1,
            backend: "flex".into(),
            num_envs: 8,
            updates: 1000,
            run_name: "navthinker".into(),
            max_nonfinite_updates: 3,
            episodes: EpisodesConfig::default(),
            ppo: PpoConfig::default(),
            model: ModelConfig::default(),
            encoder: EncoderConfig::default(),
            world_model: WorldModelConfig::default(),
            traj_reward: TrajRewardConfig::default(),
            falcon: FalconConfig::default(),
            checkpoint: CheckpointConfig::default(),
            cluster: ClusterConfig::default(),
            log: LogConfig::default(),
            eval: EvalConfig::default(),
        }
    }
}

/// Where training and validation episodes come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EpisodesConfig {
    /// Training episodes: `default:NAME` or an episode file.
    pub train: String,
    /// Held-out episodes for the periodic evaluation: `default:NAME` or a file.
    pub val: String,
    /// For `default:` sets: keep the set's seed and scenes but draw start–goal
    /// pairs with geodesic distance at most this (metres); 0 keeps `[episodes]`.
    pub max_geodesic: f32,
    /// For `default:` sets: how many episodes to draw (0 = the set's count).
    pub train_count: usize,
    /// For `default:` sets: validation episodes to draw (0 = the set's count).
    pub val_count: usize,
}

impl Default for EpisodesConfig {
    fn default() -> Self {
        EpisodesConfig {
            train: "default:hm3d-like/train".into(),
            val: "default:hm3d-like/val".into(),
            max_geodesic: 0.0,
            train_count: 0,
            val_count: 0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CheckpointConfig {
    /// Write a checkpoint every this many updates (and at the end).
    pub every: u64,
    /// Keep the newest this many checkpoints.
    pub keep: usize,
}

impl Default for CheckpointConfig {
    fn default() -> Self {
        CheckpointConfig { every: 25, keep: 3 }
    }
}

/// The coordinator and its workers (`navthinker train` runs them on loopback).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClusterConfig {
    /// Workers `navthinker train` launches (`--workers` overrides; each gets
    /// the machine's cores divided among them as its threads).
    pub workers: usize,
    /// A worker without a heartbeat for this long is dead (a new generation starts without it).
    pub heartbeat_timeout_s: f32,
    /// How often workers send a heartbeat.
    pub heartbeat_interval_ms: u32,
    /// Limit on every receive of the ring all-reduce (the longest a peer may lag).
    pub ring_timeout_s: f32,
    /// Limit on forming the ring of a generation.
    pub connect_timeout_s: f32,
    /// How long a worker keeps trying to reach a lost coordinator (and a
    /// coordinator waits for workers when none is left).
    pub reconnect_s: f32,
    /// DD-PPO preemption: a worker stops collecting once `⌈sync_frac · world⌉`
    /// workers have finished their rollout…
    pub sync_frac: f32,
    /// …and it has at least `min_fraction · num_steps` steps (habitat's 0.6 and 0.25).
    pub min_fraction: f32,
    /// Every ring frame carries a MAC keyed by the job's token, so nobody
    /// without it can alter or inject gradients. Off by default: on 2-core
    /// loopback it halves the all-reduce's bandwidth (`BENCHMARKS.md`). The
    /// ring's handshake is authenticated either way.
    pub ring_macs: bool,
}

impl Default for ClusterConfig {
    fn default() -> Self {
        ClusterConfig {
            workers: 2,
            heartbeat_timeout_s: 10.0,
            heartbeat_interval_ms: 1000,
            ring_timeout_s: 300.0,
            connect_timeout_s: 20.0,
            reconnect_s: 120.0,
            sync_frac: 0.6,
            min_fraction: 0.25,
            ring_macs: false,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// Write depth / predicted-depth images every this many updates (0 = never).
    pub image_every: u64,
    /// Show a progress bar.
    pub progress: bool,
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig { image_every: 25, progress: true }
    }
}

/// The periodic evaluation on held-out episodes during training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Evaluate every this many updates (0 = only at the end).
    pub every: u64,
    /// Episodes of the validation set per evaluation (0 = all).
    pub episodes: usize,
    /// Greedy (arg-max) actions; else sampled.
    pub greedy: bool,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig { every: 50, episodes: 100, greedy: false }
    }
}

impl TrainConfig {
    /// What the learner needs of this section.
    pub fn learner(&self) -> LearnerConfig {
        LearnerConfig {
            method: self.method,
            seed: self.seed,
            backend: self.backend.clone(),
            updates: self.updates,
            ppo: self.ppo.clone(),
            model: self.model.clone(),
            encoder: self.encoder.clone(),
            world_model: self.world_model.clone(),
            traj_reward: self.traj_reward.clone(),
            falcon: self.falcon.clone(),
        }
    }

    /// Range checks; each error names the field.
    pub fn validate(&self) -> Result<(), TrainError> {
        let check =
            |ok: bool, f: &str, m: &str| if ok { Ok(()) } else { Err(TrainError::field(f, m)) };
        check(
            self.num_envs >= 1 && self.num_envs <= 1024,
            "train.num_envs",
            "must be in 1..=1024",
        )?;
        self.learner().validate(self.num_envs)?;
        check(self.checkpoint.every >= 1, "train.checkpoint.every", "must be >= 1")?;
        check(
            (1..=1000).contains(&self.max_nonfinite_updates),
            "train.max_nonfinite_updates",
            "must be in 1..=1000",
        )?;
        check(self.checkpoint.keep >= 1, "train.checkpoint.keep", "must be >= 1")?;
        let c = &self.cluster;
        check(c.workers >= 1, "train.cluster.workers", "must be >= 1")?;
        check(
            c.heartbeat_timeout_s > 0.0 && c.heartbeat_timeout_s <= 3600.0,
            "train.cluster.heartbeat_timeout_s",
            "must be in (0, 3600] s",
        )?;
        check(
            c.heartbeat_interval_ms >= 10,
            "train.cluster.heartbeat_interval_ms",
            "must be >= 10",
        )?;
        check(
            f64::from(c.heartbeat_interval_ms) / 1000.0 < f64::from(c.heartbeat_timeout_s),
            "train.cluster.heartbeat_interval_ms",
            "must be shorter than heartbeat_timeout_s",
        )?;
        for (f, v) in [
            ("ring_timeout_s", c.ring_timeout_s),
            ("connect_timeout_s", c.connect_timeout_s),
            ("reconnect_s", c.reconnect_s),
        ] {
            check(
                v > 0.0 && v <= 86_400.0,
                &format!("train.cluster.{f}"),
                "must be in (0, 86400] s",
            )?;
        }
        check(
            c.sync_frac > 0.0 && c.sync_frac <= 1.0,
            "train.cluster.sync_frac",
            "must be in (0, 1]",
        )?;
        check(
            c.min_fraction > 0.0 && c.min_fraction <= 1.0,
            "train.cluster.min_fraction",
            "must be in (0, 1]",
        )?;
        check(
            !self.run_name.is_empty()
                && !self.run_name.contains(['/', '\\'])
                && self.run_name != "."
                && self.run_name != "..",
            "train.run_name",
            "must be one path component (not empty, `.` or `..`, no slashes)",
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests unwrap: a failure is the test failing
    use super::*;

    #[test]
    fn embedded_defaults_equal_the_code_defaults() {
        // Guards against the TOML and the Rust defaults drifting apart.
        let cfg = AppConfig::load(&[]).unwrap();
        assert_eq!(cfg, AppConfig::default());
    }

    /// The defaults are the Rust structs' (`impl Default`); the embedded
    /// `configs/default.toml` is their one document: every value the code
    /// defaults is written there (and, above, equal to the code's), so no
    /// default is known only to the code.
    #[test]
    fn every_default_is_written_in_default_toml() {
        fn leaves(t: &toml::Table, at: &str, out: &mut Vec<String>) {
            for (k, v) in t {
                let key = if at.is_empty() { k.clone() } else { format!("{at}.{k}") };
                match v {
                    toml::Value::Table(sub) => leaves(sub, &key, out),
                    _ => out.push(key),
                }
            }
        }
        let (mut code, mut file) = (Vec::new(), Vec::new());
        leaves(&AppConfig::default().to_toml().unwrap().parse().unwrap(), "", &mut code);
        leaves(&DEFAULT_TOML.parse().unwrap(), "", &mut file);
        let missing: Vec<&String> = code.iter().filter(|k| !file.contains(k)).collect();
        assert!(missing.is_empty(), "defaults configs/default.toml does not state: {missing:?}");
    }

    #[test]
    fn default_scene_settings_stay_out_of_the_written_config() {
        // Runs are named by the hash of their written configuration: the
        // [env.scenes] section must not change the hash of a run that uses no scene files.
        let mut cfg = AppConfig::load(&[]).unwrap();
        assert!(!cfg.to_toml().unwrap().contains("env.scenes"));
        cfg.env.scenes.dir = "data/scene_datasets".into();
        let text = cfg.to_toml().unwrap();
        assert!(text.contains("[env.scenes]") && text.contains("data/scene_datasets"), "{text}");
        assert_eq!(
            AppConfig::from_toml(&text, "t").unwrap().env.scenes.dir,
            std::path::PathBuf::from("data/scene_datasets")
        );
    }

    #[test]
    fn unknown_keys_and_bad_values_are_errors() {
        let dir = std::env::temp_dir().join(format!("navthinker-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("bad.toml");
        std::fs::write(&p, "[env.robot]\nradius_m = 0.3\n").unwrap();
        let e = AppConfig::load(std::slice::from_ref(&p)).unwrap_err().to_string();
        assert!(e.contains("radius_m"), "{e}");
        std::fs::write(&p, "[env.depth]\nresolution = 1000\n").unwrap();
        let e = AppConfig::load(std::slice::from_ref(&p)).unwrap_err().to_string();
        assert!(e.contains("env.depth.resolution") && e.contains("bad.toml"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
        let small = AppConfig::load(&[std::path::PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../configs/test-2core.toml"
        ))])
        .unwrap();
        assert_eq!(small.env.depth.resolution, 64);
    }

    #[test]
    fn resolved_toml_reads_back_identically() {
        let mut cfg = AppConfig::load(&[]).unwrap();
        cfg.train.method = Method::Falcon;
        cfg.train.ppo.num_steps = 17;
        let text = cfg.to_toml().unwrap();
        assert_eq!(AppConfig::from_toml(&text, "test").unwrap(), cfg);
    }

    #[test]
    fn the_preemption_rule_of_older_configs_moves_to_the_cluster_section() {
        let cfg = AppConfig::from_toml(
            "[train.ppo]\nsync_frac = 0.8\nmin_fraction = 0.5\n",
            "an older config.toml",
        )
        .unwrap();
        assert_eq!((cfg.train.cluster.sync_frac, cfg.train.cluster.min_fraction), (0.8, 0.5));
        assert_eq!((cfg.train.ppo.sync_frac, cfg.train.ppo.min_fraction), (None, None));
        let text = cfg.to_toml().unwrap();
        let t: toml::Table = text.parse().unwrap();
        assert!(
            t["train"]["ppo"].get("sync_frac").is_none()
                && t["train"]["cluster"]["sync_frac"].as_float() == Some(0.8),
            "written under [train.cluster] only:\n{text}"
        );
        assert_eq!(AppConfig::from_toml(&text, "test").unwrap(), cfg);
    }

    #[test]
    fn numbers_that_would_fail_later_are_refused_by_field() {
        for (toml, field) in [
            ("[train.cluster]\nheartbeat_timeout_s = inf\n", "train.cluster.heartbeat_timeout_s"),
            ("[train.cluster]\nreconnect_s = 1e30\n", "train.cluster.reconnect_s"),
            ("[train.ppo]\nlr = inf\n", "train.ppo.lr"),
            ("[train.ppo]\nmax_grad_norm = inf\n", "train.ppo.max_grad_norm"),
            ("[train.world_model]\nlr = nan\n", "train.world_model.lr"),
            ("[train.world_model]\ndepth_weight = inf\n", "train.world_model.depth_weight"),
            ("[env]\nstep_seconds = inf\n", "env.step_seconds"),
            ("[env.depth]\nmax_depth = inf\n", "env.depth.max_depth"),
            ("[train]\nnum_envs = 100000000\n", "train.num_envs"),
            ("[train]\nrun_name = \"..\"\n", "train.run_name"),
        ] {
            let e = AppConfig::from_toml(toml, "bad.toml").expect_err(toml).to_string();
            assert!(e.contains(field) && e.contains("bad.toml"), "{toml}: {e}");
        }
    }

    #[test]
    fn method_files_layer_on_the_base() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        for m in Method::ALL {
            let files = [
                root.join("configs/test-2core.toml"),
                root.join(format!("configs/methods/{}.toml", m.name())),
            ];
            let cfg = AppConfig::load(&files).unwrap();
            assert_eq!(cfg.train.method, m);
            assert_eq!(cfg.env.depth.resolution, 64, "the base is kept");
        }
    }
}
