//! The video diffusion network: an I2VGen-style factorised 3D UNet (paper §2.3).
//!
//! # Layout
//! - [`resnet`]: `ResBlock2d` (spatial 3x3 convolutions with the time embedding) and
//!   `TemporalConvBlock` (zero-initialised convolutions across frames).
//! - [`attention`]: `SpatialTransformer` (self-attention and cross-attention on the per-frame
//!   action condition) and `TemporalAttention` (attention across all frames).
//! - [`unet`]: `UNet3dConfig`, checked in `init`, and the down / mid / up path.
//!
//! Frames are folded into the batch for spatial operations (`[B·F, C, H, W]`) and unfolded for
//! temporal ones; the reshapes are named functions below.

pub mod attention;
pub mod resnet;
pub mod unet;

use burn::prelude::*;

/// `[B, F, C, H, W]` → `[B·F, C, H, W]`.
pub fn frames_into_batch<B: Backend>(x: Tensor<B, 5>) -> Tensor<B, 4> {
    let [b, f, c, h, w] = x.dims();
    x.reshape([b * f, c, h, w])
}

/// `[B·F, C, H, W]` → `[B, F, C, H, W]`.
pub fn batch_into_frames<B: Backend>(x: Tensor<B, 4>, frames: usize) -> Tensor<B, 5> {
    let [n, c, h, w] = x.dims();
    x.reshape([n / frames, frames, c, h, w])
}

/// `[N, C, H, W]` → `[N, H·W, C]`: pixels as tokens.
pub fn space_into_tokens<B: Backend>(x: Tensor<B, 4>) -> Tensor<B, 3> {
    let [n, c, h, w] = x.dims();
    x.reshape([n, c, h * w]).swap_dims(1, 2)
}

/// `[N, H·W, C]` → `[N, C, H, W]`.
pub fn tokens_into_space<B: Backend>(x: Tensor<B, 3>, h: usize, w: usize) -> Tensor<B, 4> {
    let [n, _, c] = x.dims();
    x.swap_dims(1, 2).reshape([n, c, h, w])
}

/// `[B·F, C, H, W]` → `[B·H·W, F, C]`: each pixel's frames as tokens.
pub fn time_into_tokens<B: Backend>(x: Tensor<B, 4>, frames: usize) -> Tensor<B, 3> {
    let [n, c, h, w] = x.dims();
    let b = n / frames;
    x.reshape([b, frames, c, h * w]).permute([0, 3, 1, 2]).reshape([b * h * w, frames, c])
}

/// `[B·H·W, F, C]` → `[B·F, C, H, W]`.
pub fn tokens_into_time<B: Backend>(x: Tensor<B, 3>, h: usize, w: usize) -> Tensor<B, 4> {
    let [n, f, c] = x.dims();
    let b = n / (h * w);
    x.reshape([b, h * w, f, c]).permute([0, 2, 3, 1]).reshape([b * f, c, h, w])
}

/// Nearest-neighbour upsampling by 2.
///
/// # Shapes
/// - `x`: `[N, C, H, W]` → `[N, C, 2H, 2W]`
pub fn upsample2x<B: Backend>(x: Tensor<B, 4>) -> Tensor<B, 4> {
    let [n, c, h, w] = x.dims();
    x.reshape([n, c, h, 1, w, 1]).expand([n, c, h, 2, w, 2]).reshape([n, c, 2 * h, 2 * w])
}

/// Sinusoidal embedding of (possibly fractional) diffusion timesteps, `[cos | sin]`.
///
/// # Shapes
/// - `t`: `[N]` → `[N, dim]`
pub fn timestep_embedding<B: Backend>(t: Tensor<B, 1>, dim: usize) -> Tensor<B, 2> {
    let half = dim / 2;
    let device = t.device();
    let freqs: Vec<f32> = (0..half).map(|i| (-(10_000f32.ln()) * i as f32 / half as f32).exp()).collect();
    let freqs = Tensor::<B, 1>::from_floats(freqs.as_slice(), &device).reshape([1, half]);
    let n = t.dims()[0];
    let args = t.reshape([n, 1]) * freqs;
    Tensor::cat(vec![args.clone().cos(), args.sin()], 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TestBackend;
    use burn::tensor::Distribution;

    #[test]
    fn reshapes_round_trip() {
        let d = Default::default();
        let x = Tensor::<TestBackend, 4>::random([6, 5, 4, 3], Distribution::Normal(0.0, 1.0), &d);
        let back = tokens_into_time(time_into_tokens(x.clone(), 3), 4, 3);
        assert_eq!(back.into_data(), x.clone().into_data());
        let back = tokens_into_space(space_into_tokens(x.clone()), 4, 3);
        assert_eq!(back.into_data(), x.clone().into_data());
        // The temporal tokens of pixel (1, 2) of clip 1 are frames 3..6 of that pixel.
        let tok = time_into_tokens(x.clone(), 3);
        let want = x.slice(s![3..6, .., 1, 2]).reshape([3, 5]);
        assert_eq!(tok.slice(s![4 * 3 + 5, .., ..]).reshape([3, 5]).into_data(), want.into_data());
    }

    #[test]
    fn upsampling_repeats_pixels() {
        let d = Default::default();
        let x = Tensor::<TestBackend, 4>::from_floats([[[[1.0, 2.0], [3.0, 4.0]]]], &d);
        let y = upsample2x(x).into_data().to_vec::<f32>().unwrap();
        assert_eq!(&y[..8], &[1.0, 1.0, 2.0, 2.0, 1.0, 1.0, 2.0, 2.0]);
    }
}
