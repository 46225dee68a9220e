//! Exact z-depth rendering of 2.5-D scenes (DESIGN §3, "Depth").
//!
//! Pinhole camera with a horizontal optical axis at `camera.height`; square
//! N×N image, row 0 at the top, column 0 at the left; each pixel holds the
//! z-depth (distance along the optical axis) of the surface seen through its
//! centre, in metres, clipped to `[0, max_depth]`.
//!
//! Because every solid is a vertical prism (or cylinder) standing on the
//! floor, one 2-D ray per column along `d_u = forward + x_u·right` (not
//! normalised, so its parameter `s` *is* the z-depth) finds everything the
//! column can see: the intervals `[s_in, s_out]` where it crosses solids,
//! front to back (overlapping solids are merged into their skyline). A
//! pixel ray of slope `y` rises as `c + s·y`; every solid covers one
//! contiguous run of rows adjacent to the rows already covered (its vertical
//! face, then its top), so a column costs O(N + hits). Columns are shaded
//! into a column-major scratch frame and transposed in tiles. Prisms are found with a uniform grid walked by DDA, stopping at the
//! first prism that reaches the ceiling; cylinders are culled per frame to
//! the columns they can cover.
//!
//! The floor and the ceiling exist only inside `[scene.min, scene.max]` (as in
//! the exported mesh): rays leaving the bounds without hitting anything read
//! `max_depth`. The camera is assumed to be inside the bounds.

use glam::Vec2;

use crate::EnvError;
use crate::scene::Scene;

mod accel;
mod mesh_renderer;

use accel::{CellGrid, Hit, ceil, floor, skyline, transpose};
pub use mesh_renderer::MeshRenderer;

/// The depth camera (DESIGN §3): square image, pinhole, horizontal axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Image side N in pixels (32–256 in use; anything ≥ 1 works).
    pub resolution: usize,
    /// Horizontal field of view, radians (default 90°).
    pub hfov: f32,
    /// Height of the optical centre above the floor, metres (default 1.25).
    pub height: f32,
    /// Depth values are clipped to `[0, max_depth]`, metres (default 10).
    pub max_depth: f32,
}

impl Default for Camera {
    fn default() -> Self {
        Camera { resolution: 128, hfov: std::f32::consts::FRAC_PI_2, height: 1.25, max_depth: 10.0 }
    }
}

impl Camera {
    /// Focal length in pixels, `(N/2) / tan(hfov/2)`.
    pub fn focal(&self) -> f32 {
        self.resolution as f32 * 0.5 / (self.hfov * 0.5).tan()
    }

    /// Camera-frame slopes `(x, y)` of the centre ray of pixel (row `v`,
    /// column `u`): `x` to the right, `y` up, per unit of forward distance.
    pub fn pixel_slopes(&self, v: usize, u: usize) -> (f32, f32) {
        let (n, f) = (self.resolution as f32, self.focal());
        ((u as f32 + 0.5 - n * 0.5) / f, (n * 0.5 - v as f32 - 0.5) / f)
    }

    /// Checks the ranges (resolution 1–4096, hfov in (0, π), positive
    /// height and max depth).
    pub fn validate(&self) -> Result<(), EnvError> {
        if !(1..=4096).contains(&self.resolution) {
            return Err(EnvError::config(
                "camera.resolution",
                format!("{} not in 1..=4096", self.resolution),
            ));
        }
        if !(self.hfov > 0.0 && self.hfov < std::f32::consts::PI) {
            return Err(EnvError::config(
                "camera.hfov",
                format!("{} rad not in (0, π)", self.hfov),
            ));
        }
        if !(self.height > 0.0 && self.height.is_finite()) {
            return Err(EnvError::config("camera.height", format!("{} must be > 0", self.height)));
        }
        if !(self.max_depth > 0.0 && self.max_depth.is_finite()) {
            return Err(EnvError::config(
                "camera.max_depth",
                format!("{} must be > 0", self.max_depth),
            ));
        }
        Ok(())
    }
}

/// A dynamic vertical cylinder (a human, a robot) standing on the floor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cylinder {
    /// Axis position on the floor, metres.
    pub center: Vec2,
    /// Radius, metres (humans 0.3).
    pub radius: f32,
    /// Height above the floor, metres (humans 1.7); clipped to the ceiling.
    pub height: f32,
}

/// One static prism: its edge half-planes `planes[start..end]` and height.
#[derive(Debug, Clone, Copy)]
struct PrismRef {
    start: u32,
    end: u32,
    height: f32,
    /// Reaches the ceiling: nothing behind it is visible.
    blocking: bool,
}

/// A cylinder of this frame with the columns it may cover.
#[derive(Debug, Clone, Copy)]
struct FrameCyl {
    center: Vec2,
    r2: f32,
    height: f32,
    u_lo: usize,
    u_hi: usize,
}

/// Per-caller scratch space: reuse one per thread/env so that rendering
/// allocates nothing in steady state.
#[derive(Debug, Clone, Default)]
pub struct RenderScratch {
    stamp: Vec<u32>,
    counter: u32,
    hits: Vec<Hit>,
    cyls: Vec<FrameCyl>,
    events: Vec<f32>,
    segs: Vec<Hit>,
    /// The frame, column-major.
    cols: Vec<f32>,
}

impl RenderScratch {
    /// Empty scratch; it grows on first use.
    pub fn new() -> Self {
        Self::default()
    }
}

/// The depth renderer of a scene: exact prism rendering for procedural
/// scenes and ROS maps, BVH ray casting for meshes. Both take the same
/// camera, dynamic cylinders and conventions (z-depth, clipped to
/// `max_depth`, row 0 on top).
#[derive(Debug)]
pub enum SceneRenderer {
    Prisms(DepthRenderer),
    Mesh(MeshRenderer),
}

impl SceneRenderer {
    pub fn camera(&self) -> &Camera {
        match self {
            SceneRenderer::Prisms(r) => r.camera(),
            SceneRenderer::Mesh(r) => r.camera(),
        }
    }

    /// See [`DepthRenderer::render`].
    pub fn render(
        &self,
        position: Vec2,
        yaw: f32,
        dynamic: &[Cylinder],
        scratch: &mut RenderScratch,
        out: &mut [f32],
    ) {
        self.render_scaled(position, yaw, dynamic, scratch, out, 1.0);
    }

    /// See [`DepthRenderer::render_scaled`].
    pub fn render_scaled(
        &self,
        position: Vec2,
        yaw: f32,
        dynamic: &[Cylinder],
        scratch: &mut RenderScratch,
        out: &mut [f32],
        scale: f32,
    ) {
        match self {
            SceneRenderer::Prisms(r) => {
                r.render_scaled(position, yaw, dynamic, scratch, out, scale)
            }
            SceneRenderer::Mesh(r) => r.render_scaled(position, yaw, dynamic, out, scale),
        }
    }
}

/// Renders depth images of one scene with one camera. Immutable after
/// construction: share it behind an `Arc` (it is `Send + Sync`).
#[derive(Debug, Clone)]
pub struct DepthRenderer {
    camera: Camera,
    ceiling: f32,
    min: Vec2,
    max: Vec2,
    focal: f32,
    /// Camera-frame x slope per column.
    col_x: Vec<f32>,
    /// 1 / y slope per row (for top faces).
    row_inv_y: Vec<f32>,
    /// Floor / ceiling / void depth per row ignoring all solids, clipped.
    row_base: Vec<f32>,
    prisms: Vec<PrismRef>,
    /// Edge half-planes `(nx, ny, o)`: inside when `nx·x + ny·y ≤ o`.
    planes: Vec<[f32; 3]>,
    grid: CellGrid,
}

impl DepthRenderer {
    /// Prepares the renderer for `scene` (prism half-planes and the grid).
    ///
    /// # Panics
    /// When `camera` fails [`Camera::validate`].
    pub fn new(scene: &Scene, camera: Camera) -> DepthRenderer {
        if let Err(e) = camera.validate() {
            panic!("DepthRenderer::new: {e}");
        }
        let ceiling = scene.ceiling_height;
        let mut prisms = Vec::with_capacity(scene.prisms.len());
        let mut planes = Vec::new();
        for p in &scene.prisms {
            let start = planes.len() as u32;
            let n = p.footprint.len();
            for i in 0..n {
                let (a, b) = (p.footprint[i], p.footprint[(i + 1) % n]);
                let e = b - a;
                let nrm = Vec2::new(e.y, -e.x);
                if nrm.length_squared() > 0.0 {
                    let nrm = nrm.normalize();
                    planes.push([nrm.x, nrm.y, nrm.dot(a)]);
                }
            }
            let height = p.height.min(ceiling);
            prisms.push(PrismRef {
                start,
                end: planes.len() as u32,
                height,
                blocking: height >= ceiling,
            });
        }
        let grid = CellGrid::build(scene);
        let n = camera.resolution;
        let focal = camera.focal();
        let half = n as f32 * 0.5;
        let col_x = (0..n).map(|u| (u as f32 + 0.5 - half) / focal).collect();
        let (c, md) = (camera.height, camera.max_depth);
        let mut row_inv_y = Vec::with_capacity(n);
        let mut row_base = Vec::with_capacity(n);
        for v in 0..n {
            let y = (half - v as f32 - 0.5) / focal;
            row_inv_y.push(1.0 / y);
            let d = if y < 0.0 {
                c / -y
            } else if y > 0.0 {
                (ceiling - c) / y
            } else {
                md
            };
            row_base.push(d.clamp(0.0, md));
        }
        DepthRenderer {
            camera,
            ceiling,
            min: scene.min,
            max: scene.max,
            focal,
            col_x,
            row_inv_y,
            row_base,
            prisms,
            planes,
            grid,
        }
    }

    /// The camera this renderer was built for.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// Renders the view from `position` (floor coordinates) looking along
    /// `yaw` into `out` (length N·N, row-major, metres), with the `dynamic`
    /// cylinders of this frame. Allocation-free once `scratch` has grown.
    ///
    /// # Panics
    /// When `out.len() != N·N`.
    pub fn render(
        &self,
        position: Vec2,
        yaw: f32,
        dynamic: &[Cylinder],
        scratch: &mut RenderScratch,
        out: &mut [f32],
    ) {
        self.render_scaled(position, yaw, dynamic, scratch, out, 1.0);
    }

    /// [`DepthRenderer::render`] with every value multiplied by `scale`
    /// (e.g. `1 / max_depth` for the policy's normalised depth) in the same pass.
    ///
    /// # Panics
    /// When `out.len() != N·N`.
    pub fn render_scaled(
        &self,
        position: Vec2,
        yaw: f32,
        dynamic: &[Cylinder],
        scratch: &mut RenderScratch,
        out: &mut [f32],
        scale: f32,
    ) {
        let n = self.camera.resolution;
        assert_eq!(out.len(), n * n, "depth buffer must hold resolution² values");
        scratch.cols.resize(n * n, 0.0);
        let (sin, cos) = yaw.sin_cos();
        let fwd = Vec2::new(cos, sin);
        let right = Vec2::new(sin, -cos);
        if scratch.stamp.len() < self.prisms.len() {
            scratch.stamp.resize(self.prisms.len(), 0);
        }
        self.cull_cylinders(position, fwd, right, dynamic, &mut scratch.cyls);
        let inside = position.cmpge(self.min).all() && position.cmple(self.max).all();
        for u in 0..n {
            let d = fwd + right * self.col_x[u];
            let s_void = if inside { self.bounds_exit(position, d) } else { f32::INFINITY };
            let s_limit = s_void.min(self.camera.max_depth);
            self.collect(position, d, u, s_limit, scratch);
            let hits = &mut scratch.hits;
            // Insertion sort: a handful of hits per column.
            for i in 1..hits.len() {
                let mut j = i;
                while j > 0 && hits[j - 1].s_in > hits[j].s_in {
                    hits.swap(j - 1, j);
                    j -= 1;
                }
            }
            // Overlapping solids (furniture against a wall, touching
            // boxes): shade their skyline, the max height along the ray.
            let mut reach = f32::NEG_INFINITY;
            let overlap = hits.iter().any(|h| {
                let o = h.s_in < reach;
                reach = reach.max(h.s_out);
                o
            });
            if overlap {
                skyline(hits, &mut scratch.events, &mut scratch.segs);
                let col = &mut scratch.cols[u * n..(u + 1) * n];
                col.copy_from_slice(&self.row_base);
                self.shade_column(&scratch.segs, s_void, col);
            } else {
                let col = &mut scratch.cols[u * n..(u + 1) * n];
                col.copy_from_slice(&self.row_base);
                self.shade_column(hits, s_void, col);
            }
        }
        transpose(&scratch.cols, out, n, scale);
    }

    /// The 2-D ray parameter at which `p + s·d` leaves the scene bounds.
    fn bounds_exit(&self, p: Vec2, d: Vec2) -> f32 {
        let tx = if d.x > 0.0 {
            (self.max.x - p.x) / d.x
        } else if d.x < 0.0 {
            (self.min.x - p.x) / d.x
        } else {
            f32::INFINITY
        };
        let ty = if d.y > 0.0 {
            (self.max.y - p.y) / d.y
        } else if d.y < 0.0 {
            (self.min.y - p.y) / d.y
        } else {
            f32::INFINITY
        };
        tx.min(ty)
    }

    /// Keeps the cylinders that may be visible, with their column ranges.
    fn cull_cylinders(
        &self,
        p: Vec2,
        fwd: Vec2,
        right: Vec2,
        dynamic: &[Cylinder],
        out: &mut Vec<FrameCyl>,
    ) {
        out.clear();
        let n = self.camera.resolution;
        let half = n as f32 * 0.5 - 0.5;
        for cy in dynamic {
            let (r, h) = (cy.radius, cy.height.min(self.ceiling));
            if !(r > 0.0 && h > 0.0) {
                continue;
            }
            let q = cy.center - p;
            let (z, xr) = (q.dot(fwd), q.dot(right));
            if z + r <= 0.0 || z - r > self.camera.max_depth {
                continue;
            }
            let (mut u_lo, mut u_hi) = (0, n - 1);
            let a = z * z - r * r;
            let k = z * z + xr * xr - r * r;
            if z > r && a > 1e-6 && k > 0.0 {
                // Column slopes x with |xr − x·z| ≤ r·√(1 + x²).
                let sq = r * k.sqrt();
                let (x1, x2) = ((z * xr - sq) / a, (z * xr + sq) / a);
                let lo = (x1 * self.focal + half).floor() - 1.0;
                let hi = (x2 * self.focal + half).ceil() + 1.0;
                if hi < 0.0 || lo > (n - 1) as f32 {
                    continue;
                }
                u_lo = lo.max(0.0) as usize;
                u_hi = (hi as usize).min(n - 1);
            }
            out.push(FrameCyl { center: cy.center, r2: r * r, height: h, u_lo, u_hi });
        }
    }

    /// Collects the hits of column `u` (ray `p + s·d`) with `s_in` below the
    /// first ceiling-high prism and below `s_limit`, unsorted.
    fn collect(&self, p: Vec2, d: Vec2, u: usize, s_limit: f32, scratch: &mut RenderScratch) {
        scratch.hits.clear();
        scratch.counter = scratch.counter.wrapping_add(1);
        if scratch.counter == 0 {
            scratch.stamp.fill(0);
            scratch.counter = 1;
        }
        let stamp_now = scratch.counter;
        let mut s_block = s_limit;
        let (stamp, hits) = (&mut scratch.stamp, &mut scratch.hits);
        self.grid.walk(p, d, |items| {
            for &id in items {
                let id = id as usize;
                if stamp[id] == stamp_now {
                    continue;
                }
                stamp[id] = stamp_now;
                let pr = self.prisms[id];
                let Some((s_in, s_out)) = self.clip_prism(&pr, p, d) else { continue };
                if s_in < s_block {
                    if pr.blocking {
                        s_block = s_in.max(0.0);
                    }
                    hits.push(Hit { s_in, s_out, height: pr.height, blocking: pr.blocking });
                }
            }
            s_block
        });
        for cy in scratch.cyls.iter().filter(|c| (c.u_lo..=c.u_hi).contains(&u)) {
            let q = p - cy.center;
            let a = d.length_squared();
            let b = q.dot(d);
            let disc = b * b - a * (q.length_squared() - cy.r2);
            if disc <= 0.0 {
                continue;
            }
            let sq = disc.sqrt();
            let (s_in, s_out) = ((-b - sq) / a, (-b + sq) / a);
            if s_out > 0.0 && s_in < s_block {
                scratch.hits.push(Hit { s_in, s_out, height: cy.height, blocking: false });
            }
        }
        scratch.hits.retain(|h| h.s_in <= s_block);
    }

    /// The interval `[s_in, s_out]` of `p + s·d` inside prism `pr`
    /// (Cyrus–Beck), if it reaches `s > 0`.
    fn clip_prism(&self, pr: &PrismRef, p: Vec2, d: Vec2) -> Option<(f32, f32)> {
        let (mut t0, mut t1) = (f32::NEG_INFINITY, f32::INFINITY);
        for &[nx, ny, o] in &self.planes[pr.start as usize..pr.end as usize] {
            let num = o - (nx * p.x + ny * p.y);
            let den = nx * d.x + ny * d.y;
            if den == 0.0 {
                if num < 0.0 {
                    return None;
                }
            } else {
                let t = num / den;
                if den < 0.0 {
                    if t > t0 {
                        t0 = t;
                    }
                } else if t < t1 {
                    t1 = t;
                }
            }
        }
        (t0 <= t1 && t1 > 0.0).then_some((t0, t1))
    }

    /// Shades one column (`col`, top to bottom, already holding the floor
    /// and ceiling) from the sorted `hits` and the void beyond the bounds
    /// at `s_void`.
    fn shade_column(&self, hits: &[Hit], s_void: f32, col: &mut [f32]) {
        let n = self.camera.resolution;
        let (c, f, md) = (self.camera.height, self.focal, self.camera.max_depth);
        let half = n as f32 * 0.5 - 0.5;
        let last = (n - 1) as f32;
        // Rows `>= vtop` are final.
        let mut vtop = n;
        for h in hits {
            let s0 = if h.s_in > 1e-6 { h.s_in } else { 1e-6 };
            let rise = h.height - c;
            // Rows v ≤ vb have not met the floor before s0.
            let vb = floor(half + c * f / s0);
            let upper = if rise < 0.0 { rise / h.s_out } else { rise / s0 };
            let v_start = ceil(half - upper * f).clamp(0.0, n as f32) as usize;
            if vb >= 0.0 {
                let v_end = ((if vb < last { vb } else { last }) as usize + 1).min(vtop); // exclusive
                if v_start < v_end {
                    let v_side =
                        (ceil(half - rise / s0 * f).max(0.0) as usize).clamp(v_start, v_end);
                    col[v_side..v_end].fill(if s0 < md { s0 } else { md });
                    for (d, inv_y) in
                        col[v_start..v_side].iter_mut().zip(&self.row_inv_y[v_start..v_side])
                    {
                        let t = rise * inv_y;
                        *d = if t < md { t } else { md };
                    }
                }
            }
            vtop = vtop.min(v_start);
            if h.blocking {
                return;
            }
        }
        if s_void < md {
            let s = s_void.max(1e-6);
            let v_start = ceil(half - (self.ceiling - c) / s * f).clamp(0.0, n as f32) as usize;
            let vb = floor(half + c * f / s);
            if vb >= 0.0 {
                let v_end = ((if vb < last { vb } else { last }) as usize + 1).min(vtop);
                if v_start < v_end {
                    col[v_start..v_end].fill(md);
                }
            }
        }
    }
}
