//! The tiny preset has the capacity to fit what it sees: on one clip its loss falls by 10x in
//! 500 steps.

use burn::module::AutodiffModule;
use burn::prelude::*;
use model::config::SimulatorConfig;
use model::diffusion::Noise;
use model::simulator::Batch;
use model::training::{OptimConfig, Trainer};

use crate::{AB, in_own_process};

/// The online model's total loss on `b`, averaged over a fixed grid of timesteps with fixed
/// noise, so that two measurements compare.
fn grid_loss(t: &Trainer<AB>, b: &Batch<AB>) -> f32 {
    let m = t.model.valid();
    let clip = Batch {
        frames: b.frames.clone().inner(),
        signals: b.signals.iter().map(|s| s.clone().inner()).collect(),
        present: b.present.clone().inner(),
    };
    let n = b.frames.dims()[0];
    let grid: Vec<i64> = (0..10).map(|i| 50 + 100 * i).collect();
    grid.iter()
        .map(|&ts| m.loss_at(&clip, &t.schedule, &mut Noise::new(9), &vec![ts; n]).total.into_scalar())
        .sum::<f32>()
        / grid.len() as f32
}

/// A smooth clip: a pattern drifting across frames, and signals that vary with time.
fn smooth_clip(cfg: &SimulatorConfig, device: &Device<AB>) -> Batch<AB> {
    let (t, s) = (cfg.history + cfg.horizon, cfg.image_size);
    let mut px = Vec::with_capacity(t * 3 * s * s);
    for f in 0..t {
        for c in 0..3 {
            for y in 0..s {
                for x in 0..s {
                    px.push(((x as f32 * 0.4 + y as f32 * 0.25 + f as f32 * 0.6 + c as f32).sin()) * 0.8);
                }
            }
        }
    }
    let frames = Tensor::from_data(TensorData::new(px, [1, t, 3, s, s]), device);
    let signals = cfg
        .modalities
        .iter()
        .map(|m| {
            let d = m.frame_dim();
            let v: Vec<f32> =
                (0..t * d).map(|k| ((k % d) as f32 * 0.37 + (k / d) as f32 * 0.5).sin()).collect();
            Tensor::from_data(TensorData::new(v, [1, t, d]), device)
        })
        .collect();
    let m = cfg.modalities.len();
    Batch { frames, signals, present: Tensor::from_bool(TensorData::new(vec![true; m], [1, m]), device) }
}

#[test]
fn the_tiny_preset_overfits_one_clip() {
    if in_own_process(module_path!(), "the_tiny_preset_overfits_one_clip") {
        return;
    }
    let cfg = SimulatorConfig::preset("tiny").unwrap();
    let device = Default::default();
    AB::seed(&device, 0);
    let b = smooth_clip(&cfg, &device);
    let opt =
        OptimConfig { learning_rate: 5e-3, modality_dropout: 0.0, all_dropout: 0.0, ..Default::default() };
    let mut trainer = Trainer::<AB>::new(cfg.init(&device), opt, 0);
    let first = grid_loss(&trainer, &b);
    for _ in 0..500 {
        trainer.step(&b);
    }
    let last = grid_loss(&trainer, &b);
    eprintln!("loss {first} → {last}");
    assert!(last < first / 10.0, "loss {first} → {last}");
}
