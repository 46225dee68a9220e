//! The NavThinker social-navigation simulator.
//!
//! Procedural 2.5-D indoor scenes in two families (`hm3d-like` for training,
//! `mp3d-like` for zero-shot evaluation), occupancy grids and geodesic
//! distance fields, crowds of humans steered by ORCA, robots with Habitat's
//! discrete actions, exact z-depth rendering, Habitat-layout episode files,
//! Falcon's rewards and metrics, rule-based baselines and a vectorized,
//! seeded environment.
//!
//! Frames: world x, y on the floor, z up, metres, radians; yaw 0 looks along
//! +x, counter-clockwise positive. Habitat's y-up frame appears only at the
//! episode-file boundary (`episode`).
//!
//! The crate depends on no ML or network crate.

mod error;
pub mod geodesic;
pub mod grid;
pub mod scene;

pub use error::EnvError;
pub use glam::Vec2;
