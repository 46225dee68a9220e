//! DD-PPO's preemption rule: stop collecting early once enough workers are done.

/// "Stop collecting when at least `min_fraction` of `num_steps` is done and
/// at least `sync_frac` of the workers have finished their rollout"
/// (Wijmans et al. 2020; habitat's defaults 0.6 and 0.25).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StragglerPolicy {
    pub sync_frac: f32,
    pub min_fraction: f32,
}

impl Default for StragglerPolicy {
    /// `train.cluster`'s defaults (habitat's 0.6 and 0.25), stated there once.
    fn default() -> Self {
        (&crate::config::ClusterConfig::default()).into()
    }
}

impl From<&crate::config::ClusterConfig> for StragglerPolicy {
    fn from(c: &crate::config::ClusterConfig) -> StragglerPolicy {
        StragglerPolicy { sync_frac: c.sync_frac, min_fraction: c.min_fraction }
    }
}

impl StragglerPolicy {
    /// Workers that must have finished before the others are preempted:
    /// `⌈sync_frac · workers⌉`, at least 1.
    pub fn quorum(&self, workers: usize) -> usize {
        ((self.sync_frac as f64 * workers as f64).ceil() as usize).clamp(1, workers.max(1))
    }

    /// Steps a worker must collect before it may be preempted: `⌈min_fraction · num_steps⌉`, at least 1.
    pub fn min_steps(&self, num_steps: usize) -> usize {
        ((self.min_fraction as f64 * num_steps as f64).ceil() as usize).clamp(1, num_steps.max(1))
    }

    /// Whether a worker that has collected `steps_done` of `num_steps` should
    /// stop now, given that `finished` of `workers` have completed their rollout.
    /// A worker always stops at `num_steps`.
    pub fn should_stop(
        &self,
        steps_done: usize,
        num_steps: usize,
        finished: usize,
        workers: usize,
    ) -> bool {
        steps_done >= num_steps
            || (steps_done >= self.min_steps(num_steps) && finished >= self.quorum(workers))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn habitat_rule() {
        let p = StragglerPolicy::default();
        // 4 workers: quorum ⌈2.4⌉ = 3; 128 steps: at least 32.
        assert_eq!(p.quorum(4), 3);
        assert_eq!(p.min_steps(128), 32);
        assert!(
            !p.should_stop(31, 128, 4, 4),
            "below min_fraction: keep going even if all others finished"
        );
        assert!(p.should_stop(32, 128, 3, 4));
        assert!(!p.should_stop(100, 128, 2, 4), "only 2 of 4 finished");
        assert!(p.should_stop(128, 128, 0, 4), "a full rollout always stops");
        // One worker: it is its own quorum, so it never waits for anyone.
        assert_eq!(p.quorum(1), 1);
        assert!(!p.should_stop(10, 64, 0, 1));
        assert!(p.should_stop(16, 64, 1, 1));
        // sync_frac 1.0 = no preemption until every worker is done.
        let strict = StragglerPolicy { sync_frac: 1.0, min_fraction: 0.25 };
        assert!(!strict.should_stop(100, 128, 3, 4));
        assert!(strict.should_stop(100, 128, 4, 4));
    }
}
