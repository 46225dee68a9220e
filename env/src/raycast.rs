//! Ray casting against triangle meshes: a bounding volume hierarchy built
//! with the binned surface-area heuristic, and z-depth frames of a pinhole
//! camera with a horizontal optical axis (DESIGN §3, "Depth").
//!
//! Primary rays are cast in 2 × 2 packets: the four rays of a quad share
//! one traversal, so a node is fetched once for four rays and rejected only
//! when all four miss it or all four already have a nearer hit. Box tests
//! are slab tests with precomputed inverse directions; triangle tests are
//! Möller–Trumbore in `f32` (errors of a few micrometres at 10 m, far below
//! the millimetre tolerance). Rays are not normalised: the ray of pixel
//! (u, v) is `forward + x_u·right + y_v·up`, so its parameter *is* the
//! z-depth.

mod build;

use glam::{Vec2, Vec3};

use crate::mesh::TriMesh;
use crate::render::Cylinder;

/// A BVH node: bounds, then either two children (`count == 0`, the left at
/// `first`, the right at `first + 1`) or a leaf of `count` triangles from
/// `first` in the reordered triangle list.
#[derive(Debug, Clone, Copy)]
struct Node {
    lo: Vec3,
    first: u32,
    hi: Vec3,
    count: u32,
}

/// One triangle for the intersection test: a corner and two edges.
#[derive(Debug, Clone, Copy)]
struct Tri {
    v0: Vec3,
    e1: Vec3,
    e2: Vec3,
}

/// Most triangles in a leaf.
const LEAF: usize = 4;
const BINS: usize = 12;

/// A triangle mesh prepared for ray queries. Immutable; `Send + Sync`.
#[derive(Debug, Clone)]
pub struct Bvh {
    nodes: Vec<Node>,
    tris: Vec<Tri>,
    /// Index into the source mesh of each reordered triangle.
    order: Vec<u32>,
}

impl Bvh {
    /// Builds the hierarchy over every triangle of `mesh`.
    pub fn new(mesh: &TriMesh) -> Bvh {
        build::build(mesh)
    }

    /// Number of triangles.
    pub fn len(&self) -> usize {
        self.tris.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tris.is_empty()
    }

    /// Bounds of the whole mesh.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        (self.nodes[0].lo, self.nodes[0].hi)
    }

    /// Front-to-back traversal for nearest hits: `enter(node, state)` is the
    /// entry parameter of the query into a node's box (∞ to skip it), `leaf`
    /// tests one triangle (its index in the reordered list) and updates the
    /// state. The nearer child is visited first; a deferred child is skipped
    /// when the hits found meanwhile are all nearer than its box.
    #[inline(always)]
    fn traverse<S>(
        &self,
        state: &mut S,
        enter: impl Fn(&Node, &S) -> f32,
        leaf: impl Fn(&Tri, u32, &mut S),
    ) {
        let mut stack = [0u32; 64];
        let mut sp = 0usize;
        let mut ni = 0u32;
        loop {
            let node = &self.nodes[ni as usize];
            if node.count > 0 {
                for k in node.first..node.first + node.count {
                    leaf(&self.tris[k as usize], k, state);
                }
            } else {
                let (a, b) = (node.first, node.first + 1);
                let ta = enter(&self.nodes[a as usize], state);
                let tb = enter(&self.nodes[b as usize], state);
                let (near, far, tn, tf) = if ta <= tb { (a, b, ta, tb) } else { (b, a, tb, ta) };
                if tn < f32::INFINITY {
                    if tf < f32::INFINITY && sp < stack.len() {
                        stack[sp] = far;
                        sp += 1;
                    }
                    ni = near;
                    continue;
                }
            }
            // Pop the next node that may still hold a nearer hit.
            loop {
                if sp == 0 {
                    return;
                }
                sp -= 1;
                ni = stack[sp];
                if enter(&self.nodes[ni as usize], state) < f32::INFINITY {
                    break;
                }
            }
        }
    }

    /// The nearest hit of the ray `o + t·d`, `0 < t < t_max`: `(t, source
    /// triangle index)`.
    pub fn cast(&self, o: Vec3, d: Vec3, t_max: f32) -> Option<(f32, u32)> {
        let inv = d.recip();
        let mut state = (t_max, None::<u32>);
        self.traverse(
            &mut state,
            |node, s| slab(node, o, inv, s.0),
            |tri, k, s| {
                let t = intersect(tri, o, d);
                if t < s.0 {
                    *s = (t, Some(k));
                }
            },
        );
        state.1.map(|k| (state.0, self.order[k as usize]))
    }

    /// Every crossing of the ray `o + t·d`, `0 < t < t_max`, appended to
    /// `out` as `(t, source triangle index)` in no particular order.
    pub fn cast_all(&self, o: Vec3, d: Vec3, t_max: f32, out: &mut Vec<(f32, u32)>) {
        let inv = d.recip();
        let mut stack = [0u32; 64];
        let mut sp = 1usize;
        while sp > 0 {
            sp -= 1;
            let node = &self.nodes[stack[sp] as usize];
            if slab(node, o, inv, t_max) == f32::INFINITY {
                continue;
            }
            if node.count > 0 {
                for k in node.first..node.first + node.count {
                    let t = intersect(&self.tris[k as usize], o, d);
                    if t < t_max {
                        out.push((t, self.order[k as usize]));
                    }
                }
            } else if sp + 2 <= stack.len() {
                stack[sp] = node.first;
                stack[sp + 1] = node.first + 1;
                sp += 2;
            }
        }
    }

    /// Nearest hits of four rays sharing an origin: `t[i]` stays at its
    /// initial value where ray `i` hits nothing nearer.
    fn cast4(&self, o: Vec3, d: &[Vec3; 4], t: &mut [f32; 4]) {
        let inv = d.map(Vec3::recip);
        self.traverse(
            t,
            |node, t| slab4(node, o, &inv, t),
            |tri, _, t| {
                for i in 0..4 {
                    let h = intersect(tri, o, d[i]);
                    if h < t[i] {
                        t[i] = h;
                    }
                }
            },
        );
    }

    /// Every hit of the ray against every triangle, no hierarchy: the
    /// reference the tests compare [`Bvh::cast`] with.
    pub fn cast_brute_force(mesh: &TriMesh, o: Vec3, d: Vec3, t_max: f32) -> Option<(f32, u32)> {
        let mut best: Option<(f32, u32)> = None;
        for k in 0..mesh.triangles.len() {
            let [a, b, c] = mesh.triangle(k);
            let t = intersect(&Tri { v0: a, e1: b - a, e2: c - a }, o, d);
            if t < t_max && best.is_none_or(|(bt, _)| t < bt) {
                best = Some((t, k as u32));
            }
        }
        best
    }
}

/// Entry parameter of the ray into `node`'s box, or ∞ when it misses or
/// enters at or beyond `limit`.
#[inline(always)]
fn slab(node: &Node, o: Vec3, inv: Vec3, limit: f32) -> f32 {
    let t0 = (node.lo - o) * inv;
    let t1 = (node.hi - o) * inv;
    let tmin = t0.min(t1);
    let tmax = t0.max(t1);
    // NaN (0 · ∞ on a slab face) compares false in max/min and is ignored by glam's min/max fallbacks.
    let enter = tmin.max_element().max(0.0);
    let exit = tmax.min_element().min(limit);
    if enter <= exit { enter } else { f32::INFINITY }
}

/// The smallest entry parameter of four rays into `node`'s box, each
/// limited by its own current hit; ∞ when none enters.
#[inline(always)]
fn slab4(node: &Node, o: Vec3, inv: &[Vec3; 4], limit: &[f32; 4]) -> f32 {
    let (lo, hi) = (node.lo - o, node.hi - o);
    let mut best = f32::INFINITY;
    for i in 0..4 {
        let t0 = lo * inv[i];
        let t1 = hi * inv[i];
        let enter = t0.min(t1).max_element().max(0.0);
        let exit = t0.max(t1).min_element().min(limit[i]);
        if enter <= exit && enter < best {
            best = enter;
        }
    }
    best
}

/// Möller–Trumbore: the ray parameter of the hit, ∞ on a miss (both faces count).
#[inline(always)]
fn intersect(tri: &Tri, o: Vec3, d: Vec3) -> f32 {
    let p = d.cross(tri.e2);
    let det = tri.e1.dot(p);
    if det.abs() < 1e-12 {
        return f32::INFINITY;
    }
    let inv = 1.0 / det;
    let s = o - tri.v0;
    let u = s.dot(p) * inv;
    if !(0.0..=1.0).contains(&u) {
        return f32::INFINITY;
    }
    let q = s.cross(tri.e1);
    let v = d.dot(q) * inv;
    if v < 0.0 || u + v > 1.0 {
        return f32::INFINITY;
    }
    let t = tri.e2.dot(q) * inv;
    if t > 0.0 { t } else { f32::INFINITY }
}

/// A pinhole view with a horizontal optical axis: `width × height` pixels,
/// square pixels with focal length `focal` (pixels), the eye at `eye`,
/// looking along `yaw` (world, counter-clockwise from +x).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    pub width: usize,
    pub height: usize,
    pub focal: f32,
    pub eye: Vec3,
    pub yaw: f32,
    pub max_depth: f32,
}

impl View {
    /// A view with horizontal field of view `hfov` (radians).
    pub fn with_hfov(
        width: usize,
        height: usize,
        hfov: f32,
        eye: Vec3,
        yaw: f32,
        max_depth: f32,
    ) -> View {
        View { width, height, focal: width as f32 * 0.5 / (hfov * 0.5).tan(), eye, yaw, max_depth }
    }

    /// The (unnormalised, unit forward component) ray of pixel (row `v`, column `u`).
    pub fn ray(&self, v: usize, u: usize) -> Vec3 {
        let (fwd, right) = self.axes();
        let (x, y) = (self.slope_x(u), self.slope_y(v));
        fwd + right * x + Vec3::Z * y
    }

    /// Rightward slope of column `u`'s rays, per unit of forward distance.
    fn slope_x(&self, u: usize) -> f32 {
        (u as f32 + 0.5 - self.width as f32 * 0.5) / self.focal
    }

    /// Upward slope of row `v`'s rays (row 0 at the top).
    fn slope_y(&self, v: usize) -> f32 {
        (self.height as f32 * 0.5 - v as f32 - 0.5) / self.focal
    }

    fn axes(&self) -> (Vec3, Vec3) {
        let (s, c) = self.yaw.sin_cos();
        (Vec3::new(c, s, 0.0), Vec3::new(s, -c, 0.0))
    }
}

/// Vertical cylinders (humans, robots) standing on the floor at `floor`.
fn cylinder_t(c: &Cylinder, floor: f32, o: Vec3, d: Vec3) -> f32 {
    let (p, dd) = (Vec2::new(o.x, o.y) - c.center, Vec2::new(d.x, d.y));
    let a = dd.length_squared();
    if a == 0.0 {
        return f32::INFINITY;
    }
    let b = p.dot(dd);
    let cc = p.length_squared() - c.radius * c.radius;
    let disc = b * b - a * cc;
    if disc < 0.0 {
        return f32::INFINITY;
    }
    let sq = disc.sqrt();
    let (t_in, t_out) = ((-b - sq) / a, (-b + sq) / a);
    if t_out <= 0.0 {
        return f32::INFINITY;
    }
    let (z0, z1) = (floor, floor + c.height);
    // The side wall.
    if t_in > 0.0 {
        let z = o.z + d.z * t_in;
        if (z0..=z1).contains(&z) {
            return t_in;
        }
    }
    // The top or bottom cap.
    if d.z != 0.0 {
        for zc in [z1, z0] {
            let t = (zc - o.z) / d.z;
            if t > t_in.max(0.0) && t < t_out {
                return t;
            }
        }
    }
    f32::INFINITY
}

/// Renders z-depth of `bvh` (and `dynamic` cylinders standing on `floor`)
/// for `view` into `out` (row-major, `width × height`), each value times
/// `scale`; misses read `max_depth`.
///
/// # Panics
/// When `out.len() != width · height`.
pub fn render(
    bvh: &Bvh,
    view: &View,
    floor: f32,
    dynamic: &[Cylinder],
    out: &mut [f32],
    scale: f32,
) {
    let (w, h) = (view.width, view.height);
    assert_eq!(out.len(), w * h, "depth buffer must hold width × height values");
    let (fwd, right) = view.axes();
    let md = view.max_depth;
    // Cylinders in front of the camera within range (a cheap cull).
    let cyl: Vec<&Cylinder> = dynamic
        .iter()
        .filter(|c| {
            let rel = c.center - Vec2::new(view.eye.x, view.eye.y);
            let ahead = rel.dot(Vec2::new(fwd.x, fwd.y));
            ahead > -c.radius && ahead < md + c.radius
        })
        .collect();
    let xs: Vec<f32> = (0..w).map(|u| view.slope_x(u)).collect();
    let ys: Vec<f32> = (0..h).map(|v| view.slope_y(v)).collect();
    let o = view.eye;
    let mut v = 0;
    while v < h {
        let v1 = (v + 1).min(h - 1);
        let mut u = 0;
        while u < w {
            let u1 = (u + 1).min(w - 1);
            let px = [(v, u), (v, u1), (v1, u), (v1, u1)];
            let d = px.map(|(pv, pu)| fwd + right * xs[pu] + Vec3::Z * ys[pv]);
            let mut t = [md; 4];
            bvh.cast4(o, &d, &mut t);
            for i in 0..4 {
                for c in &cyl {
                    let tc = cylinder_t(c, floor, o, d[i]);
                    if tc < t[i] {
                        t[i] = tc;
                    }
                }
                let (pv, pu) = px[i];
                out[pv * w + pu] = t[i].min(md) * scale;
            }
            u += 2;
        }
        v += 2;
    }
}

/// Up to `n` camera poses `(eye, yaw)` inside the mesh, seeded: over a
/// floor (the surface under a point near the bottom of the mesh), with free
/// space from the floor to `eye_height` above it and a ceiling above the
/// eye where the mesh has ceilings (a mesh without them, such as a stage or
/// a cut-away room, gets poses over its floor).
pub fn interior_poses(bvh: &Bvh, n: usize, eye_height: f32, seed: u64) -> Vec<(Vec3, f32)> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (lo, hi) = bvh.bounds();
    let (mut covered, mut open) = (Vec::new(), Vec::new());
    for _ in 0..200_000 {
        if covered.len() >= n {
            break;
        }
        let (x, y) = (rng.random_range(lo.x..=hi.x), rng.random_range(lo.y..=hi.y));
        let yaw = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
        // The floor: the first surface below a point 20 cm over the mesh's bottom.
        let probe = Vec3::new(x, y, lo.z + 0.2);
        let Some((t, _)) = bvh.cast(probe, Vec3::NEG_Z, 0.5) else { continue };
        let floor = probe.z - t;
        if bvh.cast(Vec3::new(x, y, floor + 0.02), Vec3::Z, eye_height + 0.1).is_some() {
            continue;
        }
        let eye = Vec3::new(x, y, floor + eye_height);
        if bvh.cast(eye, Vec3::Z, f32::INFINITY).is_some() {
            covered.push((eye, yaw));
        } else if open.len() < n {
            open.push((eye, yaw));
        }
    }
    if covered.len() < n / 2 {
        // Mostly open above: a stage or cut-away scene.
        covered.extend(open.into_iter().take(n - covered.len()));
    }
    covered
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_mesh() -> TriMesh {
        // A floor, a tilted panel and a box, some triangles tiny.
        let mut m = TriMesh::default();
        let mut quad = |a: Vec3, b: Vec3, c: Vec3, d: Vec3| {
            let i = m.vertices.len() as u32;
            m.vertices.extend([a, b, c, d]);
            m.triangles.push([i, i + 1, i + 2]);
            m.triangles.push([i, i + 2, i + 3]);
        };
        quad(
            Vec3::new(-5.0, -5.0, 0.0),
            Vec3::new(5.0, -5.0, 0.0),
            Vec3::new(5.0, 5.0, 0.0),
            Vec3::new(-5.0, 5.0, 0.0),
        );
        for k in 0..200 {
            let x = (k % 20) as f32 * 0.4 - 4.0;
            let y = (k / 20) as f32 * 0.9 - 4.5;
            let s = 0.05 + (k % 7) as f32 * 0.03;
            quad(
                Vec3::new(x, y, 0.2),
                Vec3::new(x + s, y, 0.4 + s),
                Vec3::new(x + s, y + s, 1.9),
                Vec3::new(x, y + s, 0.7),
            );
        }
        m
    }

    #[test]
    fn bvh_hits_equal_brute_force() {
        let m = grid_mesh();
        let bvh = Bvh::new(&m);
        assert_eq!(bvh.len(), m.triangles.len());
        let mut state = 12345u64;
        let mut rnd = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 33) as f32 / (1u64 << 31) as f32) * 2.0 - 1.0
        };
        for _ in 0..5000 {
            let o = Vec3::new(rnd() * 4.0, rnd() * 4.0, 0.5 + rnd().abs() * 2.0);
            let d = Vec3::new(rnd(), rnd(), rnd() * 0.8);
            let a = bvh.cast(o, d, 20.0);
            let b = Bvh::cast_brute_force(&m, o, d, 20.0);
            match (a, b) {
                (Some((ta, _)), Some((tb, _))) => assert!((ta - tb).abs() < 1e-5, "{ta} vs {tb}"),
                (None, None) => {}
                other => panic!("{other:?} at {o} {d}"),
            }
        }
    }

    #[test]
    fn packets_render_what_single_rays_see() {
        let m = grid_mesh();
        let bvh = Bvh::new(&m);
        // Odd sizes exercise the packets' edge rows and columns.
        let view = View::with_hfov(37, 21, 1.4, Vec3::new(0.3, -0.2, 1.1), 0.7, 10.0);
        let mut out = vec![0.0; 37 * 21];
        let cyl = [Cylinder { center: Vec2::new(1.5, 1.0), radius: 0.3, height: 1.7 }];
        render(&bvh, &view, 0.0, &cyl, &mut out, 1.0);
        for v in 0..21 {
            for u in 0..37 {
                let d = view.ray(v, u);
                let mut t = bvh.cast(view.eye, d, 10.0).map_or(10.0, |h| h.0);
                t = t.min(cylinder_t(&cyl[0], 0.0, view.eye, d)).min(10.0);
                assert!(
                    (out[v * 37 + u] - t).abs() < 1e-5,
                    "pixel ({v}, {u}): {} vs {t}",
                    out[v * 37 + u]
                );
            }
        }
    }
}
