//! The observation model `z = enc(d)`: a ViT patch encoder over depth.
//!
//! Trained once by self-supervised depth reconstruction (masked patches or
//! plain), then frozen: the world model and the policy only ever see its
//! output, computed on a non-autodiff copy, and no optimizer is handed its
//! parameters. The layout follows DINOv2 (patch conv, optional class token,
//! learned positions, pre-norm blocks with fused qkv and optional LayerScale,
//! final LayerNorm), so [`PatchEncoderConfig::depth_anything_v2_vits`] has
//! the shape of Depth Anything V2's ViT-S encoder.

use crate::{ShapeError, WeightsError};
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig};
use burn::tensor::{Bool, Device, Tensor};

use crate::transformer::{Block, BlockConfig};

/// Configuration of [`PatchEncoder`].
#[derive(Config, Debug)]
pub struct PatchEncoderConfig {
    /// Input height and width (square).
    #[config(default = 64)]
    pub image_size: usize,
    /// Patch side; `image_size` must be a multiple.
    #[config(default = 8)]
    pub patch_size: usize,
    /// Input channels (1: depth; 3 for RGB-trained weights such as Depth Anything).
    #[config(default = 1)]
    pub in_channels: usize,
    /// Token width `D`.
    #[config(default = 128)]
    pub d_model: usize,
    /// Transformer blocks.
    #[config(default = 4)]
    pub layers: usize,
    /// Attention heads.
    #[config(default = 4)]
    pub heads: usize,
    /// MLP hidden width as a multiple of `d_model`.
    #[config(default = 4)]
    pub mlp_ratio: usize,
    /// A learned class token in front (DINOv2); it is dropped from the output.
    #[config(default = false)]
    pub class_token: bool,
    /// LayerScale initial value (DINOv2: 1e-5), `None` for none.
    #[config(default = "None")]
    pub layer_scale: Option<f64>,
    /// Depth-Anything's input rule inside [`PatchEncoder::forward`]: the
    /// caller's `[b, 1, S, S]` depth in [0, 1] is repeated to 3 channels,
    /// resized (bilinear) to `image_size` and normalised with ImageNet's
    /// mean and std, as RGB-trained weights expect.
    #[config(default = false)]
    pub depth_input: bool,
}

/// ImageNet's per-channel mean and std (Depth-Anything's normalisation).
const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

impl PatchEncoderConfig {
    /// The tiny default: 64×64 depth, 8×8 patches → P = 64 tokens of D = 128, 4 blocks.
    pub fn tiny() -> Self {
        Self::new()
    }

    /// The shape of Depth Anything V2 ViT-S (DINOv2-S/14): 518×518 RGB, patch 14
    /// (37×37 = 1369 tokens), D 384, 12 blocks, 6 heads, class token, LayerScale.
    pub fn depth_anything_v2_vits() -> Self {
        Self::new()
            .with_image_size(518)
            .with_patch_size(14)
            .with_in_channels(3)
            .with_d_model(384)
            .with_layers(12)
            .with_heads(6)
            .with_class_token(true)
            .with_layer_scale(Some(1e-5))
    }

    /// Patches per side.
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    /// Patch tokens `P`.
    pub fn num_patches(&self) -> usize {
        self.grid() * self.grid()
    }

    /// Check the sizes.
    pub fn check(&self) -> Result<(), ShapeError> {
        if self.patch_size == 0 || !self.image_size.is_multiple_of(self.patch_size) {
            return Err(ShapeError(format!(
                "image_size {} is not a multiple of patch_size {}",
                self.image_size, self.patch_size
            )));
        }
        if self.heads == 0 || !self.d_model.is_multiple_of(self.heads) {
            return Err(ShapeError(format!(
                "d_model {} is not a multiple of heads {}",
                self.d_model, self.heads
            )));
        }
        Ok(())
    }

    /// Build the encoder on `device`.
    pub fn init(&self, device: &Device) -> PatchEncoder {
        let d = self.d_model;
        let tokens = self.num_patches() + usize::from(self.class_token);
        let normal = Initializer::Normal { mean: 0.0, std: 0.02 };
        let block =
            BlockConfig::new(d, self.heads, d * self.mlp_ratio).with_layer_scale(self.layer_scale);
        PatchEncoder {
            patch_embed: Conv2dConfig::new([self.in_channels, d], [self.patch_size; 2])
                .with_stride([self.patch_size; 2])
                .init(device),
            class_token: self.class_token.then(|| normal.init([1, 1, d], device)),
            pos_embed: normal.init([1, tokens, d], device),
            blocks: (0..self.layers).map(|_| block.init(device)).collect(),
            norm: LayerNormConfig::new(d).with_epsilon(1e-6).init(device),
            depth_input: self.depth_input,
            image_size: self.image_size,
        }
    }
}

/// What loading a Depth-Anything-V2 / DINOv2 file did.
#[derive(Debug, Clone)]
pub struct LoadReport {
    /// Our tensors set from the file.
    pub applied: usize,
    /// The file's position-embedding grid, when it was resampled to ours
    /// (another input size than the weights were trained at).
    pub resampled_from: Option<usize>,
    /// The file's tensors no part of the encoder (the DPT head, the mask token, ...).
    pub unused: Vec<String>,
}

/// The file's names (Depth-Anything-V2's `pretrained.` prefix optional, DINOv2's
/// own layout) to ours, applied in order to every key.
const DINOV2_KEYS: [(&str, &str); 9] = [
    (r"^pretrained\.", ""),
    (r"^patch_embed\.proj\.", "patch_embed."),
    (r"^cls_token$", "class_token"),
    (r"^blocks\.(\d+)\.attn\.qkv\.", "blocks.$1.qkv."),
    (r"^blocks\.(\d+)\.attn\.proj\.", "blocks.$1.proj."),
    (r"^blocks\.(\d+)\.mlp\.fc1\.", "blocks.$1.fc1."),
    (r"^blocks\.(\d+)\.mlp\.fc2\.", "blocks.$1.fc2."),
    (r"^blocks\.(\d+)\.ls1\.gamma$", "blocks.$1.ls1"),
    (r"^blocks\.(\d+)\.ls2\.gamma$", "blocks.$1.ls2"),
];

impl PatchEncoder {
    /// Loads a user's Depth-Anything-V2 (or plain DINOv2) encoder weights into
    /// this encoder, which must have their shape (e.g.
    /// [`PatchEncoderConfig::depth_anything_v2_vits`]): a PyTorch state dict
    /// (`.pth` / `.pt`, read by burn-store's `PytorchStore`) or a
    /// safetensors conversion (`SafetensorsStore`), with DINOv2's key names
    /// (`pretrained.blocks.N.attn.qkv.weight`, ...). PyTorch's layouts are
    /// undone by burn-store's `PyTorchToBurnAdapter` (Linear weights
    /// transposed, norms' weight/bias). Every tensor of ours must come from
    /// the file with its shape; the file's others (the DPT depth head, the
    /// mask token) are listed as unused. Nothing is downloaded.
    ///
    /// The one tensor that may differ is the position embedding: weights
    /// trained on an `M × M` grid (518 px: 37 × 37) load into an encoder of
    /// another input size by resampling their grid to ours as DINOv2 does
    /// (bicubic, `a = −0.75`, half-pixel centres, the scale
    /// `(G + 0.1) / M` of its `interpolate_offset`, no antialiasing; the
    /// class token's position kept), once, at load time.
    pub fn load_dinov2(
        mut self,
        path: &std::path::Path,
    ) -> Result<(PatchEncoder, LoadReport), WeightsError> {
        let bad = |message: String| WeightsError { path: path.to_path_buf(), message };
        if !path.is_file() {
            return Err(bad("no such file".into()));
        }
        let mut result = self.apply_dinov2(path)?;
        let mut resampled_from = None;
        // Weights of another grid: load their position embedding as it is, then resample it to ours.
        if let [burn::store::ApplyError::ShapeMismatch { path: p, expected, found }] =
            result.errors.as_slice()
            && p == "pos_embed"
            && let (Some(m), Some(g), [1, t0, d0], [1, _, d]) = (
                self.file_grid(found.as_slice()),
                self.file_grid(expected.as_slice()),
                found.as_slice(),
                expected.as_slice(),
            )
            && d0 == d
        {
            let (t0, d) = (*t0, *d);
            let dev = self.pos_embed.val().device();
            self.pos_embed = Param::from_tensor(Tensor::zeros([1, t0, d], &dev));
            result = self.apply_dinov2(path)?;
            let theirs: Vec<f32> = self
                .pos_embed
                .val()
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .map_err(|e| bad(format!("pos_embed: {e:?}")))?;
            let cls = usize::from(self.class_token.is_some());
            let mut ours = theirs[..cls * d].to_vec();
            ours.extend(resample_positions(&theirs[cls * d..], m, g, d));
            self.pos_embed =
                Param::from_tensor(Tensor::<1>::from_floats(ours.as_slice(), &dev).reshape([
                    1,
                    cls + g * g,
                    d,
                ]));
            resampled_from = Some(m);
        }
        if !result.errors.is_empty() {
            let errs: Vec<String> = result.errors.iter().take(3).map(|e| e.to_string()).collect();
            return Err(bad(format!(
                "{} tensors do not fit this encoder (is it the configured ViT size?): {}",
                result.errors.len(),
                errs.join("; ")
            )));
        }
        if !result.missing.is_empty() {
            let miss: Vec<&str> = result.missing.iter().take(8).map(|(p, _)| p.as_str()).collect();
            return Err(bad(format!(
                "{} of the encoder's tensors are not in the file (first: {}); expected Depth-Anything-V2 / DINOv2 names such as `pretrained.blocks.0.attn.qkv.weight`",
                result.missing.len(),
                miss.join(", ")
            )));
        }
        Ok((
            self,
            LoadReport { applied: result.applied.len(), unused: result.unused, resampled_from },
        ))
    }

    /// The grid side `M` of a position embedding of shape `dims`
    /// (`[1, class + M², D]`), if it is one.
    fn file_grid(&self, dims: &[usize]) -> Option<usize> {
        let cls = usize::from(self.class_token.is_some());
        let t = dims.get(1)?.checked_sub(cls)?;
        let m = (t as f64).sqrt().round() as usize;
        (m > 0 && m * m == t).then_some(m)
    }

    /// One pass of the file's tensors into this encoder.
    fn apply_dinov2(
        &mut self,
        path: &std::path::Path,
    ) -> Result<burn::store::ApplyResult, WeightsError> {
        let bad = |message: String| WeightsError { path: path.to_path_buf(), message };
        use burn::store::{ModuleSnapshot, PyTorchToBurnAdapter, PytorchStore, SafetensorsStore};
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
        let result = match ext {
            "safetensors" => {
                let mut store = SafetensorsStore::from_file(path)
                    .with_from_adapter(PyTorchToBurnAdapter)
                    .allow_partial(true)
                    .validate(false);
                for (from, to) in DINOV2_KEYS {
                    store = store.with_key_remapping(from, to);
                }
                self.load_from(&mut store).map_err(|e| bad(e.to_string()))?
            }
            "pth" | "pt" | "bin" => {
                let mut store = PytorchStore::from_file(path).allow_partial(true).validate(false);
                for (from, to) in DINOV2_KEYS {
                    store = store.with_key_remapping(from, to);
                }
                self.load_from(&mut store).map_err(|e| bad(e.to_string()))?
            }
            _ => {
                return Err(bad(
                    "expected a PyTorch state dict (.pth, .pt) or a .safetensors file".into(),
                ));
            }
        };
        Ok(result)
    }
}

/// PyTorch's bicubic convolution weights (`a = −0.75`) of the four taps
/// around a source coordinate with fractional part `t`.
fn cubic_weights(t: f64) -> [f64; 4] {
    const A: f64 = -0.75;
    let near = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// Resamples a row-major `m × m` grid of `d`-vectors to `g × g` as
/// DINOv2's `interpolate_pos_encoding` does: `F.interpolate` bicubic with
/// `scale_factor = (g + 0.1) / m`, `align_corners = False`, no antialias
/// (source `= (i + ½) · m / (g + 0.1) − ½`, taps clamped to the border).
pub fn resample_positions(grid: &[f32], m: usize, g: usize, d: usize) -> Vec<f32> {
    if m == g {
        return grid.to_vec();
    }
    let inv = m as f64 / (g as f64 + 0.1);
    let taps: Vec<([usize; 4], [f64; 4])> = (0..g)
        .map(|i| {
            let src = (i as f64 + 0.5) * inv - 0.5;
            let f = src.floor();
            let idx = [-1i64, 0, 1, 2].map(|k| (f as i64 + k).clamp(0, m as i64 - 1) as usize);
            (idx, cubic_weights(src - f))
        })
        .collect();
    let mut out = vec![0.0f32; g * g * d];
    for (i, (ri, rw)) in taps.iter().enumerate() {
        for (j, (ci, cw)) in taps.iter().enumerate() {
            for c in 0..d {
                let mut acc = 0.0f64;
                for (a, &r) in ri.iter().enumerate() {
                    let mut row = 0.0f64;
                    for (b, &col) in ci.iter().enumerate() {
                        row += cw[b] * grid[(r * m + col) * d + c] as f64;
                    }
                    acc += rw[a] * row;
                }
                out[(i * g + j) * d + c] = acc as f32;
            }
        }
    }
    out
}

/// ViT patch encoder; see [`PatchEncoderConfig`].
#[derive(Module, Debug)]
pub struct PatchEncoder {
    patch_embed: Conv2d,
    class_token: Option<Param<Tensor<3>>>,
    pos_embed: Param<Tensor<3>>,
    blocks: Vec<Block>,
    norm: LayerNorm,
    depth_input: bool,
    image_size: usize,
}

impl PatchEncoder {
    /// Depth-Anything's input rule (see [`PatchEncoderConfig::depth_input`]).
    fn depth_to_image(&self, depth: Tensor<4>) -> Tensor<4> {
        let [b, c, _, _] = depth.dims();
        let s = self.image_size;
        let x = crate::decoders::resize(depth, [s, s]);
        let x = if c == 1 { x.expand([b, 3, s, s]) } else { x };
        let dev = x.device();
        let mean = Tensor::<1>::from_floats(IMAGENET_MEAN, &dev).reshape([1, 3, 1, 1]);
        let std = Tensor::<1>::from_floats(IMAGENET_STD, &dev).reshape([1, 3, 1, 1]);
        (x - mean) / std
    }

    /// Encode a batch of images into patch features.
    ///
    /// # Shapes
    /// - `image`: `[batch, in_channels, image_size, image_size]`
    /// - output: `[batch, P, D]`, patches in row-major order
    pub fn forward(&self, image: Tensor<4>) -> Tensor<3> {
        self.forward_masked(image, None)
    }

    /// As [`PatchEncoder::forward`], with the patches where `drop` is true
    /// replaced by a zero token before the blocks (masked-reconstruction
    /// pre-training: the decoder must fill them in from the rest).
    ///
    /// # Shapes
    /// - `drop`: `[batch, P]`
    pub fn forward_masked(&self, image: Tensor<4>, drop: Option<Tensor<2, Bool>>) -> Tensor<3> {
        let image = if self.depth_input { self.depth_to_image(image) } else { image };
        let x = self.patch_embed.forward(image); // [b, D, g, g]
        let [b, d, gh, gw] = x.dims();
        let mut x = x.reshape([b, d, gh * gw]).swap_dims(1, 2); // [b, P, D]
        if let Some(drop) = drop {
            x = x.mask_fill(drop.unsqueeze_dim::<3>(2).expand([b, gh * gw, d]), 0.0);
        }
        let has_cls = self.class_token.is_some();
        if let Some(cls) = &self.class_token {
            x = Tensor::cat(vec![cls.val().expand([b, 1, d]), x], 1); // [b, 1+P, D]
        }
        x = x + self.pos_embed.val(); // broadcast over the batch
        for block in &self.blocks {
            x = block.forward(x, None, None).0;
        }
        let x = self.norm.forward(x);
        if has_cls {
            let l = x.dims()[1];
            x.slice_dim(1, 1..l)
        } else {
            x
        }
    }
}
