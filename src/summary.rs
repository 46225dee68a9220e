//! The one place results are printed: an evaluation summary as a table row
//! or JSON, and the outcome of a training job (either driver) as text or JSON.

use std::fmt::Write;

use navthinker_env::Summary;
use serde_json::{Value, json};

/// An agent's summary as JSON (`navthinker eval --json`).
pub fn agent_json(agent: &str, s: &Summary) -> Value {
    let mut v = s.rates_json();
    if let Value::Object(o) = &mut v {
        o.insert("agent".into(), json!(agent));
    }
    v
}

/// The evaluation table, in percent (with the team metrics for multi-robot sets).
pub fn table(rows: &[(String, Summary)], multi: bool) -> String {
    let mut out = String::new();
    let pct = |x: f64| format!("{:.1}", 100.0 * x);
    if multi {
        let _ = writeln!(
            out,
            "{:<8} {:>6} {:>6} {:>6} {:>7} {:>6} {:>6}",
            "agent", "SR", "SPL", "PSC", "H-Coll", "T-SR", "T-SPL"
        );
    } else {
        let _ =
            writeln!(out, "{:<8} {:>6} {:>6} {:>6} {:>7}", "agent", "SR", "SPL", "PSC", "H-Coll");
    }
    for (ag, s) in rows {
        if multi {
            let _ = writeln!(
                out,
                "{:<8} {:>6} {:>6} {:>6} {:>7} {:>6} {:>6}",
                ag,
                pct(s.sr),
                pct(s.spl),
                pct(s.psc),
                pct(s.h_coll),
                pct(s.t_sr),
                pct(s.t_spl)
            );
        } else {
            let _ = writeln!(
                out,
                "{:<8} {:>6} {:>6} {:>6} {:>7}",
                ag,
                pct(s.sr),
                pct(s.spl),
                pct(s.psc),
                pct(s.h_coll)
            );
        }
    }
    let _ = writeln!(out, "(percent; SR, SPL, PSC higher is better, H-Coll lower is better)");
    out
}

/// How a training job ended, as either driver reports it.
#[derive(Debug, Clone, Default)]
pub struct TrainOutcome {
    pub run_dir: String,
    pub method: Option<String>,
    pub updates: u64,
    pub env_steps: u64,
    pub interrupted: bool,
    /// Cluster jobs: generations the job went through.
    pub generations: Option<u64>,
    pub checkpoint: Option<String>,
    pub eval: Option<Summary>,
    /// Cluster jobs: the median interval between merged updates, as updates per second.
    pub updates_per_s_median: Option<f64>,
    /// Methods with the trajectory reward (TrajR): the updates of this job whose
    /// reward was not 0, and the updates this job trained.
    pub traj_reward: Option<(u64, u64)>,
}

impl TrainOutcome {
    pub fn print(&self, as_json: bool) {
        if as_json {
            let mut v = json!({
                "run_dir": self.run_dir,
                "updates": self.updates,
                "env_steps": self.env_steps,
                "interrupted": self.interrupted,
                "checkpoint": self.checkpoint,
                "eval": self.eval.as_ref().map(Summary::rates_json),
            });
            if let Value::Object(o) = &mut v {
                if let Some(m) = &self.method {
                    o.insert("method".into(), json!(m));
                }
                if let Some((nonzero, of)) = self.traj_reward {
                    o.insert(
                        "traj_reward".into(),
                        json!({"nonzero_updates": nonzero, "updates": of}),
                    );
                }
                if let Some(g) = self.generations {
                    o.insert("generations".into(), json!(g));
                    o.insert("updates_per_s_median".into(), json!(self.updates_per_s_median));
                }
            }
            println!("{v}");
            return;
        }
        let generations =
            self.generations.map(|g| format!(", {g} generation(s)")).unwrap_or_default();
        println!(
            "run {}: {} updates, {} env steps{generations}{}",
            self.run_dir,
            self.updates,
            self.env_steps,
            if self.interrupted { " (interrupted)" } else { "" }
        );
        if let Some(c) = &self.checkpoint {
            println!("checkpoint: {c}");
        }
        if let Some(s) = &self.eval {
            println!(
                "held-out eval: SR {:.1} SPL {:.1} PSC {:.1} H-Coll {:.1} ({} episodes)",
                100.0 * s.sr,
                100.0 * s.spl,
                100.0 * s.psc,
                100.0 * s.h_coll,
                s.episodes
            );
        }
        if let Some((nonzero, of)) = self.traj_reward {
            println!("trajectory reward (TrajR): not 0 at {nonzero} of the {of} updates trained");
        }
        if let Some(w) = self.traj_reward_warning() {
            eprintln!("warning: {w}");
        }
    }

    /// A TrajR run whose reward was 0 at every update trained as its method without TrajR would.
    pub fn traj_reward_warning(&self) -> Option<String> {
        match self.traj_reward {
            Some((0, of)) if of > 0 => Some(format!(
                "the trajectory reward (TrajR) was 0 at all {of} updates: the trajectory head never predicted a human present within `train.traj_reward.margin` of the robot, so this run trained as navthinker-lookahead would (charts/social_reward_mean in metrics.mcap); configs/methods/navthinker-state-goal.toml gives the head each human's state and goal, as NavThinker's release does"
            )),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trajectory_reward_that_never_fired_is_warned_about() {
        let o = |t| TrainOutcome { traj_reward: t, ..Default::default() };
        assert!(
            o(Some((0, 300)))
                .traj_reward_warning()
                .is_some_and(|w| w.contains("0 at all 300 updates"))
        );
        assert!(o(Some((1, 300))).traj_reward_warning().is_none());
        assert!(o(Some((0, 0))).traj_reward_warning().is_none(), "nothing trained, nothing to say");
        assert!(o(None).traj_reward_warning().is_none(), "a method without TrajR");
    }
}
