//! The factorised 3D UNet: per level, spatio-temporal layers (a spatial residual block, a
//! temporal convolution block and, at the attention resolutions, a spatial transformer with
//! cross-attention on the action condition and temporal attention), then a down- or upsample.
//!
//! The noisy target frames are concatenated on channels with the `h` context frames (every
//! target frame sees all of them); the sinusoidal timestep embedding enters every residual
//! block; the output is the v-prediction for each target frame.

use burn::module::{Param, RunningState};
use burn::prelude::*;
use burn::tensor::activation::silu;
use serde::{Deserialize, Serialize};

use super::attention::{
    SpatialTransformer, TemporalAttention, spatial_transformer_flops, spatial_transformer_params,
    temporal_attention_flops, temporal_attention_params,
};
use super::resnet::{
    BlockOptions, ResBlock2d, TemporalConvBlock, group_norm, norm_params, resblock_flops, resblock_params,
    temporal_block_flops, temporal_block_params,
};
use super::{batch_into_frames, frames_into_batch, timestep_embedding, upsample2x};
use crate::layers::{Conv2d, Dense, GroupNorm, Kernels, conv_params, dense_params};

/// Configuration of the UNet; field names are final once a checkpoint is saved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UNet3dConfig {
    pub image_size: usize,
    /// Context frames concatenated to each noisy frame (`h(x)`).
    pub context_frames: usize,
    /// Predicted frames per clip.
    pub frames: usize,
    pub base_channels: usize,
    pub channel_mults: Vec<usize>,
    pub layers_per_block: usize,
    /// Resolutions (in pixels) with attention.
    pub attention_resolutions: Vec<usize>,
    /// Channels per attention head.
    pub head_dim: usize,
    /// Width of the action condition tokens.
    pub cond_dim: usize,
    /// Condition tokens each frame attends to (history action tokens plus its own).
    pub cond_tokens: usize,
    pub norm_groups: usize,
    pub ff_mult: usize,
    /// Convolutions per temporal block.
    pub temporal_convs: usize,
    pub dropout: f64,
    /// The implementation of each heavy operation (`conv`, `compute`, `norm` in the JSON).
    #[serde(flatten)]
    pub kernels: Kernels,
}

/// Standardises the condition tokens: subtracts a running estimate of their mean (per channel)
/// and divides by one of their root mean square about it (batch norm's statistics, without
/// affine). `L_NORM` sets a token's norm to the frame change, `|z_x_t − z_x_{t−1}|`, small in
/// slow scenes; shrinking every token that far leaves the part they share (the projections'
/// biases) larger than the part the sensors change, and the cross-attention then sees tokens
/// that barely differ. Centred, what differs is all that is left; one scale for all tokens keeps
/// how much they differ from one another.
#[derive(Module, Debug)]
pub struct TokenNorm<B: Backend> {
    /// `[d]`: the running mean.
    pub mean: RunningState<Tensor<B, 1>>,
    /// `[1]`: the running mean square about the mean (its one entry counts as a parameter).
    pub mean_square: RunningState<Tensor<B, 1>>,
    pub momentum: f64,
}

impl<B: Backend> TokenNorm<B> {
    pub fn new(d: usize, device: &B::Device) -> Self {
        Self {
            mean: RunningState::new(Tensor::zeros([d], device)),
            mean_square: RunningState::new(Tensor::ones([1], device)),
            momentum: 0.1,
        }
    }

    /// Training (autodiff) uses the batch's statistics and updates the running ones; inference
    /// uses the running ones.
    ///
    /// # Shapes
    /// - `x`: `[..., d]` → the same
    pub fn forward<const D: usize>(&self, x: Tensor<B, D>) -> Tensor<B, D> {
        let device = x.device();
        let dims = x.dims();
        let d = dims[D - 1];
        let rows = x.reshape([dims.iter().product::<usize>() / d, d]);
        let (mean, mean_square) = if B::ad_enabled(&device) {
            let mean = rows.clone().mean_dim(0);
            let mean_square = (rows.clone() - mean.clone()).square().mean();
            let m = self.momentum;
            // Detached: the running statistics take no part in the loss, and a tracked blend
            // would chain every step's update into one autodiff graph that is never freed.
            let blend = |running: &RunningState<Tensor<B, 1>>, batch: Tensor<B, 1>| {
                (running.value_sync().to_device(&device).mul_scalar(1.0 - m) + batch.mul_scalar(m)).detach()
            };
            self.mean.update(blend(&self.mean, mean.clone().reshape([d])));
            self.mean_square.update(blend(&self.mean_square, mean_square.clone()));
            (mean, mean_square)
        } else {
            (
                self.mean.value().to_device(&device).reshape([1, d]),
                self.mean_square.value().to_device(&device),
            )
        };
        ((rows - mean) / (mean_square + 1e-8).sqrt().reshape([1, 1])).reshape(dims)
    }
}

/// One spatio-temporal layer.
#[derive(Module, Debug)]
pub struct Layer<B: Backend> {
    pub resnet: ResBlock2d<B>,
    pub temporal_conv: TemporalConvBlock<B>,
    pub spatial: Option<SpatialTransformer<B>>,
    pub temporal_attention: Option<TemporalAttention<B>>,
}

/// One resolution level: its layers, then a down- or upsampling convolution.
#[derive(Module, Debug)]
pub struct Level<B: Backend> {
    pub layers: Vec<Layer<B>>,
    pub resample: Option<Conv2d<B>>,
}

#[derive(Module, Debug)]
pub struct UNet3d<B: Backend> {
    pub time_embed: Vec<Dense<B>>,
    /// I2VGen's context embedding: an MLP over the condition tokens (with a residual here).
    pub cond_norm: TokenNorm<B>,
    pub cond_embed: Vec<Dense<B>>,
    pub cond_position: Param<Tensor<B, 2>>,
    pub conv_in: Conv2d<B>,
    pub down: Vec<Level<B>>,
    pub mid: Vec<Layer<B>>,
    pub up: Vec<Level<B>>,
    pub norm_out: GroupNorm<B>,
    pub conv_out: Conv2d<B>,
    pub frames: usize,
    pub base_channels: usize,
}

/// What a layer at one level has.
#[derive(Debug, Clone, Copy)]
struct LayerPlan {
    c_in: usize,
    c_out: usize,
    attention: bool,
    resolution: usize,
}

/// The channel bookkeeping of the down and up paths, shared by `init`, the parameter count and
/// the FLOP count.
struct Plan {
    down: Vec<(Vec<LayerPlan>, bool)>,
    mid: usize,
    mid_resolution: usize,
    up: Vec<(Vec<LayerPlan>, bool)>,
}

impl UNet3dConfig {
    /// Checks the configuration; returns a message naming the first problem.
    pub fn check(&self) -> Result<(), String> {
        let levels = self.channel_mults.len();
        if levels == 0 {
            return Err("`channel_mults` is empty; expected one multiplier per level".into());
        }
        if !self.image_size.is_power_of_two() || self.image_size >> (levels - 1) < 4 {
            return Err(format!(
                "`image_size` {} must be a power of two that halves {} times to at least 4",
                self.image_size,
                levels - 1
            ));
        }
        for (l, m) in self.channel_mults.iter().enumerate() {
            let c = self.base_channels * m;
            if !c.is_multiple_of(self.norm_groups.min(c)) {
                return Err(format!(
                    "level {l} has {c} channels, not divisible into {} groups",
                    self.norm_groups
                ));
            }
            if self.attention_resolutions.contains(&(self.image_size >> l))
                && !c.is_multiple_of(self.head_dim)
            {
                return Err(format!(
                    "level {l} has {c} channels, not divisible into heads of {}",
                    self.head_dim
                ));
            }
        }
        if self.layers_per_block == 0 || self.frames == 0 || self.cond_tokens == 0 {
            return Err("`layers_per_block`, `frames` and `cond_tokens` must be positive".into());
        }
        Ok(())
    }

    pub fn time_dim(&self) -> usize {
        4 * self.base_channels
    }

    fn plan(&self) -> Plan {
        let chans: Vec<usize> = self.channel_mults.iter().map(|m| m * self.base_channels).collect();
        let last = chans.len() - 1;
        let mut skips = vec![self.base_channels];
        let mut ch = self.base_channels;
        let mut down = Vec::new();
        for (l, &c) in chans.iter().enumerate() {
            let res = self.image_size >> l;
            let attention = self.attention_resolutions.contains(&res);
            let mut layers = Vec::new();
            for _ in 0..self.layers_per_block {
                layers.push(LayerPlan { c_in: ch, c_out: c, attention, resolution: res });
                ch = c;
                skips.push(ch);
            }
            let downsample = l != last;
            if downsample {
                skips.push(ch);
            }
            down.push((layers, downsample));
        }
        let mid_resolution = self.image_size >> last;
        let mut up = Vec::new();
        for (l, &c) in chans.iter().enumerate().rev() {
            let res = self.image_size >> l;
            let attention = self.attention_resolutions.contains(&res);
            let mut layers = Vec::new();
            for _ in 0..=self.layers_per_block {
                let skip = skips.pop().expect("a skip per up layer");
                layers.push(LayerPlan { c_in: ch + skip, c_out: c, attention, resolution: res });
                ch = c;
            }
            up.push((layers, l != 0));
        }
        Plan { down, mid: chans[last], mid_resolution, up }
    }

    fn heads(&self, c: usize) -> usize {
        (c / self.head_dim).max(1)
    }

    fn options(&self) -> BlockOptions {
        BlockOptions { groups: self.norm_groups, dropout: self.dropout, kernels: self.kernels }
    }

    fn layer<B: Backend>(&self, p: LayerPlan, device: &B::Device) -> Layer<B> {
        let o = self.options();
        Layer {
            resnet: ResBlock2d::new(p.c_in, p.c_out, self.time_dim(), o, device),
            temporal_conv: TemporalConvBlock::new(p.c_out, self.temporal_convs, o, device),
            spatial: p.attention.then(|| {
                SpatialTransformer::new(p.c_out, self.cond_dim, self.heads(p.c_out), self.ff_mult, o, device)
            }),
            temporal_attention: p.attention.then(|| {
                TemporalAttention::new(p.c_out, self.frames, self.heads(p.c_out), self.ff_mult, o, device)
            }),
        }
    }

    fn layer_params(&self, p: LayerPlan) -> usize {
        resblock_params(p.c_in, p.c_out, self.time_dim())
            + temporal_block_params(p.c_out, self.temporal_convs)
            + if p.attention {
                spatial_transformer_params(p.c_out, self.cond_dim, self.ff_mult)
                    + temporal_attention_params(p.c_out, self.frames, self.ff_mult)
            } else {
                0
            }
    }

    /// FLOPs of one layer for `clips` clips.
    fn layer_flops(&self, p: LayerPlan, clips: usize) -> u64 {
        let images = clips * self.frames;
        let pixels = p.resolution * p.resolution;
        let mut f = images as u64 * resblock_flops(p.c_in, p.c_out, self.time_dim(), pixels)
            + temporal_block_flops(p.c_out, self.temporal_convs, images * pixels);
        if p.attention {
            f += spatial_transformer_flops(
                p.c_out,
                self.cond_dim,
                self.ff_mult,
                images,
                pixels,
                self.cond_tokens,
            ) + temporal_attention_flops(p.c_out, self.frames, self.ff_mult, clips, pixels);
        }
        f
    }

    /// Parameters, counted from the configuration alone (no allocation).
    pub fn param_count(&self) -> usize {
        let plan = self.plan();
        let t = self.time_dim();
        let b = self.base_channels;
        let c_in = 3 + 3 * self.context_frames;
        let d = self.cond_dim;
        let mut n = dense_params(b, t, true) + dense_params(t, t, true) + self.cond_tokens * d + d + 1;
        n += dense_params(d, 4 * d, true) + dense_params(4 * d, d, true);
        n += conv_params(c_in, b, 3);
        for (layers, resample) in plan.down.iter().chain(plan.up.iter()) {
            n += layers.iter().map(|p| self.layer_params(*p)).sum::<usize>();
            if *resample {
                let c = layers.last().expect("a layer").c_out;
                n += conv_params(c, c, 3);
            }
        }
        let mid =
            LayerPlan { c_in: plan.mid, c_out: plan.mid, attention: true, resolution: plan.mid_resolution };
        n += self.layer_params(mid) + self.layer_params(LayerPlan { attention: false, ..mid });
        n + norm_params(b) + conv_params(b, 3, 3)
    }

    /// Multiply-add FLOPs (×2) of one forward pass (one denoising step) for `clips` clips.
    pub fn flops(&self, clips: usize) -> u64 {
        let plan = self.plan();
        let images = (clips * self.frames) as u64;
        let s = self.image_size as u64;
        let c_in = (3 + 3 * self.context_frames) as u64;
        let b = self.base_channels as u64;
        let d = self.cond_dim as u64;
        let mut f =
            2 * images * s * s * 9 * (c_in * b + b * 3) + 2 * images * self.cond_tokens as u64 * 8 * d * d;
        for (layers, resample) in &plan.down {
            f += layers.iter().map(|p| self.layer_flops(*p, clips)).sum::<u64>();
            if *resample {
                let p = layers.last().expect("a layer");
                let (c, r) = (p.c_out as u64, (p.resolution / 2) as u64);
                f += 2 * images * r * r * 9 * c * c;
            }
        }
        let mid =
            LayerPlan { c_in: plan.mid, c_out: plan.mid, attention: true, resolution: plan.mid_resolution };
        f += self.layer_flops(mid, clips) + self.layer_flops(LayerPlan { attention: false, ..mid }, clips);
        for (layers, resample) in &plan.up {
            f += layers.iter().map(|p| self.layer_flops(*p, clips)).sum::<u64>();
            if *resample {
                let p = layers.last().expect("a layer");
                let (c, r) = (p.c_out as u64, (p.resolution * 2) as u64);
                f += 2 * images * r * r * 9 * c * c;
            }
        }
        f
    }

    /// # Panics
    /// If [`UNet3dConfig::check`] fails.
    pub fn init<B: Backend>(&self, device: &B::Device) -> UNet3d<B> {
        if let Err(e) = self.check() {
            panic!("invalid UNet configuration: {e}");
        }
        let plan = self.plan();
        let t = self.time_dim();
        let b = self.base_channels;
        let o = self.options();
        let conv = |i, c, k, s| Conv2d::new(i, c, k, s, device).with_kernels(o.kernels);
        let level = |(layers, resample): &(Vec<LayerPlan>, bool), up: bool| {
            let c = layers.last().expect("a layer").c_out;
            Level {
                layers: layers.iter().map(|p| self.layer(*p, device)).collect(),
                resample: resample.then(|| conv(c, c, 3, if up { 1 } else { 2 })),
            }
        };
        let mid =
            LayerPlan { c_in: plan.mid, c_out: plan.mid, attention: true, resolution: plan.mid_resolution };
        UNet3d {
            time_embed: vec![Dense::new(b, t, true, device), Dense::new(t, t, true, device)],
            cond_norm: TokenNorm::new(self.cond_dim, device),
            cond_embed: vec![
                Dense::new(self.cond_dim, 4 * self.cond_dim, true, device).with_kernels(o.kernels),
                Dense::new(4 * self.cond_dim, self.cond_dim, true, device).with_kernels(o.kernels),
            ],
            cond_position: burn::nn::Initializer::Normal { mean: 0.0, std: 0.02 }
                .init([self.cond_tokens, self.cond_dim], device),
            conv_in: conv(3 + 3 * self.context_frames, b, 3, 1),
            down: plan.down.iter().map(|l| level(l, false)).collect(),
            mid: vec![self.layer(mid, device), self.layer(LayerPlan { attention: false, ..mid }, device)],
            up: plan.up.iter().map(|l| level(l, true)).collect(),
            norm_out: group_norm(self.norm_groups, b, self.kernels.norm, device),
            conv_out: conv(b, 3, 3, 1).zeroed(),
            frames: self.frames,
            base_channels: b,
        }
    }
}

impl<B: Backend> Layer<B> {
    fn forward(
        &self,
        x: Tensor<B, 4>,
        temb: Tensor<B, 2>,
        cond: Tensor<B, 3>,
        frames: usize,
    ) -> Tensor<B, 4> {
        let mut x = self.resnet.forward(x, temb);
        x = self.temporal_conv.forward(x, frames);
        if let Some(s) = &self.spatial {
            x = s.forward(x, cond);
        }
        if let Some(t) = &self.temporal_attention {
            x = t.forward(x, frames);
        }
        x
    }
}

impl<B: Backend> UNet3d<B> {
    /// Predicts `v` for the noisy target frames.
    ///
    /// # Shapes
    /// - `noisy`: `[B, F, 3, H, W]`, `context`: `[B, h, 3, H, W]` (both in [-1, 1])
    /// - `t`: `[B]` diffusion timesteps
    /// - `cond`: `[B, F, K, d]`: the action tokens each frame attends to
    /// - output: `[B, F, 3, H, W]`
    pub fn forward(
        &self,
        noisy: Tensor<B, 5>,
        context: Tensor<B, 5>,
        t: Tensor<B, 1>,
        cond: Tensor<B, 4>,
    ) -> Tensor<B, 5> {
        let [b, f, _, h, w] = noisy.dims();
        let hx = context.dims()[1];
        // Every target frame gets all context frames on its channels.
        let ctx = context.reshape([b, 1, 3 * hx, h, w]).expand([b, f, 3 * hx, h, w]);
        let x = frames_into_batch(Tensor::cat(vec![noisy, ctx], 2));
        let temb = timestep_embedding(t, self.base_channels);
        let temb = self.time_embed[1].forward(silu(self.time_embed[0].forward(temb)));
        let c_t = temb.dims()[1];
        let temb = temb.reshape([b, 1, c_t]).expand([b, f, c_t]).reshape([b * f, c_t]);
        let [_, _, k, d] = cond.dims();
        let cond = self.cond_norm.forward(cond);
        let cond = cond.clone() + self.cond_embed[1].forward(silu(self.cond_embed[0].forward(cond)));
        let cond = (cond + self.cond_position.val().reshape([1, 1, k, d])).reshape([b * f, k, d]);

        let mut x = self.conv_in.forward(x);
        let mut skips = vec![x.clone()];
        for level in &self.down {
            for layer in &level.layers {
                x = layer.forward(x, temb.clone(), cond.clone(), f);
                skips.push(x.clone());
            }
            if let Some(down) = &level.resample {
                x = down.forward(x);
                skips.push(x.clone());
            }
        }
        for layer in &self.mid {
            x = layer.forward(x, temb.clone(), cond.clone(), f);
        }
        for level in &self.up {
            for layer in &level.layers {
                let skip = skips.pop().expect("a skip per up layer");
                x = layer.forward(Tensor::cat(vec![x, skip], 1), temb.clone(), cond.clone(), f);
            }
            if let Some(up) = &level.resample {
                x = up.forward(upsample2x(x));
            }
        }
        let x = self.conv_out.forward(silu(self.norm_out.forward(x)));
        batch_into_frames(x, f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TestBackend;
    use burn::tensor::Distribution;

    pub fn tiny() -> UNet3dConfig {
        UNet3dConfig {
            image_size: 16,
            context_frames: 2,
            frames: 3,
            base_channels: 8,
            channel_mults: vec![1, 2],
            layers_per_block: 1,
            attention_resolutions: vec![8],
            head_dim: 8,
            cond_dim: 12,
            cond_tokens: 2,
            norm_groups: 4,
            ff_mult: 2,
            temporal_convs: 2,
            dropout: 0.0,
            kernels: Kernels::default(),
        }
    }

    #[test]
    fn forward_shapes_and_counted_parameters() {
        let cfg = tiny();
        let d = Default::default();
        let unet = cfg.init::<TestBackend>(&d);
        assert_eq!(unet.num_params(), cfg.param_count());
        let n = |s: [usize; 5]| Tensor::<TestBackend, 5>::random(s, Distribution::Normal(0.0, 1.0), &d);
        let v = unet.forward(
            n([2, 3, 3, 16, 16]),
            n([2, 2, 3, 16, 16]),
            Tensor::from_floats([10.0, 500.0], &d),
            Tensor::random([2, 3, 2, 12], Distribution::Normal(0.0, 1.0), &d),
        );
        assert_eq!(v.dims(), [2, 3, 3, 16, 16]);
    }

    #[test]
    fn invalid_configurations_are_explained() {
        let mut cfg = tiny();
        cfg.image_size = 12;
        assert!(cfg.check().unwrap_err().contains("power of two"));
        let mut cfg = tiny();
        cfg.head_dim = 5;
        assert!(cfg.check().unwrap_err().contains("heads of 5"));
    }
}
