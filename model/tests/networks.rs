//! Shapes, causality, action conditioning, freezing, detaching, records and
//! recurrence of the networks (run in release: `cargo test --release`).
#![allow(clippy::unwrap_used)]

use navthinker_model::burn::module::{Module, Param};
use navthinker_model::burn::nn::{GruConfig, Linear};
use navthinker_model::burn::optim::{AdamConfig, GradientsParams};
use navthinker_model::burn::store::ModuleRecord;
use navthinker_model::burn::tensor::{Bool, Device, Distribution, Int, Tensor, TensorData};
use navthinker_model::grads::{flatten_grads, param_hash, unflatten_grads};
use navthinker_model::losses::{PpoCoefficients, latent_consistency, ppo_losses};
use navthinker_model::*;

fn dev() -> Device {
    Device::flex()
}

fn vec_of<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

fn assert_same(a: &[f32], b: &[f32], what: &str) {
    let d = max_abs_diff(a, b);
    assert!(d == 0.0, "{what}: max |diff| = {d}");
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn ints2(v: Vec<i64>, shape: [usize; 2], d: &Device) -> Tensor<2, Int> {
    Tensor::from_data(TensorData::new(v, shape), d)
}

fn ints1(v: Vec<i64>, d: &Device) -> Tensor<1, Int> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), d)
}

/// A small world model for fast tests: P = 16 (32×32 depth, 8×8 patches), D = 32.
fn small() -> NetworksConfig {
    let d = 32;
    NetworksConfig::new()
        .with_encoder(
            PatchEncoderConfig::new()
                .with_image_size(32)
                .with_d_model(d)
                .with_layers(1)
                .with_heads(2),
        )
        .with_transition(
            TransitionModelConfig::new()
                .with_d_model(d)
                .with_patches(16)
                .with_layers(2)
                .with_heads(2),
        )
        .with_depth(
            DepthDecoderConfig::new()
                .with_d_model(d)
                .with_grid(4)
                .with_output_size(32)
                .with_features(16)
                .with_reassemble([8, 8, 16, 16]),
        )
        .with_trajectory(TrajectoryDecoderConfig::new().with_d_model(d).with_hidden(32))
        .with_reward(RewardDecoderConfig::new().with_d_model(d).with_hidden(16))
        .with_lookahead(LookaheadConfig::new().with_d_model(d).with_d_lookahead(8))
        .with_policy(
            PolicyConfig::new().with_hidden(32).with_encoder(
                ResNetEncoderConfig::new()
                    .with_input_size(32)
                    .with_base_planes(8)
                    .with_num_groups(4)
                    .with_output_dim(32),
            ),
        )
        .with_falcon(FalconHeadsConfig::new().with_hidden(32))
}

fn policy_input(n: usize, size: usize, lookahead: usize, d: &Device) -> PolicyInput {
    PolicyInput {
        depth: Tensor::random([n, 1, size, size], Distribution::Uniform(0.0, 1.0), d),
        goal: Tensor::random([n, 3], Distribution::Uniform(-1.0, 1.0), d),
        prev_action: ints1((0..n as i64).map(|i| i % 5).collect(), d),
        lookahead: (lookahead > 0)
            .then(|| Tensor::random([n, lookahead], Distribution::Normal(0.0, 1.0), d)),
    }
}

#[test]
fn defaults_are_consistent_and_checked() {
    NetworksConfig::new().check().unwrap();
    small().check().unwrap();
    let bad = NetworksConfig::new().with_depth(DepthDecoderConfig::new().with_d_model(64));
    let e = bad.check().unwrap_err();
    assert!(e.0.contains("depth.d_model = 64"), "{e}");
    let bad = NetworksConfig::new().with_encoder(PatchEncoderConfig::new().with_patch_size(7));
    assert!(bad.check().unwrap_err().0.contains("patch_size"));
    ResNetEncoderConfig::resnet18_256().check().unwrap();
    ResNetEncoderConfig::resnet50_256().check().unwrap();
    assert_eq!(ResNetEncoderConfig::resnet18_256().final_spatial(), 8);
    assert_eq!(ResNetEncoderConfig::cpu_default().final_spatial(), 2);
}

#[test]
fn depth_anything_vits_shape_is_constructible() {
    let c = PatchEncoderConfig::depth_anything_v2_vits();
    c.check().unwrap();
    assert_eq!((c.grid(), c.num_patches()), (37, 1369));
    let enc = c.init(&dev());
    // DINOv2 ViT-S/14: 22.06 M parameters (patch embed 226,176; cls 384;
    // pos 1370·384; 12 blocks of 1,775,232 with LayerScale; final norm 768).
    let expected = 3 * 14 * 14 * 384
        + 384
        + 384
        + 1370 * 384
        + 12 * (2 * 768
            + 384 * 1152
            + 1152
            + 384 * 384
            + 384
            + 384
            + 384 * 1536
            + 1536
            + 1536 * 384
            + 384
            + 384)
        + 768;
    assert_eq!(enc.num_params(), expected);
}

#[test]
fn shapes_at_batch_1_and_3() {
    let d = dev();
    let cfg = small();
    let enc = cfg.encoder.init(&d);
    let wm = cfg.init_world_model(&d);
    let pcfg = cfg.lookahead_policy();
    let policy = pcfg.init(&d);
    let plain = cfg.policy.init(&d);
    let look = cfg.lookahead.init(&d);
    let falcon = cfg.falcon.init(&d);
    for b in [1usize, 3] {
        let img = Tensor::<4>::random([b, 1, 32, 32], Distribution::Uniform(0.0, 1.0), &d);
        let z = enc.forward(img);
        assert_eq!(z.dims(), [b, 16, 32]);
        let zs = Tensor::<4>::random([b, 3, 16, 32], Distribution::Normal(0.0, 1.0), &d);
        let a = ints2(vec![1; b * 3], [b, 3], &d);
        assert_eq!(wm.transition.forward(zs.clone(), a.clone(), None).dims(), [b, 3, 16, 32]);
        assert_eq!(wm.transition.predict(zs.clone(), a.clone(), None).dims(), [b, 16, 32]);
        let imagined = wm.transition.imagine(zs.clone(), Some(a.slice_dim(1, 0..2)), None);
        assert_eq!(imagined.dims(), [b, 4, 16, 32]);
        assert_eq!(wm.transition.imagine(zs.slice_dim(1, 2..3), None, None).dims(), [b, 4, 16, 32]);
        let depth = wm.depth.forward(z.clone());
        assert_eq!(depth.dims(), [b, 1, 32, 32]);
        let dv = vec_of(depth);
        assert!(dv.iter().all(|&x| (0.0..=1.0).contains(&x)));
        let tp = wm.trajectory.forward(z.clone());
        assert_eq!(tp.positions.dims(), [b, 6, 5, 2]);
        assert_eq!(tp.presence.dims(), [b, 6]);
        assert_eq!(wm.reward.forward(z).dims(), [b]);
        let l = look.forward(imagined);
        assert_eq!(l.dims(), [b, 4 * 8]);
        let obs = policy_input(b, 32, pcfg.lookahead_dim, &d);
        let out = policy.step(&obs, Tensor::zeros([b, 32], &d), Tensor::ones([b], &d));
        assert_eq!(
            (out.logits.dims(), out.value.dims(), out.hidden.dims()),
            ([b, 4], [b], [b, 32])
        );
        let obs = policy_input(b, 32, 0, &d);
        let out = plain.step(&obs, Tensor::zeros([b, 32], &d), Tensor::ones([b], &d));
        assert_eq!(out.logits.dims(), [b, 4]);
        let f = falcon.forward(out.hidden);
        assert_eq!(
            (f.count_logits.dims(), f.positions.dims(), f.futures.dims()),
            ([b, 7], [b, 6, 2], [b, 6, 5, 2])
        );
    }
    // The default (CPU) networks at their real sizes, batch 2.
    let full = NetworksConfig::new();
    let p = full.lookahead_policy().init(&d);
    let obs = policy_input(2, 64, full.lookahead.output_dim(), &d);
    assert_eq!(
        p.step(&obs, Tensor::zeros([2, 512], &d), Tensor::ones([2], &d)).logits.dims(),
        [2, 4]
    );
    let z = full.encoder.init(&d).forward(obs.depth);
    assert_eq!(z.dims(), [2, 64, 128]);
    assert_eq!(full.init_world_model(&d).depth.forward(z).dims(), [2, 1, 64, 64]);
    // GPU-sized policy encoder at 256².
    let g = ResNetEncoderConfig::resnet18_256().init(&d);
    assert_eq!(g.forward(Tensor::zeros([1, 1, 256, 256], &d)).dims(), [1, 512]);
}

#[test]
fn transition_is_block_causal_with_a_window_of_h() {
    let d = dev();
    let cfg = small();
    // A random head: the zero-initialized one copies z_t whatever the context.
    let tm = cfg.transition.clone().with_zero_init_head(false).init(&d);
    let (b, t) = (2, 6);
    let z = Tensor::<4>::random([b, t, 16, 32], Distribution::Normal(0.0, 1.0), &d);
    let a = ints2((0..(b * t) as i64).map(|i| i % 4).collect(), [b, t], &d);
    let base = tm.forward(z.clone(), a.clone(), None);
    let frame = |x: &Tensor<4>, i: usize| vec_of(x.clone().slice_dim(1, i..i + 1));
    // Change frame 4 (features and action): predictions from frames 0..=3 are unchanged.
    let noise = Tensor::<4>::random([b, 1, 16, 32], Distribution::Normal(0.0, 1.0), &d);
    let z2 = z.clone().slice_assign([0..b, 4..5, 0..16, 0..32], noise);
    let a2 = a.clone().slice_assign([0..b, 4..5], ints2(vec![3, 0], [b, 1], &d));
    let changed = tm.forward(z2, a2, None);
    for i in 0..4 {
        assert_same(&frame(&base, i), &frame(&changed, i), &format!("frame {i} saw the future"));
    }
    assert!(max_abs_diff(&frame(&base, 4), &frame(&changed, 4)) > 1e-4);
    assert!(max_abs_diff(&frame(&base, 5), &frame(&changed, 5)) > 1e-4);
    // Change frame 1: predictions at frames ≥ 1 + H = 4 do not see it, even through 2 layers.
    let noise = Tensor::<4>::random([b, 1, 16, 32], Distribution::Normal(0.0, 1.0), &d);
    let z3 = z.clone().slice_assign([0..b, 1..2, 0..16, 0..32], noise);
    let changed = tm.forward(z3, a.clone(), None);
    assert_same(&frame(&base, 0), &frame(&changed, 0), "frame 0 saw frame 1");
    for i in 1..4 {
        assert!(
            max_abs_diff(&frame(&base, i), &frame(&changed, i)) > 1e-4,
            "frame {i} ignores frame 1"
        );
    }
    for i in 4..6 {
        assert_same(
            &frame(&base, i),
            &frame(&changed, i),
            &format!("frame {i} saw a frame older than H"),
        );
    }
}

#[test]
fn imagination_equals_forward_for_every_action() {
    let d = dev();
    let cfg = small();
    let tm = cfg.transition.clone().with_zero_init_head(false).init(&d);
    let b = 2;
    let z = Tensor::<4>::random([b, 3, 16, 32], Distribution::Normal(0.0, 1.0), &d);
    let past = ints2(vec![1, 2, 0, 3], [b, 2], &d);
    let valid = Tensor::<2, Bool>::from_data(
        TensorData::new(vec![true, true, true, false, true, true], [b, 3]),
        &d,
    );
    let imagined = tm.imagine(z.clone(), Some(past.clone()), Some(valid.clone()));
    // Also with a one-frame context (an episode's first step).
    let one = tm.imagine(z.clone().slice_dim(1, 2..3), None, None);
    let acts = ints2(vec![3; b], [b, 1], &d);
    let want = tm.predict(z.clone().slice_dim(1, 2..3), acts, None);
    assert!(
        max_abs_diff(&vec_of(one.slice_dim(1, 3..4).reshape([b, 16, 32])), &vec_of(want)) < 1e-4
    );
    // And forward() over a sequence equals predict() on each window, episode starts included.
    let starts = Tensor::<2, Bool>::from_data(
        TensorData::new(vec![false, false, false, false, true, false], [b, 3]),
        &d,
    );
    let seq = tm.forward(z.clone(), ints2(vec![1, 2, 0, 3, 1, 2], [b, 3], &d), Some(starts));
    let w1 = tm.predict(
        z.clone().slice_dim(0, 1..2).slice_dim(1, 1..3),
        ints2(vec![1, 2], [1, 2], &d),
        None,
    );
    let got = vec_of(seq.slice_dim(0, 1..2).slice_dim(1, 2..3));
    assert!(
        max_abs_diff(&got, &vec_of(w1)) < 1e-4,
        "forward() does not cut windows at episode starts"
    );
    for a in 0..4i64 {
        let acts = Tensor::cat(vec![past.clone(), ints2(vec![a; b], [b, 1], &d)], 1);
        let full = tm.predict(z.clone(), acts, Some(valid.clone()));
        let im = imagined.clone().slice_dim(1, a as usize..a as usize + 1).reshape([b, 16, 32]);
        let err = max_abs_diff(&vec_of(full), &vec_of(im));
        assert!(err < 1e-4, "action {a}: imagine differs from forward by {err}");
    }
    // A padding frame is ignored: sample 1's frame 0 can be anything.
    let noise = Tensor::<4>::random([1, 1, 16, 32], Distribution::Normal(0.0, 1.0), &d);
    let z2 = z.clone().slice_assign([1..2, 0..1, 0..16, 0..32], noise);
    let again = tm.imagine(z2, Some(past), Some(valid));
    assert!(
        max_abs_diff(
            &vec_of(imagined.clone().slice_dim(0, 1..2)),
            &vec_of(again.slice_dim(0, 1..2))
        ) < 1e-5
    );
    // Actions make a difference even untrained.
    let a0 = vec_of(imagined.clone().slice_dim(1, 0..1));
    let a1 = vec_of(imagined.slice_dim(1, 1..2));
    assert!(max_abs_diff(&a0, &a1) > 1e-4, "the action token has no effect");
}

/// Each frame is random content (fixed per sequence) plus a position `s_t`
/// written into feature 0 of every patch; action 1 moves it +1, action 2
/// moves it −1, actions 0 and 3 keep it, so the next frame is the last one
/// shifted by an amount only the action tells. A few hundred steps must
/// beat copy-last-frame by far and make the prediction depend on the action.
#[test]
fn action_conditioning_learns_a_shift() {
    let d = dev().autodiff();
    let cfg = small();
    d.seed(7);
    let mut tm = cfg.transition.clone().init(&d);
    let mut optim = AdamConfig::new().init();
    let (p, dm, h) = (16usize, 32usize, 3usize);
    let shift = |a: i64| match a {
        1 => 1.0f32,
        2 => -1.0,
        _ => 0.0,
    };
    let mut rng = 12345u64;
    let mut next = || {
        rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (rng >> 33) as i64
    };
    let make = |b: usize, next: &mut dyn FnMut() -> i64| {
        let mut z = vec![0f32; b * (h + 1) * p * dm];
        let mut acts = vec![0i64; b * h];
        for s in 0..b {
            let content: Vec<f32> =
                (0..p * dm).map(|_| (next() % 1000) as f32 / 1000.0 - 0.5).collect();
            let mut pos = (next() % 5) as f32 - 2.0;
            for t in 0..=h {
                for k in 0..p * dm {
                    z[(s * (h + 1) + t) * p * dm + k] =
                        content[k] + if k % dm == 0 { 0.5 * pos } else { 0.0 };
                }
                if t < h {
                    let a = next().rem_euclid(4);
                    acts[s * h + t] = a;
                    pos += shift(a);
                }
            }
        }
        (z, acts)
    };
    let batch = |b: usize, next: &mut dyn FnMut() -> i64, dev: &Device| {
        let (z, a) = make(b, next);
        let z = Tensor::<4>::from_data(TensorData::new(z, [b, h + 1, p, dm]), dev);
        (z.clone().slice_dim(1, 0..h), z.slice_dim(1, 1..h + 1), ints2(a, [b, h], dev))
    };
    for _ in 0..300 {
        let (inp, target, acts) = batch(16, &mut next, &d);
        let target = target.slice_dim(1, h - 1..h).reshape([16, p, dm]);
        let loss = latent_consistency(tm.predict(inp, acts, None), target);
        let grads = GradientsParams::from_grads(loss.backward(), &tm);
        tm = optim.step(3e-3, tm, grads);
    }
    let inf = tm.valid();
    let plain = d.clone().inner();
    let (inp, target, acts) = batch(64, &mut next, &plain);
    let target = target.slice_dim(1, h - 1..h).reshape([64, p, dm]);
    let last = inp.clone().slice_dim(1, h - 1..h).reshape([64, p, dm]);
    let model = latent_consistency(inf.predict(inp.clone(), acts, None), target.clone())
        .into_scalar::<f32>();
    let copy = latent_consistency(last, target).into_scalar::<f32>();
    eprintln!("shift task: model {model}, copy-last-frame {copy}");
    assert!(model < 0.2 * copy, "model loss {model} does not beat copy-last-frame {copy} by 5×");
    // Imagined futures differ by action: +1 and −1 move feature 0 by ±0.5.
    let past = inp.clone().dims();
    let im =
        inf.imagine(inp, Some(ints2(vec![0; past[0] * (h - 1)], [past[0], h - 1], &plain)), None);
    let feature0 = |a: usize| {
        let v = vec_of(im.clone().slice_dim(1, a..a + 1).slice_dim(3, 0..1));
        v.iter().sum::<f32>() / v.len() as f32
    };
    let (stay, up, down) = (feature0(0), feature0(1), feature0(2));
    eprintln!("imagined feature 0: stay {stay:.3}, +1 {up:.3}, -1 {down:.3}");
    assert!(up - stay > 0.3 && stay - down > 0.3, "predictions do not follow the action");
}

#[test]
fn frozen_encoder_and_detached_lookahead() {
    let ad = dev().autodiff();
    let inner = ad.clone().inner();
    let cfg = small();
    // The encoder lives on the inference device: nothing can train it.
    let encoder = cfg.encoder.init(&inner);
    let before = param_hash(&encoder);
    let wm = cfg.init_world_model(&ad);
    let pcfg = cfg.lookahead_policy();
    let policy = pcfg.init(&ad);
    let look = cfg.lookahead.init(&ad);

    // One world-model step on encoded frames.
    let depth = Tensor::<4>::random([2 * 4, 1, 32, 32], Distribution::Uniform(0.0, 1.0), &inner);
    let z = encoder.forward(depth).reshape([2, 4, 16, 32]);
    let z = Tensor::<4>::from_data(z.into_data(), &ad);
    let acts = ints2(vec![0, 1, 2, 3, 1, 2], [2, 3], &ad);
    let pred = wm.transition.forward(z.clone().slice_dim(1, 0..3), acts.clone(), None);
    let loss = latent_consistency(pred, z.clone().slice_dim(1, 1..4));
    let mut wm_optim = AdamConfig::new().init();
    let g = GradientsParams::from_grads(loss.backward(), &wm);
    let wm = wm_optim.step(1e-3, wm, g);

    // One policy step whose input goes through imagination.
    let imagined = wm.transition.imagine(z.slice_dim(1, 1..4), Some(acts.slice_dim(1, 0..2)), None);
    let l = look.forward(imagined);
    let mut obs = policy_input(2, 32, pcfg.lookahead_dim, &ad);
    obs.lookahead = Some(l);
    let out = policy.step(&obs, Tensor::zeros([2, 32], &ad), Tensor::ones([2], &ad));
    let c = PpoCoefficients { clip: 0.2, value_clip: None, value_coef: 0.5, entropy_coef: 0.01 };
    let losses = ppo_losses(
        out.logits,
        out.value,
        ints1(vec![1, 2], &ad),
        Tensor::full([2], -1.386, &ad),
        Tensor::ones([2], &ad),
        Tensor::zeros([2], &ad),
        None,
        c,
    );
    let mut raw = losses.total.backward();
    let tm_grads = GradientsParams::from_module(&mut raw, &wm.transition);
    assert_eq!(tm_grads.len(), 0, "the policy loss reached the transition model");
    let look_grads = GradientsParams::from_module(&mut raw, &look);
    assert!(!look_grads.is_empty(), "the lookahead projection is trained by the policy loss");
    let pg = GradientsParams::from_module(&mut raw, &policy);
    let mut policy_optim = AdamConfig::new().init();
    let _policy = policy_optim.step(1e-3, policy, pg);
    assert_eq!(param_hash(&encoder), before, "the encoder changed");
}

#[test]
fn records_round_trip_bit_identically() {
    let d = dev();
    let cfg = small();
    let policy = cfg.lookahead_policy().init(&d);
    let obs = policy_input(2, 32, cfg.lookahead.output_dim(), &d);
    let h = Tensor::<2>::random([2, 32], Distribution::Normal(0.0, 1.0), &d);
    let keep = Tensor::<1>::ones([2], &d);
    let out = vec_of(policy.step(&obs, h.clone(), keep.clone()).logits);
    let bytes = policy.clone().into_record().into_bytes().unwrap();
    let fresh = cfg.lookahead_policy().init(&d);
    assert_ne!(param_hash(&fresh), param_hash(&policy));
    let loaded = fresh.load_record(ModuleRecord::from_bytes(bytes).unwrap());
    assert_eq!(param_hash(&loaded), param_hash(&policy));
    assert_eq!(vec_of(loaded.step(&obs, h, keep).logits), out);

    let wm = cfg.init_world_model(&d);
    let z = Tensor::<4>::random([1, 3, 16, 32], Distribution::Normal(0.0, 1.0), &d);
    let a = ints2(vec![0, 1], [1, 2], &d);
    let before = vec_of(wm.transition.imagine(z.clone(), Some(a.clone()), None));
    let dir = std::env::temp_dir().join(format!("nt-model-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("wm.bpk");
    wm.save_file(&path).unwrap();
    let loaded = cfg.init_world_model(&d).load_file(&path);
    assert_eq!(vec_of(loaded.transition.imagine(z, Some(a), None)), before);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn gru_matches_burn_gru_and_sequence_equals_steps() {
    let d = dev();
    let (din, dh, b, t) = (6, 5, 3, 7);
    let reference = GruConfig::new(din, dh, true).init(&d);
    // Our cell with burn's weights stacked as PyTorch does: gates r, z, n.
    let cat_w = |f: &dyn Fn(&navthinker_model::burn::nn::GateController) -> Linear| {
        let ls = [f(&reference.reset_gate), f(&reference.update_gate), f(&reference.new_gate)];
        Linear {
            weight: Param::from_tensor(Tensor::cat(ls.iter().map(|l| l.weight.val()).collect(), 1)),
            bias: Some(Param::from_tensor(Tensor::cat(
                ls.iter().map(|l| l.bias.as_ref().unwrap().val()).collect(),
                0,
            ))),
        }
    };
    let cell = GruCell {
        input: cat_w(&|g| g.input_transform.clone()),
        hidden: cat_w(&|g| g.hidden_transform.clone()),
        d_hidden: dh,
    };
    let x = Tensor::<3>::random([b, t, din], Distribution::Normal(0.0, 1.0), &d);
    let h0 = Tensor::<2>::random([b, dh], Distribution::Normal(0.0, 1.0), &d);
    let want = reference.forward(x.clone(), Some(h0.clone())); // [b, t, dh]
    let xt = x.swap_dims(0, 1); // [t, b, din]
    let (seq, last) = cell.forward_seq(xt.clone(), h0.clone(), Tensor::ones([t, b], &d));
    assert!(max_abs_diff(&vec_of(seq.clone().swap_dims(0, 1)), &vec_of(want)) < 1e-5);
    // Step by step equals the sequence.
    let mut h = h0.clone();
    for i in 0..t {
        h = cell.step(xt.clone().slice_dim(0, i..i + 1).reshape([b, din]), h);
        assert_eq!(vec_of(h.clone()), vec_of(seq.clone().slice_dim(0, i..i + 1).reshape([b, dh])));
    }
    assert_eq!(vec_of(h), vec_of(last));
    // A reset at step 3 of sample 1 equals a fresh run from zeros there.
    let mut keep = vec![1f32; t * b];
    keep[3 * b + 1] = 0.0;
    let (reset, _) = cell.forward_seq(
        xt.clone(),
        h0.clone(),
        Tensor::from_data(TensorData::new(keep, [t, b]), &d),
    );
    let (fresh, _) = cell.forward_seq(
        xt.slice_dim(0, 3..t),
        Tensor::zeros([b, dh], &d),
        Tensor::ones([t - 3, b], &d),
    );
    let r = vec_of(reset.clone().slice_dim(0, 3..t).slice_dim(1, 1..2));
    let f = vec_of(fresh.slice_dim(1, 1..2));
    assert_eq!(r, f);
    // The other samples are unaffected.
    assert_eq!(vec_of(reset.slice_dim(1, 0..1)), vec_of(seq.slice_dim(1, 0..1)));
}

#[test]
fn policy_sequence_equals_steps() {
    let d = dev();
    // One GRU layer (the default), two GRU layers, and Falcon's two-layer LSTM.
    for (layers, lstm) in [(1, false), (2, false), (2, true)] {
        let mut cfg = small();
        cfg.policy = cfg.policy.clone().with_rnn_layers(layers).with_lstm(lstm);
        let policy = cfg.policy.init(&d);
        let ss = policy.state_size();
        assert_eq!(ss, layers * 32 * if lstm { 2 } else { 1 });
        assert_eq!(ss, cfg.policy.state_size());
        let (t, n) = (4, 2);
        let obs = policy_input(t * n, 32, 0, &d);
        let keep_v = vec![1.0f32, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0];
        let keep = Tensor::<2>::from_data(TensorData::new(keep_v.clone(), [t, n]), &d);
        let h0 = Tensor::<2>::random([n, ss], Distribution::Normal(0.0, 1.0), &d);
        let (seq, last) = policy.forward_seq(&obs, h0.clone(), keep);
        assert_eq!(seq.hidden.dims(), [t * n, 32]);
        let mut h = h0;
        for s in 0..t {
            let rows = s * n..(s + 1) * n;
            let o = PolicyInput {
                depth: obs.depth.clone().slice_dim(0, rows.clone()),
                goal: obs.goal.clone().slice_dim(0, rows.clone()),
                prev_action: obs.prev_action.clone().slice_dim(0, rows.clone()),
                lookahead: None,
            };
            let k = Tensor::<1>::from_data(TensorData::new(keep_v[rows.clone()].to_vec(), [n]), &d);
            let out = policy.step(&o, h, k);
            let want = vec_of(seq.logits.clone().slice_dim(0, rows.clone()));
            assert!(
                max_abs_diff(&vec_of(out.logits), &want) < 1e-5,
                "layers {layers}, lstm {lstm}"
            );
            assert!(
                max_abs_diff(&vec_of(out.hidden), &vec_of(seq.hidden.clone().slice_dim(0, rows)))
                    < 1e-5
            );
            assert_eq!(out.state.dims(), [n, ss]);
            h = out.state;
        }
        assert!(max_abs_diff(&vec_of(h), &vec_of(last)) < 1e-5, "layers {layers}, lstm {lstm}");
    }
}

#[test]
fn lstm_cell_matches_its_equations() {
    use navthinker_model::LstmCellConfig;
    let d = dev();
    let cell = LstmCellConfig::new(3, 2).init(&d);
    let x = Tensor::<2>::from_data(TensorData::new(vec![0.5f32, -1.0, 0.25], [1, 3]), &d);
    let s = Tensor::<2>::from_data(TensorData::new(vec![0.1f32, -0.2, 0.3, 0.4], [1, 4]), &d);
    let out = vec_of(cell.step(x.clone(), s.clone()));
    // By hand: gates = W_i x + b_i + W_h h + b_h, split i, f, g, o.
    let g = vec_of(cell.input.forward(x) + cell.hidden.forward(s.clone().slice_dim(1, 0..2)));
    let sig = |v: f32| 1.0 / (1.0 + (-v).exp());
    let c0 = [0.3f32, 0.4];
    for j in 0..2 {
        let (i, f, gg, o) = (sig(g[j]), sig(g[2 + j]), g[4 + j].tanh(), sig(g[6 + j]));
        let c = f * c0[j] + i * gg;
        assert!((out[2 + j] - c).abs() < 1e-5, "c[{j}]");
        assert!((out[j] - o * c.tanh()).abs() < 1e-5, "h[{j}]");
    }
}

#[test]
fn flat_gradients_round_trip_and_frozen_get_none() {
    let ad = dev().autodiff();
    let cfg = small();
    let wm = cfg.init_world_model(&ad);
    let z = Tensor::<4>::random([2, 4, 16, 32], Distribution::Normal(0.0, 1.0), &ad);
    let pred =
        wm.transition.forward(z.clone().slice_dim(1, 0..3), ints2(vec![1; 6], [2, 3], &ad), None);
    let loss = latent_consistency(pred, z.slice_dim(1, 1..4));
    let grads = GradientsParams::from_grads(loss.backward(), &wm);
    let flat = flatten_grads(&wm, &grads);
    assert_eq!(flat.len(), wm.num_params());
    // Decoders were not in this loss: their slots are zeros; the transition's are not all zero.
    assert!(flat.iter().any(|&x| x != 0.0));
    let back = unflatten_grads(&wm, &flat, &ad.clone().inner());
    assert_eq!(flatten_grads(&wm, &back), flat);
    // A frozen module gets no gradients back from the buffer.
    let frozen = wm.clone().no_grad();
    assert_eq!(unflatten_grads(&frozen, &flat, &ad.inner()).len(), 0);
}

#[test]
fn reference_step_trains() {
    let d = dev();
    let mut t = ReferenceTrainer::new(&d);
    let batch = ReferenceBatch::random(8, &d.clone().autodiff());
    let first = t.step(&batch);
    let mut last = first;
    for _ in 0..20 {
        last = t.step(&batch);
    }
    assert!(first.grad_norm > 0.0 && first.loss.is_finite());
    assert!(last.loss < first.loss, "loss did not go down: {} → {}", first.loss, last.loss);
    // The same count as PyTorch's twin: 320 + 18,496 + 36,928 + 2,097,664 + 1,575,936 + 2,052 + 513.
    assert_eq!(t.net().num_params(), 3_731_909);
}
