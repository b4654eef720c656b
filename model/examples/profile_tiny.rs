use burn::backend::{Autodiff, Flex};
use burn::module::AutodiffModule;
use burn::prelude::*;
use burn::tensor::Distribution;
use model::config::SimulatorConfig;
use model::diffusion::{Noise, Schedule};
use model::simulator::Batch;
use std::time::Instant;

type AB = Autodiff<Flex>;

fn main() {
    let preset = std::env::args().nth(1).unwrap_or("tiny".into());
    let bsz: usize = std::env::args().nth(2).map(|s| s.parse().unwrap()).unwrap_or(1);
    let cfg = SimulatorConfig::preset(&preset).unwrap();
    let d = Default::default();
    let model = cfg.init::<AB>(&d).fork(&d);
    let t = cfg.history + cfg.horizon;
    let s = cfg.image_size;
    let batch = Batch::<AB> {
        frames: Tensor::random([bsz, t, 3, s, s], Distribution::Uniform(-1.0, 1.0), &d),
        signals: cfg
            .modalities
            .iter()
            .map(|m| Tensor::random([bsz, t, m.frame_dim()], Distribution::Normal(0.0, 1.0), &d))
            .collect(),
        present: Tensor::from_bool(
            TensorData::new(vec![true; bsz * cfg.modalities.len()], [bsz, cfg.modalities.len()]),
            &d,
        ),
    };
    let sched = Schedule::cosine(1000);
    let mut noise = Noise::new(0);
    for rep in 0..3 {
        let t0 = Instant::now();
        let l = model.loss(&batch, &sched, &mut noise);
        let _ = l.total.clone().into_scalar();
        let t1 = Instant::now();
        let g = l.total.backward();
        let t2 = Instant::now();
        drop(g);
        println!("rep {rep}: forward {:?} backward {:?}", t1 - t0, t2 - t1);
    }
    // pieces, inference backend
    let m = model.valid();
    let frames = Tensor::<Flex, 5>::random([bsz, t, 3, s, s], Distribution::Uniform(-1.0, 1.0), &d);
    for (i, mo) in cfg.modalities.iter().enumerate() {
        let x = Tensor::<Flex, 3>::random([bsz, t, mo.frame_dim()], Distribution::Normal(0.0, 1.0), &d);
        let t0 = Instant::now();
        for _ in 0..10 {
            let (p, _) = m.encode(i, x.clone());
            let _ = p.into_data();
        }
        println!("encoder {mo}: {:?}", t0.elapsed() / 10);
    }
    let t0 = Instant::now();
    for _ in 0..10 {
        let _ = m.frame_features(frames.clone()).into_data();
    }
    println!("frame encoder: {:?}", t0.elapsed() / 10);
    let ctx = frames.clone().slice(s![.., 0..cfg.history, .., .., ..]);
    let noisy = frames.clone().slice(s![.., cfg.history..t, .., .., ..]);
    let tokens = Tensor::<Flex, 3>::random(
        [bsz, cfg.condition_tokens(), cfg.feature_dim],
        Distribution::Normal(0.0, 1.0),
        &d,
    );
    let t0 = Instant::now();
    for _ in 0..10 {
        let _ = m.denoise(noisy.clone(), ctx.clone(), &vec![500; bsz], tokens.clone()).into_data();
    }
    println!("unet step: {:?}  ({:.2} GFLOP)", t0.elapsed() / 10, cfg.unet.flops(bsz) as f64 / 1e9);
}
