//! `mmsim bench ops`: the UNet's heavy operations one at a time, at the shapes of the issue's
//! reference table, and its layers forward and backward at the shapes of a training step
//! (`bench/ops_torch.py` times the same ones in PyTorch), so that a slow model step can be
//! traced to the op that makes it slow.

use burn::prelude::*;
use burn::tensor::Distribution;
use burn::tensor::backend::AutodiffBackend;
use model::layers::{
    AttentionMode, Compute, Conv2d, ConvMode, Dense, GroupNorm, Kernels, NormMode, attention,
};
use serde::{Deserialize, Serialize};

use super::time;
use crate::backend::{OnAutodiff, OnBackend};
use crate::cli::OpsGroup;

/// One measurement.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Row {
    pub op: String,
    pub shape: String,
    /// How it was computed (`burn`, `gemm`, `native`, `naive`, ...) and in which dtype.
    pub variant: String,
    /// Median wall time of one call, warm.
    pub ms: f64,
    pub tflops: f64,
    /// For an attention computed by `module::attention`: its largest absolute difference from
    /// the naive attention on the same input, so that a kernel that is fast and wrong shows.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_abs_difference: Option<f64>,
}

impl Row {
    /// A measurement of `work` (FLOPs, or bytes for the TB/s rows) in `ms`, logged as it is made.
    fn new(op: &str, shape: String, variant: String, work: f64, ms: f64) -> Self {
        tracing::info!(op, shape, variant, ms, "measured");
        Self { op: op.into(), shape, variant, ms, tflops: work / (ms / 1e3) / 1e12, max_abs_difference: None }
    }
}

pub struct OpsBench {
    pub repeats: usize,
    /// Only one group of rows (all when `None`).
    pub only: Option<OpsGroup>,
}

impl OnBackend for OpsBench {
    type Output = Vec<Row>;

    fn run<B: Backend>(self, device: B::Device) -> Vec<Row> {
        let r = self.repeats;
        let mut rows = Vec::new();
        let mut push = |op: &str, shape: String, variant: String, flops: f64, ms: f64| {
            rows.push(Row::new(op, shape, variant, flops, ms))
        };
        let computes = [Compute::F32, Compute::Bf16];
        let wanted = |group| self.only.is_none_or(|only| only == group);

        // The matrix products: a square one, the UNet's convolution products and their weight
        // gradients.
        if wanted(OpsGroup::Products) {
            check_products::<B>(&device);
            let n = 4096;
            let a = Tensor::<B, 2>::random([n, n], Distribution::Normal(0.0, 1.0), &device);
            let b = Tensor::<B, 2>::random([n, n], Distribution::Normal(0.0, 1.0), &device);
            for c in computes {
                let (a, b) = (c.cast(a.clone()), c.cast(b.clone()));
                let ms = time::<B, _>(&device, r, || a.clone().matmul(b.clone())).ms;
                push("matmul", format!("{n}x{n}x{n}"), format!("{c:?}"), 2.0 * (n as f64).powi(3), ms);
            }

            // The `paper` UNet's 3x3 convolution products at batch 1 (8 frames), bf16: the im2col
            // form `[O, 9C] @ [9C, N·H·W]` with its operands in each memory layout, and transposed
            // (`[N·H·W, 9C] @ [9C, O]`), to find the layout burn's fixed matmul kernel runs fastest.
            for (c, px) in [(128, 64), (256, 32), (384, 16), (512, 8)] {
                let (m, k, n) = (c, 9 * c, 8 * px * px);
                let flops = 2.0 * (m * k * n) as f64;
                let rand = |d: [usize; 2]| {
                    Compute::Bf16.cast(Tensor::<B, 2>::random(d, Distribution::Normal(0.0, 1.0), &device))
                };
                let (w, wt, x, xt) =
                    (rand([m, k]), rand([k, m]).transpose(), rand([k, n]), rand([n, k]).transpose());
                let shape = format!("{m}x{k}x{n}");
                for (variant, lhs, rhs) in [
                    ("W·X, both row-major", w.clone(), x.clone()),
                    ("W·X, X column-major", w.clone(), xt.clone()),
                    ("W·X, W column-major", wt.clone(), x.clone()),
                    ("Xᵀ·Wᵀ, both row-major", xt.clone().transpose(), wt.clone().transpose()),
                    ("Xᵀ·Wᵀ, Wᵀ column-major", xt.clone().transpose(), w.clone().transpose()),
                ] {
                    let ms = time::<B, _>(&device, r, || lhs.clone().matmul(rhs.clone())).ms;
                    push("conv product", shape.clone(), format!("{variant}, Bf16"), flops, ms);
                }
            }

            // Their weight gradients in a batch-2 training step (24 frames), `dY Xᵀ`, `[O, N·H·W] @
            // [N·H·W, 9C]`: a product whose output is only the weight's size. As one product, and
            // split over groups of frames and summed (split-K, `Kernels::split_k`), in the layouts
            // the split convolution gives autodiff (`[G, O, P]`, `[G, 9C, P]`).
            for (c, px) in [(128, 64), (256, 32), (384, 16), (512, 8)] {
                let (m, n, p) = (c, 9 * c, 24 * px * px);
                let flops = 2.0 * (m * n * p) as f64;
                for frames in [24, 6, 2] {
                    let g = 24 / frames;
                    let rand = |d: [usize; 3]| {
                        Compute::Bf16.cast(Tensor::<B, 3>::random(d, Distribution::Normal(0.0, 1.0), &device))
                    };
                    let (dy, cols) = (rand([g, m, p / g]), rand([g, n, p / g]));
                    let ms =
                        time::<B, _>(&device, r, || dy.clone().matmul(cols.clone().transpose()).sum_dim(0))
                            .ms;
                    let variant = match g {
                        1 => "one product, Bf16".to_string(),
                        _ => format!("{g} groups of {frames} frames, summed, Bf16"),
                    };
                    push("conv weight gradient", format!("{m}x{p}x{n}"), variant, flops, ms);
                }
            }
        }
        // 3x3 convolution and group norm, [192, 128, 32, 32] (12 frames of a batch of 16 at 32 px).
        if self.only.is_none() {
            let (bn, ch, px) = (192, 128, 32);
            let x = Tensor::<B, 4>::random([bn, ch, px, px], Distribution::Normal(0.0, 1.0), &device);
            let flops = 2.0 * (bn * px * px) as f64 * (ch * ch * 9) as f64;
            for mode in [ConvMode::Native, ConvMode::Gemm] {
                for c in computes {
                    let kernels = Kernels { conv: mode, compute: c, ..Default::default() };
                    let conv = Conv2d::new(ch, ch, 3, 1, &device).with_kernels(kernels);
                    let ms = time::<B, _>(&device, r, || conv.forward(x.clone())).ms;
                    let shape = format!("[{bn},{ch},{px},{px}]->{ch}");
                    push("conv3x3", shape, format!("{mode:?} {c:?}"), flops, ms);
                }
            }
            rows.extend(group_norm_rows::<B>(x, &device, r));
        }

        // Spatial self-attention at 32 px, 4 heads of 64 over 1024 tokens: 192 images (12
        // frames of a batch of 16) and 12 (batch 1).
        if wanted(OpsGroup::Attention) {
            let (heads, len, dh) = (4, 1024, 64);
            for bn in [192, 12] {
                let q =
                    Tensor::<B, 3>::random([bn, len, heads * dh], Distribution::Normal(0.0, 1.0), &device);
                let flops = 4.0 * (bn * heads) as f64 * (len * len * dh) as f64;
                for c in computes {
                    let shape = format!("[{bn},{heads},{len},{dh}]");
                    // A kernel chosen by MMSIM_ATTENTION (the patched GPU build) is only worth its
                    // time if it computes the same attention.
                    let run = |mode| attention(q.clone(), q.clone(), q.clone(), heads, c, mode);
                    let gap = (run(AttentionMode::Module) - run(AttentionMode::Naive)).abs().max();
                    let gap: f32 = gap.into_scalar().elem();
                    for mode in [AttentionMode::Module, AttentionMode::Naive] {
                        let ms = time::<B, _>(&device, r, || run(mode)).ms;
                        let variant = format!("{} {c:?}", attention_name(mode));
                        let mut row = Row::new("attention", shape.clone(), variant, flops, ms);
                        if mode == AttentionMode::Module {
                            tracing::info!(shape, compute = ?c, max_abs_difference = gap, "module against naive attention");
                            row.max_abs_difference = Some(gap as f64);
                        }
                        rows.push(row);
                    }
                }
            }
        }

        // Batch 1, where a denoising step is some 4,000 kernels of a few MB each: group norm
        // at the first and last level of the `paper` UNet (12 frames), and a chain of 100
        // mean-subtractions of 12 rows of 4,096, each a reduction and its broadcast, timed per
        // link: what a small kernel costs as each framework launches it.
        if wanted(OpsGroup::Small) {
            for (ch, px) in [(128, 64), (512, 8)] {
                let x = Tensor::<B, 4>::random([12, ch, px, px], Distribution::Normal(0.0, 1.0), &device);
                rows.extend(group_norm_rows::<B>(x, &device, r));
            }
            let links = 100;
            let x = Tensor::<B, 2>::random([12, 4096], Distribution::Normal(0.0, 1.0), &device);
            let chain = || (0..links).fold(x.clone(), |x, _| x.clone() - x.mean_dim(1));
            let ms = time::<B, _>(&device, r, chain).ms / links as f64;
            rows.push(Row::new(
                "mean-subtract chain",
                format!("[12,4096] x{links}"),
                "f32, per link".into(),
                0.0,
                ms,
            ));
        }
        rows
    }
}

/// The same layers' training cost, forward and backward through burn's autodiff, at the shapes
/// of the `paper` model's batch-2 training step (2 clips of 12 frames), beside the same in
/// `bench/ops_torch.py`: which layer's backward is furthest behind PyTorch's.
pub struct BackwardBench {
    pub repeats: usize,
}

/// The split-K rows' group size: two 64x64 frames, eight 32x32 ones.
const SPLIT_K: usize = 8192;

/// Median milliseconds of `f(x)` summed, differentiated, and `x`'s gradient read out.
fn forward_backward<B: AutodiffBackend, const D: usize>(
    device: &B::Device,
    repeats: usize,
    x: &Tensor<B, D>,
    f: impl Fn(Tensor<B, D>) -> Tensor<B, D>,
) -> f64 {
    time::<B, _>(device, repeats, || {
        let x = x.clone().require_grad();
        let grads = f(x.clone()).sum().backward();
        x.grad(&grads)
    })
    .ms
}

impl OnAutodiff for BackwardBench {
    type Output = Vec<Row>;

    fn run<B: AutodiffBackend>(self, device: B::Device) -> Vec<Row> {
        let r = self.repeats;
        let mut rows = Vec::new();
        let mut push = |op: &str, shape: String, variant: &str, work: f64, ms: f64| {
            rows.push(Row::new(op, shape, format!("forward+backward {variant}"), work, ms))
        };
        let bn = 24;
        for (ch, px) in [(128, 64), (256, 32)] {
            let x = Tensor::<B, 4>::random([bn, ch, px, px], Distribution::Normal(0.0, 1.0), &device);
            let shape = format!("[{bn},{ch},{px},{px}]");
            // Three products a convolution (forward, input and weight gradients).
            let flops = 3.0 * 2.0 * (bn * px * px) as f64 * (ch * ch * 9) as f64;
            // The element-wise rows in TB/s of the forward's f32 traffic (one read, one write).
            let bytes = 2.0 * (bn * ch * px * px * 4) as f64;
            let kernels = Kernels { conv: ConvMode::Gemm, compute: Compute::Bf16, ..Default::default() };
            let conv = Conv2d::new(ch, ch, 3, 1, &device).with_kernels(kernels);
            let norm = GroupNorm::new(32, ch, &device).with_mode(NormMode::Rows);
            let ms = forward_backward(&device, r, &x, |x| conv.forward(x));
            push("conv3x3", shape.clone(), "Gemm Bf16", flops, ms);
            let split = conv.clone().with_kernels(Kernels { split_k: SPLIT_K, ..kernels });
            let ms = forward_backward(&device, r, &x, |x| split.forward(x));
            push("conv3x3", shape.clone(), &format!("Gemm Bf16 split-k {SPLIT_K}"), flops, ms);
            let ms = forward_backward(&device, r, &x, |x| norm.forward(x));
            push("group norm", shape.clone(), "Rows f32 (TB/s)", bytes, ms);
            let ms = forward_backward(&device, r, &x, burn::tensor::activation::silu);
            push("silu", shape.clone(), "f32 (TB/s)", bytes, ms);
            let ms = forward_backward(&device, r, &x, |x| {
                conv.forward(burn::tensor::activation::silu(norm.forward(x)))
            });
            push("norm, silu, conv", shape, "Gemm Bf16", flops, ms);
        }
        // Spatial self-attention at 32 px: 4 heads of 64 over 1024 tokens.
        let (heads, len, dh) = (4, 1024, 64);
        let q = Tensor::<B, 3>::random([bn, len, heads * dh], Distribution::Normal(0.0, 1.0), &device);
        // Its 256 → 256 projections (the dense layers of the transformers), with and without split-K.
        let flops = 3.0 * 2.0 * (bn * len) as f64 * (256 * 256) as f64;
        for split_k in [0, SPLIT_K] {
            let dense = Dense::new(256, 256, true, &device).with_kernels(Kernels {
                compute: Compute::Bf16,
                split_k_dense: split_k,
                ..Default::default()
            });
            let variant = format!("Bf16 split-k {split_k}");
            let ms = forward_backward(&device, r, &q, |q| dense.forward(q));
            push("dense 256->256", format!("[{bn},{len},256]"), &variant, flops, ms);
        }
        let flops = 3.0 * 4.0 * (bn * heads) as f64 * (len * len * dh) as f64;
        for mode in [AttentionMode::Module, AttentionMode::Naive] {
            let ms = forward_backward(&device, r, &q, |q| {
                attention(q.clone(), q.clone(), q, heads, Compute::Bf16, mode)
            });
            let variant = format!("{} Bf16", attention_name(mode));
            push("attention", format!("[{bn},{heads},{len},{dh}]"), &variant, flops, ms);
        }
        rows
    }
}

/// The rows' names for the two attentions (as before they were a model option).
fn attention_name(mode: AttentionMode) -> &'static str {
    match mode {
        AttentionMode::Module => "burn",
        AttentionMode::Naive => "naive",
    }
}

/// Group norm (32 groups) of `x` with each [`NormMode`], reported as TB/s of f32 traffic (one
/// read, one write), not FLOP/s.
fn group_norm_rows<B: Backend>(x: Tensor<B, 4>, device: &B::Device, repeats: usize) -> Vec<Row> {
    let [n, c, h, w] = x.dims();
    let bytes = 2.0 * (n * c * h * w * 4) as f64;
    [NormMode::Matmul, NormMode::Rows]
        .into_iter()
        .map(|mode| {
            let norm = GroupNorm::new(32, c, device).with_mode(mode);
            let ms = time::<B, _>(device, repeats, || norm.forward(x.clone())).ms;
            Row::new("group norm", format!("[{n},{c},{h},{w}]"), format!("{mode:?} f32 (TB/s)"), bytes, ms)
        })
        .collect()
}

/// Fails the bench when a matrix product differs from the same product summed element-wise, in
/// any operand layout the model gives one (transposed, batched, broadcast, strided): a matmul
/// kernel that is fast and wrong (a patched build's cuBLAS path, say) must not be timed.
fn check_products<B: Backend>(device: &B::Device) {
    let (bt, m, k, n) = (3, 64, 96, 80);
    let rand = |d: [usize; 3]| Tensor::<B, 3>::random(d, Distribution::Normal(0.0, 1.0), device);
    let cases = [
        ("both row-major", rand([bt, m, k]), rand([bt, k, n])),
        ("lhs transposed", rand([bt, k, m]).swap_dims(1, 2), rand([bt, k, n])),
        ("rhs transposed", rand([bt, m, k]), rand([bt, n, k]).swap_dims(1, 2)),
        ("both transposed", rand([bt, k, m]).swap_dims(1, 2), rand([bt, n, k]).swap_dims(1, 2)),
        ("rhs broadcast", rand([bt, m, k]), rand([1, k, n])),
        ("lhs broadcast", rand([1, m, k]), rand([bt, k, n])),
        ("lhs rows strided", rand([m, bt, k]).swap_dims(0, 1), rand([bt, k, n])),
        ("one vector", rand([bt, 1, k]), rand([bt, k, n])),
    ];
    for c in [Compute::F32, Compute::Bf16] {
        // TF32 and bf16 operands round to 10 and 7 bits: relative to the largest reference entry.
        let tolerance = match c {
            Compute::F32 => 5e-3,
            Compute::Bf16 => 3e-2,
        };
        for (what, a, b) in cases.iter().cloned() {
            let (a, b) = (c.cast(a), c.cast(b));
            let product = c.output(a.clone().matmul(b.clone()));
            let (a, b) = (c.output(a), c.output(b));
            let summed = (a.unsqueeze_dim::<4>(3) * b.unsqueeze_dim::<4>(1)).sum_dim(2).squeeze_dim::<3>(2);
            let scale: f32 = summed.clone().abs().max().into_scalar().elem();
            let gap: f32 = (product - summed).abs().max().into_scalar().elem();
            tracing::info!(what, compute = ?c, relative_difference = gap / scale, "matmul against the element-wise sum");
            assert!(
                gap <= tolerance * scale,
                "matmul, {what} ({c:?}): differs from the element-wise sum by {gap} (largest entry {scale}, allowed {tolerance} of it)"
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The element-wise sums agree with the CPU's products in every layout the check tries, so
    /// that a check failing on the GPU blames the GPU's product, not the check.
    #[test]
    fn the_product_check_passes_on_the_cpu() {
        check_products::<crate::backend::Cpu>(&Default::default());
    }
}
