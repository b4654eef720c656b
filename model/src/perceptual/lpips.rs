//! LPIPS v0.1 with the AlexNet trunk, with the `lpips` package's conventions: images in
//! `[-1, 1]`, its scaling layer, unit-normalised relu1..relu5 features (ε = 1e-10 added to the
//! norm), squared differences weighted by the linear heads, averaged over space, summed over
//! the five layers.
//!
//! Weights: the trunk is torchvision's `alexnet` `features` (a `.pth` state dict, or the
//! safetensors `mmsim weights lpips` writes with the same names), the heads the package's
//! `weights/v0.1/alex.pth` (`lin{k}.model.1.weight`).

use std::path::Path;

use burn::prelude::*;
use burn::tensor::module::{conv2d, max_pool2d};
use burn::tensor::ops::ConvOptions;

use super::weights::WeightFile;
use crate::checkpoint::CheckpointError;

/// AlexNet's convolutions: (index in `features`, in, out, kernel, stride, padding).
pub const TRUNK: [(usize, usize, usize, usize, usize, usize); 5] = [
    (0, 3, 64, 11, 4, 2),
    (3, 64, 192, 5, 1, 2),
    (6, 192, 384, 3, 1, 1),
    (8, 384, 256, 3, 1, 1),
    (10, 256, 256, 3, 1, 1),
];

/// The smallest frame side AlexNet's five stages accept (two 3x3 stride-2 pools after the
/// stride-4 first convolution).
pub const MIN_SIZE: usize = 31;

/// The scaling layer's per-channel shift and scale.
const SHIFT: [f32; 3] = [-0.030, -0.088, -0.188];
const SCALE: [f32; 3] = [0.458, 0.448, 0.450];

pub struct Lpips<B: Backend> {
    convs: Vec<(Tensor<B, 4>, Tensor<B, 1>, usize, usize)>,
    /// One `[C]` head per layer.
    heads: Vec<Tensor<B, 1>>,
}

impl<B: Backend> Lpips<B> {
    /// Loads the trunk from `trunk` and the heads from `heads`.
    pub fn load(trunk: &Path, heads: &Path, device: &B::Device) -> Result<Self, CheckpointError> {
        let mut t = WeightFile::open(trunk)?;
        let mut convs = Vec::new();
        for (i, c_in, c_out, k, stride, pad) in TRUNK {
            let w = t.tensor(&format!("features.{i}.weight"), [c_out, c_in, k, k], device)?;
            let b = t.tensor(&format!("features.{i}.bias"), [c_out], device)?;
            convs.push((w, b, stride, pad));
        }
        Ok(Self { convs, heads: Self::load_heads(heads, device)? })
    }

    /// The `lpips` package's linear heads (`lin{k}.model.1.weight`, `[1, C, 1, 1]`).
    pub fn load_heads(file: &Path, device: &B::Device) -> Result<Vec<Tensor<B, 1>>, CheckpointError> {
        let mut h = WeightFile::open(file)?;
        TRUNK
            .iter()
            .enumerate()
            .map(|(k, &(_, _, c, ..))| {
                h.tensor::<B, 4>(&format!("lin{k}.model.1.weight"), [1, c, 1, 1], device)
                    .map(|w| w.reshape([c]))
            })
            .collect()
    }

    /// A network from tensors already in memory (trunk `[(weight, bias)]` in `features` order).
    pub fn from_tensors(trunk: Vec<(Tensor<B, 4>, Tensor<B, 1>)>, heads: Vec<Tensor<B, 1>>) -> Self {
        assert_eq!(trunk.len(), 5, "AlexNet has five convolutions");
        let convs = trunk.into_iter().zip(TRUNK).map(|((w, b), (_, _, _, _, s, p))| (w, b, s, p)).collect();
        Self { convs, heads }
    }

    /// relu1..relu5 of AlexNet on scaled images.
    fn features(&self, x: Tensor<B, 4>) -> Vec<Tensor<B, 4>> {
        let [_, _, h, w] = x.dims();
        assert!(
            h >= MIN_SIZE && w >= MIN_SIZE,
            "LPIPS needs images of at least {MIN_SIZE}x{MIN_SIZE} pixels, got {w}x{h}"
        );
        let device = x.device();
        let shift = Tensor::<B, 1>::from_floats(SHIFT, &device).reshape([1, 3, 1, 1]);
        let scale = Tensor::<B, 1>::from_floats(SCALE, &device).reshape([1, 3, 1, 1]);
        let mut x = (x - shift) / scale;
        let mut out = Vec::with_capacity(5);
        for (k, (w, b, stride, pad)) in self.convs.iter().enumerate() {
            if k == 1 || k == 2 {
                x = max_pool2d(x, [3, 3], [2, 2], [0, 0], [1, 1], false);
            }
            let y =
                conv2d(x, w.clone(), Some(b.clone()), ConvOptions::new([*stride; 2], [*pad; 2], [1, 1], 1));
            x = burn::tensor::activation::relu(y);
            out.push(x.clone());
        }
        out
    }

    /// Per-layer distances `[N]` between images `a` and `b`, `[N, 3, H, W]` in `[-1, 1]`.
    pub fn per_layer(&self, a: Tensor<B, 4>, b: Tensor<B, 4>) -> Vec<Tensor<B, 1>> {
        let n = a.dims()[0];
        let unit = |f: Tensor<B, 4>| {
            let norm = f.clone().square().sum_dim(1).sqrt();
            f / (norm + 1e-10)
        };
        self.features(a)
            .into_iter()
            .zip(self.features(b))
            .zip(&self.heads)
            .map(|((fa, fb), head)| {
                let [_, c, h, w] = fa.dims();
                let d = (unit(fa) - unit(fb)).square();
                // The 1x1 head, then the spatial mean.
                let weighted = head.clone().reshape([1, 1, c]).matmul(d.reshape([n, c, h * w]));
                weighted.reshape([n, h * w]).mean_dim(1).reshape([n])
            })
            .collect()
    }

    /// LPIPS `[N]` between images `a` and `b`, `[N, 3, H, W]` in `[-1, 1]`.
    pub fn distance(&self, a: Tensor<B, 4>, b: Tensor<B, 4>) -> Tensor<B, 1> {
        let layers = self.per_layer(a, b);
        layers.into_iter().reduce(|x, y| x + y).expect("five layers")
    }
}
