//! Per-episode records and their aggregates, as Falcon defines them.
//!
//! Per robot: SR (STOP within the success distance), SPL = S·l/max(l, p)
//! with l the geodesic start–goal distance and p the path walked, PSC (the
//! fraction of steps on which every human is at least 1 m away; 1 with no
//! humans), H-Coll (the episode had a human contact). Per episode of K
//! robots: T-SR = 1 when all K succeed, T-SPL = the mean SPL of the K robots
//! under team success, else 0.

use serde::{Deserialize, Serialize};

use navthinker_runfiles::EvalMessage;
pub use navthinker_runfiles::{EpisodeRecord, RobotRecord};

/// Aggregates over episodes; every rate is a fraction in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub sr: f64,
    pub spl: f64,
    pub psc: f64,
    pub h_coll: f64,
    pub t_sr: f64,
    pub t_spl: f64,
    pub episodes: usize,
    /// Robot-episodes (episodes × robots per episode).
    pub robot_episodes: usize,
}

impl Summary {
    /// The summary as JSON: every rate in [0, 1], and the number of episodes.
    pub fn rates_json(&self) -> serde_json::Value {
        serde_json::json!({"sr": self.sr, "spl": self.spl, "psc": self.psc, "h_coll": self.h_coll, "t_sr": self.t_sr, "t_spl": self.t_spl, "episodes": self.episodes})
    }

    pub fn of(records: &[EpisodeRecord]) -> Summary {
        let robots: Vec<&RobotRecord> = records.iter().flat_map(|e| &e.robots).collect();
        let mean = |f: &dyn Fn(&RobotRecord) -> f64| {
            if robots.is_empty() {
                0.0
            } else {
                robots.iter().map(|r| f(r)).sum::<f64>() / robots.len() as f64
            }
        };
        let emean = |f: &dyn Fn(&EpisodeRecord) -> f64| {
            if records.is_empty() {
                0.0
            } else {
                records.iter().map(f).sum::<f64>() / records.len() as f64
            }
        };
        Summary {
            sr: mean(&|r| r.success as u8 as f64),
            spl: mean(&|r| r.spl as f64),
            psc: mean(&|r| r.psc as f64),
            h_coll: mean(&|r| r.h_coll as u8 as f64),
            t_sr: emean(&|e| e.team_success() as u8 as f64),
            t_spl: emean(&|e| e.team_spl() as f64),
            episodes: records.len(),
            robot_episodes: robots.len(),
        }
    }

    /// The held-out evaluation after `update` as `metrics.mcap`'s `/eval/val` has it.
    pub fn eval_message(&self, update: u64, env_step: u64) -> EvalMessage {
        EvalMessage {
            update,
            env_step,
            sr: self.sr,
            spl: self.spl,
            psc: self.psc,
            h_coll: self.h_coll,
            t_sr: self.t_sr,
            t_spl: self.t_spl,
            episodes: self.episodes,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(success: bool, spl: f32, psc: f32, h: bool) -> RobotRecord {
        RobotRecord {
            success,
            spl,
            psc,
            h_coll: h,
            steps: 10,
            path_length: 1.0,
            geodesic: 1.0,
            scene_collisions: 0,
            min_human_distance: 2.0,
            outcome: String::new(),
        }
    }

    #[test]
    fn team_metrics_need_every_robot() {
        let a = EpisodeRecord {
            episode_id: "a".into(),
            scene_id: "s".into(),
            humans: 0,
            robots: vec![rec(true, 0.8, 1.0, false), rec(true, 0.6, 0.5, false)],
        };
        let b = EpisodeRecord {
            episode_id: "b".into(),
            scene_id: "s".into(),
            humans: 0,
            robots: vec![rec(true, 0.9, 1.0, false), rec(false, 0.0, 1.0, true)],
        };
        let s = Summary::of(&[a, b]);
        assert!((s.sr - 0.75).abs() < 1e-9);
        assert!((s.t_sr - 0.5).abs() < 1e-9);
        assert!((s.t_spl - 0.35).abs() < 1e-6); // (0.7 + 0) / 2
        assert!((s.spl - 0.575).abs() < 1e-6);
        assert!((s.h_coll - 0.25).abs() < 1e-9);
        assert!((s.psc - 0.875).abs() < 1e-6);
        assert_eq!(s.episodes, 2);
        assert_eq!(s.robot_episodes, 4);
    }
}
