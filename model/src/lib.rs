//! The learned parts of mmsim, in burn, generic over the backend. The crate does no I/O beyond
//! checkpoints.
//!
//! # Layout
//! - [`layers`]: dense, convolution and attention operations, their precision and conv mode.
//! - [`expert`]: the per-modality expert encoders, decoders and projections (§2.1), `L_SSL`.
//! - [`anchor`]: the context anchor and channel-wise cross-attention (equation 1).
//! - [`fusion`]: masked softmax fusion over modalities and its ablations (§2.1).
//! - [`interaction`]: relaxed hyperplane and hard projection (§2.2), `L_NORM`.
//! - [`frame_encoder`]: the frozen frame encoder that gives `z_x`.
//! - [`video`]: the factorised 3D UNet (§2.3).
//! - [`checkpoint`]: per-part safetensors checkpoints.
//! - [`metrics`]: MSE, PSNR, SSIM and their confidence intervals; [`perceptual`]: LPIPS and FVD.

pub mod anchor;
pub mod checkpoint;
pub mod config;
pub mod diffusion;
pub mod expert;
pub mod frame_encoder;
pub mod fusion;
pub mod interaction;
pub mod layers;
pub mod metrics;
pub mod parallel;
pub mod perceptual;
pub mod simulator;
pub mod training;
pub mod video;

/// The backend unit tests run on (the CPU backend the workspace builds).
#[cfg(test)]
pub type TestBackend = burn::backend::Flex;
