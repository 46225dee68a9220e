//! The range checks of `[env]`, section by section; each error names its field.

use super::*;

pub(super) fn check(ok: bool, field: &str, message: impl Into<String>) -> Result<(), EnvError> {
    if ok { Ok(()) } else { Err(EnvError::config(field, message)) }
}

impl RobotConfig {
    /// Checks `env.robot`'s ranges; the error names the field.
    pub fn validate(&self) -> Result<(), EnvError> {
        let r = self;
        check(
            r.radius > 0.0 && r.radius < 1.0,
            "env.robot.radius",
            format!("{} must be in (0, 1) m", r.radius),
        )?;
        check(
            r.height > 0.0 && r.height <= 3.0,
            "env.robot.height",
            format!("{} must be in (0, 3] m", r.height),
        )?;
        check(
            r.forward_step > 0.0 && r.forward_step <= 1.0,
            "env.robot.forward_step",
            format!("{} must be in (0, 1] m", r.forward_step),
        )?;
        check(
            r.turn_degrees > 0.0 && r.turn_degrees <= 90.0,
            "env.robot.turn_degrees",
            format!("{} must be in (0, 90]", r.turn_degrees),
        )?;
        check(
            r.success_distance > 0.0 && r.success_distance <= 5.0,
            "env.robot.success_distance",
            format!("{} must be in (0, 5] m", r.success_distance),
        )?;
        check(
            r.max_steps > 0 && r.max_steps <= 100_000,
            "env.robot.max_steps",
            format!("{} must be in 1..=100000", r.max_steps),
        )?;
        Ok(())
    }
}

impl HumanConfig {
    /// Checks `env.humans`'s ranges; the error names the field.
    pub fn validate(&self) -> Result<(), EnvError> {
        let h = self;
        check(
            h.radius > 0.0 && h.radius < 1.0,
            "env.humans.radius",
            format!("{} must be in (0, 1) m", h.radius),
        )?;
        check(
            h.speed_ratio > 0.0 && h.speed_ratio <= 10.0,
            "env.humans.speed_ratio",
            format!("{} must be in (0, 10]", h.speed_ratio),
        )?;
        check(
            (0.0..1.0).contains(&h.robot_margin),
            "env.humans.robot_margin",
            "must be in [0, 1) m",
        )?;
        check(
            h.speed_scale[0] > 0.0
                && h.speed_scale[0] <= h.speed_scale[1]
                && h.speed_scale[1] <= 10.0,
            "env.humans.speed_scale",
            "must be [lo, hi] with 0 < lo <= hi <= 10",
        )?;
        check(
            h.neighbor_dist > 0.0 && h.neighbor_dist <= 50.0,
            "env.humans.neighbor_dist",
            format!("{} must be in (0, 50] m", h.neighbor_dist),
        )?;
        check(
            h.time_horizon > 0.0
                && h.time_horizon <= 60.0
                && h.time_horizon_obst > 0.0
                && h.time_horizon_obst <= 60.0,
            "env.humans.time_horizon",
            "ORCA horizons must be in (0, 60] s",
        )?;
        check(h.max_count <= 64, "env.humans.max_count", "must be <= 64")?;
        check(
            (0.0..=180.0).contains(&h.turn_degrees),
            "env.humans.turn_degrees",
            format!("{} must be in [0, 180] (0: instant turns)", h.turn_degrees),
        )?;
        check(
            (0.0..=180.0).contains(&h.turn_threshold_degrees),
            "env.humans.turn_threshold_degrees",
            format!("{} must be in [0, 180]", h.turn_threshold_degrees),
        )?;
        check(
            h.future_steps >= 1 && h.future_steps <= 50,
            "env.humans.future_steps",
            "must be in 1..=50",
        )?;
        Ok(())
    }
}

impl DepthConfig {
    /// Checks `env.depth`'s ranges; the error names the field.
    pub fn validate(&self) -> Result<(), EnvError> {
        let d = self;
        check(
            (32..=256).contains(&d.resolution),
            "env.depth.resolution",
            format!("{} must be in 32..=256", d.resolution),
        )?;
        check(
            d.hfov_degrees > 10.0 && d.hfov_degrees < 170.0,
            "env.depth.hfov_degrees",
            "must be in (10, 170)",
        )?;
        check(
            d.height > 0.0 && d.height <= 3.0,
            "env.depth.height",
            format!("{} must be in (0, 3] m", d.height),
        )?;
        check(
            d.max_depth > 0.0 && d.max_depth <= 100.0,
            "env.depth.max_depth",
            format!("{} must be in (0, 100] m", d.max_depth),
        )?;
        Ok(())
    }
}

impl RewardConfig {
    /// Checks `env.reward`'s ranges; the error names the field.
    pub fn validate(&self) -> Result<(), EnvError> {
        let w = self;
        for (v, f) in [
            (w.proximity, "env.reward.proximity"),
            (w.contact, "env.reward.contact"),
            (w.scene_collision, "env.reward.scene_collision"),
            (w.trajectory_cover, "env.reward.trajectory_cover"),
        ] {
            check(
                v.is_finite() && v >= 0.0,
                f,
                format!("{v} must be a penalty magnitude >= 0 (it is subtracted)"),
            )?;
        }
        check(
            w.proximity_distance > 0.0 && w.proximity_distance <= 10.0,
            "env.reward.proximity_distance",
            format!("{} must be in (0, 10] m", w.proximity_distance),
        )?;
        check(
            (0.0..=10.0).contains(&w.social_goal_distance),
            "env.reward.social_goal_distance",
            format!("{} must be in [0, 10] m", w.social_goal_distance),
        )?;
        check(
            (0.0..=1.0).contains(&w.cover_distance),
            "env.reward.cover_distance",
            format!("{} must be in [0, 1] m", w.cover_distance),
        )?;
        for (v, f) in [
            (w.progress, "env.reward.progress"),
            (w.slack, "env.reward.slack"),
            (w.success, "env.reward.success"),
        ] {
            check(v.is_finite(), f, "must be finite")?;
        }
        Ok(())
    }
}
