//! Building the [`Bvh`]: top down, each node split where the binned surface-area heuristic
//! over its triangles' centroids is cheapest.

use glam::Vec3;

use super::{BINS, Bvh, LEAF, Node, Tri};
use crate::mesh::TriMesh;

/// One SAH bin: its triangle count and the bounds of those triangles.
type Bin = (u32, Vec3, Vec3);

/// The best split found so far: `(cost, axis, first bin of the right side)`.
type Split = (f32, usize, usize);

/// Builds the hierarchy over every triangle of `mesh`.
pub(super) fn build(mesh: &TriMesh) -> Bvh {
    let n = mesh.triangles.len();
    let corners: Vec<[Vec3; 3]> = (0..n).map(|t| mesh.triangle(t)).collect();
    let prims = Prims::of(&corners);
    let mut order: Vec<u32> = (0..n as u32).collect();
    let mut nodes = Vec::with_capacity(2 * n.max(1));
    nodes.push(Node { lo: Vec3::ZERO, first: 0, hi: Vec3::ZERO, count: n as u32 });
    let mut stack = vec![0usize];
    while let Some(ni) = stack.pop() {
        let (first, count) = (nodes[ni].first as usize, nodes[ni].count as usize);
        let items = &mut order[first..first + count];
        let (clo, chi) = prims.fit(&mut nodes[ni], items);
        if count <= LEAF {
            continue;
        }
        let mid = prims.partition(items, clo, chi);
        if mid == 0 || mid == count {
            continue;
        }
        let left = nodes.len();
        nodes.push(Node { lo: Vec3::ZERO, first: first as u32, hi: Vec3::ZERO, count: mid as u32 });
        nodes.push(Node {
            lo: Vec3::ZERO,
            first: (first + mid) as u32,
            hi: Vec3::ZERO,
            count: (count - mid) as u32,
        });
        nodes[ni].first = left as u32;
        nodes[ni].count = 0;
        stack.push(left);
        stack.push(left + 1);
    }
    let tris = order
        .iter()
        .map(|&t| {
            let [a, b, c] = corners[t as usize];
            Tri { v0: a, e1: b - a, e2: c - a }
        })
        .collect();
    Bvh { nodes, tris, order }
}

/// Per source triangle: its centroid and bounds.
struct Prims {
    centroid: Vec<Vec3>,
    tlo: Vec<Vec3>,
    thi: Vec<Vec3>,
}

impl Prims {
    /// Centroids and bounds of triangles with these corners.
    fn of(corners: &[[Vec3; 3]]) -> Prims {
        let centroid: Vec<Vec3> = corners.iter().map(|c| (c[0] + c[1] + c[2]) / 3.0).collect();
        let (tlo, thi): (Vec<Vec3>, Vec<Vec3>) =
            corners.iter().map(|c| (c[0].min(c[1]).min(c[2]), c[0].max(c[1]).max(c[2]))).unzip();
        Prims { centroid, tlo, thi }
    }

    /// Sets `node`'s bounds to those of `items`; returns the bounds of their centroids.
    fn fit(&self, node: &mut Node, items: &[u32]) -> (Vec3, Vec3) {
        let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
        let (mut clo, mut chi) = (lo, hi);
        for &t in items.iter() {
            lo = lo.min(self.tlo[t as usize]);
            hi = hi.max(self.thi[t as usize]);
            clo = clo.min(self.centroid[t as usize]);
            chi = chi.max(self.centroid[t as usize]);
        }
        node.lo = lo;
        node.hi = hi;
        (clo, chi)
    }

    /// Reorders `items` (centroid bounds `clo`, `chi`) into the two sides of the cheapest
    /// split; returns the size of the left side.
    fn partition(&self, items: &mut [u32], clo: Vec3, chi: Vec3) -> usize {
        let count = items.len();
        // Binned SAH over the centroid bounds, every axis.
        let extent = chi - clo;
        let best = self.best_split(items, clo, extent);
        if best.0.is_finite() {
            let (axis, split) = (best.1, best.2);
            let k = BINS as f32 / extent[axis];
            let mut i = 0;
            for j in 0..count {
                let t = items[j] as usize;
                let b = (((self.centroid[t][axis] - clo[axis]) * k) as usize).min(BINS - 1);
                if b < split {
                    items.swap(i, j);
                    i += 1;
                }
            }
            i
        } else {
            // All centroids coincide: split the list in half.
            count / 2
        }
    }

    /// The cheapest split of `items` over every axis with a centroid extent; cost ∞ when none.
    fn best_split(&self, items: &[u32], clo: Vec3, extent: Vec3) -> Split {
        let mut best = (f32::INFINITY, 0usize, 0usize);
        for axis in 0..3 {
            if extent[axis] <= 0.0 {
                continue;
            }
            let bins = self.bins(items, clo, extent, axis);
            sweep_bins(&bins, axis, &mut best);
        }
        best
    }

    /// `items` binned by centroid along `axis`, `BINS` bins over the centroid bounds.
    fn bins(&self, items: &[u32], clo: Vec3, extent: Vec3, axis: usize) -> [Bin; BINS] {
        let mut bins = [(0u32, Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)); BINS];
        let k = BINS as f32 / extent[axis];
        for &t in items.iter() {
            let b = (((self.centroid[t as usize][axis] - clo[axis]) * k) as usize).min(BINS - 1);
            bins[b].0 += 1;
            bins[b].1 = bins[b].1.min(self.tlo[t as usize]);
            bins[b].2 = bins[b].2.max(self.thi[t as usize]);
        }
        bins
    }
}

/// Sweeps the bins of `axis` from both ends and keeps in `best` any cheaper split between them.
fn sweep_bins(bins: &[Bin; BINS], axis: usize, best: &mut Split) {
    let mut left = [(0u32, 0.0f32); BINS];
    let (mut c, mut l, mut h) = (0u32, Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    for b in 0..BINS {
        c += bins[b].0;
        l = l.min(bins[b].1);
        h = h.max(bins[b].2);
        left[b] = (c, if c > 0 { area(l, h) } else { 0.0 });
    }
    let (mut c, mut l, mut h) = (0u32, Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    for b in (1..BINS).rev() {
        c += bins[b].0;
        l = l.min(bins[b].1);
        h = h.max(bins[b].2);
        let (lc, la) = left[b - 1];
        if lc == 0 || c == 0 {
            continue;
        }
        let cost = lc as f32 * la + c as f32 * area(l, h);
        if cost < best.0 {
            *best = (cost, axis, b);
        }
    }
}

/// Half the surface area of the box `[lo, hi]` (0 when empty): the SAH's cost weight.
#[inline]
fn area(lo: Vec3, hi: Vec3) -> f32 {
    let e = (hi - lo).max(Vec3::ZERO);
    e.x * e.y + e.y * e.z + e.z * e.x
}
