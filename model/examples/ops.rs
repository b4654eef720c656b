use burn::backend::Flex;
use burn::nn::GroupNormConfig;
use burn::prelude::*;
use burn::tensor::Distribution;
use model::layers::{Conv2d, ConvMode, Kernels, TemporalConv};
use std::time::Instant;

fn time<F: FnMut()>(name: &str, mut f: F) {
    f();
    let t0 = Instant::now();
    for _ in 0..10 {
        f();
    }
    println!("{name:<40} {:>10.3?}", t0.elapsed() / 10);
}

fn main() {
    let d = Default::default();
    let x = Tensor::<Flex, 4>::random([32, 32, 32, 32], Distribution::Normal(0.0, 1.0), &d);
    let gn = GroupNormConfig::new(8, 32).init::<Flex>(&d);
    time("groupnorm [32,32,32,32]", || {
        let _ = gn.forward(x.clone()).into_data();
    });
    time("silu", || {
        let _ = burn::tensor::activation::silu(x.clone()).into_data();
    });
    time("add", || {
        let _ = (x.clone() + x.clone()).into_data();
    });
    time("mean_dim(3)", || {
        let _ = x.clone().reshape([32 * 8, 4 * 32 * 32]).mean_dim(1).into_data();
    });
    time("var_mean", || {
        let _ = x.clone().reshape([32 * 8, 4 * 32 * 32]).var_mean(1).0.into_data();
    });
    let c = Conv2d::<Flex>::new(32, 32, 3, 1, &d);
    time("conv3x3 native", || {
        let _ = c.forward(x.clone()).into_data();
    });
    let cg = Conv2d::<Flex>::new(32, 32, 3, 1, &d)
        .with_kernels(Kernels { conv: ConvMode::Gemm, ..Default::default() });
    time("conv3x3 gemm", || {
        let _ = cg.forward(x.clone()).into_data();
    });
    let tc = TemporalConv::<Flex>::new(32, 32, false, &d);
    let x5 = x.clone().reshape([4, 8, 32, 32, 32]);
    time("temporal conv", || {
        let _ = tc.forward(x5.clone()).into_data();
    });
    time("into_data only", || {
        let _ = x.clone().into_data();
    });
    time("permute copy", || {
        let _ = x.clone().permute([0, 2, 3, 1]).into_data();
    });
    let ones = Tensor::<Flex, 2>::ones([4 * 32 * 32, 1], &d);
    time("mean via matmul", || {
        let _ = x.clone().reshape([32 * 8, 4 * 32 * 32]).matmul(ones.clone()).into_data();
    });
    time("gn via matmul", || {
        let g = x.clone().reshape([32 * 8, 4096]);
        let n = 4096.0;
        let mean = g.clone().matmul(ones.clone()) / n;
        let msq = g.clone().square().matmul(ones.clone()) / n;
        let var = msq - mean.clone().square();
        let y = (g - mean) / (var + 1e-5).sqrt();
        let _ = y.reshape([32, 32, 32, 32]).into_data();
    });
    let w2 = Tensor::<Flex, 4>::random([32, 32, 3, 1], Distribution::Normal(0.0, 0.1), &d);
    time("temporal via conv2d(3,1)+permutes", || {
        let y = x.clone().reshape([4, 8, 32, 1024]).swap_dims(1, 2);
        let y = burn::tensor::module::conv2d(
            y,
            w2.clone(),
            None,
            burn::tensor::ops::ConvOptions::new([1, 1], [1, 0], [1, 1], 1),
        );
        let _ = y.swap_dims(1, 2).reshape([32, 32, 32, 32]).into_data();
    });
    let w3 = Tensor::<Flex, 5>::random([32, 32, 3, 1, 1], Distribution::Normal(0.0, 0.1), &d);
    time("temporal via conv3d(3,1,1)+permutes", || {
        let y = x.clone().reshape([4, 8, 32, 32, 32]).swap_dims(1, 2);
        let y = burn::tensor::module::conv3d(
            y,
            w3.clone(),
            None,
            burn::tensor::ops::ConvOptions::new([1, 1, 1], [1, 0, 0], [1, 1, 1], 1),
        );
        let _ = y.swap_dims(1, 2).reshape([32, 32, 32, 32]).into_data();
    });
    time("exp", || {
        let _ = x.clone().exp().into_data();
    });
    time("tanh", || {
        let _ = x.clone().tanh().into_data();
    });
    time("x*sigmoid", || {
        let _ = (x.clone() * burn::tensor::activation::sigmoid(x.clone())).into_data();
    });
    time("relu", || {
        let _ = burn::tensor::activation::relu(x.clone()).into_data();
    });
    time("mul", || {
        let _ = (x.clone() * x.clone()).into_data();
    });
    time("div", || {
        let _ = (x.clone() / x.clone()).into_data();
    });
    time("sqrt", || {
        let _ = x.clone().abs().sqrt().into_data();
    });
    time("clamp", || {
        let _ = x.clone().clamp(-1.0, 1.0).into_data();
    });
}

#[allow(dead_code)]
fn extra() {}
