//! Simulator configuration: one validated tree with documented defaults.
//!
//! Defaults follow Falcon's Social-HM3D task (Gong et al., "From Cognition to
//! Precognition: A Future-Aware Framework for Social Navigation", ICRA 2025,
//! built on Habitat 3.0): robot radius 0.25 m; one MOVE_FORWARD is Falcon's
//! `lin_speed: 25` integrated over Habitat's control step of 1/120 s
//! (0.2083 m) and one turn its `ang_speed: 10` rad/s over the same step
//! (4.775°); success = STOP within 0.2 m, 500 steps; humanoid/robot linear
//! speeds 10 vs 25 (ratio 0.4); humans stop after their last waypoint;
//! Falcon's training rewards; depth 90° hfov at 1.25 m clipped to 10 m.
//! `env/README.md` gives the source of every value. Every struct denies
//! unknown keys, so a misspelt key is an error, not a silent default.

use serde::{Deserialize, Serialize};

use crate::EnvError;

mod validate;
use crate::orca::AgentParams;
use validate::check;

/// The whole simulator configuration (`[env]` in the TOML configs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    pub robot: RobotConfig,
    pub humans: HumanConfig,
    pub depth: DepthConfig,
    pub reward: RewardConfig,
    pub metrics: MetricsConfig,
    /// Occupancy grid cell size, metres.
    pub grid_resolution: f32,
    /// Simulated seconds per step (humans move `speed · step_seconds` per step).
    pub step_seconds: f32,
    /// Scenes from files (`[env.scenes]`). Left out of the written config
    /// while it holds its defaults, so that adding it changed no run's
    /// configuration hash.
    #[serde(skip_serializing_if = "ScenesConfig::is_default")]
    pub scenes: ScenesConfig,
}

/// Scenes from files (`[env.scenes]`): where an episode file's `scene_id`
/// is found, and how a mesh becomes a floor (docs/scenes.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScenesConfig {
    /// The directory `scene_id` paths are resolved against, as habitat-lab
    /// resolves them (a leading `data/scene_datasets/` dropped; then the
    /// file name alone). `--scene-dir` on the command line.
    pub dir: std::path::PathBuf,
    /// File name → file name in `dir`, for scenes stored under another name
    /// or format (`"van-gogh-room.glb" = "van-gogh-room.mesh.ply"`).
    pub aliases: std::collections::BTreeMap<String, String>,
    /// A mesh's up axis: `auto` (its stage config, else the format's
    /// convention), `z` or `y`.
    pub up: String,
    /// A mesh's unit: `auto` (millimetres when it spans more than 300 units), `m` or `mm`.
    pub unit: String,
    /// Free height the floor needs above it, metres (habitat-sim's default agent: 1.5).
    pub agent_height: f32,
    /// Largest step between neighbouring floor cells, and the clutter height stepped over, metres.
    pub max_climb: f32,
    /// Steepest walkable surface, degrees.
    pub max_slope_degrees: f32,
    /// A ROS map's occupied cells become walls of this height, metres.
    pub wall_height: f32,
}

impl Default for ScenesConfig {
    fn default() -> Self {
        ScenesConfig {
            dir: ".".into(),
            aliases: Default::default(),
            up: "auto".into(),
            unit: "auto".into(),
            agent_height: 1.5,
            max_climb: 0.2,
            max_slope_degrees: 45.0,
            wall_height: 2.5,
        }
    }
}

impl ScenesConfig {
    pub fn is_default(&self) -> bool {
        *self == ScenesConfig::default()
    }

    /// The mesh options: `auto` fields left to detection.
    pub fn mesh_options(&self) -> Result<crate::mesh::MeshOptions, EnvError> {
        let up = match self.up.as_str() {
            "auto" => None,
            s => Some(
                s.parse()
                    .map_err(|e: EnvError| EnvError::config("env.scenes.up", e.to_string()))?,
            ),
        };
        let unit = match self.unit.as_str() {
            "auto" => None,
            s => Some(
                s.parse()
                    .map_err(|e: EnvError| EnvError::config("env.scenes.unit", e.to_string()))?,
            ),
        };
        Ok(crate::mesh::MeshOptions { up, unit })
    }

    /// The floor settings, with cells of `resolution` on the level at `floor_height`.
    pub fn nav_options(
        &self,
        resolution: f32,
        floor_height: Option<f32>,
    ) -> crate::mesh::floor::NavOptions {
        crate::mesh::floor::NavOptions {
            resolution,
            agent_height: self.agent_height,
            max_climb: self.max_climb,
            max_slope_degrees: self.max_slope_degrees,
            floor_height,
        }
    }
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            robot: RobotConfig::default(),
            humans: HumanConfig::default(),
            depth: DepthConfig::default(),
            reward: RewardConfig::default(),
            metrics: MetricsConfig::default(),
            grid_resolution: 0.05,
            step_seconds: 0.25,
            scenes: ScenesConfig::default(),
        }
    }
}

/// Falcon's MOVE_FORWARD: `lin_speed: 25` over one control step of 1/120 s
/// (habitat-lab's `ctrl_freq` default; `BaseVelAction.update_base`
/// integrates the velocity once per action over `1 / ctrl_freq`).
pub const FALCON_FORWARD_STEP: f32 = 25.0 / 120.0;
/// Falcon's turns: `ang_speed: 10` over 1/120 s; habitat-sim's
/// `VelocityControl::integrateTransform` reads angular velocity in rad/s,
/// so one turn is 1/12 rad = 4.7746°.
pub const FALCON_TURN_DEGREES: f32 = 4.774_648;

/// habitat-lab's `OracleNavActionConfig.turn_thresh` (0.1 rad) in degrees:
/// Falcon's humans walk only when their path is within this of their heading.
pub const HUMAN_TURN_THRESHOLD_DEGREES: f32 = 5.729_578;

/// The robot: a cylinder with Habitat's discrete actions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// Cylinder radius, metres (Falcon: 0.25).
    pub radius: f32,
    /// Cylinder height, metres (how other robots see it in depth).
    pub height: f32,
    /// MOVE_FORWARD distance, metres (Falcon: 25 m/s × 1/120 s = 0.2083).
    pub forward_step: f32,
    /// TURN_LEFT / TURN_RIGHT angle, degrees (Falcon: 10 rad/s × 1/120 s = 4.775°).
    pub turn_degrees: f32,
    /// STOP within this geodesic distance of the goal is a success (0.2 m).
    pub success_distance: f32,
    /// Steps before a timeout (500).
    pub max_steps: u32,
}

impl Default for RobotConfig {
    fn default() -> Self {
        RobotConfig {
            radius: 0.25,
            height: 1.3,
            forward_step: FALCON_FORWARD_STEP,
            turn_degrees: FALCON_TURN_DEGREES,
            success_distance: 0.2,
            max_steps: 500,
        }
    }
}

/// Humans: cylinders walking waypoint routes, steered by ORCA.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HumanConfig {
    pub radius: f32,
    pub height: f32,
    /// Base speed as a fraction of the robot's forward step per step (Falcon: 10/25 = 0.4).
    pub speed_ratio: f32,
    /// Per-human speed scale range, drawn at episode generation.
    pub speed_scale: [f32; 2],
    /// Whether humans see the robot as an agent to avoid (false: the robot is invisible to them, as in Falcon).
    pub react_to_robot: bool,
    /// Whether a human walks its route in a loop (start → waypoints → start
    /// …); false: it stops at its last waypoint and stands there for the
    /// rest of the episode, as Falcon's humans do.
    pub loop_routes: bool,
    /// A human whose path turns by `turn_threshold_degrees` or more stops
    /// and turns on the spot by at most this much per step before it walks
    /// on (Falcon's humanoids: `ang_speed: 10` rad/s over 1/120 s, the
    /// robot's 4.775°, below habitat-lab's `turn_thresh` of 0.1 rad they
    /// walk). 0: humans turn instantly.
    pub turn_degrees: f32,
    pub turn_threshold_degrees: f32,
    /// Extra clearance, metres, that reacting humans keep from a robot (its
    /// ORCA radius is the robot radius plus this): ORCA alone lets agents
    /// pass at exactly touching distance, which would count as contact.
    pub robot_margin: f32,
    /// ORCA neighbour distance, metres.
    pub neighbor_dist: f32,
    pub max_neighbors: usize,
    /// ORCA time horizons (agents, obstacles), seconds.
    pub time_horizon: f32,
    pub time_horizon_obst: f32,
    /// Future positions given as privileged information (T = 5).
    pub future_steps: usize,
    /// Most humans an episode may hold (the privileged arrays' size).
    pub max_count: usize,
}

impl Default for HumanConfig {
    fn default() -> Self {
        HumanConfig {
            radius: 0.3,
            height: 1.7,
            speed_ratio: 0.4,
            speed_scale: [0.8, 1.2],
            react_to_robot: false,
            loop_routes: false,
            turn_degrees: FALCON_TURN_DEGREES,
            turn_threshold_degrees: HUMAN_TURN_THRESHOLD_DEGREES,
            robot_margin: 0.1,
            neighbor_dist: 5.0,
            max_neighbors: 10,
            time_horizon: 2.0,
            time_horizon_obst: 1.0,
            future_steps: 5,
            max_count: 6,
        }
    }
}

/// The egocentric depth camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthConfig {
    /// Square image side, pixels (32–256).
    pub resolution: usize,
    pub hfov_degrees: f32,
    /// Camera height above the floor, metres.
    pub height: f32,
    /// Depth is clipped to `[0, max_depth]` metres and normalised by it.
    pub max_depth: f32,
}

impl Default for DepthConfig {
    fn default() -> Self {
        DepthConfig { resolution: 128, hfov_degrees: 90.0, height: 1.25, max_depth: 10.0 }
    }
}

/// How the proximity penalty is shaped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ProximityShape {
    /// Falcon's: `Σ_i −proximity · exp(−d_i / proximity_distance)` over the
    /// humans closer than `proximity_distance`.
    Exponential,
    /// `−proximity` once per step when the nearest human is closer than
    /// `proximity_distance` (this project's setting before calibration).
    Nearest,
}

/// Reward weights. Per robot and step: `progress·Δgeodesic + slack +
/// success·S + proximity term + contact term + scene term + trajectory-cover
/// term + extra`; every penalty weight is a positive magnitude that is
/// subtracted. Defaults are Falcon's training configuration
/// (`falcon_task_detail.yaml`, `MultiAgentNavReward`); `configs/legacy-task.toml`
/// restores the earlier weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// Weight of the decrease in geodesic distance to the goal per step (Falcon: 1.5).
    pub progress: f32,
    /// Per-step constant (Falcon/Habitat slack: −0.002).
    pub slack: f32,
    /// Terminal bonus on success (10).
    pub success: f32,
    /// Proximity penalty magnitude (Falcon: 0.003).
    pub proximity: f32,
    /// Humans closer than this count for the proximity penalty (Falcon: 2 m),
    /// and it is the decay length of the exponential shape.
    pub proximity_distance: f32,
    pub proximity_shape: ProximityShape,
    /// Robot–human distance for the proximity penalty: geodesic where a
    /// path exists (Euclidean otherwise), as Falcon's `use_geo_distance`.
    pub proximity_geodesic: bool,
    /// The proximity and trajectory-cover terms apply only while the goal is
    /// farther than this, metres (Falcon's `allow_distance`: 2; 0 = always).
    pub social_goal_distance: f32,
    /// Penalty on human contact (the episode ends; Falcon: 0.015).
    pub contact: f32,
    /// Penalty when a forward step is blocked by the scene or another robot
    /// (Falcon: 0.005 on any robot–scene contact).
    pub scene_collision: f32,
    /// Trajectory-cover penalty (Falcon: 0.0005): per human, `−w / (1 + t)`
    /// for the first `t` of its next points (its position, then the corners of
    /// its path through its remaining waypoints, five in all) within
    /// `cover_distance` of the robot.
    pub trajectory_cover: f32,
    /// Falcon's `cover_future_dis_thre`: 0.05 m.
    pub cover_distance: f32,
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            progress: 1.5,
            slack: -0.002,
            success: 10.0,
            proximity: 0.003,
            proximity_distance: 2.0,
            proximity_shape: ProximityShape::Exponential,
            proximity_geodesic: true,
            social_goal_distance: 2.0,
            contact: 0.015,
            scene_collision: 0.005,
            trajectory_cover: 0.0005,
            cover_distance: 0.05,
        }
    }
}

/// How the episode metrics are measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MetricsConfig {
    /// PSC's personal-space radius (Falcon: 1 m): a step is compliant when
    /// every human is at least this far from the robot.
    pub psc_distance: f32,
    /// PSC with geodesic robot–human distance where a path exists
    /// (Euclidean otherwise), as Falcon's `PersonalSpaceCompliance`; false:
    /// Euclidean centre distance. (H-Coll is always a centre-distance
    /// contact: there are no articulated human meshes here.)
    pub psc_geodesic: bool,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        MetricsConfig { psc_distance: 1.0, psc_geodesic: true }
    }
}

impl EnvConfig {
    /// Checks every range; the error names the field.
    pub fn validate(&self) -> Result<(), EnvError> {
        self.robot.validate()?;
        self.humans.validate()?;
        self.depth.validate()?;
        self.reward.validate()?;
        let m = &self.metrics;
        check(
            m.psc_distance > 0.0 && m.psc_distance <= 10.0,
            "env.metrics.psc_distance",
            format!("{} must be in (0, 10] m", m.psc_distance),
        )?;
        check(
            self.grid_resolution >= 0.01 && self.grid_resolution <= 0.25,
            "env.grid_resolution",
            format!("{} must be in [0.01, 0.25] m", self.grid_resolution),
        )?;
        check(
            self.step_seconds > 0.0 && self.step_seconds <= 10.0,
            "env.step_seconds",
            format!("{} must be in (0, 10] s", self.step_seconds),
        )?;
        let s = &self.scenes;
        s.mesh_options()?;
        s.nav_options(self.grid_resolution, None).validate().map_err(|e| match e {
            EnvError::Config { field, message } => {
                EnvError::config(field.replace("nav.", "env.scenes."), message)
            }
            e => e,
        })?;
        check(
            s.wall_height > 0.0 && s.wall_height <= 20.0,
            "env.scenes.wall_height",
            format!("{} must be in (0, 20] m", s.wall_height),
        )?;
        Ok(())
    }

    /// Human base speed, m/s.
    pub fn human_speed(&self) -> f32 {
        self.humans.speed_ratio * self.robot_speed()
    }

    /// Robot speed when moving forward every step, m/s.
    pub fn robot_speed(&self) -> f32 {
        self.robot.forward_step / self.step_seconds
    }
}

impl HumanConfig {
    /// ORCA parameters of an agent of `radius` and `max_speed` in this crowd.
    pub fn orca_params(&self, radius: f32, max_speed: f32) -> AgentParams {
        AgentParams {
            neighbor_dist: self.neighbor_dist,
            max_neighbors: self.max_neighbors,
            time_horizon: self.time_horizon,
            time_horizon_obst: self.time_horizon_obst,
            radius,
            max_speed,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bad_values_name_their_field() {
        EnvConfig::default().validate().unwrap();
        let mut c = EnvConfig::default();
        c.depth.resolution = 512;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("env.depth.resolution"), "{e}");
        let mut c = EnvConfig::default();
        c.robot.radius = -1.0;
        assert!(c.validate().unwrap_err().to_string().contains("env.robot.radius"));
        // Falcon: 0.2083 m per 0.25 s step, humans at 0.4 of it.
        assert!((EnvConfig::default().human_speed() - 0.4 * 25.0 / 120.0 / 0.25).abs() < 1e-6);
        assert!((FALCON_TURN_DEGREES - (10.0f32 / 120.0).to_degrees()).abs() < 1e-5);
        let mut c = EnvConfig::default();
        c.reward.contact = -1.0;
        assert!(c.validate().unwrap_err().to_string().contains("env.reward.contact"));
    }
}
