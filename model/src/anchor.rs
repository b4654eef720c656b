//! Channel-wise cross-attention with the averaged context anchor (paper §2.1, equation 1).
//!
//! With the anchor `z̄ = mean_t z_{x_t}` over the context frames and a projected action feature
//! `z` (both of dimension `d`), each anchor channel `i` attends over the action's channels `l`,
//! and channel `j` of the action is rescaled by the attention it receives from every anchor
//! channel:
//!
//! `z_j ← Σ_i [exp(z̄_i z_j) / Σ_l exp(z̄_i z_l)] · z_j`
//!
//! Derived from MMVidSim `src/video/models/model_video_history_hyperplane.py` L958-967.
//! NOTE: the official code attends frame-wise between target features and the anchor repeated
//! 8 times, so every key is identical and the weights are uniformly 1/8: the anchor has no
//! effect there. mmsim computes equation 1 as written.

use burn::prelude::*;
use burn::tensor::activation::softmax;

/// The anchor: the mean of the encoded context frames.
///
/// # Shapes
/// - `context_features`: `[B, h, d]` → `[B, d]`
pub fn anchor<B: Backend>(context_features: Tensor<B, 3>) -> Tensor<B, 2> {
    context_features.mean_dim(1).squeeze_dim(1)
}

/// Equation 1, for every frame and modality at once.
///
/// # Shapes
/// - `anchor`: `[B, d]`
/// - `z`: `[B, N, d]` (N = frames × modalities) → `[B, N, d]`
pub fn channel_attention<B: Backend>(anchor: Tensor<B, 2>, z: Tensor<B, 3>) -> Tensor<B, 3> {
    let [b, n, d] = z.dims();
    // scores[b, n, i, l] = z̄_i · z_l; softmax over l; column sums over i give each z_j's gate.
    let scores = anchor.reshape([b, 1, d, 1]) * z.clone().reshape([b, n, 1, d]); // eq. 1
    let weights = softmax(scores, 3);
    let gate = weights.sum_dim(2).reshape([b, n, d]);
    z * gate
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TestBackend;

    #[test]
    fn equation_one_on_hand_built_vectors() {
        let device = Default::default();
        let anchor = Tensor::<TestBackend, 2>::from_floats([[1.0, -2.0]], &device);
        let z = Tensor::<TestBackend, 3>::from_floats([[[0.5, 1.5]]], &device);
        let got = channel_attention(anchor, z).into_data().to_vec::<f32>().unwrap();
        // By hand: rows i of exp(z̄_i z_l), normalised over l, summed over i.
        let (a, zz) = ([1.0f64, -2.0], [0.5f64, 1.5]);
        let mut gate = [0.0f64; 2];
        for ai in a {
            let e: Vec<f64> = zz.iter().map(|zl| (ai * zl).exp()).collect();
            let s: f64 = e.iter().sum();
            for j in 0..2 {
                gate[j] += e[j] / s;
            }
        }
        for j in 0..2 {
            assert!((got[j] as f64 - zz[j] * gate[j]).abs() < 1e-6, "{got:?}");
        }
        // The gates sum to the number of anchor channels.
        assert!((gate.iter().sum::<f64>() - 2.0).abs() < 1e-12);
    }

    #[test]
    fn the_anchor_changes_the_gates() {
        let device = Default::default();
        let z = Tensor::<TestBackend, 3>::from_floats([[[0.5, 1.5, -1.0]]], &device);
        let a1 = Tensor::<TestBackend, 2>::from_floats([[1.0, 0.0, 2.0]], &device);
        let a2 = Tensor::<TestBackend, 2>::from_floats([[-1.0, 0.5, 0.0]], &device);
        let d = (channel_attention(a1, z.clone()) - channel_attention(a2, z)).abs().sum().into_scalar();
        assert!(d > 1e-3, "unlike the official code, the anchor matters");
    }
}
