//! The world model judged on a policy's own rollouts (the paper's Table V
//! protocol), step by step as the episodes run: at frame `t` the model
//! imagines `ẑ^{(a)}_{t+1}` for every action from the context ending at
//! `t`; at `t + 1` the imagination of the action taken is scored against
//! what was observed. Every figure is printed beside a baseline that
//! needs no model: the copied last frame for the latent and depth, a
//! constant-velocity extrapolation for the human trajectories.

use std::collections::BTreeMap;

use burn::tensor::Device;
use navthinker_model::WorldModel;
use serde::Serialize;

use crate::targets::Targets;
use crate::tensors::{tensor, to_vec};

/// Names of the actions, in index order.
pub const ACTION_NAMES: [&str; 4] = ["stop", "forward", "left", "right"];

/// One frame of every row, as the probe takes it.
#[derive(Debug)]
pub struct ScoredStep<'a> {
    /// `[rows, P·D]`: the encoded frame `z_t`.
    pub z: &'a [f32],
    /// `[rows, S·S]`: the depth `d_t` (normalized).
    pub depth: &'a [f32],
    /// `[rows, |A|, P·D]`: `ẑ^{(a)}_{t+1}` imagined from the context ending at `t`.
    pub imagined: &'a [f32],
    /// The trajectory targets at `t` (see [`crate::targets::select_targets`]).
    pub targets: &'a Targets,
    /// `[rows, N, HUMAN_STATE_DIM]`: the target slots' state-goal rows at `t`
    /// (see [`Targets::gather_state`]), the conditioned head's input; empty
    /// for the head that sees only `z`.
    pub state: &'a [f32],
    /// `[rows, N, 2]`: every human's position now, world frame.
    pub humans_world: &'a [f32],
    /// `[rows, 3]`: robot pose `[x, y, yaw]`.
    pub pose: &'a [f32],
    /// `[rows]`: 0 where `t` starts an episode.
    pub keep: &'a [f32],
    /// `[rows]`: the row's robot is in a running episode at `t`.
    pub live: &'a [bool],
    /// `[rows]`: the action taken after `t`.
    pub actions: &'a [i64],
}

#[derive(Debug, Clone)]
struct Prev {
    z: Vec<f32>,
    depth: Vec<f32>,
    imagined: Vec<f32>,
    humans_world: Vec<f32>,
    action: usize,
}

#[derive(Debug, Clone, Copy, Default)]
struct Acc {
    windows: u64,
    tokens: f64,
    cos: f64,
    cos_copy: f64,
    cos_delta: f64,
    latent: f64,
    latent_copy: f64,
    pixels: f64,
    depth_sq: f64,
    depth_sq_copy: f64,
    depth_sq_copy_decoded: f64,
    depth_sq_auto: f64,
    points: f64,
    ade: f64,
    ade_cv: f64,
    finals: f64,
    fde: f64,
    fde_cv: f64,
    /// Pairs of moving actions (forward/left/right) whose imaginations were compared.
    pairs: f64,
    spread_latent: f64,
    spread_depth_sq: f64,
    /// Pixels compared in `spread_depth_sq`.
    spread_pixels: f64,
}

impl Acc {
    fn add(&mut self, o: &Acc) {
        self.windows += o.windows;
        let f = |a: &mut f64, b: f64| *a += b;
        f(&mut self.tokens, o.tokens);
        f(&mut self.cos, o.cos);
        f(&mut self.cos_copy, o.cos_copy);
        f(&mut self.cos_delta, o.cos_delta);
        f(&mut self.latent, o.latent);
        f(&mut self.latent_copy, o.latent_copy);
        f(&mut self.pixels, o.pixels);
        f(&mut self.depth_sq, o.depth_sq);
        f(&mut self.depth_sq_copy, o.depth_sq_copy);
        f(&mut self.depth_sq_copy_decoded, o.depth_sq_copy_decoded);
        f(&mut self.depth_sq_auto, o.depth_sq_auto);
        f(&mut self.points, o.points);
        f(&mut self.ade, o.ade);
        f(&mut self.ade_cv, o.ade_cv);
        f(&mut self.finals, o.finals);
        f(&mut self.fde, o.fde);
        f(&mut self.fde_cv, o.fde_cv);
        f(&mut self.pairs, o.pairs);
        f(&mut self.spread_latent, o.spread_latent);
        f(&mut self.spread_depth_sq, o.spread_depth_sq);
        f(&mut self.spread_pixels, o.spread_pixels);
    }

    fn metrics(&self) -> WmMetrics {
        let div = |a: f64, n: f64| if n > 0.0 { (a / n) as f32 } else { f32::NAN };
        let rms = |a: f64, n: f64| if n > 0.0 { (a / n).sqrt() as f32 } else { f32::NAN };
        let latent = div(self.latent, self.tokens);
        let latent_copy = div(self.latent_copy, self.tokens);
        let depth_rmse = rms(self.depth_sq, self.pixels);
        let depth_rmse_copy = rms(self.depth_sq_copy, self.pixels);
        WmMetrics {
            windows: self.windows,
            cos_sim: div(self.cos, self.tokens),
            cos_sim_copy: div(self.cos_copy, self.tokens),
            cos_sim_delta: div(self.cos_delta, self.tokens),
            latent,
            latent_copy,
            latent_ratio: latent / latent_copy,
            depth_rmse,
            depth_rmse_copy,
            depth_ratio: depth_rmse / depth_rmse_copy,
            depth_rmse_copy_decoded: rms(self.depth_sq_copy_decoded, self.pixels),
            depth_rmse_autoencode: rms(self.depth_sq_auto, self.pixels),
            trajectory_points: self.points as u64,
            ade: div(self.ade, self.points),
            fde: div(self.fde, self.finals),
            ade_const_vel: div(self.ade_cv, self.points),
            fde_const_vel: div(self.fde_cv, self.finals),
            action_spread_latent: div(self.spread_latent, self.pairs),
            action_spread_depth: rms(self.spread_depth_sq, self.spread_pixels),
        }
    }
}

/// The world model's figures on one set of windows (all, or one action's).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct WmMetrics {
    pub windows: u64,
    /// Mean cosine similarity of `ẑ_{t+1}` to `z_{t+1}` over patches.
    pub cos_sim: f32,
    /// The same for the copy-last guess `z_t`: how alike consecutive frames are.
    pub cos_sim_copy: f32,
    /// Cosine of the predicted change `ẑ_{t+1} − z_t` to the true change (copy-last: 0).
    pub cos_sim_delta: f32,
    /// `‖ẑ_{t+1} − z_{t+1}‖²` per patch, and the copy guess's.
    pub latent: f32,
    pub latent_copy: f32,
    /// `latent / latent_copy` (below 1: the model beats copying).
    pub latent_ratio: f32,
    /// RMSE of the depth decoded from `ẑ_{t+1}` against `d_{t+1}` (normalized depth).
    pub depth_rmse: f32,
    /// RMSE of the true `d_t` as the guess of `d_{t+1}`.
    pub depth_rmse_copy: f32,
    /// `depth_rmse / depth_rmse_copy`.
    pub depth_ratio: f32,
    /// RMSE of the depth decoded from `z_t` against `d_{t+1}` (copying in feature space).
    pub depth_rmse_copy_decoded: f32,
    /// RMSE of the depth decoded from the true `z_{t+1}`: the decoder's floor.
    pub depth_rmse_autoencode: f32,
    /// Target (human, step) points scored.
    pub trajectory_points: u64,
    /// Displacement errors (metres) of the trajectories decoded from `ẑ_{t+1}`.
    pub ade: f32,
    pub fde: f32,
    /// The same for each human's last step repeated at constant velocity.
    pub ade_const_vel: f32,
    pub fde_const_vel: f32,
    /// Mean squared distance per patch between the imaginations of two
    /// different moving actions (forward/left/right), to set against `latent`.
    pub action_spread_latent: f32,
    /// RMS difference between the depths decoded from two moving actions'
    /// imaginations, to set against `depth_rmse`.
    pub action_spread_depth: f32,
}

/// The whole report: overall and per action taken.
#[derive(Debug, Clone, Serialize)]
pub struct WmReport {
    #[serde(flatten)]
    pub all: WmMetrics,
    pub per_action: BTreeMap<String, WmMetrics>,
}

/// Scores imaginations as a rollout goes; see the module docs.
#[derive(Debug)]
pub struct WmScorer {
    rows: usize,
    frame: usize,
    pixels: usize,
    humans: usize,
    horizon: usize,
    num_actions: usize,
    prev: Vec<Option<Prev>>,
    acc: Vec<Acc>,
    device: Device,
}

fn cos(a: &[f32], b: &[f32]) -> f64 {
    let (mut ab, mut aa, mut bb) = (0.0f64, 0.0f64, 0.0f64);
    for (&x, &y) in a.iter().zip(b) {
        ab += f64::from(x) * f64::from(y);
        aa += f64::from(x) * f64::from(x);
        bb += f64::from(y) * f64::from(y);
    }
    let n = (aa * bb).sqrt();
    if n > 1e-16 { ab / n } else { 0.0 }
}

fn sq(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| f64::from(x - y).powi(2)).sum()
}

/// A robot-frame point (x forward, y left) in the world frame of `pose = [x, y, yaw]`.
pub fn to_world(pose: &[f32], p: [f32; 2]) -> [f32; 2] {
    let (s, c) = pose[2].sin_cos();
    [pose[0] + c * p[0] - s * p[1], pose[1] + s * p[0] + c * p[1]]
}

/// Latent figures of one row, patch by patch: the imagination of the action
/// taken and the copied last frame against the observed `target`.
fn add_latent_figures(a: &mut Acc, p: &Prev, target: &[f32], f: usize, patches: usize, d: usize) {
    let pred = &p.imagined[p.action * f..(p.action + 1) * f];
    for k in 0..patches {
        let tok = k * d..(k + 1) * d;
        let (pz, tz, cz) = (&pred[tok.clone()], &target[tok.clone()], &p.z[tok]);
        a.cos += cos(pz, tz);
        a.cos_copy += cos(cz, tz);
        let dp: Vec<f32> = pz.iter().zip(cz).map(|(x, y)| x - y).collect();
        let dt: Vec<f32> = tz.iter().zip(cz).map(|(x, y)| x - y).collect();
        a.cos_delta += cos(&dp, &dt);
        a.latent += sq(pz, tz);
        a.latent_copy += sq(cz, tz);
    }
}

impl WmScorer {
    /// A probe for `rows` rows of frames of `P·D = frame` floats, `S·S = pixels` depth, `humans × horizon` targets.
    pub fn new(
        rows: usize,
        frame: usize,
        pixels: usize,
        humans: usize,
        horizon: usize,
        num_actions: usize,
        device: Device,
    ) -> WmScorer {
        WmScorer {
            rows,
            frame,
            pixels,
            humans,
            horizon,
            num_actions,
            prev: vec![None; rows],
            acc: vec![Acc::default(); num_actions],
            device,
        }
    }

    /// Score the rows whose previous frame imagined this one, then remember this frame.
    pub fn observe(&mut self, wm: &WorldModel, s: &ScoredStep<'_>, patches: usize) {
        let scored: Vec<usize> = (0..self.rows)
            .filter(|&r| s.live[r] && s.keep[r] != 0.0 && self.prev[r].is_some())
            .collect();
        if !scored.is_empty() {
            self.score_rows(wm, s, patches, &scored);
        }
        self.remember(s);
    }

    /// Score the `scored` rows' imaginations of this frame into the action taken's accumulator.
    fn score_rows(
        &mut self,
        wm: &WorldModel,
        s: &ScoredStep<'_>,
        patches: usize,
        scored: &[usize],
    ) {
        let (f, px, na) = (self.frame, self.pixels, self.num_actions);
        let d = f / patches.max(1);
        // One decoder pass: [copy z_t, target z_{t+1}, the |A| imaginations] per scored row.
        let per = 2 + na;
        let dec = self.decode_depths(wm, s, patches, d, scored); // [m·per, 1, S, S]
        let positions = self.decode_trajectories(wm, s, patches, d, scored); // [m, N, T, 2]
        for (i, &r) in scored.iter().enumerate() {
            let p = self.prev[r].as_ref().expect("scored rows have a previous frame");
            let mut a =
                Acc { windows: 1, tokens: patches as f64, pixels: px as f64, ..Acc::default() };
            let target = &s.z[r * f..(r + 1) * f];
            add_latent_figures(&mut a, p, target, f, patches, d);
            let row_dec = &dec[i * per * px..(i + 1) * per * px];
            self.add_depth_figures(&mut a, p, row_dec, &s.depth[r * px..(r + 1) * px], patches);
            self.add_trajectory_figures(&mut a, s, p, r, &positions, i);
            self.acc[p.action.min(na - 1)].add(&a);
        }
    }

    /// Depths decoded from `[copy z_t, target z_{t+1}, the |A| imaginations]`
    /// of every scored row, in one pass: `[m·(2 + |A|), 1, S, S]` flat.
    fn decode_depths(
        &self,
        wm: &WorldModel,
        s: &ScoredStep<'_>,
        patches: usize,
        d: usize,
        scored: &[usize],
    ) -> Vec<f32> {
        let f = self.frame;
        let m = scored.len();
        let per = 2 + self.num_actions;
        let mut zs = Vec::with_capacity(m * per * f);
        for &r in scored {
            let p = self.prev[r].as_ref().expect("scored rows have a previous frame");
            zs.extend_from_slice(&p.z);
            zs.extend_from_slice(&s.z[r * f..(r + 1) * f]);
            zs.extend_from_slice(&p.imagined);
        }
        to_vec(wm.depth.forward(tensor(zs, [m * per, patches, d], &self.device))) // [m·per, 1, S, S]
    }

    /// Trajectories decoded from every scored row's imagination of the
    /// action taken: `[m, N, T, 2]` flat.
    fn decode_trajectories(
        &self,
        wm: &WorldModel,
        s: &ScoredStep<'_>,
        patches: usize,
        d: usize,
        scored: &[usize],
    ) -> Vec<f32> {
        let f = self.frame;
        let m = scored.len();
        let mut chosen = Vec::with_capacity(m * f);
        for &r in scored {
            let p = self.prev[r].as_ref().expect("scored rows have a previous frame");
            chosen.extend_from_slice(&p.imagined[p.action * f..(p.action + 1) * f]);
        }
        let zc = tensor(chosen, [m, patches, d], &self.device);
        let traj = if s.state.is_empty() {
            wm.trajectory.forward(zc)
        } else {
            let dim = crate::HUMAN_STATE_DIM;
            let per = self.humans * dim;
            let st: Vec<f32> = scored
                .iter()
                .flat_map(|&r| s.state[r * per..(r + 1) * per].iter().copied())
                .collect();
            wm.trajectory.forward_conditioned(zc, tensor(st, [m, self.humans, dim], &self.device))
        };
        to_vec(traj.positions) // [m, N, T, 2]
    }

    /// Depth figures of one row from its decoded depths `row_dec`
    /// (`[2 + |A|, S·S]`) against the true next depth, and the spread
    /// between the moving actions' imaginations.
    fn add_depth_figures(
        &self,
        a: &mut Acc,
        p: &Prev,
        row_dec: &[f32],
        true_next: &[f32],
        patches: usize,
    ) {
        let (f, px, na) = (self.frame, self.pixels, self.num_actions);
        let dec_of = |j: usize| &row_dec[j * px..(j + 1) * px];
        a.depth_sq = sq(dec_of(2 + p.action), true_next);
        a.depth_sq_copy = sq(&p.depth, true_next);
        a.depth_sq_copy_decoded = sq(dec_of(0), true_next);
        a.depth_sq_auto = sq(dec_of(1), true_next);
        // Moving actions (forward, left, right) against each other.
        let moving: Vec<usize> = (1..na.min(4)).collect();
        for (x, &u) in moving.iter().enumerate() {
            for &v in &moving[x + 1..] {
                a.pairs += 1.0;
                a.spread_latent +=
                    sq(&p.imagined[u * f..(u + 1) * f], &p.imagined[v * f..(v + 1) * f])
                        / patches as f64;
                a.spread_depth_sq += sq(dec_of(2 + u), dec_of(2 + v));
                a.spread_pixels += px as f64;
            }
        }
    }

    /// Trajectory errors of scored row `i` (rollout row `r`), decoded and
    /// constant-velocity, against the targets at `t + 1`.
    fn add_trajectory_figures(
        &self,
        a: &mut Acc,
        s: &ScoredStep<'_>,
        p: &Prev,
        r: usize,
        positions: &[f32],
        i: usize,
    ) {
        let (nh, t) = (self.humans, self.horizon);
        // Trajectories: target slot j holds human `source[j]`; positions in the robot frame at t+1.
        let pose = &s.pose[r * 3..r * 3 + 3];
        for j in 0..nh {
            let slot = r * nh + j;
            if s.targets.mask[slot] == 0.0 {
                continue;
            }
            let src = s.targets.source[slot].max(0) as usize;
            let now = [s.humans_world[(r * nh + src) * 2], s.humans_world[(r * nh + src) * 2 + 1]];
            let before = [p.humans_world[src * 2], p.humans_world[src * 2 + 1]];
            let vel = [now[0] - before[0], now[1] - before[1]];
            for k in 0..t {
                let q = (slot * t + k) * 2;
                let truth = [s.targets.future[q], s.targets.future[q + 1]];
                let o = ((i * nh + j) * t + k) * 2;
                let e = f64::from((positions[o] - truth[0]).hypot(positions[o + 1] - truth[1]));
                let tw = to_world(pose, truth);
                let cv = [now[0] + (k + 1) as f32 * vel[0], now[1] + (k + 1) as f32 * vel[1]];
                let e_cv = f64::from((cv[0] - tw[0]).hypot(cv[1] - tw[1]));
                a.points += 1.0;
                a.ade += e;
                a.ade_cv += e_cv;
                if k + 1 == t {
                    a.finals += 1.0;
                    a.fde += e;
                    a.fde_cv += e_cv;
                }
            }
        }
    }

    /// Remember this frame of every live row for scoring at the next.
    fn remember(&mut self, s: &ScoredStep<'_>) {
        let (f, px, na) = (self.frame, self.pixels, self.num_actions);
        let hw = self.humans * 2;
        for r in 0..self.rows {
            self.prev[r] = s.live[r].then(|| Prev {
                z: s.z[r * f..(r + 1) * f].to_vec(),
                depth: s.depth[r * px..(r + 1) * px].to_vec(),
                imagined: s.imagined[r * na * f..(r + 1) * na * f].to_vec(),
                humans_world: s.humans_world[r * hw..(r + 1) * hw].to_vec(),
                action: (s.actions[r].max(0) as usize).min(na - 1),
            });
        }
    }

    /// Windows scored so far.
    pub fn windows(&self) -> u64 {
        self.acc.iter().map(|a| a.windows).sum()
    }

    /// The figures so far, overall and per action.
    pub fn report(&self) -> WmReport {
        let mut all = Acc::default();
        let mut per_action = BTreeMap::new();
        for (i, a) in self.acc.iter().enumerate() {
            all.add(a);
            per_action.insert(
                ACTION_NAMES.get(i).map_or_else(|| format!("action{i}"), |s| s.to_string()),
                a.metrics(),
            );
        }
        WmReport { all: all.metrics(), per_action }
    }
}
