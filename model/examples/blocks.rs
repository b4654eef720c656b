use burn::backend::Flex;
use burn::prelude::*;
use burn::tensor::Distribution;
use model::layers::Kernels;
use model::video::attention::{SpatialTransformer, TemporalAttention};
use model::video::resnet::{BlockOptions, ResBlock2d, TemporalConvBlock};
use std::time::Instant;

fn time<F: FnMut()>(name: &str, mut f: F) {
    f();
    let t0 = Instant::now();
    for _ in 0..5 {
        f();
    }
    println!("{name:<50} {:>10.3?}", t0.elapsed() / 5);
}

fn main() {
    let d = Default::default();
    let o = BlockOptions { groups: 8, dropout: 0.0, kernels: Kernels::default() };
    for (c, r) in [(32usize, 32usize), (64, 16), (64, 8)] {
        let n = 32; // 4 clips x 8 frames
        let x = Tensor::<Flex, 4>::random([n, c, r, r], Distribution::Normal(0.0, 1.0), &d);
        let temb = Tensor::<Flex, 2>::random([n, 128], Distribution::Normal(0.0, 1.0), &d);
        let cond = Tensor::<Flex, 3>::random([n, 5, 128], Distribution::Normal(0.0, 1.0), &d);
        let rb = ResBlock2d::<Flex>::new(c, c, 128, o, &d);
        time(&format!("resblock c={c} r={r}"), || {
            let _ = rb.forward(x.clone(), temb.clone()).into_data();
        });
        let tb = TemporalConvBlock::<Flex>::new(c, 2, o, &d);
        time(&format!("temporal conv block c={c} r={r}"), || {
            let _ = tb.forward(x.clone(), 8).into_data();
        });
        let st = SpatialTransformer::<Flex>::new(c, 128, c / 32, 2, o, &d);
        time(&format!("spatial transformer c={c} r={r}"), || {
            let _ = st.forward(x.clone(), cond.clone()).into_data();
        });
        let ta = TemporalAttention::<Flex>::new(c, 8, c / 32, 2, o, &d);
        time(&format!("temporal attention c={c} r={r}"), || {
            let _ = ta.forward(x.clone(), 8).into_data();
        });
    }
}
