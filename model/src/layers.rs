//! The heavy operations every part of the model runs through: dense layers, 3x3 and temporal
//! convolutions, attention. Each takes a [`Compute`] setting: weights stay f32 (the master
//! copies the optimizer updates), and with `Compute::Bf16` the operands are cast to bf16 for the
//! matrix work and the result back to f32, because burn 0.21 has no autocast.
//!
//! Convolutions have two implementations with the same parameters, so a checkpoint serves
//! both: burn's `conv2d` ([`ConvMode::Native`], fastest on the CPU backend, and on the GPU,
//! where mmsim's build of burn-cuda runs it through cuDNN) and an im2col through one large
//! matrix product ([`ConvMode::Gemm`]: the nine shifted views of the padded input concatenated
//! on channels, multiplied by the `[O, 9C]` weight), which took burn's much faster matmul path
//! on the GPU before cuDNN did.

use burn::module::Param;
use burn::nn::Initializer;
use burn::prelude::*;
use burn::tensor::{DType, FloatDType};
use serde::{Deserialize, Serialize};

/// Precision of the matrix work.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Compute {
    #[default]
    F32,
    Bf16,
}

impl Compute {
    /// Casts an operand to the compute dtype.
    pub fn cast<B: Backend, const D: usize>(self, x: Tensor<B, D>) -> Tensor<B, D> {
        match self {
            Compute::F32 => x,
            Compute::Bf16 if x.dtype() == DType::BF16 => x,
            Compute::Bf16 => x.cast(FloatDType::BF16),
        }
    }

    /// Casts a result back to f32.
    pub fn output<B: Backend, const D: usize>(self, x: Tensor<B, D>) -> Tensor<B, D> {
        match self {
            Compute::F32 => x,
            Compute::Bf16 => x.cast(FloatDType::F32),
        }
    }
}

/// How 3x3 convolutions are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ConvMode {
    #[default]
    Native,
    /// im2col, `[O, 9C] @ [9C, N·H·W]`. (The same product with the pixels as rows was slower
    /// on the GPU with cubek and with cuBLAS, 2026-12-19 and 21, and is gone.)
    Gemm,
}

/// How group normalisation sums its groups; both keep the statistics in f32.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NormMode {
    /// Products with a ones vector: ten times faster than the reductions on the CPU backend.
    #[default]
    Matmul,
    /// The backend's reductions over whole rows, one each for the mean and the mean square: on
    /// the GPU an f32 product would run in TF32, and the GPU build's reduction routine spreads
    /// a long row over many threads (docs/GPU.md).
    Rows,
}

/// How attention is computed; both give the same result.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AttentionMode {
    /// burn's `module::attention` (its fused kernel, where the backend has one for the shapes):
    /// twice as fast as [`AttentionMode::Naive`] on the CPU backend.
    #[default]
    Module,
    /// `softmax(Q Kᵀ / √d) V` as two products and a softmax: a quarter faster than
    /// `module::attention` as a single bf16 op on an H200, where burn 0.21 takes no flash path
    /// for the UNet's shapes, but no faster in a sampled clip (docs/BENCHMARKS.md).
    Naive,
}

/// The implementation of each heavy operation. What pays differs between the CPU and GPU
/// backends (measured in `docs/BENCHMARKS.md`); the parameters are the same for all of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct Kernels {
    pub conv: ConvMode,
    pub compute: Compute,
    pub norm: NormMode,
    pub attention: AttentionMode,
    /// Split-K for the weight gradients of a training step (0: off). The weight gradient of
    /// `W X` is a product over the pixel (or token) dimension, tens of thousands long, whose
    /// output is only the weight's `[O, K]`: burn's matmul kernels have no split over the
    /// shared dimension, so it runs on a few dozen thread blocks of the GPU's hundred-odd SMs.
    /// With a split, every convolution's product under autodiff is batched over groups of at
    /// most this many rows of that dimension, and its weight gradient is the groups' products
    /// summed.
    pub split_k: usize,
    /// The same for the dense layers, whose weights are small (a 256 → 256 layer over 24,576
    /// rows was 60 % slower split in groups of 8,192 rows on an H200, forward and backward).
    pub split_k_dense: usize,
}

/// The number of groups that split `items` items of `per_item` rows each into groups of at most
/// `chunk` rows (a group holds at least one item): the smallest divisor of `items` that does. 1
/// (no split) when `chunk` is 0, the rows fit one group, or the groups would hold fewer than a
/// quarter of `chunk` rows (`items` with no divisor near the size).
pub fn split_groups(items: usize, per_item: usize, chunk: usize) -> usize {
    let rows = items * per_item;
    if chunk == 0 || rows <= chunk {
        return 1;
    }
    // Fewer groups than `fewest` overfill them, more than `most` hold under a quarter of
    // `chunk`: only divisors in between are searched (every forward pass calls this).
    let fewest = rows.div_ceil(chunk.max(per_item));
    let most = (4 * rows / chunk).min(items);
    (fewest..=most).find(|g| items.is_multiple_of(*g)).unwrap_or(1)
}

/// A divisor of `rows` near its square root (1 for fewer than 4,096 rows): the fold that
/// turns a sum over `rows` into two sums over about `√rows` each.
fn fold_rows(rows: usize) -> usize {
    if rows < 4096 {
        return 1;
    }
    let root = (rows as f64).sqrt() as usize;
    (root..=4 * root).find(|k| rows.is_multiple_of(*k)).unwrap_or(1)
}

/// `W X` for a weight `[O, K]` and activations in `G` groups, `[G, K, P]` → `[G, O, P]`: one 2D
/// product when `G = 1`, else the weight broadcast over the groups, so that autodiff computes
/// its gradient as `G` products summed ([`Kernels::split_k`]).
fn grouped_product<B: Backend>(weight: Tensor<B, 2>, cols: Tensor<B, 3>) -> Tensor<B, 3> {
    let [g, k, p] = cols.dims();
    if g == 1 { weight.matmul(cols.reshape([k, p])).unsqueeze() } else { weight.unsqueeze().matmul(cols) }
}

/// Parameters of a [`Dense`] layer.
pub fn dense_params(d_in: usize, d_out: usize, bias: bool) -> usize {
    d_in * d_out + if bias { d_out } else { 0 }
}

/// Parameters of a [`Conv2d`] layer.
pub fn conv_params(c_in: usize, c_out: usize, kernel: usize) -> usize {
    c_out * c_in * kernel * kernel + c_out
}

/// Parameters of a [`TemporalConv`] layer.
pub fn temporal_conv_params(c_in: usize, c_out: usize) -> usize {
    c_out * c_in * 3 + c_out
}

fn uniform_init<B: Backend, const D: usize>(
    shape: [usize; D],
    fan_in: usize,
    device: &B::Device,
) -> Param<Tensor<B, D>> {
    // PyTorch's default for linear and conv layers: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    let bound = 1.0 / (fan_in as f64).sqrt();
    Initializer::Uniform { min: -bound, max: bound }.init(shape, device)
}

/// `y = x W + b`, over the last dimension.
#[derive(Module, Debug)]
pub struct Dense<B: Backend> {
    /// `[d_in, d_out]`.
    pub weight: Param<Tensor<B, 2>>,
    pub bias: Option<Param<Tensor<B, 1>>>,
    pub compute: Compute,
    /// [`Kernels::split_k_dense`].
    pub split_k: usize,
}

impl<B: Backend> Dense<B> {
    pub fn new(d_in: usize, d_out: usize, bias: bool, device: &B::Device) -> Self {
        Self {
            weight: uniform_init([d_in, d_out], d_in, device),
            bias: bias.then(|| uniform_init([d_out], d_in, device)),
            compute: Compute::F32,
            split_k: 0,
        }
    }

    /// A layer whose output starts at zero (residual branches that begin as the identity).
    pub fn zeros(d_in: usize, d_out: usize, device: &B::Device) -> Self {
        Self {
            weight: Initializer::Zeros.init([d_in, d_out], device),
            bias: Some(Initializer::Zeros.init([d_out], device)),
            compute: Compute::F32,
            split_k: 0,
        }
    }

    /// The layer with `k`'s precision and split (the rest of `k` is for other layers).
    pub fn with_kernels(mut self, k: Kernels) -> Self {
        self.compute = k.compute;
        self.split_k = k.split_k_dense;
        self
    }

    /// # Shapes
    /// - `x`: `[..., d_in]` → `[..., d_out]`
    pub fn forward<const D: usize>(&self, x: Tensor<B, D>) -> Tensor<B, D> {
        let dims = x.dims();
        let d_in = dims[D - 1];
        let rows = x.shape().num_elements() / d_in;
        let w = self.compute.cast(self.weight.val());
        let x = self.compute.cast(x.reshape([rows, d_in]));
        let ad = B::ad_enabled(&x.device());
        let g = if ad { split_groups(rows, 1, self.split_k) } else { 1 };
        let y = if g == 1 {
            x.matmul(w)
        } else {
            // [G, rows / G, d_in] @ [1, d_in, d_out]: contiguous reshapes, no copy.
            let d_out = w.dims()[1];
            x.reshape([g, rows / g, d_in]).matmul(w.unsqueeze()).reshape([rows, d_out])
        };
        let mut y = self.compute.output(y);
        if let Some(b) = &self.bias {
            let d_out = b.dims()[0];
            let k = if ad { fold_rows(rows) } else { 1 };
            // The bias's gradient sums the rows. burn-cubecl sums each output column in one GPU
            // thread, so the transformers' 110,592 rows a 256-wide layer took 8.5 ms on 256
            // threads (H200). As `[k, rows/k, d_out]` the sum is over `k`, then over `rows/k`.
            y = (y.reshape([k, rows / k, d_out]) + b.val().reshape([1, 1, d_out])).reshape([rows, d_out]);
        }
        let mut out = dims;
        out[D - 1] = y.dims()[1];
        y.reshape(out)
    }
}

/// A 2D convolution with a square kernel (3x3 or 1x1), stride 1 or 2, same padding.
#[derive(Module, Debug)]
pub struct Conv2d<B: Backend> {
    /// `[out, in, k, k]`, PyTorch's layout.
    pub weight: Param<Tensor<B, 4>>,
    pub bias: Param<Tensor<B, 1>>,
    pub kernel: usize,
    pub stride: usize,
    pub mode: ConvMode,
    pub compute: Compute,
    /// [`Kernels::split_k`], over whole images.
    pub split_k: usize,
}

impl<B: Backend> Conv2d<B> {
    pub fn new(c_in: usize, c_out: usize, kernel: usize, stride: usize, device: &B::Device) -> Self {
        assert!(kernel == 1 || kernel == 3, "only 1x1 and 3x3 kernels are used, got {kernel}");
        assert!(stride == 1 || stride == 2, "stride must be 1 or 2, got {stride}");
        let fan_in = c_in * kernel * kernel;
        Self {
            weight: uniform_init([c_out, c_in, kernel, kernel], fan_in, device),
            bias: uniform_init([c_out], fan_in, device),
            kernel,
            stride,
            mode: ConvMode::Native,
            compute: Compute::F32,
            split_k: 0,
        }
    }

    /// Zero weights and bias: the layer starts by outputting zero (and still trains).
    pub fn zeroed(mut self) -> Self {
        let [o, i, k, _] = self.weight.dims();
        let device = self.bias.device();
        self.weight = Initializer::Zeros.init([o, i, k, k], &device);
        self.bias = Initializer::Zeros.init([o], &device);
        self
    }

    /// The layer with `k`'s convolution, precision and split.
    pub fn with_kernels(mut self, k: Kernels) -> Self {
        self.mode = k.conv;
        self.compute = k.compute;
        self.split_k = k.split_k;
        self
    }

    /// # Shapes
    /// - `x`: `[N, C, H, W]` → `[N, O, H / stride, W / stride]`
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let y = match self.mode {
            ConvMode::Native => {
                let pad = self.kernel / 2;
                let options = burn::tensor::ops::ConvOptions::new([self.stride; 2], [pad; 2], [1, 1], 1);
                let y = burn::tensor::module::conv2d(
                    self.compute.cast(x),
                    self.compute.cast(self.weight.val()),
                    None,
                    options,
                );
                self.compute.output(y)
            }
            ConvMode::Gemm => self.forward_gemm(x),
        };
        let [n, o, _, _] = y.dims();
        y + per_channel(self.bias.val(), [n, o, 1, 1], 1)
    }

    /// The convolution as one 2D product, `[O, K] @ [K, N·Ho·Wo]` with `K = 9C` (or `C` for
    /// 1x1), rather than a weight broadcast over the batch (`[1, O, K] @ [N, K, Ho·Wo]`, 11-12
    /// TFLOP/s on an H100 without autotune; the 2D form was not measurably faster there). Under
    /// autodiff with [`Kernels::split_k`], `G` products over groups of whole images.
    fn forward_gemm(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let [n, c, h, w] = x.dims();
        let [o, _, k, _] = self.weight.dims();
        let s = self.stride;
        let (ho, wo) = (h.div_ceil(s), w.div_ceil(s));
        let x = self.compute.cast(x);
        let weight = self.weight.val();
        let ad = B::ad_enabled(&x.device());
        let g = if ad { split_groups(n, ho * wo, self.split_k) } else { 1 };
        // An image tensor `[N, C', Ho, Wo]` as the groups' columns `[G, C', N/G·Ho·Wo]`.
        let group = |v: Tensor<B, 4>| {
            let c = v.dims()[1];
            v.reshape([g, n / g, c, ho, wo]).swap_dims(1, 2)
        };
        let (cols, weight) = if k == 1 {
            let cols = if s == 1 { x } else { x.slice(s![.., .., 0..h;2, 0..w;2]) };
            (group(cols).reshape([g, c, n / g * ho * wo]), weight.reshape([o, c]))
        } else if !ad {
            // Without autodiff: the 3x3 windows of the padded input as a strided view, `[N, C,
            // Ho, Wo, 3, 3]`, laid out as `[9C, N·Ho·Wo]` by one copy. (burn's unfold backward
            // walks the windows one by one, so training takes the concatenation below.)
            let xp = pad_zeros(x, [(0, 0), (0, 0), (1, 1), (1, 1)]);
            let windows: Tensor<B, 6> = xp.unfold::<5, _>(2, 3, s).unfold(3, 3, s);
            let cols = windows.permute([1, 4, 5, 0, 2, 3]).reshape([1, 9 * c, n * ho * wo]);
            // [O, C, 3, 3] as [O, 9C]: channels outer, (dy, dx) inner, as in the view.
            (cols, weight.reshape([o, 9 * c]))
        } else {
            let xp = pad_zeros(x, [(0, 0), (0, 0), (1, 1), (1, 1)]);
            let mut views = Vec::with_capacity(9);
            for dy in 0..3 {
                for dx in 0..3 {
                    let v = xp.clone().slice(s![.., .., dy..dy + h, dx..dx + w]);
                    let v = if s == 1 { v } else { v.slice(s![.., .., 0..h;2, 0..w;2]) };
                    views.push(group(v));
                }
            }
            // The nine views, (dy, dx) outer and channels inner, as the weight.
            let cols = Tensor::cat(views, 1).reshape([g, 9 * c, n / g * ho * wo]);
            (cols, weight.permute([0, 2, 3, 1]).reshape([o, 9 * c]))
        };
        let y = self.compute.output(grouped_product(self.compute.cast(weight), cols));
        if g == 1 {
            y.reshape([o, n, ho, wo]).swap_dims(0, 1)
        } else {
            y.reshape([g, o, n / g, ho, wo]).swap_dims(1, 2).reshape([n, o, ho, wo])
        }
    }
}

/// A 1D convolution over frames (kernel 3, same padding), applied at every pixel: natively a
/// `(3, 1)` 2D convolution over `[B, C, T, H·W]`, or three shifted copies in one product.
#[derive(Module, Debug)]
pub struct TemporalConv<B: Backend> {
    /// `[out, in, 3]`.
    pub weight: Param<Tensor<B, 3>>,
    pub bias: Param<Tensor<B, 1>>,
    pub mode: ConvMode,
    pub compute: Compute,
    /// [`Kernels::split_k`], over whole frames.
    pub split_k: usize,
}

impl<B: Backend> TemporalConv<B> {
    pub fn new(c_in: usize, c_out: usize, zero: bool, device: &B::Device) -> Self {
        let (weight, bias) = if zero {
            (Initializer::Zeros.init([c_out, c_in, 3], device), Initializer::Zeros.init([c_out], device))
        } else {
            (uniform_init([c_out, c_in, 3], c_in * 3, device), uniform_init([c_out], c_in * 3, device))
        };
        Self { weight, bias, mode: ConvMode::Native, compute: Compute::F32, split_k: 0 }
    }

    /// The layer with `k`'s convolution, precision and split.
    pub fn with_kernels(mut self, k: Kernels) -> Self {
        self.mode = k.conv;
        self.compute = k.compute;
        self.split_k = k.split_k;
        self
    }

    /// # Shapes
    /// - `x`: `[B, T, C, H, W]` → `[B, T, O, H, W]`
    pub fn forward(&self, x: Tensor<B, 5>) -> Tensor<B, 5> {
        let [b, t, c, h, w] = x.dims();
        let o = self.bias.dims()[0];
        if self.mode == ConvMode::Native {
            let xs = self.compute.cast(x.reshape([b, t, c, h * w]).swap_dims(1, 2));
            let weight = self.compute.cast(self.weight.val().reshape([o, c, 3, 1]));
            let options = burn::tensor::ops::ConvOptions::new([1, 1], [1, 0], [1, 1], 1);
            let y = self.compute.output(burn::tensor::module::conv2d(xs, weight, None, options));
            let y = y.swap_dims(1, 2).reshape([b, t, o, h, w]);
            return y + per_channel(self.bias.val(), [b, t, o, 1, 1], 2);
        }
        // Three shifted copies in time, then one product over (shift, channel).
        let xc = self.compute.cast(x);
        let xp = pad_zeros(xc, [(0, 0), (1, 1), (0, 0), (0, 0), (0, 0)]);
        // [B, T, 3, C, H, W]: a strided view copied once without autodiff (see `Conv2d`).
        let ad = B::ad_enabled(&xp.device());
        let shifted: Tensor<B, 6> = if ad {
            Tensor::stack((0..3).map(|k| xp.clone().slice(s![.., k..k + t, .., .., ..])).collect(), 2)
        } else {
            xp.unfold::<6, _>(1, 3, 1).permute([0, 1, 5, 2, 3, 4])
        };
        // One 2D product, [O, 3C] @ [3C, B·T·H·W], as in `Conv2d` (and its split over frames).
        let (n, g) = (b * t, if ad { split_groups(b * t, h * w, self.split_k) } else { 1 });
        // (`[B, T]` is split only under autodiff, where `shifted` is contiguous: unfolded, the
        // split would cost a copy of its own.)
        let cols = if g == 1 {
            shifted.permute([2, 3, 0, 1, 4, 5]).reshape([1, 3 * c, n * h * w])
        } else {
            let shifted = shifted.reshape([g, n / g, 3, c, h, w]);
            shifted.permute([0, 2, 3, 1, 4, 5]).reshape([g, 3 * c, n / g * h * w])
        };
        let weight = self.weight.val().permute([0, 2, 1]).reshape([o, 3 * c]);
        let y = self.compute.output(grouped_product(self.compute.cast(weight), cols));
        let y = if g == 1 {
            y.reshape([o, b, t, h, w]).permute([1, 2, 0, 3, 4])
        } else {
            y.reshape([g, o, n / g, h, w]).swap_dims(1, 2).reshape([b, t, o, h, w])
        };
        y + per_channel(self.bias.val(), [b, t, o, 1, 1], 2)
    }
}

/// Zero padding in the tensor's own dtype: burn's `pad` fills an f32 tensor and assigns the
/// input into it, which the fusing GPU backends reject for a bf16 input.
fn pad_zeros<B: Backend, const D: usize>(x: Tensor<B, D>, pads: [(usize, usize); D]) -> Tensor<B, D> {
    let dims = x.dims();
    let padded: [usize; D] = std::array::from_fn(|i| dims[i] + pads[i].0 + pads[i].1);
    let ranges: [std::ops::Range<usize>; D] = std::array::from_fn(|i| pads[i].0..pads[i].0 + dims[i]);
    Tensor::zeros(padded, (&x.device(), x.dtype())).slice_assign(ranges, x)
}

/// Group normalization, `Y = (X − μ_g) / √(σ²_g + ε) · γ + β` over groups of channels (with
/// all their pixels), in f32, the group sums as [`NormMode`] says.
#[derive(Module, Debug)]
pub struct GroupNorm<B: Backend> {
    pub gamma: Param<Tensor<B, 1>>,
    pub beta: Param<Tensor<B, 1>>,
    pub groups: usize,
    pub epsilon: f64,
    pub mode: NormMode,
}

impl<B: Backend> GroupNorm<B> {
    pub fn new(groups: usize, channels: usize, device: &B::Device) -> Self {
        assert!(channels.is_multiple_of(groups), "{channels} channels do not split into {groups} groups");
        Self {
            gamma: Initializer::Ones.init([channels], device),
            beta: Initializer::Zeros.init([channels], device),
            groups,
            epsilon: 1e-5,
            mode: NormMode::Matmul,
        }
    }

    pub fn with_mode(mut self, mode: NormMode) -> Self {
        self.mode = mode;
        self
    }

    /// # Shapes
    /// - `x`: `[N, C, ...]` → `[N, C, ...]`
    pub fn forward<const D: usize>(&self, x: Tensor<B, D>) -> Tensor<B, D> {
        let dims = x.dims();
        let (n, c) = (dims[0], dims[1]);
        let len = x.shape().num_elements() / (n * self.groups);
        let g = x.reshape([n * self.groups, len]);
        let (mean, mean_square) = match self.mode {
            NormMode::Matmul => {
                let ones = Tensor::<B, 2>::ones([len, 1], &g.device()).div_scalar(len as f32);
                (g.clone().matmul(ones.clone()), g.clone().square().matmul(ones))
            }
            NormMode::Rows => (g.clone().mean_dim(1), g.clone().square().mean_dim(1)),
        };
        let var = (mean_square - mean.clone().square()).clamp_min(0.0);
        let y = (g - mean) / (var + self.epsilon).sqrt();
        let mut shape = [1usize; D];
        shape[0] = n;
        shape[1] = c;
        y.reshape(dims) * per_channel(self.gamma.val(), shape, 1) + per_channel(self.beta.val(), shape, 1)
    }
}

/// A per-channel vector shaped to broadcast over a tensor of `shape`, whose axis `axis` holds
/// the channels and whose axes before it the items. On burn-flex it is repeated for each item,
/// so that the product or sum broadcasts a scalar per row of `[items·C, rest]`, flex's fast
/// path: a `[1, C, 1, 1]` operand falls back to an element-by-element walk there, which took a
/// fifth of a `tiny` training step. Elsewhere it broadcasts: on the GPU each repeat is a copy
/// that keeps the binary op out of the fused element-wise kernels (about 470 launches a step
/// in the profile of docs/BENCHMARKS.md).
fn per_channel<B: Backend, const D: usize>(v: Tensor<B, 1>, shape: [usize; D], axis: usize) -> Tensor<B, D> {
    let c = v.dims()[0];
    debug_assert_eq!(shape[axis], c);
    if B::name(&v.device()).contains("flex") {
        let items = shape[..axis].iter().product();
        v.reshape([1, c]).repeat_dim(0, items).reshape(shape)
    } else {
        let broadcast: [usize; D] = std::array::from_fn(|i| if i < axis { 1 } else { shape[i] });
        v.reshape(broadcast)
    }
}

/// Multi-head scaled dot-product attention over `[N, L, C]` token sets.
///
/// # Shapes
/// - `q`: `[N, Lq, C]`, `k`, `v`: `[N, Lk, C]` → `[N, Lq, C]`
pub fn attention<B: Backend>(
    q: Tensor<B, 3>,
    k: Tensor<B, 3>,
    v: Tensor<B, 3>,
    heads: usize,
    compute: Compute,
    mode: AttentionMode,
) -> Tensor<B, 3> {
    let [n, lq, c] = q.dims();
    let lk = k.dims()[1];
    let dh = c / heads;
    let split = |x: Tensor<B, 3>, l: usize| compute.cast(x.reshape([n, l, heads, dh]).swap_dims(1, 2));
    let (q, k, v) = (split(q, lq), split(k, lk), split(v, lk));
    let out = match mode {
        AttentionMode::Module => burn::tensor::module::attention(
            q,
            k,
            v,
            None,
            None,
            burn::tensor::ops::AttentionModuleOptions::default(),
        ),
        AttentionMode::Naive => {
            let scores = q.matmul(k.transpose()).mul_scalar(1.0 / (dh as f64).sqrt());
            burn::tensor::activation::softmax(scores, 3).matmul(v)
        }
    };
    compute.output(out).swap_dims(1, 2).reshape([n, lq, c])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TestBackend;
    use burn::backend::Autodiff;
    use burn::module::AutodiffModule;
    use burn::tensor::Distribution;

    #[test]
    fn gemm_convolution_equals_burns_conv2d() {
        let device = Default::default();
        for (k, s) in [(3, 1), (3, 2), (1, 1), (1, 2)] {
            let conv = Conv2d::<TestBackend>::new(5, 7, k, s, &device);
            let x = Tensor::<TestBackend, 4>::random([2, 5, 8, 6], Distribution::Normal(0.0, 1.0), &device);
            let native = conv.forward(x.clone());
            let gemm = Conv2d { mode: ConvMode::Gemm, ..conv.clone() };
            // Without autodiff the windows are a strided view; with it, a concatenation.
            let tracked = Conv2d::<Autodiff<TestBackend>>::from_inner(gemm.clone());
            for (path, y) in [
                ("view", gemm.forward(x.clone())),
                ("cat", tracked.forward(Tensor::from_inner(x.clone())).inner()),
            ] {
                assert_eq!(native.dims(), y.dims(), "k={k} s={s} {path}");
                let err = (native.clone() - y).abs().max().into_scalar();
                assert!(err < 1e-4, "k={k} s={s} {path}: max difference {err}");
            }
        }
    }

    /// Mixed precision: the operands of a bf16 layer are bf16, its weights and output f32, and the
    /// result is the f32 one up to bf16 rounding.
    fn check_bf16_compute<B: Backend>(device: &B::Device) {
        let x = Tensor::<B, 4>::random([2, 8, 6, 6], Distribution::Normal(0.0, 1.0), device);
        assert_eq!(Compute::Bf16.cast(x.clone()).dtype(), DType::BF16);
        assert_eq!(Compute::Bf16.output(Compute::Bf16.cast(x.clone())).dtype(), DType::F32);
        for mode in [ConvMode::Native, ConvMode::Gemm] {
            let conv = Conv2d::<B>::new(8, 16, 3, 1, device)
                .with_kernels(Kernels { conv: mode, ..Default::default() });
            let reference = conv.forward(x.clone());
            let conv =
                conv.with_kernels(Kernels { conv: mode, compute: Compute::Bf16, ..Default::default() });
            let y = conv.forward(x.clone());
            assert_eq!(conv.weight.val().dtype(), DType::F32, "master weights stay f32");
            assert_eq!(y.dtype(), DType::F32, "{mode:?}: the result is f32");
            let rel = ((y - reference.clone()).square().sum() / reference.square().sum())
                .sqrt()
                .into_scalar()
                .elem::<f32>();
            assert!(rel > 1e-5 && rel < 2e-2, "{mode:?}: relative error {rel} is not bf16 rounding");
        }
        let xt = Tensor::<B, 5>::random([1, 4, 8, 3, 3], Distribution::Normal(0.0, 1.0), device);
        for mode in [ConvMode::Native, ConvMode::Gemm] {
            let conv = TemporalConv { mode, ..TemporalConv::<B>::new(8, 8, false, device) };
            let reference = conv.forward(xt.clone());
            let y = TemporalConv { compute: Compute::Bf16, ..conv }.forward(xt.clone());
            assert_eq!(y.dtype(), DType::F32, "{mode:?}: the temporal result is f32");
            let rel = ((y - reference.clone()).square().sum() / reference.square().sum())
                .sqrt()
                .into_scalar()
                .elem::<f32>();
            assert!(rel > 1e-5 && rel < 2e-2, "temporal {mode:?}: relative error {rel}");
        }
        let q = Tensor::<B, 3>::random([2, 10, 16], Distribution::Normal(0.0, 1.0), device);
        for mode in [AttentionMode::Module, AttentionMode::Naive] {
            let a32 = attention(q.clone(), q.clone(), q.clone(), 2, Compute::F32, mode);
            let a16 = attention(q.clone(), q.clone(), q.clone(), 2, Compute::Bf16, mode);
            assert_eq!(a16.dtype(), DType::F32);
            let rel =
                ((a16 - a32.clone()).square().sum() / a32.square().sum()).sqrt().into_scalar().elem::<f32>();
            assert!(rel > 1e-5 && rel < 2e-2, "{mode:?} attention: relative error {rel}");
        }
    }

    #[test]
    fn naive_attention_equals_burns() {
        let device = Default::default();
        let normal = |shape: [usize; 3]| {
            Tensor::<TestBackend, 3>::random(shape, Distribution::Normal(0.0, 1.0), &device)
        };
        // Cross-attention: 7 queries over 5 keys, 3 heads of 4.
        let (q, k, v) = (normal([2, 7, 12]), normal([2, 5, 12]), normal([2, 5, 12]));
        let burns = attention(q.clone(), k.clone(), v.clone(), 3, Compute::F32, AttentionMode::Module);
        let naive = attention(q.clone(), k.clone(), v.clone(), 3, Compute::F32, AttentionMode::Naive);
        assert_eq!(naive.dims(), [2, 7, 12]);
        let err = (naive - burns.clone()).abs().max().into_scalar();
        assert!(err < 1e-5, "naive attention is {err} off burn's");
        // One head is not three: the comparison can fail.
        let one_head = attention(q, k, v, 1, Compute::F32, AttentionMode::Naive);
        assert!((one_head - burns).abs().max().into_scalar() > 1e-2);
    }

    #[test]
    fn bf16_compute_casts_operands_and_keeps_f32_weights() {
        check_bf16_compute::<TestBackend>(&Default::default());
    }

    #[cfg(feature = "cuda")]
    #[test]
    fn bf16_compute_on_cuda() {
        check_bf16_compute::<burn::backend::Cuda>(&Default::default());
    }

    #[test]
    fn group_norm_matches_burns() {
        let device = Default::default();
        // Short groups, and long ones (4 rows of 16,384).
        for (dims, groups) in [([2, 6, 3, 5], 3), ([2, 8, 64, 64], 2)] {
            let x = Tensor::<TestBackend, 4>::random(dims, Distribution::Normal(1.0, 2.0), &device);
            let c = dims[1];
            let burns =
                burn::nn::GroupNormConfig::new(groups, c).init::<TestBackend>(&device).forward(x.clone());
            for mode in [NormMode::Matmul, NormMode::Rows] {
                let ours =
                    GroupNorm::<TestBackend>::new(groups, c, &device).with_mode(mode).forward(x.clone());
                let err = (ours - burns.clone()).abs().max().into_scalar();
                assert!(err < 1e-4, "{dims:?} {mode:?}: {err}");
            }
        }
    }

    #[test]
    fn split_groups_divide_the_items() {
        assert_eq!(split_groups(6, 16, 32), 3, "two 16-row images a group");
        assert_eq!(split_groups(6, 16, 0), 1, "0 is off");
        assert_eq!(split_groups(6, 16, 96), 1, "the rows fit one group");
        assert_eq!(split_groups(6, 64, 32), 6, "an image is the smallest group");
        assert_eq!(split_groups(96, 1, 40), 3, "the smallest divisor whose groups fit");
        assert_eq!(split_groups(101, 1, 32), 1, "a prime count would give groups of one row");
    }

    /// Split-K changes how autodiff sums a weight gradient, not what it is: outputs and the
    /// gradients of the input and the weight match the unsplit layer's, for every layer that
    /// splits (each test shape splits into three groups).
    #[test]
    fn split_k_keeps_outputs_and_gradients() {
        type Ad = Autodiff<TestBackend>;
        let device = Default::default();
        // y, ∂(Σy²)/∂x and ∂(Σy²)/∂w, flattened.
        fn run<const D: usize, const W: usize>(
            x: &Tensor<TestBackend, D>,
            weight: &Param<Tensor<Ad, W>>,
            f: impl Fn(Tensor<Ad, D>) -> Tensor<Ad, D>,
        ) -> Vec<f32> {
            let x = Tensor::<Ad, D>::from_inner(x.clone()).require_grad();
            let y = f(x.clone());
            let grads = y.clone().square().sum().backward();
            let parts = [
                y.inner().flatten::<1>(0, D - 1),
                x.grad(&grads).unwrap().flatten::<1>(0, D - 1),
                weight.grad(&grads).unwrap().flatten::<1>(0, W - 1),
            ];
            Tensor::cat(parts.to_vec(), 0).into_data().to_vec().unwrap()
        }
        let compare = |what: &str, a: Vec<f32>, b: Vec<f32>| {
            assert_eq!(a.len(), b.len());
            // Relative to the value: the weight gradients sum thousands of rows in f32.
            let err = a.iter().zip(&b).map(|(a, b)| (a - b).abs() / (1.0 + a.abs())).fold(0.0, f32::max);
            assert!(err < 1e-5, "{what}: max relative difference {err}");
        };
        let kernels =
            |split_k| Kernels { conv: ConvMode::Gemm, split_k, split_k_dense: split_k, ..Kernels::default() };
        let normal = Distribution::Normal(0.0, 1.0);

        // Six 4x4 images (16 rows each), groups of at most 32 rows: three groups.
        assert_eq!(split_groups(6, 16, 32), 3);
        let x = Tensor::<TestBackend, 4>::random([6, 5, 4, 4], normal, &device);
        for (k, s) in [(3, 1), (3, 2), (1, 1)] {
            let conv = Conv2d::<Ad>::new(5, 7, k, s, &device).with_kernels(kernels(0));
            let unsplit = run(&x, &conv.weight, |x| conv.forward(x));
            // (Cloned once its lazily initialised weights exist, so that they are shared.)
            let split = conv.clone().with_kernels(kernels(if s == 2 { 8 } else { 32 }));
            compare(&format!("conv k={k} s={s}"), unsplit, run(&x, &split.weight, |x| split.forward(x)));
        }
        // Two clips of three frames of 4x4: three groups of two frames.
        let xt = Tensor::<TestBackend, 5>::random([2, 3, 5, 4, 4], normal, &device);
        let conv = TemporalConv::<Ad>::new(5, 7, false, &device).with_kernels(kernels(0));
        let unsplit = run(&xt, &conv.weight, |x| conv.forward(x));
        let split = conv.clone().with_kernels(kernels(32));
        compare("temporal conv", unsplit, run(&xt, &split.weight, |x| split.forward(x)));
        // 4,096 token rows, groups of at most 1,400 rows: four groups of 1,024.
        assert_eq!(split_groups(4096, 1, 1400), 4);
        let xd = Tensor::<TestBackend, 3>::random([2, 2048, 5], normal, &device);
        let dense = Dense::<Ad>::new(5, 7, true, &device);
        let unsplit = run(&xd, &dense.weight, |x| dense.forward(x));
        let split = dense.clone().with_kernels(kernels(1400));
        compare("dense", unsplit, run(&xd, &split.weight, |x| split.forward(x)));
        // Under autodiff the bias is added over rows folded 64 x 64: its gradient is still the
        // rows' sum of ∂(Σy²)/∂y = 2y, and the output the one without autodiff.
        assert_eq!(fold_rows(4096), 64);
        let y = split.forward(Tensor::from_inner(xd.clone()));
        let grads = y.clone().square().sum().backward();
        let bias = split.bias.as_ref().unwrap().grad(&grads).unwrap();
        let rows_sum = y.clone().inner().mul_scalar(2.0).reshape([4096, 7]).sum_dim(0).reshape([7]);
        compare("dense bias", bias.into_data().to_vec().unwrap(), rows_sum.into_data().to_vec().unwrap());
        let plain = split.valid().forward(xd.clone());
        compare("dense output", y.inner().into_data().to_vec().unwrap(), plain.into_data().to_vec().unwrap());
    }

    /// Both convolution modes give the same outputs and the same gradients of the input and the
    /// weight, in both precisions, within `f32_tol` (relative to the norm) for f32 and bf16
    /// rounding for bf16. On the GPU build that is cuDNN's forward, data and weight-gradient
    /// convolutions against im2col products on cuBLAS: two implementations that share no code.
    fn check_native_equals_gemm<B: Backend>(device: &B::Device, f32_tol: f32) {
        type Ad<B> = Autodiff<B>;
        fn run<B: Backend, const D: usize, const W: usize>(
            x: &Tensor<B, D>,
            weight: &Param<Tensor<Ad<B>, W>>,
            f: impl Fn(Tensor<Ad<B>, D>) -> Tensor<Ad<B>, D>,
        ) -> [Tensor<B, 1>; 3] {
            let x = Tensor::<Ad<B>, D>::from_inner(x.clone()).require_grad();
            let y = f(x.clone());
            let grads = y.clone().square().sum().backward();
            [
                y.inner().flatten::<1>(0, D - 1),
                x.grad(&grads).unwrap().flatten::<1>(0, D - 1),
                weight.grad(&grads).unwrap().flatten::<1>(0, W - 1),
            ]
        }
        let compare = |what: &str, tol: f32, a: [Tensor<B, 1>; 3], b: [Tensor<B, 1>; 3]| {
            for (part, (a, b)) in
                ["output", "input gradient", "weight gradient"].iter().zip(a.into_iter().zip(b))
            {
                let rel =
                    ((a - b.clone()).square().sum() / b.square().sum()).sqrt().into_scalar().elem::<f32>();
                assert!(rel < tol, "{what}: the {part} differs by {rel} (relative), more than {tol}");
            }
        };
        let normal = Distribution::Normal(0.0, 1.0);
        let x = Tensor::<B, 4>::random([3, 6, 9, 8], normal, device);
        let xt = Tensor::<B, 5>::random([2, 4, 6, 3, 5], normal, device);
        for (compute, tol) in [(Compute::F32, f32_tol), (Compute::Bf16, 2e-2)] {
            let kernels = |conv| Kernels { conv, compute, ..Kernels::default() };
            for (k, s) in [(3, 1), (3, 2), (1, 1), (1, 2)] {
                let conv = Conv2d::<Ad<B>>::new(6, 10, k, s, device).with_kernels(kernels(ConvMode::Native));
                let native = run(&x, &conv.weight, |x| conv.forward(x));
                let gemm = conv.clone().with_kernels(kernels(ConvMode::Gemm));
                compare(
                    &format!("{compute:?} conv k={k} s={s}"),
                    tol,
                    native,
                    run(&x, &gemm.weight, |x| gemm.forward(x)),
                );
            }
            // The native temporal convolution reads a strided view of its input.
            let conv =
                TemporalConv::<Ad<B>>::new(6, 5, false, device).with_kernels(kernels(ConvMode::Native));
            let native = run(&xt, &conv.weight, |x| conv.forward(x));
            let gemm = conv.clone().with_kernels(kernels(ConvMode::Gemm));
            compare(
                &format!("{compute:?} temporal conv"),
                tol,
                native,
                run(&xt, &gemm.weight, |x| gemm.forward(x)),
            );
        }
    }

    #[test]
    fn native_and_gemm_convolutions_agree_in_gradients() {
        check_native_equals_gemm::<TestBackend>(&Default::default(), 1e-5);
    }

    /// TF32 products on both sides: agreement to about 1e-3.
    #[cfg(feature = "cuda")]
    #[test]
    fn native_and_gemm_convolutions_agree_on_cuda() {
        check_native_equals_gemm::<burn::backend::Cuda>(&Default::default(), 5e-3);
    }

    #[test]
    fn temporal_conv_is_a_convolution_over_frames() {
        let device = Default::default();
        let conv = TemporalConv::<TestBackend>::new(3, 2, false, &device);
        let x = Tensor::<TestBackend, 5>::random([1, 4, 3, 2, 2], Distribution::Normal(0.0, 1.0), &device);
        let y = conv.forward(x.clone());
        let gemm = TemporalConv { mode: ConvMode::Gemm, ..conv.clone() };
        let tracked = TemporalConv::<Autodiff<TestBackend>>::from_inner(gemm.clone());
        let cat = tracked.forward(Tensor::from_inner(x.clone())).inner();
        for (path, other) in [("view", gemm.forward(x.clone())), ("cat", cat)] {
            assert!((y.clone() - other).abs().max().into_scalar() < 1e-5, "gemm ({path}) agrees with native");
        }
        // Frame 1, pixel (0, 1), output channel 1, by hand: sum over k of W[1, c, k] x[t - 1 + k].
        let w = conv.weight.val().into_data().to_vec::<f32>().unwrap();
        let b = conv.bias.val().into_data().to_vec::<f32>().unwrap();
        let xs = x.into_data().to_vec::<f32>().unwrap();
        let at = |t: usize, c: usize| xs[((t * 3 + c) * 2) * 2 + 1];
        let mut want = b[1];
        for k in 0..3 {
            for c in 0..3 {
                want += w[(3 + c) * 3 + k] * at(k, c);
            }
        }
        let got = y.slice(s![0, 1, 1, 0, 1]).into_scalar();
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }
}
