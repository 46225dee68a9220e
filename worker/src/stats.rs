//! A rank's [`TrainStats`] as the protocol carries them.

use navthinker_proto::pb;
use navthinker_runfiles::TrainStats;

/// The wire form of a rank's stats (the cluster fields are the coordinator's to set).
pub(crate) fn to_pb(s: &TrainStats) -> pb::TrainStats {
    pb::TrainStats {
        update: s.update,
        env_step: s.env_step,
        policy: s.policy,
        value: s.value,
        entropy: s.entropy,
        approx_kl: s.approx_kl,
        clipfrac: s.clipfrac,
        explained_variance: s.explained_variance,
        grad_norm: s.grad_norm,
        nonfinite_steps: s.nonfinite_steps,
        aux_count: s.aux_count,
        aux_position: s.aux_position,
        aux_future: s.aux_future,
        sps: s.sps,
        lr: s.lr,
        rollout_steps: s.rollout_steps,
        recent_sr: s.recent_sr,
        episodes: s.episodes,
        reward_mean: s.reward_mean,
        social_reward_mean: s.social_reward_mean,
        preempted: s.preempted,
        collect_s: s.collect_s,
        env_s: s.env_s,
        world_model_acting_s: s.world_model_acting_s,
        policy_acting_s: s.policy_acting_s,
        ppo_update_s: s.ppo_update_s,
        wm_update_s: s.wm_update_s,
        wm_latent: s.wm_latent,
        wm_depth_l1: s.wm_depth_l1,
        wm_trajectory: s.wm_trajectory,
        wm_presence: s.wm_presence,
        wm_reward: s.wm_reward,
        wm_grad_norm: s.wm_grad_norm,
    }
}
