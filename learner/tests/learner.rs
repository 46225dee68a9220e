//! The learner's numerical seams: the gradient reducer with the global
//! clip, PPO on a rollout, and checkpoint records that resume bit-exactly.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the test failing

use burn::module::Module;
use burn::nn::LinearConfig;
use burn::optim::{AdamConfig, GradientsParams, OptimizerRecord, SgdConfig};
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device, Tensor, TensorData};
use navthinker_learner::config::{Method, ModelConfig, PpoConfig};
use navthinker_collective::{Collective, CollectiveError, Local};
use navthinker_learner::actor_critic::ActorCritic;
use navthinker_learner::ppo::PpoTrainer;
use navthinker_learner::{RolloutStorage, reduce_clip_step};
use navthinker_model::grads::{flatten_grads, flatten_params, param_hash};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Sums two identical ranks (what a 2-worker all-reduce-sum would give).
struct Doubling;

impl Collective for Doubling {
    fn rank(&self) -> usize {
        0
    }
    fn world_size(&self) -> usize {
        2
    }
    fn all_reduce_mean(&mut self, flat: &mut [f32], w: f32) -> Result<f32, CollectiveError> {
        flat.iter_mut().for_each(|x| *x *= 2.0);
        Ok(w)
    }
    fn all_gather(&mut self, mine: &[f64]) -> Result<Vec<Vec<f64>>, CollectiveError> {
        Ok(vec![mine.to_vec(), mine.to_vec()])
    }
    fn broadcast(&mut self, _root: usize, data: Option<Vec<u8>>) -> Result<Vec<u8>, CollectiveError> {
        Ok(data.unwrap_or_default())
    }
}

#[test]
fn reducer_then_global_clip_then_step() {
    let device = Device::flex().autodiff();
    let lin = LinearConfig::new(3, 2).init(&device);
    let before = flatten_params(&lin);
    // loss = sum(W x + b) with x = (1, 2, 3): dW = [[1, 2, 3]] per output row (burn stores W as [in, out]), db = 1.
    let x = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 2.0, 3.0], [1, 3]), &device);
    let loss = lin.forward(x).sum();
    let grads = GradientsParams::from_grads(loss.backward(), &lin);
    let raw = flatten_grads(&lin, &grads);
    let raw_norm = raw.iter().map(|g| g * g).sum::<f32>().sqrt();
    assert!((raw_norm - (2.0f32 * 14.0 + 2.0).sqrt()).abs() < 1e-5, "{raw:?}");
    // SGD with lr 1: the update is exactly minus the reduced, clipped gradient.
    let mut sgd = SgdConfig::new().init();
    let max_norm = 0.5;
    let (lin2, info) = reduce_clip_step(lin, &grads, &mut Doubling, 1.0, max_norm, &mut sgd, 1.0, &device.clone().inner()).unwrap();
    assert!((info.grad_norm - 2.0 * raw_norm).abs() < 1e-4, "the norm is taken after the reduction");
    let after = flatten_params(&lin2);
    let step: Vec<f32> = before.iter().zip(&after).map(|(b, a)| b - a).collect();
    let step_norm = step.iter().map(|g| g * g).sum::<f32>().sqrt();
    assert!((step_norm - max_norm).abs() < 1e-4, "clipped to the global norm: {step_norm}");
    // Same direction as the raw gradient (a per-tensor clip would change it).
    let scale = step[0] / raw[0];
    for (s, g) in step.iter().zip(&raw) {
        assert!((s - scale * g).abs() < 1e-5);
    }
    // Below the threshold nothing is scaled.
    let lin3 = LinearConfig::new(3, 2).init(&device);
    let loss = lin3.forward(Tensor::<2>::from_data(TensorData::new(vec![0.01f32, 0.0, 0.0], [1, 3]), &device)).sum();
    let g = GradientsParams::from_grads(loss.backward(), &lin3);
    let (_, info) = reduce_clip_step(lin3, &g, &mut Local::single(), 1.0, 100.0, &mut SgdConfig::new().init(), 1.0, &device.inner()).unwrap();
    assert!(info.grad_norm < 100.0);
}

fn small_model() -> ModelConfig {
    ModelConfig { policy_hidden: 16, policy_base_planes: 8, patch_size: 8, d_model: 16, encoder_layers: 1, heads: 2, transition_layers: 1, history: 3, d_lookahead: 4, decoder_features: 8 }
}

fn random_rollout(method: Method, rng: &mut ChaCha8Rng) -> RolloutStorage {
    let (steps, rows, side, hs) = (6, 4, 32, 16);
    let look = if method.uses_world_model() { 4 * 16 } else { 0 };
    let mut st = RolloutStorage::new(steps, rows, side, look, 3, 5, hs);
    st.len = 5; // preempted one step early
    for x in st.depth.iter_mut() {
        *x = rng.random();
    }
    for x in st.goal.iter_mut().chain(st.lookahead.iter_mut()).chain(st.hidden.iter_mut()).chain(st.human_future.iter_mut()) {
        *x = rng.random_range(-1.0..1.0);
    }
    for j in 0..steps * rows {
        st.actions[j] = rng.random_range(0..4);
        st.prev_action[j] = rng.random_range(0..5);
        st.keep[j] = if rng.random::<f32>() < 0.2 { 0.0 } else { 1.0 };
        st.log_probs[j] = -1.386;
        st.values[j] = rng.random_range(-1.0..1.0);
        st.rewards[j] = rng.random_range(-0.1..0.5);
        st.dones[j] = rng.random::<f32>() < 0.1;
        st.active[j] = rng.random::<f32>() < 0.9;
        for h in 0..3 {
            st.human_mask[j * 3 + h] = if rng.random::<f32>() < 0.5 { 1.0 } else { 0.0 };
        }
    }
    st.last_values = vec![0.3; rows];
    st
}

#[test]
fn ppo_updates_every_method_and_resumes_bit_exactly() {
    let net = small_model().networks(32, 3, 5).unwrap();
    for method in Method::ALL {
        let device = Device::flex().autodiff();
        device.seed(7);
        let cfg = PpoConfig { minibatches: 2, ..PpoConfig::default() };
        let mut a = PpoTrainer::new(ActorCritic::init(method, &net, &device), &cfg, 0.1, &device);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut st = random_rollout(method, &mut rng);
        let h0 = param_hash(a.model());
        let s = a.update(&mut st, 2, cfg.lr, &mut Local::single(), &mut rng).unwrap();
        assert_ne!(param_hash(a.model()), h0, "{method}: the update changes the weights");
        assert!(s.entropy > 0.0 && s.entropy <= 4f32.ln() + 1e-4, "{method}: {s:?}");
        assert!(s.grad_norm > 0.0 && s.value > 0.0);
        if method == Method::Falcon {
            assert!(s.aux_count > 0.0 && s.aux_future > 0.0);
        }
        // Round-trip the weights and Adam's state through bytes into fresh modules.
        let rec = a.model().clone().into_record().into_bytes().unwrap().to_vec();
        let opt = a.optimizer().to_record().into_bytes().unwrap().to_vec();
        let other = Device::flex().autodiff();
        other.seed(99); // different initial weights
        let mut b = PpoTrainer::new(ActorCritic::init(method, &net, &other), &cfg, 0.1, &other);
        let ac = b.model().clone().load_record(ModuleRecord::from_bytes(Bytes::from_bytes_vec(rec)).unwrap());
        let o = AdamConfig::new().with_epsilon(cfg.eps).init().load_record(OptimizerRecord::from_bytes(Bytes::from_bytes_vec(opt)).unwrap());
        b.restore(ac, o);
        assert_eq!(param_hash(a.model()), param_hash(b.model()));
        // The next update is identical in both (Adam's moments came back too).
        let mut st2 = st.clone();
        let (mut r1, mut r2) = (ChaCha8Rng::seed_from_u64(11), ChaCha8Rng::seed_from_u64(11));
        a.update(&mut st, 2, cfg.lr, &mut Local::single(), &mut r1).unwrap();
        b.update(&mut st2, 2, cfg.lr, &mut Local::single(), &mut r2).unwrap();
        assert_eq!(param_hash(a.model()), param_hash(b.model()), "{method}: resumed update differs");
    }
}

#[test]
fn bad_model_sizes_are_named() {
    let mut m = small_model();
    m.patch_size = 7;
    let e = m.networks(32, 3, 5).unwrap_err().to_string();
    assert!(e.contains("train.model.patch_size"), "{e}");
    let mut m = small_model();
    m.heads = 3;
    assert!(m.networks(32, 3, 5).unwrap_err().to_string().contains("train.model.heads"));
}
