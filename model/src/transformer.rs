//! Pre-norm transformer blocks shared by the patch encoder (ViT) and the
//! transition model, with an attention that can extend cached keys/values.
//!
//! Written out rather than taken from `burn::nn::transformer` for three
//! reasons: the transition model attends from new tokens to keys/values
//! computed once for a shared context (imagination of all actions), the
//! attention goes through burn's fused `attention` op, and the parameter
//! layout (fused `qkv`, optional LayerScale) is the one of DINOv2 / Depth
//! Anything checkpoints.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::gelu;
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Bool, Device, Tensor};

/// Configuration of one [`Block`].
#[derive(Config, Debug)]
pub struct BlockConfig {
    /// Token width.
    pub d_model: usize,
    /// Attention heads (`d_model` must be a multiple).
    pub heads: usize,
    /// Hidden width of the MLP.
    pub d_ff: usize,
    /// LayerScale initial value (DINOv2: 1e-5); `None` for no LayerScale.
    #[config(default = "None")]
    pub layer_scale: Option<f64>,
    /// LayerNorm epsilon.
    #[config(default = 1e-6)]
    pub norm_eps: f64,
}

/// Pre-norm block: `x + ls1·attn(norm1(x))`, then `x + ls2·mlp(norm2(x))`.
#[derive(Module, Debug)]
pub struct Block {
    norm1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    ls1: Option<Param<Tensor<1>>>,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Option<Param<Tensor<1>>>,
    heads: usize,
}

/// Keys and values of one block for a set of tokens.
///
/// `[batch, heads, tokens, d_head]` each.
#[derive(Debug, Clone)]
pub struct KeyValues {
    /// Keys.
    pub k: Tensor<4>,
    /// Values.
    pub v: Tensor<4>,
}

impl KeyValues {
    /// Repeat every batch row `n` times (row `i` becomes rows `i·n .. i·n+n`).
    pub fn repeat_rows(&self, n: usize) -> Self {
        let rep = |t: &Tensor<4>| {
            let [b, h, l, d] = t.dims();
            t.clone().unsqueeze_dim::<5>(1).expand([b, n, h, l, d]).reshape([b * n, h, l, d])
        };
        Self { k: rep(&self.k), v: rep(&self.v) }
    }
}

impl BlockConfig {
    /// Build the block on `device`.
    pub fn init(&self, device: &Device) -> Block {
        assert!(self.d_model.is_multiple_of(self.heads), "d_model must be a multiple of heads");
        let ls = |d: usize| {
            self.layer_scale.map(|v| Initializer::Constant { value: v }.init([d], device))
        };
        let norm = || LayerNormConfig::new(self.d_model).with_epsilon(self.norm_eps).init(device);
        Block {
            norm1: norm(),
            qkv: LinearConfig::new(self.d_model, 3 * self.d_model).init(device),
            proj: LinearConfig::new(self.d_model, self.d_model).init(device),
            ls1: ls(self.d_model),
            norm2: norm(),
            fc1: LinearConfig::new(self.d_model, self.d_ff).init(device),
            fc2: LinearConfig::new(self.d_ff, self.d_model).init(device),
            ls2: ls(self.d_model),
            heads: self.heads,
        }
    }
}

impl Block {
    /// Self-attention over `x`, optionally also attending to `past` keys/values
    /// (placed before `x`'s own). Returns the new tokens and `x`'s keys/values.
    ///
    /// # Shapes
    /// - `x`: `[batch, tokens, d_model]`
    /// - `past`: `[batch, heads, past_tokens, d_head]` each
    /// - `mask`: `[batch, heads, tokens, past_tokens + tokens]`, `true` = may not attend
    /// - output: `[batch, tokens, d_model]`
    pub fn forward(
        &self,
        x: Tensor<3>,
        past: Option<&KeyValues>,
        mask: Option<Tensor<4, Bool>>,
    ) -> (Tensor<3>, KeyValues) {
        let [b, l, d] = x.dims();
        let dh = d / self.heads;
        let qkv = self.qkv.forward(self.norm1.forward(x.clone())); // [b, l, 3d]
        let qkv = qkv.reshape([b, l, 3, self.heads, dh]).permute([2, 0, 3, 1, 4]); // [3, b, heads, l, dh]
        let q: Tensor<4> = qkv.clone().slice_dim(0, 0..1).squeeze_dim(0);
        let k: Tensor<4> = qkv.clone().slice_dim(0, 1..2).squeeze_dim(0);
        let v: Tensor<4> = qkv.slice_dim(0, 2..3).squeeze_dim(0);
        let own = KeyValues { k: k.clone(), v: v.clone() };
        let (k, v) = match past {
            Some(p) => (Tensor::cat(vec![p.k.clone(), k], 2), Tensor::cat(vec![p.v.clone(), v], 2)),
            None => (k, v),
        };
        let opts = AttentionModuleOptions { scale: None, softcap: None, is_causal: false };
        let ctx = attention(q, k, v, mask, None, opts); // [b, heads, l, dh]
        let ctx = ctx.swap_dims(1, 2).reshape([b, l, d]);
        let a = self.proj.forward(ctx);
        let x = x + scale(a, &self.ls1);
        let m = self.fc2.forward(gelu(self.fc1.forward(self.norm2.forward(x.clone()))));
        (x + scale(m, &self.ls2), own)
    }
}

fn scale(t: Tensor<3>, ls: &Option<Param<Tensor<1>>>) -> Tensor<3> {
    match ls {
        Some(g) => t * g.val().unsqueeze_dims::<3>(&[0, 1]),
        None => t,
    }
}
