//! Rule-based baselines (rows of the paper's tables): `astar`, `orca`, `random`.

use std::str::FromStr;
use std::sync::Arc;

use glam::Vec2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::EnvError;
use crate::episode::wrap_angle;
use crate::geodesic::line_of_sight;
use crate::orca::{AgentParams, Crowd};
use crate::plan::plan_path;
use crate::sim::{Action, Env};

/// A controller for the robots of one environment.
pub trait Agent: Send {
    /// Called after every `Env::reset`.
    fn reset(&mut self, env: &Env);
    /// Robot `k`'s action for the current state.
    fn act(&mut self, env: &Env, k: usize) -> Action;
}

/// Which baseline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Baseline {
    Astar,
    Orca,
    Random,
}

impl FromStr for Baseline {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        match s {
            "astar" => Ok(Baseline::Astar),
            "orca" => Ok(Baseline::Orca),
            "random" => Ok(Baseline::Random),
            _ => Err(EnvError::config("--agent", format!("unknown agent `{s}` (expected astar, orca or random)"))),
        }
    }
}

impl Baseline {
    pub fn name(self) -> &'static str {
        match self {
            Baseline::Astar => "astar",
            Baseline::Orca => "orca",
            Baseline::Random => "random",
        }
    }
    pub fn make(self) -> Box<dyn Agent> {
        match self {
            Baseline::Astar => Box::new(AstarAgent::default()),
            Baseline::Orca => Box::new(OrcaAgent::default()),
            Baseline::Random => Box::new(RandomAgent::default()),
        }
    }
}

/// Heading tolerance for moving forward (15°).
const HEADING_TOLERANCE: f32 = 15.0 * std::f32::consts::PI / 180.0;

/// A global path per robot, followed with a look-ahead on line of sight.
#[derive(Debug, Default, Clone)]
struct PathFollower {
    path: Vec<Vec2>,
    next: usize,
    last_pos: Vec2,
    stuck: u32,
}

impl PathFollower {
    fn plan(env: &Env, k: usize) -> PathFollower {
        let r = &env.robots()[k];
        let a = env.assets();
        let path = plan_path(&a.robot_free, r.position, r.goal).unwrap_or_else(|| vec![r.position, r.goal]);
        PathFollower { path, next: 1, last_pos: r.position, stuck: 0 }
    }

    /// The point to head for: the farthest path vertex visible from `pos`.
    fn target(&mut self, env: &Env, k: usize) -> Vec2 {
        let pos = env.robots()[k].position;
        if (pos - self.last_pos).length() < 1e-4 {
            self.stuck += 1;
        } else {
            self.stuck = 0;
        }
        self.last_pos = pos;
        if self.stuck >= 12 {
            // Not moving for a while (turning in place is fine, sliding into a corner is not): re-plan.
            *self = PathFollower::plan(env, k);
        }
        let free = &env.assets().robot_free;
        while self.next + 1 < self.path.len() && ((self.path[self.next] - pos).length() < 0.2 || line_of_sight(&free.grid, &free.free, pos, self.path[self.next + 1])) {
            self.next += 1;
        }
        self.path[self.next.min(self.path.len() - 1)]
    }
}

/// Turn towards `heading` or go forward when within the tolerance.
fn steer(yaw: f32, heading: f32) -> Action {
    let e = wrap_angle(heading - yaw);
    if e.abs() < HEADING_TOLERANCE {
        Action::Forward
    } else if e > 0.0 {
        Action::TurnLeft
    } else {
        Action::TurnRight
    }
}

/// Stop when the goal (known from GPS+compass) is closer than this fraction
/// of the success distance.
const STOP_MARGIN: f32 = 0.9;

/// `astar`: plans on the occupancy grid and follows the path; ignores humans.
#[derive(Debug, Default)]
pub struct AstarAgent {
    followers: Vec<PathFollower>,
}

impl Agent for AstarAgent {
    fn reset(&mut self, env: &Env) {
        self.followers = (0..env.robots().len()).map(|k| PathFollower::plan(env, k)).collect();
    }

    fn act(&mut self, env: &Env, k: usize) -> Action {
        let r = &env.robots()[k];
        if (r.goal - r.position).length() < STOP_MARGIN * env.config().robot.success_distance {
            return Action::Stop;
        }
        let t = self.followers[k].target(env, k);
        let d = t - r.position;
        steer(r.yaw, d.y.atan2(d.x))
    }
}

/// `orca`: the robot runs ORCA itself with the ground-truth positions and
/// velocities of the humans (and other robots), the global path's next
/// waypoint as its preferred velocity, and maps the ORCA velocity to the
/// discrete actions: forward when it points within 15° of the heading and
/// asks for at least a third of full speed, otherwise turn towards it
/// (turning in place is how a discrete robot waits).
#[derive(Debug, Default)]
pub struct OrcaAgent {
    followers: Vec<PathFollower>,
    crowd: Option<Crowd>,
}

impl OrcaAgent {
    /// Extra clearance the robot keeps around itself in ORCA, metres.
    pub const MARGIN: f32 = 0.1;
}

impl Agent for OrcaAgent {
    fn reset(&mut self, env: &Env) {
        self.followers = (0..env.robots().len()).map(|k| PathFollower::plan(env, k)).collect();
        let mut crowd = Crowd::new(Arc::clone(&env.assets().obstacles));
        let cfg = env.config();
        let vmax = cfg.robot_speed();
        let hc = &cfg.humans;
        for i in 0..env.humans().len() {
            let a = crowd.add_agent(env.human_position(i), env.human_velocity(i), hc.orca_params(hc.radius, env.humans()[i].speed));
            crowd.set_driven(a, true);
            // Humans that ignore the robot leave all the avoiding to it.
            crowd.set_cooperative(a, hc.react_to_robot);
        }
        for r in env.robots() {
            let p = AgentParams { time_horizon_obst: 0.5, ..hc.orca_params(cfg.robot.radius + Self::MARGIN, vmax) };
            let a = crowd.add_agent(r.position, r.velocity, p);
            crowd.set_driven(a, true);
        }
        self.crowd = Some(crowd);
    }

    fn act(&mut self, env: &Env, k: usize) -> Action {
        let r = &env.robots()[k];
        if (r.goal - r.position).length() < STOP_MARGIN * env.config().robot.success_distance {
            return Action::Stop;
        }
        let target = self.followers[k].target(env, k);
        let Some(crowd) = self.crowd.as_mut() else { return Action::Stop };
        let cfg = env.config();
        let dt = cfg.step_seconds;
        let vmax = cfg.robot_speed();
        let nh = env.humans().len();
        for i in 0..nh {
            crowd.set_position(i, env.human_position(i));
            crowd.set_velocity(i, env.human_velocity(i));
        }
        for (j, o) in env.robots().iter().enumerate() {
            crowd.set_position(nh + j, o.position);
            crowd.set_velocity(nh + j, o.velocity);
            crowd.set_driven(nh + j, j != k);
            crowd.set_pref_velocity(nh + j, Vec2::ZERO);
        }
        let d = target - r.position;
        crowd.set_pref_velocity(nh + k, d.normalize_or_zero() * vmax.min(d.length() / dt));
        crowd.compute_velocities(dt);
        let v = crowd.new_velocity(nh + k);
        let heading = if v.length() > 1e-3 { v.y.atan2(v.x) } else { d.y.atan2(d.x) };
        match steer(r.yaw, heading) {
            Action::Forward if v.length() < vmax / 3.0 => {
                // ORCA says wait: turn in place towards the path instead of stepping.
                if wrap_angle(d.y.atan2(d.x) - r.yaw) >= 0.0 { Action::TurnLeft } else { Action::TurnRight }
            }
            a => a,
        }
    }
}

/// `random`: uniform over FORWARD / TURN_LEFT / TURN_RIGHT, and STOP when
/// within the success distance (as habitat-baselines' RandomAgent, which is
/// given the goal distance). Seeded from the episode id.
#[derive(Debug)]
pub struct RandomAgent {
    rng: ChaCha8Rng,
}

impl Default for RandomAgent {
    fn default() -> Self {
        RandomAgent { rng: ChaCha8Rng::seed_from_u64(0) }
    }
}

impl Agent for RandomAgent {
    fn reset(&mut self, env: &Env) {
        let seed = crate::fnv1a(env.episode().episode_id.as_bytes());
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    fn act(&mut self, env: &Env, k: usize) -> Action {
        let r = &env.robots()[k];
        if (r.goal - r.position).length() < STOP_MARGIN * env.config().robot.success_distance {
            return Action::Stop;
        }
        [Action::Forward, Action::TurnLeft, Action::TurnRight][self.rng.random_range(0..3)]
    }
}
