use burn::backend::{Autodiff, Flex};
use burn::module::AutodiffModule;
use burn::prelude::*;
use model::config::SimulatorConfig;
use model::diffusion::Noise;
use model::simulator::Batch;
use model::training::{OptimConfig, Trainer};
type AB = Autodiff<Flex>;
fn main() {
    let lr: f64 = std::env::args().nth(1).map(|s| s.parse().unwrap()).unwrap_or(1e-3);
    let cfg = SimulatorConfig::preset("tiny").unwrap();
    let device = Default::default();
    let (t, s) = (cfg.history + cfg.horizon, cfg.image_size);
    let mut px = Vec::new();
    for f in 0..t {
        for c in 0..3 {
            for y in 0..s {
                for x in 0..s {
                    px.push(((x as f32 * 0.4 + y as f32 * 0.25 + f as f32 * 0.6 + c as f32).sin()) * 0.8);
                }
            }
        }
    }
    let frames = Tensor::from_data(TensorData::new(px, [1, t, 3, s, s]), &device);
    let signals = cfg
        .modalities
        .iter()
        .map(|m| {
            let d = m.frame_dim();
            let v: Vec<f32> =
                (0..t * d).map(|k| ((k % d) as f32 * 0.37 + (k / d) as f32 * 0.5).sin()).collect();
            Tensor::from_data(TensorData::new(v, [1, t, d]), &device)
        })
        .collect();
    let m = cfg.modalities.len();
    let b = Batch::<AB> {
        frames,
        signals,
        present: Tensor::from_bool(TensorData::new(vec![true; m], [1, m]), &device),
    };
    let opt =
        OptimConfig { learning_rate: lr, modality_dropout: 0.0, all_dropout: 0.0, ..Default::default() };
    let mut tr = Trainer::<AB>::new(cfg.init(&device), opt, 0);
    let grid: Vec<i64> = (0..10).map(|i| 50 + 100 * i).collect();
    let clip = Batch {
        frames: b.frames.clone().inner(),
        signals: b.signals.iter().map(|s| s.clone().inner()).collect(),
        present: b.present.clone().inner(),
    };
    let eval = |tr: &Trainer<AB>| {
        let m = tr.model.valid();
        for &t in &grid {
            let l = m.loss_at(&clip, &tr.schedule, &mut Noise::new(9), &[t]);
            print!(
                "t{t}: {:.3}/{:.3}/{:.3}  ",
                l.vdm.into_scalar(),
                l.ssl.into_scalar(),
                l.norm.into_scalar()
            );
        }
        println!();
        let tot: f32 = grid
            .iter()
            .map(|&t| m.loss_at(&clip, &tr.schedule, &mut Noise::new(9), &[t]).total.into_scalar())
            .sum::<f32>()
            / 10.0;
        println!("mean total {tot}");
    };
    eval(&tr);
    for i in 0..500 {
        let l = tr.step(&b);
        if i % 100 == 0 {
            eval(&tr);
        }
        if i % 10 == 0 {
            println!(
                "{i}: total {:.3} vdm {:.4} ssl {:.4} norm {:.4} grad {:.2}",
                l.total, l.vdm, l.ssl, l.norm, l.grad_norm
            );
        }
    }
}
