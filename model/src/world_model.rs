//! The transition model: a causal transformer over frames of `P + 1` tokens
//! (the `P` patch features of `z_t` and one token for the action `a_t`)
//! predicting `ẑ_{t+1}` from the last `H` frames.
//!
//! Every prediction is made from its own window of at most `H` frames, so a
//! frame older than `H` cannot reach it, not even through a stack of layers
//! (a sliding-window mask over one long sequence would let information hop
//! one window per layer). Inside a window attention is block-causal: a token
//! of slot `i` sees every token of slots `≤ i` (its own frame entirely, so the
//! patches of frame `t` know `a_t`). Positions: a learned spatial embedding
//! per token slot (`P + 1`) plus a learned temporal embedding per window slot
//! (`H`); the newest frame always sits in the last slot, so a short context
//! (an episode start) is a window whose first slots are empty. The head
//! predicts a residual on `z_t`, so an untrained model copies the last frame.

use crate::ShapeError;
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{
    Embedding, EmbeddingConfig, Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig,
};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};

use crate::transformer::{Block, BlockConfig, KeyValues};

/// Configuration of [`TransitionModel`].
#[derive(Config, Debug)]
pub struct TransitionModelConfig {
    /// Width of the patch features `D` (the encoder's).
    #[config(default = 128)]
    pub d_model: usize,
    /// Patch tokens per frame `P` (the encoder's).
    #[config(default = 64)]
    pub patches: usize,
    /// Transformer blocks (2 on the CPU default: imagination runs at every
    /// environment step, and its cost is linear in the depth).
    #[config(default = 2)]
    pub layers: usize,
    /// Attention heads.
    #[config(default = 4)]
    pub heads: usize,
    /// MLP hidden width as a multiple of `d_model`.
    #[config(default = 4)]
    pub mlp_ratio: usize,
    /// Attention window `H` in frames (NavThinker: 3).
    #[config(default = 3)]
    pub history: usize,
    /// Discrete actions `|A|`; index `|A|` is "no action".
    #[config(default = 4)]
    pub num_actions: usize,
    /// Start the output head at zero, so the untrained model copies `z_t`.
    #[config(default = true)]
    pub zero_init_head: bool,
}

impl TransitionModelConfig {
    /// Check the sizes.
    pub fn check(&self) -> Result<(), ShapeError> {
        if self.heads == 0 || !self.d_model.is_multiple_of(self.heads) {
            return Err(ShapeError(format!(
                "d_model {} is not a multiple of heads {}",
                self.d_model, self.heads
            )));
        }
        if self.history == 0 {
            return Err(ShapeError("history must be at least 1 frame".into()));
        }
        Ok(())
    }

    /// Build the model on `device`.
    pub fn init(&self, device: &Device) -> TransitionModel {
        let d = self.d_model;
        let normal = Initializer::Normal { mean: 0.0, std: 0.02 };
        let block = BlockConfig::new(d, self.heads, d * self.mlp_ratio);
        TransitionModel {
            action_embed: EmbeddingConfig::new(self.num_actions + 1, d).init(device),
            spatial_pos: normal.init([self.patches + 1, d], device),
            temporal_pos: normal.init([self.history, d], device),
            blocks: (0..self.layers).map(|_| block.init(device)).collect(),
            norm: LayerNormConfig::new(d).init(device),
            head: if self.zero_init_head {
                LinearConfig::new(d, d).with_initializer(Initializer::Zeros).init(device)
            } else {
                LinearConfig::new(d, d).init(device)
            },
            patches: self.patches,
            history: self.history,
            heads: self.heads,
            num_actions: self.num_actions,
        }
    }
}

/// Action-conditioned transition model; see [`TransitionModelConfig`].
#[derive(Module, Debug)]
pub struct TransitionModel {
    action_embed: Embedding,
    spatial_pos: Param<Tensor<2>>,
    temporal_pos: Param<Tensor<2>>,
    blocks: Vec<Block>,
    norm: LayerNorm,
    head: Linear,
    patches: usize,
    history: usize,
    heads: usize,
    num_actions: usize,
}

impl TransitionModel {
    /// Attention window `H`.
    pub fn history(&self) -> usize {
        self.history
    }

    /// Patch tokens per frame `P`.
    pub fn patches(&self) -> usize {
        self.patches
    }

    /// Number of actions `|A|`.
    pub fn num_actions(&self) -> usize {
        self.num_actions
    }

    /// Tokens of `k` consecutive frames placed in window slots `s0 .. s0 + k`.
    fn tokens(&self, z: Tensor<4>, actions: Tensor<2, Int>, s0: usize) -> Tensor<3> {
        let [b, k, p, d] = z.dims();
        let a = self.action_embed.forward(actions).reshape([b, k, 1, d]); // [b, k, 1, D]
        let x = Tensor::cat(vec![z, a], 2); // [b, k, P+1, D]
        let spatial = self.spatial_pos.val().reshape([1, 1, p + 1, d]);
        let temporal = self.temporal_pos.val().slice_dim(0, s0..s0 + k).reshape([1, k, 1, d]);
        (x + spatial + temporal).reshape([b, k * (p + 1), d])
    }

    /// Predict `ẑ_{t+1}` from one window: the last `K ≤ H` frames, newest last.
    ///
    /// Frames where `valid` is false (before an episode start inside the
    /// window) are attended to by nobody but themselves.
    ///
    /// # Shapes
    /// - `z`: `[batch, K, P, D]`
    /// - `actions`: `[batch, K]` (`a_j` taken after observing `z_j`; the last is the one imagined)
    /// - `valid`: `[batch, K]`
    /// - output: `[batch, P, D]`
    pub fn predict(
        &self,
        z: Tensor<4>,
        actions: Tensor<2, Int>,
        valid: Option<Tensor<2, Bool>>,
    ) -> Tensor<3> {
        let [b, k, p, d] = z.dims();
        assert!(k >= 1 && k <= self.history, "a window holds 1..=H frames, got {k}");
        let device = z.device();
        let last = z.clone().slice_dim(1, k - 1..k).reshape([b, p, d]);
        let mut x = self.tokens(z, actions, self.history - k); // [b, K·(P+1), D]
        let mask = self.mask(b, k, 0, k, valid, &device);
        for block in &self.blocks {
            x = block.forward(x, None, Some(mask.clone())).0;
        }
        let x = x.slice_dim(1, (k - 1) * (p + 1)..(k - 1) * (p + 1) + p); // [b, P, D]
        last + self.head.forward(self.norm.forward(x))
    }

    /// Predict the next patch features after every frame of a sequence
    /// (teacher forcing), each from its own window of the last `H` frames.
    ///
    /// A window never reaches back past an episode start: frame `j` is in the
    /// window of frame `t` only if no episode starts in `j + 1 ..= t`.
    /// Costs `H` frames of attention per prediction; for training on sampled
    /// windows call [`TransitionModel::predict`] directly.
    ///
    /// # Shapes
    /// - `z`: `[batch, frames, P, D]`, `actions`: `[batch, frames]`
    /// - `episode_start`: `[batch, frames]`, true where a new episode begins
    /// - output: `[batch, frames, P, D]`, frame `t` predicting `z_{t+1}`
    pub fn forward(
        &self,
        z: Tensor<4>,
        actions: Tensor<2, Int>,
        episode_start: Option<Tensor<2, Bool>>,
    ) -> Tensor<4> {
        let [b, t, p, d] = z.dims();
        let h = self.history;
        let device = z.device();
        // Left-pad with H − 1 empty frames, then cut one window per frame.
        let pad = |x: Tensor<4>| Tensor::cat(vec![Tensor::zeros([b, h - 1, p, d], &device), x], 1);
        let zp = pad(z); // [b, t+h−1, P, D]
        let ap = Tensor::cat(vec![Tensor::<2, Int>::zeros([b, h - 1], &device), actions], 1);
        let starts: Vec<bool> = match episode_start {
            Some(s) => s.into_data().try_to_vec::<bool>().unwrap_or_else(|_| vec![false; b * t]),
            None => vec![false; b * t],
        };
        let mut valid = Vec::with_capacity(b * t * h);
        for i in 0..b {
            for end in 0..t {
                for slot in 0..h {
                    // window slot `slot` holds frame end − (h − 1 − slot)
                    let back = h - 1 - slot;
                    let ok = back <= end && !(end + 1 - back..=end).any(|g| starts[i * t + g]);
                    valid.push(ok);
                }
            }
        }
        let windows: Vec<Tensor<4>> =
            (0..t).map(|end| zp.clone().slice_dim(1, end..end + h)).collect();
        let wz = Tensor::stack::<5>(windows, 1).reshape([b * t, h, p, d]);
        let wa: Vec<Tensor<2, Int>> =
            (0..t).map(|end| ap.clone().slice_dim(1, end..end + h)).collect();
        let wa = Tensor::stack::<3>(wa, 1).reshape([b * t, h]);
        let valid = Tensor::<2, Bool>::from_data(TensorData::new(valid, [b * t, h]), &device);
        self.predict(wz, wa, Some(valid)).reshape([b, t, p, d])
    }

    /// Imagine `ẑ^{(a)}_{t+1}` for every action `a` at once.
    ///
    /// The context frames (all but the last) are run once per sample and
    /// their keys/values reused by the `|A|` candidates, which differ only in
    /// the last frame's action token. Equal to [`TransitionModel::predict`]
    /// with each candidate as the last action.
    ///
    /// # Shapes
    /// - `z`: `[batch, K, P, D]`, `1 ≤ K ≤ H`, the last frame is `z_t`
    /// - `past_actions`: `[batch, K − 1]`, the actions taken after each earlier frame
    /// - `valid`: `[batch, K]`, false for frames before an episode start (the last must be valid)
    /// - output: `[batch, |A|, P, D]`
    pub fn imagine(
        &self,
        z: Tensor<4>,
        past_actions: Option<Tensor<2, Int>>,
        valid: Option<Tensor<2, Bool>>,
    ) -> Tensor<4> {
        let [b, k, p, d] = z.dims();
        let device = z.device();
        let na = self.num_actions;
        assert!(k >= 1 && k <= self.history, "imagine needs 1..=H context frames, got {k}");
        let s0 = self.history - k;
        let last = z.clone().slice_dim(1, k - 1..k); // [b, 1, P, D]

        // Context frames: keys/values per block, computed once per sample.
        let mut past: Vec<KeyValues> = Vec::new();
        if k > 1 {
            let pa = past_actions.expect("past_actions needed for more than one frame");
            let mut x = self.tokens(z.slice_dim(1, 0..k - 1), pa, s0);
            let ctx_valid = valid.clone().map(|v| v.slice_dim(1, 0..k - 1));
            let mask = self.mask(b, k - 1, 0, k - 1, ctx_valid, &device);
            for block in &self.blocks {
                let (y, kv) = block.forward(x, None, Some(mask.clone()));
                x = y;
                past.push(kv.repeat_rows(na));
            }
        }

        // The current frame once per candidate action: batch b·|A|.
        let cand: Vec<i64> = (0..b).flat_map(|_| 0..na as i64).collect();
        let cand = Tensor::<2, Int>::from_data(TensorData::new(cand, [b * na, 1]), &device);
        let last_rep = last.clone().expand([b, na, p, d]).reshape([b * na, 1, p, d]);
        let mut x = self.tokens(last_rep, cand, self.history - 1); // [b·|A|, P+1, D]
        let valid_rep =
            valid.map(|v| v.unsqueeze_dim::<3>(1).expand([b, na, k]).reshape([b * na, k]));
        let mask = self.mask(b * na, 1, k - 1, k, valid_rep, &device);
        for (i, block) in self.blocks.iter().enumerate() {
            x = block.forward(x, past.get(i), Some(mask.clone())).0;
        }
        let x = x.slice_dim(1, 0..p); // [b·|A|, P, D]
        let pred = last.reshape([b, 1, p, d]).expand([b, na, p, d]).reshape([b * na, p, d])
            + self.head.forward(self.norm.forward(x));
        pred.reshape([b, na, p, d])
    }

    /// Attention mask for `q_frames` query frames starting at window frame
    /// `q0` over key frames `0 .. k_frames` of the same window (`true` =
    /// blocked): a later frame, or an invalid frame other than the query's own.
    fn mask(
        &self,
        batch: usize,
        q_frames: usize,
        q0: usize,
        k_frames: usize,
        valid: Option<Tensor<2, Bool>>,
        device: &Device,
    ) -> Tensor<4, Bool> {
        let n = self.patches + 1;
        let (lq, lk) = (q_frames * n, k_frames * n);
        let valid: Option<Vec<bool>> = valid.and_then(|v| v.into_data().try_to_vec::<bool>().ok());
        let rows = if valid.is_some() { batch } else { 1 };
        let mut m = Vec::with_capacity(rows * lq * lk);
        for r in 0..rows {
            for iq in 0..lq {
                let fq = q0 + iq / n;
                for ik in 0..lk {
                    let fk = ik / n;
                    let invalid = match &valid {
                        Some(v) => fk != fq && !v.get(r * k_frames + fk).copied().unwrap_or(true),
                        None => false,
                    };
                    m.push(fk > fq || invalid);
                }
            }
        }
        let m = Tensor::<4, Bool>::from_data(TensorData::new(m, [rows, 1, lq, lk]), device);
        m.expand([batch, self.heads, lq, lk])
    }
}
