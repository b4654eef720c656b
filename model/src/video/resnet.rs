//! Residual blocks: one spatial, one temporal.

use burn::nn::{Dropout, DropoutConfig};
use burn::prelude::*;
use burn::tensor::activation::silu;

use super::{batch_into_frames, frames_into_batch};
use crate::layers::{
    Conv2d, Dense, GroupNorm, Kernels, NormMode, TemporalConv, conv_params, dense_params,
    temporal_conv_params,
};

/// Parameters of a group norm over `c` channels.
pub fn norm_params(c: usize) -> usize {
    2 * c
}

pub fn group_norm<B: Backend>(groups: usize, c: usize, mode: NormMode, device: &B::Device) -> GroupNorm<B> {
    GroupNorm::new(groups.min(c), c, device).with_mode(mode)
}

/// `h = conv2(silu(norm2(conv1(silu(norm1(x))) + W silu(temb))))`, `out = skip(x) + h`, with the
/// second convolution zero-initialised so the block starts as (a projection of) the identity.
#[derive(Module, Debug)]
pub struct ResBlock2d<B: Backend> {
    pub norm1: GroupNorm<B>,
    pub conv1: Conv2d<B>,
    pub time: Dense<B>,
    pub norm2: GroupNorm<B>,
    pub dropout: Dropout,
    pub conv2: Conv2d<B>,
    pub skip: Option<Conv2d<B>>,
}

/// Construction settings shared by the UNet's blocks.
#[derive(Debug, Clone, Copy)]
pub struct BlockOptions {
    pub groups: usize,
    pub dropout: f64,
    pub kernels: Kernels,
}

impl<B: Backend> ResBlock2d<B> {
    pub fn new(c_in: usize, c_out: usize, c_time: usize, o: BlockOptions, device: &B::Device) -> Self {
        let conv = |i, k: usize| Conv2d::new(i, c_out, k, 1, device).with_kernels(o.kernels);
        Self {
            norm1: group_norm(o.groups, c_in, o.kernels.norm, device),
            conv1: conv(c_in, 3),
            time: Dense::new(c_time, c_out, true, device).with_kernels(o.kernels),
            norm2: group_norm(o.groups, c_out, o.kernels.norm, device),
            dropout: DropoutConfig::new(o.dropout).init(),
            conv2: conv(c_out, 3).zeroed(),
            skip: (c_in != c_out).then(|| conv(c_in, 1)),
        }
    }

    /// # Shapes
    /// - `x`: `[N, C_in, H, W]`, `temb`: `[N, C_time]` → `[N, C_out, H, W]`
    pub fn forward(&self, x: Tensor<B, 4>, temb: Tensor<B, 2>) -> Tensor<B, 4> {
        let h = self.conv1.forward(silu(self.norm1.forward(x.clone())));
        let [n, c, _, _] = h.dims();
        let h = h + self.time.forward(silu(temb)).reshape([n, c, 1, 1]);
        let h = self.conv2.forward(self.dropout.forward(silu(self.norm2.forward(h))));
        let skip = match &self.skip {
            Some(s) => s.forward(x),
            None => x,
        };
        skip + h
    }
}

/// Convolutions across frames (kernel 3) at every pixel, each after a per-frame group norm and
/// SiLU, the last zero-initialised, around a residual: `x + conv_n(…silu(norm_1(x)))`
/// (I2VGen's `TemporalConvBlock_v2` has four).
#[derive(Module, Debug)]
pub struct TemporalConvBlock<B: Backend> {
    pub norms: Vec<GroupNorm<B>>,
    pub convs: Vec<TemporalConv<B>>,
}

impl<B: Backend> TemporalConvBlock<B> {
    pub fn new(c: usize, depth: usize, o: BlockOptions, device: &B::Device) -> Self {
        let convs = (0..depth)
            .map(|i| TemporalConv::new(c, c, i + 1 == depth, device).with_kernels(o.kernels))
            .collect();
        Self { norms: (0..depth).map(|_| group_norm(o.groups, c, o.kernels.norm, device)).collect(), convs }
    }

    /// # Shapes
    /// - `x`: `[B·F, C, H, W]` → `[B·F, C, H, W]`
    pub fn forward(&self, x: Tensor<B, 4>, frames: usize) -> Tensor<B, 4> {
        let mut h = x.clone();
        for (norm, conv) in self.norms.iter().zip(&self.convs) {
            h = frames_into_batch(conv.forward(batch_into_frames(silu(norm.forward(h)), frames)));
        }
        x + h
    }
}

/// Parameters of a [`ResBlock2d`].
pub fn resblock_params(c_in: usize, c_out: usize, c_time: usize) -> usize {
    norm_params(c_in)
        + conv_params(c_in, c_out, 3)
        + dense_params(c_time, c_out, true)
        + norm_params(c_out)
        + conv_params(c_out, c_out, 3)
        + if c_in != c_out { conv_params(c_in, c_out, 1) } else { 0 }
}

/// FLOPs of a [`ResBlock2d`] on one image of `pixels` pixels.
pub fn resblock_flops(c_in: usize, c_out: usize, c_time: usize, pixels: usize) -> u64 {
    let p = pixels as u64;
    2 * p * (9 * c_in * c_out + 9 * c_out * c_out + if c_in != c_out { c_in * c_out } else { 0 }) as u64
        + 2 * (c_time * c_out) as u64
}

/// Parameters of a [`TemporalConvBlock`].
pub fn temporal_block_params(c: usize, depth: usize) -> usize {
    depth * (norm_params(c) + temporal_conv_params(c, c))
}

/// FLOPs of a [`TemporalConvBlock`] over `pixels` pixels of all frames.
pub fn temporal_block_flops(c: usize, depth: usize, pixels: usize) -> u64 {
    depth as u64 * 2 * (pixels * 3 * c * c) as u64
}
