//! Checkpoints of a [`Learner`]: the snapshot and the bit-exact restore, the
//! rank's sampling-stream offset they carry, and a checkpoint's networks
//! loaded on their own (to act, or to train the world model further).

use std::collections::BTreeMap;
use std::path::Path;

use burn::module::Module;
use burn::optim::{AdamConfig, OptimizerRecord};
use burn::store::ModuleRecord;
use burn::tensor::Bytes;
use navthinker_model::WorldModel;
use navthinker_runfiles::{Checkpoint, ResumeRecord, config_hash};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{Learner, ObsShape};
use crate::LearnerError;
use crate::acting::ActingNets;
use crate::actor_critic::ActorCritic;
use crate::config::{LearnerConfig, Method};

fn bytes_of(r: Result<Bytes, impl std::fmt::Display>, what: &str) -> Result<Vec<u8>, LearnerError> {
    r.map(|b| b.to_vec())
        .map_err(|e| LearnerError::config(what, format!("serializing the record: {e}")))
}

/// The checkpoint's record `name`, or an error naming the file.
fn record_bytes(ck: &Checkpoint, name: &str, path: &Path) -> Result<Bytes, LearnerError> {
    let b = ck
        .records
        .get(name)
        .ok_or_else(|| LearnerError::file(path, format!("checkpoint has no `{name}`")))?;
    Ok(Bytes::from_bytes_vec(b.clone()))
}

fn module_record(ck: &Checkpoint, name: &str, path: &Path) -> Result<ModuleRecord, LearnerError> {
    ModuleRecord::from_bytes(record_bytes(ck, name, path)?)
        .map_err(|e| LearnerError::file(path, format!("`{name}`: {e}")))
}

fn optim_record(ck: &Checkpoint, name: &str, path: &Path) -> Result<OptimizerRecord, LearnerError> {
    OptimizerRecord::from_bytes(record_bytes(ck, name, path)?)
        .map_err(|e| LearnerError::file(path, format!("`{name}`: {e}")))
}

/// The sampling RNG of a `resume` record: serde JSON under `rng`, or the
/// hex seed, stream and word position of checkpoints written before it.
fn rng_of(ck: &Checkpoint, rec: &ResumeRecord, path: &Path) -> Result<ChaCha8Rng, LearnerError> {
    if !rec.rng.is_empty() {
        return serde_json::from_str(&rec.rng)
            .map_err(|e| LearnerError::file(path, format!("`resume` record: bad `rng`: {e}")));
    }
    let get = |k: &str| {
        ck.resume.get(k).ok_or_else(|| {
            LearnerError::file(path, format!("`resume` record: missing `rng` (or `{k}`)"))
        })
    };
    let seed = get("rng_seed")?;
    let mut s = [0u8; 32];
    for (i, b) in s.iter_mut().enumerate() {
        *b = seed
            .get(i * 2..i * 2 + 2)
            .and_then(|h| u8::from_str_radix(h, 16).ok())
            .ok_or_else(|| LearnerError::file(path, "`resume` record: bad `rng_seed`"))?;
    }
    let bad = |k: &str| LearnerError::file(path, format!("`resume` record: bad `{k}`"));
    let mut rng = ChaCha8Rng::from_seed(s);
    rng.set_stream(get("rng_stream")?.parse::<u64>().map_err(|_| bad("rng_stream"))?);
    rng.set_word_pos(get("rng_word_pos")?.parse::<u128>().map_err(|_| bad("rng_word_pos"))?);
    Ok(rng)
}

/// The networks of a checkpoint, ready to act (for `navthinker eval --agent checkpoint:PATH`).
pub fn load_acting(
    ck: &Checkpoint,
    path: &Path,
    cfg: &LearnerConfig,
    shape: ObsShape,
) -> Result<(ActingNets, Method), LearnerError> {
    let method: Method =
        ck.resume.get("method").map(|m| m.parse()).transpose()?.unwrap_or(cfg.method);
    let net = cfg.networks(shape)?;
    let device = cfg
        .backend()?
        .device()
        .map_err(|e| LearnerError::config("train.backend", e.to_string()))?;
    let ac = ActorCritic::init(method, &net, &device).try_load_record(module_record(
        ck,
        "policy.bpk",
        path,
    )?);
    let ac = ac.map_err(|e| {
        LearnerError::file(path, format!("`policy.bpk` does not fit the configured networks: {e}"))
    })?;
    let (encoder, world) = if method.uses_world_model() {
        let enc =
            net.encoder.init(&device).try_load_record(module_record(ck, "encoder.bpk", path)?);
        let wm = net.init_world_model(&device).try_load_record(module_record(
            ck,
            "world-model.bpk",
            path,
        )?);
        let fit = |e| {
            LearnerError::file(
                path,
                format!("world-model records do not fit the configured networks: {e}"),
            )
        };
        (Some(enc.map_err(fit)?), Some(wm.map_err(fit)?))
    } else {
        (None, None)
    };
    let transition = cfg.world_model.transition;
    Ok((
        ActingNets {
            ac,
            encoder,
            world,
            history: net.transition.history,
            frame: net.transition.patches * net.transition.d_model,
            transition,
            device,
        },
        method,
    ))
}

/// A checkpoint's world model on the training (autodiff) device, to train
/// it further (`navthinker wm-fit`); `None` for a method without one.
pub fn load_world_model(
    ck: &Checkpoint,
    path: &Path,
    cfg: &LearnerConfig,
    shape: ObsShape,
) -> Result<Option<WorldModel>, LearnerError> {
    if !ck.records.contains_key("world-model.bpk") {
        return Ok(None);
    }
    let net = cfg.networks(shape)?;
    let device = cfg
        .backend()?
        .train_device()
        .map_err(|e| LearnerError::config("train.backend", e.to_string()))?;
    let wm =
        net.init_world_model(&device).try_load_record(module_record(ck, "world-model.bpk", path)?);
    Ok(Some(wm.map_err(|e| {
        LearnerError::file(
            path,
            format!("`world-model.bpk` does not fit the configured networks: {e}"),
        )
    })?))
}

impl Learner {
    /// Move the sampling stream to rank `offset`'s (a rank whose state
    /// the others copied keeps its draws but takes its new rank's stream,
    /// so no two ranks of a generation share one).
    pub fn set_stream_offset(&mut self, offset: u64) {
        let base = self.rng.get_stream().wrapping_sub(self.stream_offset);
        self.rng.set_stream(base.wrapping_add(offset));
        self.stream_offset = offset;
    }

    /// The whole learner state as a checkpoint (what [`Learner::restore`] reads);
    /// `config_toml` is the run's resolved configuration, stored with it.
    pub fn snapshot(&self, config_toml: &str) -> Result<Checkpoint, LearnerError> {
        if !self.params_finite() {
            return Err(LearnerError::NonFinite(self.update));
        }
        let mut records = BTreeMap::new();
        records.insert(
            "policy.bpk".to_string(),
            bytes_of(self.ppo.model().clone().into_record().into_bytes(), "policy")?,
        );
        records.insert(
            "policy-optim.bpk".to_string(),
            bytes_of(self.ppo.optimizer().to_record().into_bytes(), "policy optimizer")?,
        );
        if let Some(w) = &self.world {
            records.insert(
                "world-model.bpk".to_string(),
                bytes_of(w.model().clone().into_record().into_bytes(), "world model")?,
            );
            records.insert(
                "world-model-optim.bpk".to_string(),
                bytes_of(w.optimizer().to_record().into_bytes(), "world-model optimizer")?,
            );
        }
        if let Some(e) = &self.encoder {
            records.insert(
                "encoder.bpk".to_string(),
                bytes_of(e.clone().into_record().into_bytes(), "encoder")?,
            );
        }
        // The stream is stored without this rank's offset: rank r of a later generation adds its own.
        let mut rng = self.rng.clone();
        rng.set_stream(rng.get_stream().wrapping_sub(self.stream_offset));
        let rec = ResumeRecord {
            update: self.update,
            env_steps: self.env_steps,
            wm_updates: Some(self.world.as_ref().map(|w| w.updates).unwrap_or(0)),
            method: self.cfg.method.name().to_string(),
            rng: serde_json::to_string(&rng)
                .map_err(|e| LearnerError::config("rng", e.to_string()))?,
            config: config_toml.to_string(),
            config_hash: config_hash(config_toml),
            param_hash: format!("{:016x}", self.param_hash()),
            // The driver that owns the learner knows the build: it adds it (`Rank::snapshot`).
            builds: Vec::new(),
        };
        Ok(Checkpoint { resume: rec.to_map(), records })
    }

    /// Restore weights, optimizer states, counters and the RNG from a
    /// checkpoint; `stream_offset` picks this rank's RNG stream (0 continues
    /// the checkpoint's own stream exactly).
    pub fn restore(
        &mut self,
        ck: &Checkpoint,
        p: &Path,
        stream_offset: u64,
    ) -> Result<(), LearnerError> {
        let rec = ResumeRecord::of(ck, p)?;
        if !rec.method.is_empty() && rec.method != self.cfg.method.name() {
            return Err(LearnerError::file(
                p,
                format!(
                    "checkpoint of method `{}`, the run is `{}`",
                    rec.method,
                    self.cfg.method.name()
                ),
            ));
        }
        let mut rng = rng_of(ck, &rec, p)?;
        let ac = self
            .ppo
            .model()
            .clone()
            .try_load_record(module_record(ck, "policy.bpk", p)?)
            .map_err(|e| LearnerError::file(p, format!("policy.bpk: {e}")))?;
        let optim = AdamConfig::new()
            .with_epsilon(self.cfg.ppo.eps)
            .init()
            .load_record(optim_record(ck, "policy-optim.bpk", p)?);
        self.ppo.restore(ac, optim);
        self.encoder = None;
        if let Some(w) = self.world.as_mut() {
            let wm = w
                .model()
                .clone()
                .try_load_record(module_record(ck, "world-model.bpk", p)?)
                .map_err(|e| LearnerError::file(p, format!("world-model.bpk: {e}")))?;
            let optim = AdamConfig::new().with_epsilon(1e-8).init().load_record(optim_record(
                ck,
                "world-model-optim.bpk",
                p,
            )?);
            let wm_updates = rec
                .wm_updates
                .ok_or_else(|| LearnerError::file(p, "`resume` record: missing `wm_updates`"))?;
            w.restore(wm, optim, wm_updates);
            if ck.records.contains_key("encoder.bpk") {
                let enc = self
                    .net
                    .encoder
                    .init(&self.inner)
                    .try_load_record(module_record(ck, "encoder.bpk", p)?)
                    .map_err(|e| LearnerError::file(p, format!("encoder.bpk: {e}")))?;
                self.encoder = Some(enc);
            }
        }
        rng.set_stream(rng.get_stream().wrapping_add(stream_offset));
        self.rng = rng;
        self.stream_offset = stream_offset;
        self.update = rec.update;
        self.env_steps = rec.env_steps;
        Ok(())
    }
}
