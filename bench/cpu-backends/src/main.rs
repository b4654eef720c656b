//! Which CPU backend should mmsim train on? Times, side by side in one run, the ops a UNet is made
//! of on every CPU backend burn 0.21 ships without a download: ndarray, candle and flex.
//!
//! `cargo run --release` (from this folder). Prints one row per op and backend: median ms and
//! GFLOP/s over the repeats.

use std::time::Instant;

use burn::backend::{Autodiff, Flex, NdArray};
use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::prelude::*;
use burn::tensor::Distribution;

const REPEATS: usize = 5;

fn median_ms(mut f: impl FnMut()) -> f64 {
    f(); // warm-up
    let mut t: Vec<f64> = (0..REPEATS)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(|a, b| a.partial_cmp(b).unwrap());
    t[REPEATS / 2]
}

/// 3x3 same-padding convolution as one matmul over channels-last tensors: the nine shifted views
/// of the padded input are concatenated on channels, then multiplied by the [9·C, O] weight.
fn conv3x3_nhwc<B: Backend>(x: Tensor<B, 4>, w: Tensor<B, 2>) -> Tensor<B, 4> {
    let [b, h, wd, c] = x.dims();
    let o = w.dims()[1];
    let xp = x.pad([(1, 1), (1, 1), (0, 0)], burn::tensor::ops::PadMode::Constant(0.0));
    let mut cols = Vec::with_capacity(9);
    for dy in 0..3 {
        for dx in 0..3 {
            cols.push(xp.clone().slice([0..b, dy..dy + h, dx..dx + wd, 0..c]));
        }
    }
    let cols = Tensor::cat(cols, 3).reshape([b * h * wd, 9 * c]);
    cols.matmul(w).reshape([b, h, wd, o])
}

fn run<B: burn::tensor::backend::AutodiffBackend>(name: &str, device: &B::Device) {
    let (n, c, hw, o) = (24, 32, 32, 32);
    let conv_flops = 2.0 * (n * hw * hw * o * c * 9) as f64;

    // burn's conv2d module, NCHW, forward + backward.
    let conv: Conv2d<B> = Conv2dConfig::new([c, o], [3, 3])
        .with_padding(PaddingConfig2d::Same)
        .init(device);
    let x = Tensor::<B, 4>::random([n, c, hw, hw], Distribution::Normal(0.0, 1.0), device);
    let ms = median_ms(|| {
        let y = conv.forward(x.clone().require_grad());
        let g = y.sum().backward();
        let _ = conv.weight.grad(&g).unwrap().into_data();
    });
    report(name, "conv2d 3x3 fwd+bwd [24,32,32,32] (burn conv2d)", ms, 3.0 * conv_flops);

    // The same convolution through matmul, channels-last.
    let w = Param::from_tensor(Tensor::<B, 2>::random([9 * c, o], Distribution::Normal(0.0, 0.1), device));
    let xl = Tensor::<B, 4>::random([n, hw, hw, c], Distribution::Normal(0.0, 1.0), device);
    let ms = median_ms(|| {
        let y = conv3x3_nhwc(xl.clone().require_grad(), w.val());
        let g = y.sum().backward();
        let _ = w.grad(&g).unwrap().into_data();
    });
    report(name, "conv2d 3x3 fwd+bwd [24,32,32,32] (shifts + matmul, NHWC)", ms, 3.0 * conv_flops);

    let a = Tensor::<B, 2>::random([512, 512], Distribution::Normal(0.0, 1.0), device);
    let b = Tensor::<B, 2>::random([512, 512], Distribution::Normal(0.0, 1.0), device);
    let ms = median_ms(|| {
        let _ = a.clone().matmul(b.clone()).into_data();
    });
    report(name, "matmul 512x512", ms, 2.0 * 512f64.powi(3));

    let q = Tensor::<B, 4>::random([8, 4, 256, 32], Distribution::Normal(0.0, 1.0), device);
    let ms = median_ms(|| {
        let s = q.clone().matmul(q.clone().swap_dims(2, 3)).div_scalar(32f32.sqrt());
        let p = burn::tensor::activation::softmax(s, 3);
        let _ = p.matmul(q.clone()).into_data();
    });
    report(name, "attention [8,4,256,32] (matmul-softmax-matmul)", ms, 4.0 * (8 * 4 * 256 * 256 * 32) as f64);

    let s = Tensor::<B, 4>::random([8, 4, 256, 256], Distribution::Normal(0.0, 1.0), device);
    let ms = median_ms(|| {
        let _ = burn::tensor::activation::softmax(s.clone(), 3).into_data();
    });
    report(name, "softmax [8,4,256,256] last dim", ms, 5.0 * (8 * 4 * 256 * 256) as f64);
    let ms = median_ms(|| {
        let m = s.clone().max_dim(3);
        let e = (s.clone() - m).exp();
        let z = e.clone().sum_dim(3);
        let _ = (e / z).into_data();
    });
    report(name, "softmax [8,4,256,256] by hand (max, exp, sum, div)", ms, 5.0 * (8 * 4 * 256 * 256) as f64);

    // Group norm over channels-last activations, forward + backward.
    let g = Tensor::<B, 4>::random([24, 32, 32, 64], Distribution::Normal(0.0, 1.0), device);
    let ms = median_ms(|| {
        let x = g.clone().require_grad();
        let xg = x.clone().reshape([24, 32 * 32, 8, 8]);
        let mean = xg.clone().mean_dim(1).mean_dim(3);
        let xc = xg - mean;
        let var = xc.clone().powi_scalar(2).mean_dim(1).mean_dim(3);
        let y = (xc / (var + 1e-5).sqrt()).reshape([24, 32, 32, 64]);
        let y = burn::tensor::activation::silu(y);
        let grads = y.sum().backward();
        let _ = x.grad(&grads).unwrap().into_data();
    });
    report(name, "group norm + silu fwd+bwd [24,32,32,64] NHWC", ms, 10.0 * (24 * 32 * 32 * 64) as f64);

    let t = Tensor::<B, 4>::random([24, 32, 32, 64], Distribution::Normal(0.0, 1.0), device);
    let ms = median_ms(|| {
        let _ = t.clone().permute([0, 3, 1, 2]).reshape([24 * 64, 32 * 32]).into_data();
    });
    report(name, "permute+reshape copy [24,32,32,64]", ms, 0.0);
}

fn report(backend: &str, op: &str, ms: f64, flops: f64) {
    println!("| {backend} | {op} | {ms:.1} | {:.1} |", flops / ms / 1e6);
}

fn main() {
    println!("| backend | op | median ms | GFLOP/s |");
    println!("|---|---|---|---|");
    run::<Autodiff<NdArray>>("ndarray", &Default::default());
    run::<Autodiff<Flex>>("flex", &Default::default());
}
