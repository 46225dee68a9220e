//! The small vector helpers of RVO2's `Vector2.h` and `Definitions.h`,
//! written out so that the rounding follows RVO2 (division by a scalar is a
//! multiplication by its reciprocal, as in RVO2's `operator/`).

use glam::Vec2;

/// RVO2's `RVO_EPSILON`.
pub(crate) const EPSILON: f32 = 0.00001;

/// `a.x * b.y - a.y * b.x`.
#[inline]
pub(crate) fn det(a: Vec2, b: Vec2) -> f32 {
    a.x * b.y - a.y * b.x
}

/// Squared length.
#[inline]
pub(crate) fn abs_sq(v: Vec2) -> f32 {
    v.dot(v)
}

/// `v / s` as RVO2 computes it: `v * (1 / s)`.
#[inline]
pub(crate) fn div(v: Vec2, s: f32) -> Vec2 {
    let inv = 1.0 / s;
    Vec2::new(v.x * inv, v.y * inv)
}

/// `v / |v|` (NaN for the zero vector, as in RVO2; callers guard where it matters).
#[inline]
pub(crate) fn normalize(v: Vec2) -> Vec2 {
    div(v, abs_sq(v).sqrt())
}

/// Signed area test: positive when `c` lies to the left of the line `a -> b`.
#[inline]
pub(crate) fn left_of(a: Vec2, b: Vec2, c: Vec2) -> f32 {
    det(a - c, b - a)
}

/// Squared distance from `c` to the segment `a`–`b`.
#[inline]
pub(crate) fn dist_sq_point_line_segment(a: Vec2, b: Vec2, c: Vec2) -> f32 {
    let r = (c - a).dot(b - a) / abs_sq(b - a);
    if r < 0.0 {
        abs_sq(c - a)
    } else if r > 1.0 {
        abs_sq(c - b)
    } else {
        abs_sq(c - (a + r * (b - a)))
    }
}
