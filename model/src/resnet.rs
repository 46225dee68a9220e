//! The policy's depth encoder: a ResNet with GroupNorm, as in DD-PPO.
//!
//! Habitat's `ResNetEncoder`: a stem (conv, GroupNorm, ReLU, max-pool), four
//! stages of basic or bottleneck blocks (strides 1, 2, 2, 2; widths base ×1,
//! ×2, ×4, ×8), a 3×3 compression conv to about 2048 flat features, then a
//! linear layer with ReLU. GroupNorm instead of BatchNorm, because rollouts
//! see batches of a few correlated frames.

use crate::ShapeError;
use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// Configuration of [`ResNetEncoder`].
#[derive(Config, Debug)]
pub struct ResNetEncoderConfig {
    /// Input channels (1 for depth).
    #[config(default = 1)]
    pub in_channels: usize,
    /// Input height and width (square).
    #[config(default = 64)]
    pub input_size: usize,
    /// Width of the first stage (habitat: 32).
    #[config(default = 16)]
    pub base_planes: usize,
    /// GroupNorm groups (habitat: base_planes / 2).
    #[config(default = 8)]
    pub num_groups: usize,
    /// Blocks per stage (ResNet-18: [2, 2, 2, 2]; ResNet-50: [3, 4, 6, 3]).
    #[config(default = "[1, 1, 1, 1]")]
    pub layers: [usize; 4],
    /// Bottleneck blocks (expansion 4, ResNet-50) instead of basic blocks.
    #[config(default = false)]
    pub bottleneck: bool,
    /// Stem kernel (7 as in ResNet; 3 is enough for small inputs).
    #[config(default = 3)]
    pub stem_kernel: usize,
    /// Flat size after the compression conv (habitat: 2048).
    #[config(default = 2048)]
    pub compressed_features: usize,
    /// Output feature size.
    #[config(default = 512)]
    pub output_dim: usize,
}

impl ResNetEncoderConfig {
    /// The narrow CPU default: 64×64 depth, base 16, one basic block per stage.
    pub fn cpu_default() -> Self {
        Self::new()
    }

    /// The GPU configuration: ResNet-18-like (habitat `resnet18`, base 32) at 256×256.
    pub fn resnet18_256() -> Self {
        Self::new()
            .with_input_size(256)
            .with_base_planes(32)
            .with_num_groups(16)
            .with_layers([2, 2, 2, 2])
            .with_stem_kernel(7)
    }

    /// ResNet-50-like (bottleneck blocks, base 32) at 256×256.
    pub fn resnet50_256() -> Self {
        Self::resnet18_256().with_layers([3, 4, 6, 3]).with_bottleneck(true)
    }

    /// Spatial size after the stem and the four stages.
    pub fn final_spatial(&self) -> usize {
        let mut s = conv_out(self.input_size, self.stem_kernel, 2, self.stem_kernel / 2);
        s = conv_out(s, 3, 2, 1); // max-pool
        for _ in 0..3 {
            s = conv_out(s, 3, 2, 1);
        }
        s
    }

    fn expansion(&self) -> usize {
        if self.bottleneck { 4 } else { 1 }
    }

    /// Channels out of the compression conv.
    pub fn compression_channels(&self) -> usize {
        let s = self.final_spatial();
        (self.compressed_features as f64 / (s * s) as f64).round().max(1.0) as usize
    }

    /// Build the encoder on `device`. Panics on a configuration whose sizes
    /// do not fit (GroupNorm groups must divide every width); use
    /// [`ResNetEncoderConfig::check`] first on user input.
    pub fn init(&self, device: &Device) -> ResNetEncoder {
        let gn = |c: usize| GroupNormConfig::new(self.num_groups.min(c), c).init(device);
        let stem = Conv2dConfig::new([self.in_channels, self.base_planes], [self.stem_kernel; 2])
            .with_stride([2, 2])
            .with_padding(pad(self.stem_kernel / 2))
            .with_bias(false)
            .init(device);
        let mut blocks = Vec::new();
        let mut in_c = self.base_planes;
        for (stage, &n) in self.layers.iter().enumerate() {
            let planes = self.base_planes << stage;
            for b in 0..n {
                let stride = if stage > 0 && b == 0 { 2 } else { 1 };
                blocks.push(ResBlock::new(in_c, planes, stride, self.bottleneck, &gn, device));
                in_c = planes * self.expansion();
            }
        }
        let cc = self.compression_channels();
        let s = self.final_spatial();
        ResNetEncoder {
            stem,
            stem_norm: gn(self.base_planes),
            pool: MaxPool2dConfig::new([3, 3]).with_strides([2, 2]).with_padding(pad(1)).init(),
            blocks,
            compress: conv3(in_c, cc, 1, device),
            compress_norm: gn(cc),
            fc: LinearConfig::new(cc * s * s, self.output_dim).init(device),
        }
    }

    /// Check the sizes: every width divisible by its GroupNorm group count, output non-empty.
    pub fn check(&self) -> Result<(), ShapeError> {
        if self.final_spatial() == 0 {
            return Err(ShapeError(format!(
                "input_size {} is too small for a ResNet (needs ≥ 32)",
                self.input_size
            )));
        }
        for stage in 0..4 {
            let c = self.base_planes << stage;
            if !c.is_multiple_of(self.num_groups.min(c)) {
                return Err(ShapeError(format!(
                    "num_groups {} does not divide width {c}",
                    self.num_groups
                )));
            }
        }
        let cc = self.compression_channels();
        if !cc.is_multiple_of(self.num_groups.min(cc)) {
            return Err(ShapeError(format!(
                "num_groups {} does not divide the {cc} compression channels",
                self.num_groups
            )));
        }
        Ok(())
    }
}

fn conv_out(size: usize, k: usize, stride: usize, pad: usize) -> usize {
    (size + 2 * pad).saturating_sub(k) / stride + 1
}

fn pad(p: usize) -> PaddingConfig2d {
    PaddingConfig2d::Explicit(p, p, p, p)
}

fn conv3(cin: usize, cout: usize, stride: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([cin, cout], [3, 3])
        .with_stride([stride, stride])
        .with_padding(pad(1))
        .with_bias(false)
        .init(device)
}

fn conv1(cin: usize, cout: usize, stride: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([cin, cout], [1, 1])
        .with_stride([stride, stride])
        .with_bias(false)
        .init(device)
}

/// A residual block: two 3×3 convs (basic) or 1×1, 3×3, 1×1 (bottleneck).
#[derive(Module, Debug)]
pub struct ResBlock {
    convs: Vec<Conv2d>,
    norms: Vec<GroupNorm>,
    downsample: Option<Downsample>,
}

/// The 1×1 projection of the skip path when the shape changes.
#[derive(Module, Debug)]
pub struct Downsample {
    conv: Conv2d,
    norm: GroupNorm,
}

impl ResBlock {
    fn new(
        in_c: usize,
        planes: usize,
        stride: usize,
        bottleneck: bool,
        gn: &dyn Fn(usize) -> GroupNorm,
        device: &Device,
    ) -> Self {
        let (convs, out_c) = if bottleneck {
            let out = planes * 4;
            (
                vec![
                    conv1(in_c, planes, 1, device),
                    conv3(planes, planes, stride, device),
                    conv1(planes, out, 1, device),
                ],
                out,
            )
        } else {
            (vec![conv3(in_c, planes, stride, device), conv3(planes, planes, 1, device)], planes)
        };
        let norms = convs.iter().map(|c| gn(c.weight.dims()[0])).collect();
        let downsample = (stride != 1 || in_c != out_c)
            .then(|| Downsample { conv: conv1(in_c, out_c, stride, device), norm: gn(out_c) });
        Self { convs, norms, downsample }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let skip = match &self.downsample {
            Some(d) => d.norm.forward(d.conv.forward(x.clone())),
            None => x.clone(),
        };
        let mut y = x;
        let last = self.convs.len() - 1;
        for (i, (c, n)) in self.convs.iter().zip(&self.norms).enumerate() {
            y = n.forward(c.forward(y));
            if i < last {
                y = relu(y);
            }
        }
        relu(y + skip)
    }
}

/// ResNet depth encoder with GroupNorm; see [`ResNetEncoderConfig`].
#[derive(Module, Debug)]
pub struct ResNetEncoder {
    stem: Conv2d,
    stem_norm: GroupNorm,
    pool: MaxPool2d,
    blocks: Vec<ResBlock>,
    compress: Conv2d,
    compress_norm: GroupNorm,
    fc: Linear,
}

impl ResNetEncoder {
    /// # Shapes
    /// - `depth`: `[batch, in_channels, input_size, input_size]`, normalized to [0, 1]
    /// - output: `[batch, output_dim]`
    pub fn forward(&self, depth: Tensor<4>) -> Tensor<2> {
        let x = relu(self.stem_norm.forward(self.stem.forward(depth))); // [b, base, s/2, s/2]
        let mut x = self.pool.forward(x); // [b, base, s/4, s/4]
        for block in &self.blocks {
            x = block.forward(x);
        } // [b, 8·base·exp, s/32, s/32]
        let x = relu(self.compress_norm.forward(self.compress.forward(x))); // [b, cc, s/32, s/32]
        let [b, c, h, w] = x.dims();
        relu(self.fc.forward(x.reshape([b, c * h * w]))) // [b, output_dim]
    }
}
