//! The small linear programs that pick a velocity from a set of ORCA
//! half-planes, as in RVO2's `linearProgram1`, `linearProgram2` and
//! `linearProgram3` (incremental randomised-LP style, solved in the order the
//! constraints are given, no shuffling).
//!
//! Each [`Line`] is a directed line; the permitted half-plane lies to its
//! left (`det(direction, point - v) <= 0` for a permitted `v`).

use glam::Vec2;

use super::math::{EPSILON, abs_sq, det, normalize};

/// A directed line: the ORCA half-plane constraint `{ v : det(direction, point - v) <= 0 }`,
/// that is, the half-plane to the left of `direction` through `point`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Line {
    /// A point on the line.
    pub point: Vec2,
    /// The line's direction, of unit length.
    pub direction: Vec2,
}

/// RVO2 `linearProgram1`: optimises on line `line_no` subject to the
/// constraints of `lines[..line_no]` and the circle of radius `radius`.
///
/// With `direction_opt` it maximises along `opt_velocity` (a unit vector),
/// otherwise it finds the point closest to `opt_velocity`. Writes `result`
/// and returns `true` on success; returns `false` (leaving `result` as it
/// was) when the program is infeasible.
pub fn linear_program1(
    lines: &[Line],
    line_no: usize,
    radius: f32,
    opt_velocity: Vec2,
    direction_opt: bool,
    result: &mut Vec2,
) -> bool {
    let Some(line) = lines.get(line_no) else {
        return false;
    };
    let dot_product = line.point.dot(line.direction);
    let discriminant = dot_product * dot_product + radius * radius - abs_sq(line.point);

    if discriminant < 0.0 {
        // The max-speed circle fully invalidates this line.
        return false;
    }

    let sqrt_discriminant = discriminant.sqrt();
    let mut t_left = -dot_product - sqrt_discriminant;
    let mut t_right = -dot_product + sqrt_discriminant;

    for other in &lines[..line_no] {
        let denominator = det(line.direction, other.direction);
        let numerator = det(other.direction, line.point - other.point);

        if denominator.abs() <= EPSILON {
            // Lines are (almost) parallel.
            if numerator < 0.0 {
                return false;
            }
            continue;
        }

        let t = numerator / denominator;
        if denominator >= 0.0 {
            // `other` bounds this line on the right.
            t_right = t_right.min(t);
        } else {
            // `other` bounds this line on the left.
            t_left = t_left.max(t);
        }

        if t_left > t_right {
            return false;
        }
    }

    if direction_opt {
        // Optimise direction.
        if opt_velocity.dot(line.direction) > 0.0 {
            *result = line.point + t_right * line.direction;
        } else {
            *result = line.point + t_left * line.direction;
        }
    } else {
        // Optimise closest point.
        let t = line.direction.dot(opt_velocity - line.point);
        if t < t_left {
            *result = line.point + t_left * line.direction;
        } else if t > t_right {
            *result = line.point + t_right * line.direction;
        } else {
            *result = line.point + t * line.direction;
        }
    }

    true
}

/// RVO2 `linearProgram2`: the velocity within the circle of radius `radius`
/// satisfying all `lines` that is closest to `opt_velocity` (or, with
/// `direction_opt`, furthest along the unit vector `opt_velocity`).
///
/// Returns `lines.len()` on success, or the index of the first line that
/// made the program infeasible; `result` then holds the optimum of the lines
/// before it.
pub fn linear_program2(
    lines: &[Line],
    radius: f32,
    opt_velocity: Vec2,
    direction_opt: bool,
    result: &mut Vec2,
) -> usize {
    if direction_opt {
        // Optimise direction; the optimisation velocity is of unit length here.
        *result = opt_velocity * radius;
    } else if abs_sq(opt_velocity) > radius * radius {
        // Optimise closest point, outside the circle.
        *result = normalize(opt_velocity) * radius;
    } else {
        // Optimise closest point, inside the circle.
        *result = opt_velocity;
    }

    for (i, line) in lines.iter().enumerate() {
        if det(line.direction, line.point - *result) > 0.0 {
            // The result does not satisfy constraint i: compute a new optimum.
            let temp_result = *result;
            if !linear_program1(lines, i, radius, opt_velocity, direction_opt, result) {
                *result = temp_result;
                return i;
            }
        }
    }

    lines.len()
}

/// RVO2 `linearProgram3`: the fallback when [`linear_program2`] fails at
/// `begin_line`. Keeps the first `num_obst_lines` (obstacle) constraints
/// hard and minimises the largest violation of the remaining (agent)
/// constraints, by solving a 2-D LP over projected bisector lines.
///
/// `proj_lines` is scratch space (cleared and reused, so no allocation in
/// the steady state). `result` must hold the output of the failed
/// [`linear_program2`] on entry and holds the answer on return.
pub fn linear_program3(
    lines: &[Line],
    num_obst_lines: usize,
    begin_line: usize,
    radius: f32,
    result: &mut Vec2,
    proj_lines: &mut Vec<Line>,
) {
    let num_obst_lines = num_obst_lines.min(lines.len());
    let mut distance = 0.0_f32;

    for i in begin_line..lines.len() {
        let line_i = lines[i];
        if det(line_i.direction, line_i.point - *result) > distance {
            // The result does not satisfy constraint i.
            proj_lines.clear();
            proj_lines.extend_from_slice(&lines[..num_obst_lines]);

            // (When i is itself an obstacle line the range is empty, as in RVO2.)
            for line_j in &lines[num_obst_lines..i.max(num_obst_lines)] {
                let determinant = det(line_i.direction, line_j.direction);
                let point = if determinant.abs() <= EPSILON {
                    // Lines i and j are parallel.
                    if line_i.direction.dot(line_j.direction) > 0.0 {
                        // Same direction.
                        continue;
                    }
                    // Opposite directions.
                    0.5 * (line_i.point + line_j.point)
                } else {
                    line_i.point
                        + (det(line_j.direction, line_i.point - line_j.point) / determinant)
                            * line_i.direction
                };
                let direction = normalize(line_j.direction - line_i.direction);
                proj_lines.push(Line { point, direction });
            }

            let temp_result = *result;
            let opt = Vec2::new(-line_i.direction.y, line_i.direction.x);
            if linear_program2(proj_lines, radius, opt, true, result) < proj_lines.len() {
                // In principle this cannot happen: the result is by definition
                // already feasible for this program. If it does, it is due to
                // floating-point error, and the current result is kept.
                *result = temp_result;
            }

            distance = det(line_i.direction, line_i.point - *result);
        }
    }
}
