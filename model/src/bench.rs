//! Timing of the networks for `navthinker bench model`.
//!
//! Every figure is the median of `iters` timed repetitions after `warmup`
//! untimed ones, with the device synchronized before the clock stops.
//! Training steps are the whole step: forward, loss, backward, gradients
//! flattened and clipped by the global norm, Adam.

use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Bool, Device, Distribution, Int, Tensor, TensorData};

use crate::grads::{clip_global_norm, flatten_grads, unflatten_grads};
use crate::losses::{
    PpoCoefficients, depth_l1, latent_consistency, ppo_losses, presence_bce, reward_mse,
    trajectory_l2,
};
use crate::policy::{Policy, PolicyConfig, PolicyInput};
use crate::reference::{ReferenceBatch, ReferenceNetConfig, ReferenceTrainer};
use crate::{Backend, BackendError, NetworksConfig, PatchEncoder, WorldModel};

/// What to run.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Backend to time.
    pub backend: Backend,
    /// Timed repetitions per figure.
    pub iters: usize,
    /// Untimed repetitions first.
    pub warmup: usize,
    /// Windows (`H` frames + the next) per world-model train step.
    pub wm_batch: usize,
    /// Environments of the timed PPO step (32 steps each).
    pub train_envs: usize,
    /// The networks to time; `None`: the fixed CPU defaults
    /// (`NetworksConfig::new()`, 64×64 depth), comparable across runs.
    pub networks: Option<NetworksConfig>,
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self {
            backend: Backend::Flex,
            iters: 10,
            warmup: 2,
            wm_batch: 32,
            train_envs: 8,
            networks: None,
        }
    }
}

/// The figures (milliseconds, medians).
#[derive(Debug, Clone, serde::Serialize)]
pub struct ModelBench {
    /// Policy step (inference device) at batch 8, lookahead policy.
    pub policy_infer_ms_b8: f64,
    /// Same at batch 32.
    pub policy_infer_ms_b32: f64,
    /// Policy PPO step (recurrent) at `policy_train_batch` = 32 steps × `train_envs` (default 8: 256).
    pub policy_train_ms: f64,
    pub policy_train_batch: usize,
    /// Imagination of all 4 actions from an `H`-frame context, batch 8.
    pub wm_imagine_ms_b8: f64,
    /// World-model step: transition (latent loss) + decoders, `wm_train_batch` windows.
    pub wm_train_ms: f64,
    /// Patch encoder at batch 8.
    pub encoder_ms_b8: f64,
    /// Reference net PPO step at batch 256 (compare with PyTorch).
    pub ref_train_ms_b256: f64,
    /// Reference net forward at batch 256, no autodiff.
    pub ref_infer_ms_b256: f64,
    /// Windows of `H` frames (+ the target frame) per world-model step.
    pub wm_train_batch: usize,
    /// Depth side of the timed networks' input.
    pub resolution: usize,
    /// Backend timed.
    pub backend: String,
    /// rayon threads.
    pub threads: usize,
    /// Timed repetitions per figure.
    pub iters: usize,
    /// Parameter counts.
    pub params: ParamCounts,
}

/// Parameter counts of the benchmarked networks.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ParamCounts {
    /// Lookahead policy.
    pub policy: usize,
    /// Transition model + decoders.
    pub world_model: usize,
    /// Patch encoder.
    pub encoder: usize,
    /// Reference net.
    pub reference: usize,
}

fn median_ms(device: &Device, warmup: usize, iters: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..warmup {
        f();
    }
    let _ = device.sync();
    let mut t: Vec<f64> = (0..iters.max(1))
        .map(|_| {
            let t0 = Instant::now();
            f();
            let _ = device.sync();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    let n = t.len();
    if n % 2 == 1 { t[n / 2] } else { 0.5 * (t[n / 2 - 1] + t[n / 2]) }
}

fn ints(v: Vec<i64>, shape: [usize; 1], device: &Device) -> Tensor<1, Int> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

fn policy_input(n: usize, side: usize, lookahead: usize, device: &Device) -> PolicyInput {
    PolicyInput {
        depth: Tensor::random([n, 1, side, side], Distribution::Uniform(0.0, 1.0), device),
        goal: Tensor::random([n, 3], Distribution::Uniform(-1.0, 1.0), device),
        prev_action: ints((0..n as i64).map(|i| i % 5).collect(), [n], device),
        lookahead: (lookahead > 0)
            .then(|| Tensor::random([n, lookahead], Distribution::Normal(0.0, 1.0), device)),
    }
}

/// The device and repetition counts every figure is timed with.
#[derive(Clone, Copy)]
struct Timer<'a> {
    dev: &'a Device,
    warmup: usize,
    iters: usize,
}

impl Timer<'_> {
    /// [`median_ms`] of `f` with this timer's device and counts.
    fn median_ms(&self, f: impl FnMut()) -> f64 {
        median_ms(self.dev, self.warmup, self.iters, f)
    }
}

/// Run every measurement on `opts.backend`.
pub fn bench_model(opts: &BenchOptions) -> Result<ModelBench, BackendError> {
    let dev = opts.backend.device()?;
    let ad = dev.clone().autodiff();
    let (w, it) = (opts.warmup, opts.iters);
    let timer = Timer { dev: &dev, warmup: w, iters: it };
    dev.seed(0);
    let cfg = opts.networks.clone().unwrap_or_else(NetworksConfig::new);
    let pcfg = cfg.lookahead_policy();
    let side = pcfg.encoder.input_size;

    // Policy inference.
    let policy = pcfg.init(&ad);
    let policy_inf = policy.valid();
    let policy_infer_ms_b8 = time_policy_infer(timer, &policy_inf, &pcfg, 8);
    let policy_infer_ms_b32 = time_policy_infer(timer, &policy_inf, &pcfg, 32);

    // Policy PPO step at 32 × train_envs.
    let (policy_train_ms, n) = time_policy_train(timer, &ad, &policy, &pcfg, opts.train_envs);

    // Encoder and imagination (inference device).
    let (encoder, encoder_ms_b8) = time_encoder(timer, &cfg);
    let wm = cfg.init_world_model(&ad);
    let wm_inf = wm.valid();
    let wm_imagine_ms_b8 = time_wm_imagine(timer, &wm_inf, &cfg);

    // World-model step on windows of H frames and the frame after.
    let b = opts.wm_batch;
    let wm_train_ms = time_wm_train(timer, &ad, wm, &cfg, b);

    // Reference net.
    let (ref_train_ms_b256, ref_infer_ms_b256) = time_reference(timer, &ad);

    Ok(ModelBench {
        policy_infer_ms_b8,
        policy_infer_ms_b32,
        policy_train_ms,
        policy_train_batch: n,
        wm_imagine_ms_b8,
        wm_train_ms,
        encoder_ms_b8,
        ref_train_ms_b256,
        ref_infer_ms_b256,
        wm_train_batch: b,
        resolution: side,
        backend: opts.backend.to_string(),
        threads: rayon_threads(),
        iters: it,
        params: ParamCounts {
            policy: policy_inf.num_params(),
            world_model: wm_inf.num_params(),
            encoder: encoder.num_params(),
            reference: ReferenceNetConfig::new().init(&dev).num_params(),
        },
    })
}

/// Policy step (inference device) at batch `n`.
fn time_policy_infer(t: Timer<'_>, policy_inf: &Policy, pcfg: &PolicyConfig, n: usize) -> f64 {
    let (dev, la, side) = (t.dev, pcfg.lookahead_dim, pcfg.encoder.input_size);
    let obs = policy_input(n, side, la, dev);
    let h = Tensor::<2>::zeros([n, pcfg.state_size()], dev);
    let keep = Tensor::<1>::ones([n], dev);
    t.median_ms(|| {
        let out = policy_inf.step(&obs, h.clone(), keep.clone());
        let _ = out.logits.into_data();
    })
}

/// Policy PPO step (recurrent) at 32 steps × `train_envs`: `(ms, batch)`.
fn time_policy_train(
    t: Timer<'_>,
    ad: &Device,
    policy: &Policy,
    pcfg: &PolicyConfig,
    train_envs: usize,
) -> (f64, usize) {
    let (la, side) = (pcfg.lookahead_dim, pcfg.encoder.input_size);
    let (steps, envs) = (32, train_envs.max(1));
    let n = steps * envs;
    let obs = policy_input(n, side, la, ad);
    let h0 = Tensor::<2>::zeros([envs, pcfg.state_size()], ad);
    let keep: Vec<f32> = (0..n).map(|i| if i % 37 == 0 { 0.0 } else { 1.0 }).collect();
    let keep = Tensor::<2>::from_data(TensorData::new(keep, [steps, envs]), ad);
    let actions = ints((0..n as i64).map(|i| (i * 7 + 3) % 4).collect(), [n], ad);
    let adv = Tensor::<1>::random([n], Distribution::Normal(0.0, 1.0), ad);
    let ret = Tensor::<1>::random([n], Distribution::Normal(0.0, 1.0), ad);
    let old_v = Tensor::<1>::random([n], Distribution::Normal(0.0, 1.0), ad);
    let old_lp = Tensor::<1>::full([n], -1.386, ad);
    let coefs =
        PpoCoefficients { clip: 0.2, value_clip: Some(0.2), value_coef: 0.5, entropy_coef: 0.01 };
    let mut optim = AdamConfig::new().with_epsilon(1e-5).init();
    let mut policy_opt = Some(policy.clone());
    let policy_train_ms = t.median_ms(|| {
        let Some(p) = policy_opt.take() else { return };
        let (out, _) = p.forward_seq(&obs, h0.clone(), keep.clone());
        let l = ppo_losses(
            out.logits,
            out.value,
            actions.clone(),
            old_lp.clone(),
            adv.clone(),
            ret.clone(),
            Some(old_v.clone()),
            coefs,
        );
        let grads = GradientsParams::from_grads(l.total.backward(), &p);
        let mut flat = flatten_grads(&p, &grads);
        clip_global_norm(&mut flat, 0.2);
        let grads = unflatten_grads(&p, &flat, t.dev);
        policy_opt = Some(optim.step(2.5e-4, p, grads));
    });
    (policy_train_ms, n)
}

/// Patch encoder (inference device) at batch 8: the encoder and its ms.
fn time_encoder(t: Timer<'_>, cfg: &NetworksConfig) -> (PatchEncoder, f64) {
    let dev = t.dev;
    // An encoder with Depth-Anything's input rule takes the depth frames as they are.
    let eside =
        if cfg.encoder.depth_input { cfg.depth.output_size } else { cfg.encoder.image_size };
    let encoder = cfg.encoder.init(dev);
    let depth8 = Tensor::<4>::random([8, 1, eside, eside], Distribution::Uniform(0.0, 1.0), dev);
    let encoder_ms_b8 = t.median_ms(|| {
        let _ = encoder.forward(depth8.clone()).into_data();
    });
    (encoder, encoder_ms_b8)
}

/// Imagination of all 4 actions from an `H`-frame context, batch 8.
fn time_wm_imagine(t: Timer<'_>, wm_inf: &WorldModel, cfg: &NetworksConfig) -> f64 {
    let dev = t.dev;
    let (hist, p, d) = (cfg.transition.history, cfg.encoder.num_patches(), cfg.encoder.d_model);
    let z_ctx = Tensor::<4>::random([8, hist, p, d], Distribution::Normal(0.0, 1.0), dev);
    let a_ctx = Tensor::<2, Int>::from_data(
        TensorData::new(vec![1i64; 8 * (hist - 1)], [8, hist - 1]),
        dev,
    );
    t.median_ms(|| {
        let _ = wm_inf.transition.imagine(z_ctx.clone(), Some(a_ctx.clone()), None).into_data();
    })
}

/// World-model step (latent loss + decoders) on `b` windows of `H` frames
/// and the frame after.
fn time_wm_train(t: Timer<'_>, ad: &Device, wm: WorldModel, cfg: &NetworksConfig, b: usize) -> f64 {
    let (hist, p, d) = (cfg.transition.history, cfg.encoder.num_patches(), cfg.encoder.d_model);
    let dside = cfg.depth.output_size;
    let z = Tensor::<4>::random([b, hist + 1, p, d], Distribution::Normal(0.0, 1.0), ad);
    let acts = Tensor::<2, Int>::from_data(
        TensorData::new((0..(b * hist) as i64).map(|i| i % 4).collect::<Vec<_>>(), [b, hist]),
        ad,
    );
    let m = b;
    let depth_t = Tensor::<4>::random([m, 1, dside, dside], Distribution::Uniform(0.0, 1.0), ad);
    let valid_px = Tensor::<4>::ones([m, 1, dside, dside], ad);
    let (nh, hz) = (cfg.trajectory.humans, cfg.trajectory.horizon);
    let traj_t = Tensor::<4>::random([m, nh, hz, 2], Distribution::Normal(0.0, 1.0), ad);
    let traj_m = Tensor::<3>::ones([m, nh, hz], ad);
    let pres_t = Tensor::<2>::ones([m, nh], ad);
    let rew_t = Tensor::<1>::random([m], Distribution::Normal(0.0, 1.0), ad);
    let mut wm_optim = AdamConfig::new().with_epsilon(1e-5).init();
    let mut wm_opt = Some(wm);
    t.median_ms(|| {
        let Some(wmm) = wm_opt.take() else { return };
        let inp = z.clone().slice_dim(1, 0..hist);
        let zt = z.clone().slice_dim(1, hist..hist + 1).reshape([m, p, d]);
        let pred = wmm.transition.predict(inp, acts.clone(), None::<Tensor<2, Bool>>);
        let lat = latent_consistency(pred, zt.clone());
        let dl = depth_l1(wmm.depth.forward(zt.clone()), depth_t.clone(), valid_px.clone());
        let tp = wmm.trajectory.forward(zt.clone());
        let tl = trajectory_l2(tp.positions, traj_t.clone(), traj_m.clone())
            + presence_bce(tp.presence, pres_t.clone());
        let rl = reward_mse(wmm.reward.forward(zt), rew_t.clone());
        let total = lat + dl + tl + rl;
        let grads = GradientsParams::from_grads(total.backward(), &wmm);
        let mut flat = flatten_grads(&wmm, &grads);
        clip_global_norm(&mut flat, 1.0);
        let grads = unflatten_grads(&wmm, &flat, t.dev);
        wm_opt = Some(wm_optim.step(1e-4, wmm, grads));
    })
}

/// Reference net PPO step and forward (no autodiff), both at batch 256.
fn time_reference(t: Timer<'_>, ad: &Device) -> (f64, f64) {
    let dev = t.dev;
    let mut trainer = ReferenceTrainer::new(dev);
    let batch = ReferenceBatch::random(256, ad);
    let ref_train_ms_b256 = t.median_ms(|| {
        trainer.step(&batch);
    });
    let ref_inf = trainer.net().valid();
    let depth256 = Tensor::<4>::random([256, 1, 64, 64], Distribution::Uniform(0.0, 1.0), dev);
    let h256 = Tensor::<2>::zeros([256, 512], dev);
    let ref_infer_ms_b256 = t.median_ms(|| {
        let _ = ref_inf.forward(depth256.clone(), h256.clone()).0.into_data();
    });
    (ref_train_ms_b256, ref_infer_ms_b256)
}

fn rayon_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}

/// Depth-Anything-V2's ViT-S/14 encoder forward (random weights: the cost
/// does not depend on them) on `depth_side`² depth frames through its input
/// rule at `input_size`: `(batch, median ms)` per batch size.
pub fn bench_dav2_encoder(
    backend: Backend,
    warmup: usize,
    iters: usize,
    depth_side: usize,
    input_size: usize,
    batches: &[usize],
) -> Result<Vec<(usize, f64)>, BackendError> {
    let dev = backend.device()?;
    dev.seed(0);
    let enc = crate::PatchEncoderConfig::depth_anything_v2_vits()
        .with_image_size(input_size)
        .with_depth_input(true)
        .init(&dev);
    Ok(batches
        .iter()
        .map(|&b| {
            let depth = Tensor::<4>::random(
                [b, 1, depth_side, depth_side],
                Distribution::Uniform(0.0, 1.0),
                &dev,
            );
            (
                b,
                median_ms(&dev, warmup, iters, || {
                    let _ = enc.forward(depth.clone()).into_data();
                }),
            )
        })
        .collect())
}
