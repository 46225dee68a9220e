//! Gradients as one flat `f32` buffer: the layout every rank shares.
//!
//! The PPO update clips by the *global* gradient norm, and the distributed
//! learner all-reduces one contiguous buffer. burn's
//! `GradientClipping::Norm` clips each tensor on its own, so clipping is done
//! here, on the flat buffer. Parameters are visited in module order; a
//! parameter without a gradient (frozen, or unused by this loss) contributes
//! zeros so the layout never depends on which parameters a loss touched.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};

/// Total number of float parameters of `module` (the flat buffer's length).
pub fn flat_len<M: Module>(module: &M) -> usize {
    module.num_params()
}

struct Flatten<'a> {
    grads: &'a GradientsParams,
    out: Vec<f32>,
}

impl ModuleVisitor for Flatten<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let len = param.lazy_shape().num_elements();
        match self.grads.get::<D>(param.id) {
            Some(g) => match g.into_data().try_into_vec::<f32>() {
                Ok(v) => self.out.extend_from_slice(&v),
                Err(_) => self.out.extend(std::iter::repeat_n(0.0, len)),
            },
            None => self.out.extend(std::iter::repeat_n(0.0, len)),
        }
    }
}

/// Copy the gradients of `module`'s parameters into one buffer, in module order.
pub fn flatten_grads<M: Module>(module: &M, grads: &GradientsParams) -> Vec<f32> {
    let mut v = Flatten { grads, out: Vec::with_capacity(flat_len(module)) };
    module.visit(&mut v);
    v.out
}

struct Unflatten<'a> {
    flat: &'a [f32],
    offset: usize,
    device: &'a Device,
    out: GradientsParams,
}

impl ModuleVisitor for Unflatten<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let shape = param.lazy_shape();
        let len = shape.num_elements();
        let slice = &self.flat[self.offset..self.offset + len];
        self.offset += len;
        if !param.val().is_require_grad() {
            return;
        }
        let t = Tensor::<D>::from_data(TensorData::new(slice.to_vec(), shape), self.device);
        self.out.register::<D>(param.id, t);
    }
}

/// The inverse of [`flatten_grads`]: gradients for every trainable
/// parameter of `module`, built on `device` (the *inner*, non-autodiff
/// device of the module, as the optimizer expects). Frozen parameters get
/// none, so the optimizer leaves them alone.
///
/// # Panics
/// If `flat.len()` differs from [`flat_len`] of `module`.
pub fn unflatten_grads<M: Module>(module: &M, flat: &[f32], device: &Device) -> GradientsParams {
    assert_eq!(flat.len(), flat_len(module), "flat gradient length does not match the module");
    let mut v = Unflatten { flat, offset: 0, device, out: GradientsParams::new() };
    module.visit(&mut v);
    v.out
}

/// Euclidean norm of the whole buffer (accumulated in f64).
pub fn global_norm(flat: &[f32]) -> f32 {
    flat.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>().sqrt() as f32
}

/// Scale the buffer so its global norm is at most `max_norm`; returns the
/// norm before clipping. Same rule as PyTorch's `clip_grad_norm_`
/// (`scale = max_norm / (norm + 1e-6)` when `norm > max_norm`).
pub fn clip_global_norm(flat: &mut [f32], max_norm: f32) -> f32 {
    let norm = global_norm(flat);
    if norm > max_norm {
        let s = max_norm / (norm + 1e-6);
        flat.iter_mut().for_each(|x| *x *= s);
    }
    norm
}

struct ParamFlatten {
    out: Vec<f32>,
}

impl ModuleVisitor for ParamFlatten {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Ok(v) = param.val().into_data().try_into_vec::<f32>() {
            self.out.extend_from_slice(&v);
        }
    }
}

/// All float parameters of `module` in module order (for hashes and broadcasts).
pub fn flatten_params<M: Module>(module: &M) -> Vec<f32> {
    let mut v = ParamFlatten { out: Vec::with_capacity(module.num_params()) };
    module.visit(&mut v);
    v.out
}

/// FNV-1a hash of the parameters' bits (little-endian): equal hashes mean bit-identical weights.
pub fn param_hash<M: Module>(module: &M) -> u64 {
    use std::hash::Hasher;
    let mut h = fnv::FnvHasher::default();
    for x in flatten_params(module) {
        h.write(&x.to_bits().to_le_bytes());
    }
    h.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn global_clip_scales_the_whole_buffer() {
        let mut v = vec![3.0f32, 4.0, 0.0];
        assert_eq!(clip_global_norm(&mut v, 10.0), 5.0);
        assert_eq!(v, [3.0, 4.0, 0.0]);
        let n = clip_global_norm(&mut v, 1.0);
        assert_eq!(n, 5.0);
        assert!((global_norm(&v) - 1.0).abs() < 1e-5);
        assert!((v[0] / v[1] - 0.75).abs() < 1e-6, "direction kept");
    }
}
