//! The navigable floor of a triangle mesh, as a 2.5-D occupancy grid.
//!
//! 1. **Walkable surfaces.** At every cell centre a vertical line collects
//!    its crossings with the mesh. A crossing of a triangle that faces up (by
//!    its winding, counter-clockwise seen from the front, as Recast and
//!    habitat-sim decide), no steeper than `max_slope`, with at least
//!    `agent_height` of free space above it (up to the next crossing) is a
//!    place to stand. The underside of a ceiling faces down: a room's roof
//!    is walkable only where the mesh models its top.
//! 2. **Levels.** Standing places of 8-neighbouring cells whose heights
//!    differ by at most `max_climb` are connected; each connected set is a
//!    level (the floor, a bed top, a roof). The chosen level is the one at a
//!    given floor height, or else the lowest of the large ones (at least a
//!    quarter of the largest's area): a roof is as large as the floor but
//!    above it.
//! 3. **Obstacles.** Every triangle is clipped to every cell its footprint
//!    overlaps; a cell is blocked when some triangle has a part in the
//!    body's band `(h + max_climb, h + agent_height)` above the cell's floor
//!    height `h` (thin chair legs and table edges between cell centres
//!    included), or when the cell is not on the chosen level.
//!
//! The defaults are habitat-sim's navmesh settings for its default agent
//! (cells of 5 cm, height 1.5 m, climb 0.2 m, slope 45°).

use std::path::Path;

use glam::{Vec2, Vec3};

use super::TriMesh;
use crate::EnvError;
use crate::collide::StaticGeometry;
use crate::grid::{FreeMask, Grid};
use crate::raycast::Bvh;
use crate::scene::{Prism, PrismKind};

/// How far a requested floor height may be from the level it picks, metres.
pub const LEVEL_MATCH: f32 = 0.4;

/// What counts as navigable.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavOptions {
    /// Cell side, metres.
    pub resolution: f32,
    /// Free height needed above the floor, metres.
    pub agent_height: f32,
    /// Largest step up or down between neighbouring cells, and the height of
    /// clutter the agent steps over, metres.
    pub max_climb: f32,
    /// Steepest walkable surface, degrees.
    pub max_slope_degrees: f32,
    /// Pick the largest level within `max_climb` of this height, else the
    /// nearest within [`LEVEL_MATCH`] (e.g. an episode's start); `None`: the
    /// lowest large level.
    pub floor_height: Option<f32>,
}

impl Default for NavOptions {
    fn default() -> Self {
        NavOptions {
            resolution: 0.05,
            agent_height: 1.5,
            max_climb: 0.2,
            max_slope_degrees: 45.0,
            floor_height: None,
        }
    }
}

impl NavOptions {
    pub fn validate(&self) -> Result<(), EnvError> {
        let pos = |name: &str, v: f32| {
            if v > 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err(EnvError::config(name, format!("{v} must be > 0")))
            }
        };
        pos("nav.resolution", self.resolution)?;
        pos("nav.agent_height", self.agent_height)?;
        pos("nav.max_climb", self.max_climb)?;
        if !(self.max_slope_degrees > 0.0 && self.max_slope_degrees < 90.0) {
            return Err(EnvError::config(
                "nav.max_slope_degrees",
                format!("{} not in (0, 90)", self.max_slope_degrees),
            ));
        }
        Ok(())
    }
}

/// One connected walkable level.
#[derive(Debug, Clone, PartialEq)]
pub struct Level {
    pub cells: usize,
    pub area_m2: f32,
    /// Median floor height, metres.
    pub height: f32,
}

/// The chosen level of a mesh as a grid.
#[derive(Debug, Clone)]
pub struct FloorMap {
    pub grid: Grid,
    /// Floor height per cell on the chosen level; NaN elsewhere.
    pub height: Vec<f32>,
    /// Cells the agent cannot stand in: an obstacle in the body's band, or not on the level.
    pub blocked: Vec<bool>,
    /// Median floor height of the chosen level.
    pub floor: f32,
    /// Every level found, largest first, and the index of the chosen one.
    pub levels: Vec<Level>,
    pub chosen: usize,
    pub options: NavOptions,
}

impl FloorMap {
    /// Analyses `mesh` (with its `bvh`; `path` names it in errors). Errors when the mesh has no
    /// walkable surface with room to stand, or none at the requested height.
    pub fn new(
        path: &Path,
        mesh: &TriMesh,
        bvh: &Bvh,
        opts: &NavOptions,
    ) -> Result<FloorMap, EnvError> {
        opts.validate()?;
        let (lo, hi) = bvh.bounds();
        let grid = Grid::covering(Vec2::new(lo.x, lo.y), Vec2::new(hi.x, hi.y), opts.resolution);
        if grid.len() > 64_000_000 {
            return Err(EnvError::config(
                "nav.resolution",
                format!(
                    "{} m cells make a {} × {} grid; use larger cells",
                    opts.resolution, grid.width, grid.height
                ),
            ));
        }
        // 1. Standing places per cell: (height), from the top down.
        let stands = standing_places(mesh, bvh, &grid, opts, lo, hi);
        // 2. Levels: connected standing places.
        let levels = connected_levels(&grid, &stands, opts);
        if levels.is_empty() {
            return Err(EnvError::mesh(
                path,
                format!(
                    "no floor: no upward-facing surface flatter than {}° has {} m of free space above it (a mesh whose faces all wind clockwise faces down everywhere)",
                    opts.max_slope_degrees, opts.agent_height
                ),
            ));
        }
        let summary = summarize_levels(&levels, opts);
        let chosen = choose_level(path, &summary, opts)?;
        let (cells, heights) = &levels[summary[chosen].1];
        let mut height = vec![f32::NAN; grid.len()];
        for (&c, &z) in cells.iter().zip(heights) {
            height[c] = z;
        }
        // 3. Obstacles in the body's band.
        let blocked = blocked_cells(mesh, &grid, &height, opts);
        let floor = summary[chosen].0.height;
        Ok(FloorMap {
            grid,
            height,
            blocked,
            floor,
            levels: summary.into_iter().map(|(l, _)| l).collect(),
            chosen,
            options: *opts,
        })
    }

    /// Free space for a disc of `radius`: cells whose centre is at least
    /// `radius` from every blocked cell (as squares; exact distances, as for
    /// the procedural scenes' prisms) and from the grid's bounds.
    pub fn free_mask(&self, radius: f32) -> FreeMask {
        let (min, max) = self.grid.bounds();
        FreeMask::of_prisms(self.grid, (min, max), &self.prisms(), radius)
    }

    /// The blocked rectangles as prisms of the agent's height: what the
    /// procedural scenes' collision, inflation and ORCA code consume.
    pub fn prisms(&self) -> Vec<Prism> {
        self.blocked_rectangles()
            .into_iter()
            .map(|(lo, hi)| Prism::aabb(lo, hi, self.options.agent_height, PrismKind::Furniture))
            .collect()
    }

    /// Exact disc queries against the blocked cells (robot motion and sliding).
    pub fn geometry(&self) -> StaticGeometry {
        let (min, max) = self.grid.bounds();
        StaticGeometry::of_prisms(min, max, &self.prisms())
    }

    /// Free cells on the chosen level.
    pub fn free_cells(&self) -> usize {
        self.blocked.iter().filter(|&&b| !b).count()
    }

    /// The blocked cells as axis-aligned rectangles (`grid::cell_rectangles`).
    pub fn blocked_rectangles(&self) -> Vec<(Vec2, Vec2)> {
        crate::grid::cell_rectangles(&self.grid, &self.blocked)
    }
}

fn heights_list(levels: &[(Level, usize)]) -> String {
    levels
        .iter()
        .take(8)
        .map(|(l, _)| format!("{:.2} m ({:.1} m²)", l.height, l.area_m2))
        .collect::<Vec<_>>()
        .join(", ")
}

/// A connected level's cells and the floor height of each.
type LevelCells = (Vec<usize>, Vec<f32>);

/// Standing heights per cell of `grid`: flat, upward crossings of a vertical line through the
/// cell centre with `agent_height` of free space above, from the top down.
fn standing_places(
    mesh: &TriMesh,
    bvh: &Bvh,
    grid: &Grid,
    opts: &NavOptions,
    lo: Vec3,
    hi: Vec3,
) -> Vec<Vec<f32>> {
    let cos_slope = opts.max_slope_degrees.to_radians().cos();
    let normals: Vec<Vec3> = (0..mesh.triangles.len())
        .map(|t| {
            let [a, b, c] = mesh.triangle(t);
            (b - a).cross(c - a).normalize_or_zero()
        })
        .collect();
    let top = hi.z + 1.0;
    let span = hi.z - lo.z + 2.0;
    let mut stands: Vec<Vec<f32>> = vec![Vec::new(); grid.len()];
    let mut hits = Vec::new();
    for (i, s) in stands.iter_mut().enumerate() {
        let c = grid.center_of(i);
        hits.clear();
        bvh.cast_all(Vec3::new(c.x, c.y, top), Vec3::NEG_Z, span, &mut hits);
        hits.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut above = f32::INFINITY; // height of the nearest crossing above
        let mut k = 0;
        while k < hits.len() {
            let z = top - hits[k].0;
            // Coincident crossings (shared edges, doubled faces) count once; any flat one makes the place flat.
            let mut flat = false;
            while k < hits.len() && top - hits[k].0 > z - 1e-3 {
                flat |= normals[hits[k].1 as usize].z >= cos_slope;
                k += 1;
            }
            if flat && above - z >= opts.agent_height {
                s.push(z);
            }
            above = z;
        }
    }
    stands
}

/// The connected sets of standing places (8-neighbours within `max_climb`), in order of discovery.
fn connected_levels(grid: &Grid, stands: &[Vec<f32>], opts: &NavOptions) -> Vec<LevelCells> {
    let mut offset = Vec::with_capacity(grid.len() + 1);
    let mut total = 0usize;
    for s in stands {
        offset.push(total);
        total += s.len();
    }
    offset.push(total);
    let mut label = vec![u32::MAX; total];
    let mut levels: Vec<LevelCells> = Vec::new();
    let mut queue = Vec::new();
    for i in 0..grid.len() {
        for k in 0..stands[i].len() {
            if label[offset[i] + k] != u32::MAX {
                continue;
            }
            let id = levels.len() as u32;
            label[offset[i] + k] = id;
            queue.clear();
            queue.push((i, k));
            let (mut cells, mut heights) = (Vec::new(), Vec::new());
            while let Some((ci, ck)) = queue.pop() {
                let z = stands[ci][ck];
                cells.push(ci);
                heights.push(z);
                for (j, _) in grid.neighbours8(ci) {
                    for (jk, &zj) in stands[j].iter().enumerate() {
                        if (zj - z).abs() <= opts.max_climb && label[offset[j] + jk] == u32::MAX {
                            label[offset[j] + jk] = id;
                            queue.push((j, jk));
                        }
                    }
                }
            }
            levels.push((cells, heights));
        }
    }
    levels
}

/// Each level's size and median height with its index in `levels`, largest first (then lowest).
fn summarize_levels(levels: &[LevelCells], opts: &NavOptions) -> Vec<(Level, usize)> {
    let mut summary: Vec<(Level, usize)> = levels
        .iter()
        .enumerate()
        .map(|(id, (cells, h))| {
            let mut h = h.clone();
            h.sort_by(f32::total_cmp);
            (
                Level {
                    cells: cells.len(),
                    area_m2: cells.len() as f32 * opts.resolution * opts.resolution,
                    height: h[h.len() / 2],
                },
                id,
            )
        })
        .collect();
    summary.sort_by(|a, b| b.0.cells.cmp(&a.0.cells).then(a.0.height.total_cmp(&b.0.height)));
    summary
}

/// The index in `summary` of the level to map: at `opts.floor_height`, else the lowest large one.
fn choose_level(
    path: &Path,
    summary: &[(Level, usize)],
    opts: &NavOptions,
) -> Result<usize, EnvError> {
    Ok(match opts.floor_height {
        // The largest level within a step of the height (rooms behind closed doors are levels
        // of their own at the same height); else the nearest within LEVEL_MATCH: a navmesh's
        // points sit above the surface they stand on (habitat-sim's by about 0.18 m on van-gogh-room).
        Some(f) => summary
            .iter()
            .position(|(l, _)| (l.height - f).abs() <= opts.max_climb)
            .or_else(|| {
                summary
                    .iter()
                    .enumerate()
                    .filter(|(_, (l, _))| (l.height - f).abs() <= LEVEL_MATCH)
                    .min_by(|a, b| (a.1.0.height - f).abs().total_cmp(&(b.1.0.height - f).abs()))
                    .map(|(k, _)| k)
            })
            .ok_or_else(|| EnvError::NoLevel {
                path: path.to_path_buf(),
                height: f,
                levels: heights_list(summary),
            })?,
        None => {
            let big = summary[0].0.cells / 4;
            summary
                .iter()
                .enumerate()
                .filter(|(_, (l, _))| l.cells >= big)
                .min_by(|a, b| a.1.0.height.total_cmp(&b.1.0.height))
                .map(|(k, _)| k)
                .unwrap_or(0)
        }
    })
}

/// Cells off the level (NaN `height`) or with some triangle part in the body's band above them.
fn blocked_cells(mesh: &TriMesh, grid: &Grid, height: &[f32], opts: &NavOptions) -> Vec<bool> {
    let mut blocked: Vec<bool> = height.iter().map(|h| h.is_nan()).collect();
    let mut poly = Vec::with_capacity(16);
    let mut tmp = Vec::with_capacity(16);
    for t in 0..mesh.triangles.len() {
        let tri = mesh.triangle(t);
        let (tlo, thi) = (tri[0].min(tri[1]).min(tri[2]), tri[0].max(tri[1]).max(tri[2]));
        let Some((x0, y0)) = cell_clamped(grid, Vec2::new(tlo.x, tlo.y)) else { continue };
        let Some((x1, y1)) = cell_clamped(grid, Vec2::new(thi.x, thi.y)) else { continue };
        for y in y0..=y1 {
            for x in x0..=x1 {
                let i = grid.index(x, y);
                if blocked[i] {
                    continue;
                }
                let h = height[i];
                let (band_lo, band_hi) = (h + opts.max_climb, h + opts.agent_height);
                if thi.z <= band_lo || tlo.z >= band_hi {
                    continue;
                }
                let c0 = grid.origin + Vec2::new(x as f32, y as f32) * grid.resolution;
                if let Some((zmin, zmax)) =
                    clip_z_range(&tri, c0, c0 + Vec2::splat(grid.resolution), &mut poly, &mut tmp)
                    && zmax > band_lo
                    && zmin < band_hi
                {
                    blocked[i] = true;
                }
            }
        }
    }
    blocked
}

fn cell_clamped(g: &Grid, p: Vec2) -> Option<(usize, usize)> {
    let c = ((p - g.origin) / g.resolution).floor();
    if !c.is_finite() {
        return None;
    }
    Some(((c.x.max(0.0) as usize).min(g.width - 1), (c.y.max(0.0) as usize).min(g.height - 1)))
}

/// The z range of triangle `tri` over the square `[lo, hi]` in x, y, or `None`
/// when they do not overlap (Sutherland–Hodgman clipping against the four sides).
fn clip_z_range(
    tri: &[Vec3; 3],
    lo: Vec2,
    hi: Vec2,
    poly: &mut Vec<Vec3>,
    tmp: &mut Vec<Vec3>,
) -> Option<(f32, f32)> {
    poly.clear();
    poly.extend_from_slice(tri);
    for (axis, bound, keep_below) in
        [(0usize, lo.x, false), (0, hi.x, true), (1, lo.y, false), (1, hi.y, true)]
    {
        tmp.clear();
        let n = poly.len();
        if n == 0 {
            return None;
        }
        let inside = |p: &Vec3| if keep_below { p[axis] <= bound } else { p[axis] >= bound };
        for k in 0..n {
            let (a, b) = (poly[k], poly[(k + 1) % n]);
            let (ia, ib) = (inside(&a), inside(&b));
            if ia {
                tmp.push(a);
            }
            if ia != ib {
                let t = (bound - a[axis]) / (b[axis] - a[axis]);
                tmp.push(a + (b - a) * t);
            }
        }
        std::mem::swap(poly, tmp);
    }
    if poly.is_empty() {
        return None;
    }
    Some(poly.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), p| (l.min(p.z), h.max(p.z))))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn boxes(list: &[(Vec3, Vec3)]) -> TriMesh {
        let mut m = TriMesh::default();
        for &(lo, hi) in list {
            let i = m.vertices.len() as u32;
            for k in 0..8 {
                m.vertices.push(Vec3::new(
                    if k & 1 == 0 { lo.x } else { hi.x },
                    if k & 2 == 0 { lo.y } else { hi.y },
                    if k & 4 == 0 { lo.z } else { hi.z },
                ));
            }
            // Outward faces, counter-clockwise seen from outside.
            for f in
                [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
            {
                m.triangles.push([i + f[0], i + f[1], i + f[2]]);
                m.triangles.push([i + f[0], i + f[2], i + f[3]]);
            }
        }
        m
    }

    /// A 4 × 3 m room: a floor slab, a ceiling slab at 2.5 m, a thin post, a
    /// table (top at 0.75 m), a 0.1 m rug (stepped over) and a raised 0.6 m
    /// platform (its own level: too high to climb, clear above).
    fn room() -> TriMesh {
        boxes(&[
            (Vec3::new(0.0, 0.0, -0.1), Vec3::new(4.0, 3.0, 0.0)),
            (Vec3::new(0.0, 0.0, 2.5), Vec3::new(4.0, 3.0, 2.6)),
            (Vec3::new(1.01, 1.01, 0.0), Vec3::new(1.03, 1.03, 2.5)),
            (Vec3::new(2.0, 0.5, 0.7), Vec3::new(3.0, 1.5, 0.75)),
            (Vec3::new(0.2, 2.0, 0.0), Vec3::new(1.0, 2.8, 0.1)),
            (Vec3::new(3.0, 2.0, 0.0), Vec3::new(4.0, 3.0, 0.6)),
        ])
    }

    #[test]
    fn box_faces_wind_outwards() {
        let m = boxes(&[(Vec3::ZERO, Vec3::ONE)]);
        for t in 0..m.triangles.len() {
            let [a, b, c] = m.triangle(t);
            let n = (b - a).cross(c - a);
            assert!(n.dot((a + b + c) / 3.0 - Vec3::splat(0.5)) > 0.0, "triangle {t}");
        }
    }

    #[test]
    fn floor_obstacles_and_levels_of_a_box_room() {
        let m = room();
        let bvh = Bvh::new(&m);
        let f = FloorMap::new(Path::new("room"), &m, &bvh, &NavOptions::default()).unwrap();
        assert!(f.floor.abs() < 0.11, "floor {}", f.floor);
        let at = |x: f32, y: f32| f.grid.cell_index(Vec2::new(x, y)).unwrap();
        assert!(!f.blocked[at(0.5, 0.5)], "open floor");
        assert!(f.blocked[at(1.02, 1.02)], "the 2 cm post, between cell centres, blocks its cell");
        assert!(f.blocked[at(2.5, 1.0)], "under the table");
        assert!(!f.blocked[at(0.6, 2.4)], "the rug is stepped over");
        assert!((f.height[at(0.6, 2.4)] - 0.1).abs() < 1e-4);
        assert!(f.blocked[at(3.5, 2.5)], "the platform is another level");
        // Levels: the floor (with the rug), the platform top; the ceiling's top is the largest, but higher.
        assert!(f.levels.len() >= 3, "{:?}", f.levels);
        let platform =
            f.levels.iter().find(|l| (l.height - 0.6).abs() < 1e-3).expect("platform level");
        assert!((platform.area_m2 - 1.0).abs() < 0.15, "{platform:?}");
        // Asking for the platform's height picks it.
        let p = FloorMap::new(
            Path::new("room"),
            &m,
            &bvh,
            &NavOptions { floor_height: Some(0.6), ..NavOptions::default() },
        )
        .unwrap();
        assert!(!p.blocked[at(3.5, 2.5)] && p.blocked[at(0.5, 0.5)]);
        // Rectangles cover exactly the blocked cells.
        let rects = f.blocked_rectangles();
        for i in 0..f.grid.len() {
            let c = f.grid.center_of(i);
            let inside =
                rects.iter().any(|(lo, hi)| c.x > lo.x && c.y > lo.y && c.x < hi.x && c.y < hi.y);
            assert_eq!(inside, f.blocked[i], "cell {i} at {c}");
        }
        assert!(rects.len() < f.blocked.iter().filter(|&&b| b).count() / 4);
    }

    #[test]
    fn a_mesh_without_a_floor_is_refused() {
        // Two walls and nothing to stand on.
        let mut m = boxes(&[(Vec3::ZERO, Vec3::splat(0.5))]);
        m.triangles.retain(|t| {
            let [a, b, c] = [t[0], t[1], t[2]].map(|i| m.vertices[i as usize]);
            (b - a).cross(c - a).z.abs() < 1e-6
        });
        let e = FloorMap::new(Path::new("box"), &m, &Bvh::new(&m), &NavOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("no floor"), "{e}");
        let m = room();
        let e = FloorMap::new(
            Path::new("box"),
            &m,
            &Bvh::new(&m),
            &NavOptions { floor_height: Some(1.3), ..NavOptions::default() },
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("no walkable level at height 1.30"), "{e}");
    }
}
