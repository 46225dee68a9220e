//! Where the reference PPO step's time goes, part by part (medians, ms):
//! `cargo run --release -p navthinker-model --example profile_reference`.
//!
//! Forward and backward of each layer are timed on their own (the layer's
//! output summed as a stand-in loss), then the step's parts: forward + PPO
//! loss, backward, gradient flatten + global clip + unflatten, Adam.
#![allow(clippy::unwrap_used)]

use std::time::Instant;

use navthinker_model::burn::module::Module;
use navthinker_model::burn::nn::conv::Conv2dConfig;
use navthinker_model::burn::nn::{LinearConfig, PaddingConfig2d};
use navthinker_model::burn::optim::{AdamConfig, GradientsParams};
use navthinker_model::burn::tensor::activation::relu;
use navthinker_model::burn::tensor::{Device, Distribution, Int, Tensor, TensorData};
use navthinker_model::grads::{clip_global_norm, flatten_grads, unflatten_grads};
use navthinker_model::losses::{PpoCoefficients, ppo_losses};
use navthinker_model::{GruCellConfig, ReferenceNetConfig};

fn median(mut f: impl FnMut() -> f64) -> f64 {
    f();
    let mut v: Vec<f64> = (0..7).map(|_| f()).collect();
    v.sort_by(f64::total_cmp);
    v[3]
}

fn ms(t0: Instant) -> f64 {
    t0.elapsed().as_secs_f64() * 1e3
}

fn main() {
    let ad = Device::flex().autodiff();
    let inner = ad.clone().inner();
    let n = 256;
    profile_layers(&ad, n);
    profile_matmuls(&inner);
    profile_step(&ad, &inner, n);
}

/// Print the forward and backward medians of one layer (`f` builds its summed output).
fn time_layer(name: &str, f: &dyn Fn() -> Tensor<1>) {
    let fwd = median(|| {
        let t0 = Instant::now();
        let _ = f().into_data();
        ms(t0)
    });
    let bwd = median(|| {
        let l = f();
        let t0 = Instant::now();
        let _g = l.backward();
        ms(t0)
    });
    println!("{name:38} {fwd:8.1} {bwd:9.1}");
}

/// Forward and backward of each layer of the reference net on its own.
fn profile_layers(ad: &Device, n: usize) {
    println!("layer (batch {n})                     forward  backward");
    for (cin, cout, s) in [(1usize, 32usize, 64usize), (32, 64, 32), (64, 64, 16)] {
        let conv = Conv2dConfig::new([cin, cout], [3, 3])
            .with_stride([2, 2])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(ad);
        let x =
            Tensor::<4>::random([n, cin, s, s], Distribution::Uniform(0.0, 1.0), ad).require_grad();
        time_layer(&format!("conv {cin}->{cout} 3x3/2 on {s}x{s} + ReLU"), &|| {
            relu(conv.forward(x.clone())).sum()
        });
    }
    let fc = LinearConfig::new(4096, 512).init(ad);
    let x = Tensor::<2>::random([n, 4096], Distribution::Uniform(0.0, 1.0), ad).require_grad();
    time_layer("linear 4096->512 + ReLU", &|| relu(fc.forward(x.clone())).sum());
    let gru = GruCellConfig::new(512, 512).init(ad);
    let x = Tensor::<2>::random([n, 512], Distribution::Uniform(0.0, 1.0), ad).require_grad();
    let h = Tensor::<2>::zeros([n, 512], ad);
    time_layer("GRU cell 512 (hidden zeros)", &|| gru.step(x.clone(), h.clone()).sum());
}

/// Raw matrix products (the transformer's and the linear layers' kernel).
fn profile_matmuls(inner: &Device) {
    println!("\nmatmul (inference device)              ms   GFLOP/s");
    for (m, k, nn) in [(512usize, 128usize, 384usize), (2048, 128, 384), (1024, 1024, 1024)] {
        let a = Tensor::<2>::random([m, k], Distribution::Normal(0.0, 1.0), inner);
        let b = Tensor::<2>::random([k, nn], Distribution::Normal(0.0, 1.0), inner);
        let t = median(|| {
            let t0 = Instant::now();
            let _ = a.clone().matmul(b.clone()).into_data();
            ms(t0)
        });
        println!(
            "{:38} {t:6.2} {:9.1}",
            format!("{m}x{k} · {k}x{nn}"),
            2.0 * (m * k * nn) as f64 / t / 1e6
        );
    }
}

/// The whole step, part by part.
fn profile_step(ad: &Device, inner: &Device, n: usize) {
    let mut net = ReferenceNetConfig::new().init(ad);
    let mut optim = AdamConfig::new().with_epsilon(1e-5).init();
    let depth = Tensor::<4>::random([n, 1, 64, 64], Distribution::Uniform(0.0, 1.0), ad);
    let h0 = Tensor::<2>::zeros([n, 512], ad);
    let acts: Vec<i64> = (0..n as i64).map(|i| (i * 7 + 3) % 4).collect();
    let actions = Tensor::<1, Int>::from_data(TensorData::new(acts, [n]), ad);
    let adv = Tensor::<1>::random([n], Distribution::Normal(0.0, 1.0), ad);
    let ret = Tensor::<1>::random([n], Distribution::Normal(0.0, 1.0), ad);
    let old = Tensor::<1>::full([n], -1.386, ad);
    let c = PpoCoefficients { clip: 0.2, value_clip: None, value_coef: 1.0, entropy_coef: 0.01 };
    let mut parts = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
    for i in 0..8 {
        let t0 = Instant::now();
        let (logits, values) = net.forward(depth.clone(), h0.clone());
        let l = ppo_losses(
            logits,
            values,
            actions.clone(),
            old.clone(),
            adv.clone(),
            ret.clone(),
            None,
            c,
        );
        let _ = l.total.clone().into_data();
        let t1 = Instant::now();
        let grads = GradientsParams::from_grads(l.total.backward(), &net);
        let t2 = Instant::now();
        let mut flat = flatten_grads(&net, &grads);
        clip_global_norm(&mut flat, 0.5);
        let grads = unflatten_grads(&net, &flat, inner);
        let t3 = Instant::now();
        net = optim.step(2.5e-4, net, grads);
        let _ = net.num_params();
        let t4 = Instant::now();
        if i > 0 {
            for (p, (a, b)) in parts.iter_mut().zip([(t0, t1), (t1, t2), (t2, t3), (t3, t4)]) {
                p.push((b - a).as_secs_f64() * 1e3);
            }
        }
    }
    print_step_parts(n, parts);
}

/// Print the step's part medians (of 7) and their sum.
fn print_step_parts(n: usize, parts: [Vec<f64>; 4]) {
    println!("\nreference PPO step (batch {n}), medians of 7:");
    let mut total = 0.0;
    for (name, mut v) in ["forward + PPO loss", "backward", "flatten + clip + unflatten", "Adam"]
        .into_iter()
        .zip(parts)
    {
        v.sort_by(f64::total_cmp);
        total += v[3];
        println!("  {name:28} {:8.1}", v[3]);
    }
    println!("  {:28} {total:8.1}", "sum");
}
