//! Attention blocks of the UNet's lower resolutions.
//!
//! Derived from VGen's `UNetSD_I2VGen` as modified by MMVidSim (`unet_ours_lcd.py`, `util.py`).
//! NOTE: there, the "self"-attention is built with the context dimension and attends to the
//! single conditioning token, and the temporal transformer repeats per-frame tokens over space
//! blocks; so the official UNet has no real self-attention and loses frame alignment. Here the
//! spatial block has true self-attention over pixels, then cross-attention on the frame's own
//! action tokens, and temporal attention attends over all frames at each pixel.

use burn::module::Param;
use burn::nn::{LayerNorm, LayerNormConfig};
use burn::prelude::*;
use burn::tensor::activation::gelu;

use super::resnet::{BlockOptions, group_norm, norm_params};
use super::{space_into_tokens, time_into_tokens, tokens_into_space, tokens_into_time};
use crate::layers::{AttentionMode, Compute, Dense, GroupNorm, Kernels, attention, dense_params};

fn layer_norm<B: Backend>(c: usize, device: &B::Device) -> LayerNorm<B> {
    LayerNormConfig::new(c).init(device)
}

/// Multi-head attention: queries from `x`, keys and values from `context` (or `x`).
#[derive(Module, Debug)]
pub struct Attention<B: Backend> {
    pub query: Dense<B>,
    pub key: Dense<B>,
    pub value: Dense<B>,
    pub output: Dense<B>,
    pub heads: usize,
    pub compute: Compute,
    pub mode: AttentionMode,
}

impl<B: Backend> Attention<B> {
    pub fn new(c: usize, c_context: usize, heads: usize, kernels: Kernels, device: &B::Device) -> Self {
        let d = |i, o| Dense::new(i, o, false, device).with_kernels(kernels);
        Self {
            query: d(c, c),
            key: d(c_context, c),
            value: d(c_context, c),
            output: Dense::new(c, c, true, device).with_kernels(kernels),
            heads,
            compute: kernels.compute,
            mode: kernels.attention,
        }
    }

    /// # Shapes
    /// - `x`: `[N, Lq, C]`, `context`: `[N, Lk, C_context]` → `[N, Lq, C]`
    pub fn forward(&self, x: Tensor<B, 3>, context: Tensor<B, 3>) -> Tensor<B, 3> {
        let q = self.query.forward(x);
        let k = self.key.forward(context.clone());
        let v = self.value.forward(context);
        self.output.forward(attention(q, k, v, self.heads, self.compute, self.mode))
    }
}

/// GEGLU feed-forward: `W2 (a ⊙ gelu(g))` with `[a | g] = W1 x`.
#[derive(Module, Debug)]
pub struct FeedForward<B: Backend> {
    pub proj_in: Dense<B>,
    pub proj_out: Dense<B>,
}

impl<B: Backend> FeedForward<B> {
    pub fn new(c: usize, mult: usize, kernels: Kernels, device: &B::Device) -> Self {
        Self {
            proj_in: Dense::new(c, 2 * mult * c, true, device).with_kernels(kernels),
            proj_out: Dense::new(mult * c, c, true, device).with_kernels(kernels),
        }
    }

    pub fn forward(&self, x: Tensor<B, 3>) -> Tensor<B, 3> {
        let mut halves = self.proj_in.forward(x).chunk(2, 2);
        let gate = halves.pop().expect("two halves");
        let a = halves.pop().expect("two halves");
        self.proj_out.forward(a * gelu(gate))
    }
}

/// Spatial transformer of one frame: self-attention over its pixels, cross-attention on its
/// action tokens, feed-forward; pre-norm residuals, and a zero-initialised output projection
/// so the block starts as the identity.
#[derive(Module, Debug)]
pub struct SpatialTransformer<B: Backend> {
    pub norm: GroupNorm<B>,
    pub proj_in: Dense<B>,
    pub norm_self: LayerNorm<B>,
    pub self_attention: Attention<B>,
    pub norm_cross: LayerNorm<B>,
    pub cross_attention: Attention<B>,
    pub norm_ff: LayerNorm<B>,
    pub feed_forward: FeedForward<B>,
    pub proj_out: Dense<B>,
}

impl<B: Backend> SpatialTransformer<B> {
    pub fn new(
        c: usize,
        c_cond: usize,
        heads: usize,
        ff_mult: usize,
        o: BlockOptions,
        device: &B::Device,
    ) -> Self {
        Self {
            norm: group_norm(o.groups, c, o.kernels.norm, device),
            proj_in: Dense::new(c, c, true, device).with_kernels(o.kernels),
            norm_self: layer_norm(c, device),
            self_attention: Attention::new(c, c, heads, o.kernels, device),
            norm_cross: layer_norm(c, device),
            cross_attention: Attention::new(c, c_cond, heads, o.kernels, device),
            norm_ff: layer_norm(c, device),
            feed_forward: FeedForward::new(c, ff_mult, o.kernels, device),
            proj_out: Dense::zeros(c, c, device).with_kernels(o.kernels),
        }
    }

    /// # Shapes
    /// - `x`: `[B·F, C, H, W]`, `cond`: `[B·F, K, C_cond]` (the frame's action tokens)
    pub fn forward(&self, x: Tensor<B, 4>, cond: Tensor<B, 3>) -> Tensor<B, 4> {
        let [_, _, h, w] = x.dims();
        let t = self.proj_in.forward(space_into_tokens(self.norm.forward(x.clone())));
        let n = self.norm_self.forward(t.clone());
        let t = t + self.self_attention.forward(n.clone(), n);
        let t = t.clone() + self.cross_attention.forward(self.norm_cross.forward(t), cond);
        let t = t.clone() + self.feed_forward.forward(self.norm_ff.forward(t));
        x + tokens_into_space(self.proj_out.forward(t), h, w)
    }
}

/// A transformer across all frames at each pixel (I2VGen's temporal transformer: norm, input
/// projection, attention with a learned frame-position embedding, feed-forward), each a
/// pre-norm residual whose output projection starts at zero.
#[derive(Module, Debug)]
pub struct TemporalAttention<B: Backend> {
    pub norm: LayerNorm<B>,
    pub proj_in: Dense<B>,
    pub position: Param<Tensor<B, 2>>,
    pub attention: Attention<B>,
    pub proj_out: Dense<B>,
    pub norm_ff: LayerNorm<B>,
    pub feed_forward: FeedForward<B>,
}

impl<B: Backend> TemporalAttention<B> {
    pub fn new(
        c: usize,
        frames: usize,
        heads: usize,
        ff_mult: usize,
        o: BlockOptions,
        device: &B::Device,
    ) -> Self {
        let mut feed_forward = FeedForward::new(c, ff_mult, o.kernels, device);
        feed_forward.proj_out = Dense::zeros(ff_mult * c, c, device).with_kernels(o.kernels);
        Self {
            norm: layer_norm(c, device),
            proj_in: Dense::new(c, c, true, device).with_kernels(o.kernels),
            position: burn::nn::Initializer::Normal { mean: 0.0, std: 0.02 }.init([frames, c], device),
            attention: Attention::new(c, c, heads, o.kernels, device),
            proj_out: Dense::zeros(c, c, device).with_kernels(o.kernels),
            norm_ff: layer_norm(c, device),
            feed_forward,
        }
    }

    /// # Shapes
    /// - `x`: `[B·F, C, H, W]` → `[B·F, C, H, W]`
    pub fn forward(&self, x: Tensor<B, 4>, frames: usize) -> Tensor<B, 4> {
        let [_, _, h, w] = x.dims();
        let t = time_into_tokens(x, frames);
        let n = self.proj_in.forward(self.norm.forward(t.clone())) + self.position.val().unsqueeze();
        let t = t + self.proj_out.forward(self.attention.forward(n.clone(), n));
        let t = t.clone() + self.feed_forward.forward(self.norm_ff.forward(t));
        tokens_into_time(t, h, w)
    }
}

/// Parameters of an [`Attention`].
pub fn attention_params(c: usize, c_context: usize) -> usize {
    2 * c * c + 2 * c_context * c + c
}

/// FLOPs of an [`Attention`].
pub fn attention_flops(c: usize, c_context: usize, n: usize, lq: usize, lk: usize) -> u64 {
    let (n, lq, lk, c, cc) = (n as u64, lq as u64, lk as u64, c as u64, c_context as u64);
    2 * n * (lq * c * c * 2 + lk * cc * c * 2) + 4 * n * lq * lk * c
}

/// Parameters of an [`FeedForward`].
pub fn feed_forward_params(c: usize, mult: usize) -> usize {
    dense_params(c, 2 * mult * c, true) + dense_params(mult * c, c, true)
}

/// FLOPs of an [`FeedForward`].
pub fn feed_forward_flops(c: usize, mult: usize, tokens: usize) -> u64 {
    2 * (tokens * 3 * mult * c * c) as u64
}

/// Parameters of an [`SpatialTransformer`].
pub fn spatial_transformer_params(c: usize, c_cond: usize, ff_mult: usize) -> usize {
    norm_params(c)
        + 2 * dense_params(c, c, true)
        + 3 * norm_params(c)
        + attention_params(c, c)
        + attention_params(c, c_cond)
        + feed_forward_params(c, ff_mult)
}

/// FLOPs of an [`SpatialTransformer`].
pub fn spatial_transformer_flops(
    c: usize,
    c_cond: usize,
    ff_mult: usize,
    images: usize,
    pixels: usize,
    cond_tokens: usize,
) -> u64 {
    let tokens = images * pixels;
    2 * 2 * (tokens * c * c) as u64
        + attention_flops(c, c, images, pixels, pixels)
        + attention_flops(c, c_cond, images, pixels, cond_tokens)
        + feed_forward_flops(c, ff_mult, tokens)
}

/// Parameters of an [`TemporalAttention`].
pub fn temporal_attention_params(c: usize, frames: usize, ff_mult: usize) -> usize {
    2 * norm_params(c)
        + frames * c
        + attention_params(c, c)
        + 2 * dense_params(c, c, true)
        + feed_forward_params(c, ff_mult)
}

/// FLOPs of an [`TemporalAttention`].
pub fn temporal_attention_flops(c: usize, frames: usize, ff_mult: usize, clips: usize, pixels: usize) -> u64 {
    let tokens = clips * pixels * frames;
    attention_flops(c, c, clips * pixels, frames, frames)
        + 2 * 2 * (tokens * c * c) as u64
        + feed_forward_flops(c, ff_mult, tokens)
}
