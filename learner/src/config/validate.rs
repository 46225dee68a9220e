//! The range checks of the learner's sections (`train.ppo`, `train.encoder`,
//! `train.world_model`); each error names its field.

use super::*;

impl PpoConfig {
    /// `train.ppo`'s ranges; `num_envs` bounds the minibatches.
    pub fn validate(&self, num_envs: usize) -> Result<(), LearnerError> {
        let p = self;
        check(p.num_steps >= 1, "train.ppo.num_steps", "must be >= 1")?;
        check((0.0..=1.0).contains(&p.gamma), "train.ppo.gamma", "must be in [0, 1]")?;
        check((0.0..=1.0).contains(&p.gae_lambda), "train.ppo.gae_lambda", "must be in [0, 1]")?;
        check(p.clip > 0.0 && p.clip < 1.0, "train.ppo.clip", "must be in (0, 1)")?;
        check(
            (0.0..=100.0).contains(&p.value_coef),
            "train.ppo.value_coef",
            "must be in [0, 100]",
        )?;
        check(
            (0.0..=100.0).contains(&p.entropy_coef),
            "train.ppo.entropy_coef",
            "must be in [0, 100]",
        )?;
        check(p.lr > 0.0 && p.lr < 1.0, "train.ppo.lr", "must be in (0, 1)")?;
        check(p.eps > 0.0 && p.eps <= 1.0, "train.ppo.eps", "must be in (0, 1]")?;
        check(
            p.max_grad_norm > 0.0 && p.max_grad_norm <= 1000.0,
            "train.ppo.max_grad_norm",
            "must be in (0, 1000]",
        )?;
        check(p.num_steps <= 100_000, "train.ppo.num_steps", "must be <= 100000")?;
        check(p.epochs >= 1 && p.epochs <= 1000, "train.ppo.epochs", "must be in 1..=1000")?;
        check(
            p.minibatches >= 1 && p.minibatches <= num_envs,
            "train.ppo.minibatches",
            "must be in 1..=num_envs (minibatches are split by environment)",
        )?;
        Ok(())
    }
}

impl EncoderConfig {
    /// `train.encoder`'s ranges and what `method` needs of it.
    pub fn validate(&self, method: Method) -> Result<(), LearnerError> {
        let e = self;
        if e.kind == EncoderKind::Dav2Vits {
            check(
                !e.weights.is_empty(),
                "train.encoder.weights",
                "dav2-vits needs the Depth-Anything-V2 weights file (depth_anything_v2_vits.pth or a safetensors conversion); nothing is downloaded",
            )?;
            check(
                e.file.is_empty(),
                "train.encoder.file",
                "give either an encoder record (file) or dav2-vits weights, not both",
            )?;
        } else if e.file.is_empty() && method.uses_world_model() {
            check(
                e.frames >= e.batch && e.batch >= 1,
                "train.encoder.frames",
                "must be >= batch >= 1",
            )?;
        }
        check(e.lr > 0.0 && e.lr < 1.0, "train.encoder.lr", "must be in (0, 1)")?;
        check(
            (0.0..=1.0).contains(&e.astar_noise),
            "train.encoder.astar_noise",
            "must be in [0, 1]",
        )?;
        Ok(())
    }
}

impl WorldModelConfig {
    /// `train.world_model`'s ranges.
    pub fn validate(&self) -> Result<(), LearnerError> {
        let w = self;
        check(w.batch >= 1, "train.world_model.batch", "must be >= 1")?;
        check(w.replay_capacity >= 64, "train.world_model.replay_capacity", "must be >= 64")?;
        check(w.lr > 0.0 && w.lr < 1.0, "train.world_model.lr", "must be in (0, 1)")?;
        check(
            w.max_grad_norm > 0.0 && w.max_grad_norm <= 1000.0,
            "train.world_model.max_grad_norm",
            "must be in (0, 1000]",
        )?;
        let weights = [
            ("depth_weight", w.depth_weight),
            ("traj_weight", w.traj_weight),
            ("presence_weight", w.presence_weight),
            ("reward_weight", w.reward_weight),
            ("coupling_depth_weight", w.coupling_depth_weight),
            ("coupling_traj_weight", w.coupling_traj_weight),
        ];
        for (f, v) in weights {
            check(
                (0.0..=1000.0).contains(&v),
                &format!("train.world_model.{f}"),
                "must be in [0, 1000]",
            )?;
        }
        check(
            (0.0..0.9).contains(&w.holdout_fraction),
            "train.world_model.holdout_fraction",
            "must be in [0, 0.9)",
        )?;
        check(w.eval_windows >= 1, "train.world_model.eval_windows", "must be >= 1")?;
        Ok(())
    }
}
