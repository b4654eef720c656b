//! The frame encoder that gives `z_x`: a small convolutional autoencoder that mmsim pretrains
//! on frames (`mmsim train-frames`) and freezes while the simulator trains.
//!
//! The paper uses a frozen pretrained OpenCLIP ViT-H-14, which cannot be downloaded here; a
//! pretrained encoder of this architecture can be loaded from a safetensors file instead.

use burn::prelude::*;
use burn::tensor::activation::silu;
use serde::{Deserialize, Serialize};

use crate::layers::{Conv2d, Dense, conv_params};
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
}
