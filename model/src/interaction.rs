//! Context-aware latent interaction (paper §2.2).
//!
//! With the context vector `c` as a hyperplane normal and `ĉ = c / |c|`:
//! - hard projection (equation 2): `y' = y − ⟨y, ĉ⟩ ĉ`, always orthogonal to the context;
//! - relaxed hyperplane (the default): `y' = y` where `⟨y, c⟩ ≥ 0`, the hard projection below;
//! - none: `y' = y`.
//!
//! `L_NORM = ‖ |y'_t| − |z_{x_t} − z_{x_{t−1}}| ‖²` matches the interaction's magnitude to the
//! frame-to-frame change in the frame encoder's space.
//!
//! Derived from MMVidSim `src/video/models/encoders.py` L152-155 (whose epsilon it keeps).

use burn::prelude::*;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InteractionKind {
    #[default]
    Relaxed,
    Hard,
    None,
}

const EPS: f32 = 1e-6;

/// `y − ⟨y, ĉ⟩ ĉ` (equation 2).
fn project_out<B: Backend>(y: Tensor<B, 3>, c: Tensor<B, 3>) -> Tensor<B, 3> {
    let norm2 = c.clone().square().sum_dim(2);
    let dot = (y.clone() * c.clone()).sum_dim(2);
    y - c * (dot / (norm2 + EPS))
}

/// Applies the interaction to cross-modal features `y` against per-token context vectors `c`.
///
/// # Shapes
/// - `y`, `c`: `[B, N, d]` → `[B, N, d]`
pub fn interact<B: Backend>(kind: InteractionKind, y: Tensor<B, 3>, c: Tensor<B, 3>) -> Tensor<B, 3> {
    match kind {
        InteractionKind::None => y,
        InteractionKind::Hard => project_out(y, c),
        InteractionKind::Relaxed => {
            let dot = (y.clone() * c.clone()).sum_dim(2); // [B, N, 1]
            let below = dot.lower_elem(0.0).expand(y.dims());
            let projected = project_out(y.clone(), c);
            y.mask_where(below, projected)
        }
    }
}

/// `L_NORM`: the mean over tokens of `(|y'_t| − |Δz_t|)²`.
///
/// # Shapes
/// - `interaction`: `[B, N, d]`, `frame_delta`: `[B, N, d_x]` (`z_{x_t} − z_{x_{t−1}}`)
pub fn norm_loss<B: Backend>(interaction: Tensor<B, 3>, frame_delta: Tensor<B, 3>) -> Tensor<B, 1> {
    let a = interaction.square().sum_dim(2).add_scalar(EPS).sqrt();
    let b = frame_delta.square().sum_dim(2).add_scalar(EPS).sqrt();
    (a - b).square().mean()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TestBackend;

    fn t(v: &[f32]) -> Tensor<TestBackend, 3> {
        Tensor::<TestBackend, 1>::from_floats(v, &Default::default()).reshape([1, 1, v.len()])
    }

    fn vec(x: Tensor<TestBackend, 3>) -> Vec<f32> {
        x.into_data().to_vec::<f32>().unwrap()
    }

    #[test]
    fn relaxed_keeps_a_vector_in_the_positive_half_space() {
        let (y, c) = ([1.0, 2.0, 0.0], [1.0, 0.0, 0.0]); // ⟨y, c⟩ = 1 ≥ 0
        assert_eq!(vec(interact(InteractionKind::Relaxed, t(&y), t(&c))), y.to_vec());
    }

    #[test]
    fn relaxed_projects_a_vector_below_the_hyperplane() {
        let (y, c) = ([-3.0, 2.0, 1.0], [2.0, 0.0, 0.0]); // ⟨y, c⟩ = −6 < 0 → y − (−3)(1,0,0)·(−1)…
        let got = vec(interact(InteractionKind::Relaxed, t(&y), t(&c)));
        // ĉ = (1, 0, 0): y − ⟨y, ĉ⟩ ĉ = (−3, 2, 1) − (−3)(1, 0, 0) = (0, 2, 1).
        for (g, w) in got.iter().zip([0.0, 2.0, 1.0]) {
            assert!((g - w).abs() < 1e-5, "{got:?}");
        }
    }

    #[test]
    fn hard_projection_is_orthogonal_to_the_context() {
        let device = Default::default();
        let y = Tensor::<TestBackend, 3>::random(
            [2, 5, 7],
            burn::tensor::Distribution::Normal(0.0, 1.0),
            &device,
        );
        let c = Tensor::<TestBackend, 3>::random(
            [2, 5, 7],
            burn::tensor::Distribution::Normal(0.0, 1.0),
            &device,
        );
        let p = interact(InteractionKind::Hard, y, c.clone());
        let dot = (p * c).sum_dim(2).abs().max().into_scalar();
        assert!(dot < 1e-4, "⟨y', c⟩ = {dot}");
    }

    #[test]
    fn norm_loss_matches_the_magnitudes() {
        let l = norm_loss(t(&[3.0, 4.0]), t(&[0.0, 2.0, 0.0])).into_scalar();
        assert!((l - 9.0).abs() < 1e-3, "(5 − 2)² = 9, got {l}");
    }
}
