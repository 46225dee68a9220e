//! Global path planning on occupancy grids: A* (the `pathfinding` crate)
//! over 8-connected free cells, then string pulling with line-of-sight
//! checks so the path is a short polyline of corner points.

use glam::Vec2;
use pathfinding::prelude::astar;

use crate::geodesic::line_of_sight;
use crate::grid::FreeMask;

/// Plans a path from `from` to `to` over the free cells of `mask`; the
/// result starts at `from` and ends at `to`. `None` when either end is not
/// free or no path exists.
pub fn plan_path(mask: &FreeMask, from: Vec2, to: Vec2) -> Option<Vec<Vec2>> {
    let g = &mask.grid;
    let s = g.cell_index(from).filter(|&i| mask.free[i])?;
    let t = g.cell_index(to).filter(|&i| mask.free[i])?;
    let (tx, ty) = g.coords(t);
    // Costs in millimetres so they are integers (A* needs Ord).
    let (cells, _) = astar(
        &s,
        |&i| {
            g.neighbours8(i)
                .filter(|&(j, _)| mask.free[j] && mask.diagonal_ok(i, j))
                .map(|(j, w)| (j, (w * g.resolution * 1000.0) as u32))
                .collect::<Vec<_>>()
        },
        |&i| {
            let (x, y) = g.coords(i);
            let (dx, dy) = ((x as f32 - tx as f32).abs(), (y as f32 - ty as f32).abs());
            // Octile distance: admissible on the 8-connected grid.
            ((dx.max(dy) + (std::f32::consts::SQRT_2 - 1.0) * dx.min(dy)) * g.resolution * 1000.0 * 0.999) as u32
        },
        |&i| i == t,
    )?;
    let mut pts: Vec<Vec2> = Vec::with_capacity(cells.len());
    pts.push(from);
    pts.extend(cells.iter().skip(1).take(cells.len().saturating_sub(2)).map(|&i| g.center_of(i)));
    pts.push(to);
    Some(string_pull(mask, &pts))
}

/// Removes every vertex that the previous kept vertex can see past.
pub fn string_pull(mask: &FreeMask, pts: &[Vec2]) -> Vec<Vec2> {
    if pts.len() <= 2 {
        return pts.to_vec();
    }
    let mut out = vec![pts[0]];
    let mut i = 0;
    while i < pts.len() - 1 {
        // Farthest j visible from pts[i] (exponential + linear probing would be faster; paths are short).
        let mut j = pts.len() - 1;
        while j > i + 1 && !line_of_sight(&mask.grid, &mask.free, pts[i], pts[j]) {
            j -= 1;
        }
        out.push(pts[j]);
        i = j;
    }
    out
}

/// Length of a polyline.
pub fn path_length(pts: &[Vec2]) -> f32 {
    pts.windows(2).map(|w| (w[1] - w[0]).length()).sum()
}

/// The point `dist` metres along the polyline (clamped to its end).
pub fn point_along(pts: &[Vec2], mut dist: f32) -> Vec2 {
    for w in pts.windows(2) {
        let l = (w[1] - w[0]).length();
        if dist <= l && l > 0.0 {
            return w[0] + (w[1] - w[0]) * (dist / l);
        }
        dist -= l;
    }
    pts.last().copied().unwrap_or(Vec2::ZERO)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Family, Prism, PrismKind, Scene, SceneId, Split};

    #[test]
    fn path_goes_around_a_wall_and_is_taut() {
        let s = Scene {
            id: SceneId { family: Family::Hm3dLike, split: Split::Test, index: 0 },
            min: Vec2::ZERO,
            max: Vec2::new(10.0, 10.0),
            ceiling_height: 2.5,
            prisms: vec![Prism::aabb(Vec2::new(4.95, 0.0), Vec2::new(5.05, 6.0), 2.5, PrismKind::Wall)],
            rooms: vec![],
            doors: vec![],
        };
        let m = FreeMask::new(&s, 0.05, 0.25);
        let p = plan_path(&m, Vec2::new(2.0, 1.0), Vec2::new(8.0, 1.0)).unwrap();
        assert_eq!(p[0], Vec2::new(2.0, 1.0));
        assert_eq!(*p.last().unwrap(), Vec2::new(8.0, 1.0));
        assert!(p.iter().any(|q| q.y > 6.2), "{p:?}");
        let l = path_length(&p);
        // The taut path is about 12.2 m (tangents and a 0.3 m cap); a grid path would be ~13.
        assert!(l > 12.1 && l < 12.5, "length {l}");
        assert!(p.len() <= 5);
        assert!(plan_path(&m, Vec2::new(2.0, 1.0), Vec2::new(5.0, 3.0)).is_none());
    }
}
