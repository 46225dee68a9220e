//! ORCA crowd simulation: a port of the RVO2 library (van den Berg, Guy,
//! Lin and Manocha, "Reciprocal n-body collision avoidance", and the RVO2
//! C++ library's `RVOSimulator`, `Agent`, `Obstacle` and `KdTree`).
//!
//! Each step follows RVO2's `doStep`: the agent k-d tree is rebuilt; for
//! every agent its nearest obstacle edges and agents are found with the
//! obstacle and agent k-d trees; ORCA half-plane constraints are built for
//! obstacle edges (with RVO2's covered-edge, convex-vertex and foreign-leg
//! rules) and for agents (each cooperative pair takes half of the needed
//! correction); the new velocity is the one closest to the preferred
//! velocity within the max-speed disc (`linearProgram2`), or, when the
//! constraints are infeasible, the one that violates the agent constraints
//! least while keeping the obstacle ones (`linearProgram3`). Agents then move
//! by `new_velocity * dt`.
//!
//! Departures from RVO2, all outside the paths RVO2 defines:
//!
//! * [`Crowd::set_driven`] and [`Crowd::set_cooperative`] (a robot moved by
//!   its own controller, and one that does not avoid: the others then take
//!   the whole correction instead of half) are additions.
//! * Where RVO2 divides by zero and produces NaN (two agents exactly on top
//!   of each other with equal velocities; a velocity exactly on an obstacle
//!   cut-off centre), a fixed direction is used instead.
//! * [`Obstacles::new`] drops consecutive duplicate vertices and skips
//!   polygons with fewer than two distinct vertices or non-finite ones,
//!   where RVO2 would build NaN edge directions or report an error.
//! * The agent k-d tree is walked with an explicit stack instead of
//!   recursion, in the same order with the same pruning, so results are
//!   identical.
//! * The obstacle-segment collision test uses `0 <= s <= 1`, as RVO2 has
//!   since 2020 (v2.0.2 had `s < 1`, which produced NaN when `s` was exactly 1).
//!
//! Faithfulness: on RVO2's Circle (250 agents) and Blocks examples this port
//! reproduces C++ RVO2 (g++ -O2, x86-64) step for step: the same number of
//! steps to finish and the same minimum distances (see the tests). Both
//! scenarios are chaotic in the last bit of the arithmetic, so step counts
//! from other builds (other compilers, FMA contraction, single- versus
//! double-precision start angles) differ by several per cent.
//!
//! Everything is `f32` with [`glam::Vec2`], as RVO2 uses `float`; the
//! vector helpers round as RVO2's do. No allocation happens in
//! [`Crowd::step`] once a crowd has reached its size.

mod circle;
mod crowd;
mod kdtree;
pub mod linear_program;
mod math;
mod obstacles;

#[cfg(test)]
mod tests;

pub use circle::{CIRCLE_PARAMS, CIRCLE_TIME_STEP, CircleReport, circle_benchmark};
pub use crowd::{AgentParams, Crowd};
pub use linear_program::Line;
pub use obstacles::Obstacles;
