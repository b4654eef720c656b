//! The frame encoder that gives `z_x`: a small convolutional autoencoder that mmsim pretrains
//! on frames (`mmsim train-frames`) and freezes while the simulator trains.
//!
//! The paper uses a frozen pretrained OpenCLIP ViT-H-14, which cannot be downloaded here; a
//! pretrained encoder of this architecture can be loaded from a safetensors file instead.

use burn::prelude::*;
use burn::tensor::activation::silu;
use serde::{Deserialize, Serialize};

use crate::layers::{Conv2d, Dense, Kernels, conv_params};
use crate::video::upsample2x;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameEncoderConfig {
    pub image_size: usize,
    /// Channels of the first convolution; each halving of the resolution doubles them.
    pub channels: usize,
    /// Width of `z_x` (the anchor dimension `d`).
    pub latent: usize,
}

impl FrameEncoderConfig {
    /// Stride-2 stages down to 4 x 4.
    fn stages(&self) -> usize {
        assert!(
            self.image_size >= 8 && self.image_size.is_power_of_two(),
            "image size must be a power of two ≥ 8"
        );
        (self.image_size / 4).trailing_zeros() as usize
    }

    fn widths(&self) -> Vec<usize> {
        (0..=self.stages()).map(|i| self.channels << i).collect()
    }

    pub fn param_count(&self) -> usize {
        let w = self.widths();
        let s = self.stages();
        let top = w[s] * 16;
        let convs: usize =
            conv_params(3, w[0], 3) + (0..s).map(|i| conv_params(w[i], w[i + 1], 3)).sum::<usize>();
        let deconvs: usize =
            (0..s).map(|i| conv_params(w[i + 1], w[i], 3)).sum::<usize>() + conv_params(w[0], 3, 3);
        convs + deconvs + 2 * (top * self.latent) + top + self.latent
    }

    pub fn init<B: Backend>(&self, device: &B::Device) -> FrameEncoder<B> {
        let w = self.widths();
        let s = self.stages();
        let mut down = vec![Conv2d::new(3, w[0], 3, 1, device)];
        down.extend((0..s).map(|i| Conv2d::new(w[i], w[i + 1], 3, 2, device)));
        let mut up: Vec<_> = (0..s).rev().map(|i| Conv2d::new(w[i + 1], w[i], 3, 1, device)).collect();
        up.push(Conv2d::new(w[0], 3, 3, 1, device));
        FrameEncoder {
            down,
            to_latent: Dense::new(w[s] * 16, self.latent, true, device),
            from_latent: Dense::new(self.latent, w[s] * 16, true, device),
            up,
            top_channels: w[s],
        }
    }
}

#[derive(Module, Debug)]
pub struct FrameEncoder<B: Backend> {
    pub down: Vec<Conv2d<B>>,
    pub to_latent: Dense<B>,
    pub from_latent: Dense<B>,
    pub up: Vec<Conv2d<B>>,
    pub top_channels: usize,
}

impl<B: Backend> FrameEncoder<B> {
    /// Its convolutions computed as `k` says (see [`Conv2d::with_kernels`]).
    pub fn with_conv_kernels(mut self, k: Kernels) -> Self {
        let set = |convs: Vec<Conv2d<B>>| convs.into_iter().map(|c| c.with_kernels(k)).collect();
        self.down = set(self.down);
        self.up = set(self.up);
        self
    }

    /// # Shapes
    /// - `frames`: `[N, 3, S, S]` in [-1, 1] → `z_x`: `[N, latent]`
    pub fn encode(&self, frames: Tensor<B, 4>) -> Tensor<B, 2> {
        let mut h = frames;
        for c in &self.down {
            h = silu(c.forward(h));
        }
        let n = h.dims()[0];
        self.to_latent.forward(h.reshape([n, self.top_channels * 16]))
    }

    /// # Shapes
    /// - `z`: `[N, latent]` → `[N, 3, S, S]`
    pub fn decode(&self, z: Tensor<B, 2>) -> Tensor<B, 4> {
        let n = z.dims()[0];
        let mut h = silu(self.from_latent.forward(z)).reshape([n, self.top_channels, 4, 4]);
        let last = self.up.len() - 1;
        for (i, c) in self.up.iter().enumerate() {
            if i != last {
                h = silu(c.forward(upsample2x(h)));
            } else {
                h = c.forward(h);
            }
        }
        h
    }

    /// The autoencoder's reconstruction loss, for pretraining.
    pub fn reconstruction_loss(&self, frames: Tensor<B, 4>) -> Tensor<B, 1> {
        let rec = self.decode(self.encode(frames.clone()));
        (rec - frames).square().mean()
    }
}

/// How much `z_x` varies over a set of clips: a collapsed encoder (one latent for every frame)
/// leaves the simulator's anchor, interaction and `L_NORM` without signal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatentSpread {
    /// Root mean square of `z_x`.
    pub rms: f32,
    /// Root mean square of `z_x` minus its mean over the clips' frames.
    pub spread: f32,
    /// Root mean square of `z_{x_t} − z_{x_{t−1}}` within clips.
    pub change: f32,
}

impl LatentSpread {
    /// Spread below this fraction of the latent's size counts as collapsed.
    pub const COLLAPSED: f32 = 0.1;

    pub fn collapsed(&self) -> bool {
        self.spread.is_nan() || self.spread < Self::COLLAPSED * self.rms
    }
}

/// # Shapes
/// - `z`: `[B, T, d]` (`z_x` of each clip's frames, `T ≥ 2`)
pub fn latent_spread<B: Backend>(z: Tensor<B, 3>) -> LatentSpread {
    let [b, t, d] = z.dims();
    let rms = |x: Tensor<B, 3>| x.square().mean().sqrt().into_scalar().elem::<f32>();
    let flat = z.clone().reshape([1, b * t, d]);
    let centred = flat.clone() - flat.mean_dim(1);
    LatentSpread {
        rms: rms(z.clone()),
        spread: rms(centred),
        change: rms(z.clone().slice(s![.., 1..t, ..]) - z.slice(s![.., 0..t - 1, ..])),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TestBackend;

    #[test]
    fn shapes_and_parameter_count() {
        let cfg = FrameEncoderConfig { image_size: 32, channels: 8, latent: 24 };
        let fe = cfg.init::<TestBackend>(&Default::default());
        assert_eq!(fe.num_params(), cfg.param_count());
        let x = Tensor::<TestBackend, 4>::zeros([2, 3, 32, 32], &Default::default());
        let z = fe.encode(x);
        assert_eq!(z.dims(), [2, 24]);
        assert_eq!(fe.decode(z).dims(), [2, 3, 32, 32]);
    }

    #[test]
    fn a_constant_latent_counts_as_collapsed_and_a_varied_one_does_not() {
        let dev = Default::default();
        let same = Tensor::<TestBackend, 3>::ones([2, 3, 4], &dev);
        let s = latent_spread(same);
        assert!(s.collapsed() && s.spread == 0.0 && s.change == 0.0 && (s.rms - 1.0).abs() < 1e-6);
        // Frames 0, 1, 2 of each clip at 0, 1, 2 in every channel: mean 1, spread √(2/3), change 1.
        let ramp =
            Tensor::<TestBackend, 1>::from_floats([0.0, 1.0, 2.0], &dev).reshape([1, 3, 1]).expand([2, 3, 4]);
        let s = latent_spread(ramp);
        assert!(!s.collapsed());
        assert!((s.spread - (2.0f32 / 3.0).sqrt()).abs() < 1e-6 && (s.change - 1.0).abs() < 1e-6);
    }
}
