//! Fusion of the per-modality features into one cross-modal feature `y_t` (paper §2.1).
//!
//! Softmax fusion, per channel over the modality axis:
//! `y_t = Σ_m w_{t,m} z_{t,m}`, `w_{t,m} = exp(z_{t,m}) / Σ_{m'} exp(z_{t,m'})`.
//!
//! The sums run over the modalities that are present only: an absent modality gets no weight
//! and no gradient, and with none present `y_t = 0`. Ablations: mean, max, concatenation.
//!
//! Derived from MMVidSim `src/video/models/encoders.py` L108-111. NOTE: the official code feeds
//! zeros for missing modalities, which still pass their encoders and take part in the softmax;
//! mmsim masks them out.

use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::layers::{Dense, dense_params};

/// Which symmetric function fuses the modalities.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FusionKind {
    #[default]
    Softmax,
    Mean,
    Max,
    /// Not symmetric: a linear layer over the concatenated features (absent ones zero).
    Concat,
}

/// A finite stand-in for −∞ that keeps `exp` and `max` NaN-free.
const NEG: f32 = -1e30;

#[derive(Module, Debug)]
pub struct Fusion<B: Backend> {
    pub kind: FusionKind,
    pub concat: Option<Dense<B>>,
}

impl<B: Backend> Fusion<B> {
    pub fn new(kind: FusionKind, modalities: usize, d: usize, device: &B::Device) -> Self {
        let concat = (kind == FusionKind::Concat).then(|| Dense::new(modalities * d, d, true, device));
        Self { kind, concat }
    }

    /// # Shapes
    /// - `z`: `[B, T, M, d]` per-modality features
    /// - `present`: `[B, M]`, true where the modality is present
    /// - output: `[B, T, d]`
    pub fn forward(&self, z: Tensor<B, 4>, present: Tensor<B, 2, Bool>) -> Tensor<B, 3> {
        let [b, t, m, d] = z.dims();
        let absent = present.clone().bool_not().reshape([b, 1, m, 1]).expand([b, t, m, d]);
        let keep = present.float().reshape([b, 1, m, 1]);
        // Absent features are zeroed by multiplication: no value and no gradient reaches them.
        let zm = z.clone() * keep.clone();
        let count = keep.clone().sum_dim(2); // [b, 1, 1, 1]
        match self.kind {
            FusionKind::Softmax => {
                let logits = z.mask_fill(absent, NEG);
                let max = logits.clone().max_dim(2).detach();
                let e = (logits - max).exp() * keep;
                let denom = e.clone().sum_dim(2).clamp_min(1e-30);
                (e / denom * zm).sum_dim(2).reshape([b, t, d])
            }
            FusionKind::Mean => (zm.sum_dim(2) / count.clamp_min(1.0)).reshape([b, t, d]),
            FusionKind::Max => {
                let max = z.mask_fill(absent, NEG).max_dim(2);
                // With no modality present the result is zero, not −∞.
                (max * count.clamp_max(1.0)).reshape([b, t, d])
            }
            FusionKind::Concat => {
                let dense = self.concat.as_ref().expect("concat fusion has its layer");
                dense.forward(zm.reshape([b, t, m * d]))
            }
        }
    }
}

/// Parameters of a [`Fusion`].
pub fn fusion_params(kind: FusionKind, modalities: usize, d: usize) -> usize {
    if kind == FusionKind::Concat { dense_params(modalities * d, d, true) } else { 0 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TestBackend;
    use burn::backend::Autodiff;
    use burn::tensor::Distribution;

    type AB = Autodiff<TestBackend>;

    fn z(device: &Device<TestBackend>) -> Tensor<TestBackend, 4> {
        Tensor::random([2, 3, 4, 5], Distribution::Normal(0.0, 1.0), device)
    }

    #[test]
    fn softmax_fusion_is_the_formula() {
        let device = Default::default();
        let z = Tensor::<TestBackend, 4>::from_floats([[[[1.0, -1.0], [2.0, 0.5]]]], &device);
        let present = Tensor::<TestBackend, 2, Bool>::from_bool([[true, true]].into(), &device);
        let y = Fusion::new(FusionKind::Softmax, 2, 2, &device)
            .forward(z, present)
            .into_data()
            .to_vec::<f32>()
            .unwrap();
        let f = |a: f32, b: f32| (a.exp() * a + b.exp() * b) / (a.exp() + b.exp());
        assert!((y[0] - f(1.0, 2.0)).abs() < 1e-6 && (y[1] - f(-1.0, 0.5)).abs() < 1e-6, "{y:?}");
    }

    #[test]
    fn symmetric_fusions_are_invariant_to_permuting_modalities() {
        let device = Default::default();
        let z = z(&device);
        let present = Tensor::<TestBackend, 2, Bool>::from_bool(
            [[true, true, false, true], [true, false, true, true]].into(),
            &device,
        );
        let perm = [2usize, 0, 3, 1];
        let idx = Tensor::<TestBackend, 1, Int>::from_ints(perm, &device);
        let zp = z.clone().select(2, idx.clone());
        let pp = present.clone().int().select(1, idx).bool();
        for kind in [FusionKind::Softmax, FusionKind::Mean, FusionKind::Max] {
            let f = Fusion::new(kind, 4, 5, &device);
            let a = f.forward(z.clone(), present.clone());
            let b = f.forward(zp.clone(), pp.clone());
            let err = (a - b).abs().max().into_scalar();
            assert!(err < 1e-6, "{kind:?}: {err}");
        }
    }

    #[test]
    fn a_masked_modality_has_no_influence_and_gets_no_gradient() {
        let device = Default::default();
        let present = Tensor::<AB, 2, Bool>::from_bool(
            [[true, false, true, true], [false, true, true, false]].into(),
            &device,
        );
        for kind in [FusionKind::Softmax, FusionKind::Mean, FusionKind::Max, FusionKind::Concat] {
            let f = Fusion::<AB>::new(kind, 4, 5, &device);
            let base = Tensor::<AB, 4>::random([2, 3, 4, 5], Distribution::Normal(0.0, 1.0), &device);
            // Change only the masked entries: the output must not move.
            let noise = Tensor::<AB, 4>::random([2, 3, 4, 5], Distribution::Normal(0.0, 100.0), &device);
            let masked = present.clone().bool_not().reshape([2, 1, 4, 1]).expand([2, 3, 4, 5]).float();
            let changed = base.clone() + noise * masked.clone();
            let a = f.forward(base.clone(), present.clone());
            let b = f.forward(changed, present.clone());
            assert!((a.clone() - b).abs().max().into_scalar() < 1e-5, "{kind:?} output moved");
            let z = base.require_grad();
            let grads = f.forward(z.clone(), present.clone()).sum().backward();
            let g = z.grad(&grads).unwrap();
            let leak = (g * masked.inner()).abs().max().into_scalar();
            assert_eq!(leak, 0.0, "{kind:?} leaks gradient into a masked modality");
        }
    }

    #[test]
    fn with_no_modality_present_the_feature_is_zero() {
        let device = Default::default();
        let present = Tensor::<TestBackend, 2, Bool>::from_bool([[false; 4], [false; 4]].into(), &device);
        for kind in [FusionKind::Softmax, FusionKind::Mean, FusionKind::Max] {
            let y = Fusion::new(kind, 4, 5, &device).forward(z(&device), present.clone());
            assert_eq!(y.abs().max().into_scalar(), 0.0, "{kind:?}");
        }
    }
}
