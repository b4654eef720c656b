//! The conditioning pathway, isolated: two clips with the same context whose futures differ only
//! by what the sensors say, so a model that predicts them must have read the sensors through
//! the experts, fusion, interaction and the UNet's cross-attention.

use burn::module::AutodiffModule;
use burn::prelude::*;
use model::config::SimulatorConfig;
use model::diffusion::{HIDING_SIGNAL, Noise};
use model::simulator::Batch;
use model::training::{OptimConfig, Trainer};

use crate::{AB, B, in_own_process};

/// The two clips (every signal +1 → the future brightens by 0.5; −1 → it darkens).
struct Clips {
    cfg: SimulatorConfig,
    frames: Vec<f32>,
    signals: Vec<Vec<f32>>,
}

impl Clips {
    fn new(cfg: SimulatorConfig) -> Self {
        let (h, t, s) = (cfg.history, cfg.history + cfg.horizon, cfg.image_size);
        let mut frames = Vec::new();
        let mut signals = vec![Vec::new(); cfg.modalities.len()];
        for sign in [1.0f32, -1.0] {
            for f in 0..t {
                let shift = if f < h { 0.0 } else { 0.5 * sign };
                for c in 0..3 {
                    for y in 0..s {
                        for x in 0..s {
                            frames.push(((x as f32 * 0.5 + y as f32 * 0.3 + c as f32).sin()) * 0.4 + shift);
                        }
                    }
                }
            }
            for (k, m) in cfg.modalities.iter().enumerate() {
                signals[k].extend(std::iter::repeat_n(sign, t * m.frame_dim()));
            }
        }
        Self { cfg, frames, signals }
    }

    /// Both clips, with the sensors present or every modality masked; `swapped` gives each clip
    /// the other's sensors.
    fn batch<Bk: Backend>(&self, present: bool, swapped: bool, device: &Bk::Device) -> Batch<Bk> {
        let (t, s, m) = (self.cfg.history + self.cfg.horizon, self.cfg.image_size, self.cfg.modalities.len());
        let signals = self
            .cfg
            .modalities
            .iter()
            .zip(&self.signals)
            .map(|(md, v)| {
                let x = Tensor::from_data(TensorData::new(v.clone(), [2, t, md.frame_dim()]), device);
                if swapped { x.flip([0]) } else { x }
            })
            .collect();
        Batch {
            frames: Tensor::from_data(TensorData::new(self.frames.clone(), [2, t, 3, s, s]), device),
            signals,
            present: Tensor::from_bool(TensorData::new(vec![present; 2 * m], [2, m]), device),
        }
    }
}

/// Denoising losses summed over the timesteps that hide the future (same noise each time).
struct Hidden {
    with: f32,
    masked: f32,
    swapped: f32,
}

/// Trains `tiny` 300 steps on the two clips with `L_NORM` at `norm_weight`, from a seeded
/// initialisation, and measures it with the sensors, with every modality masked (the
/// no-action baseline, which training also sees through whole-action dropout) and with each
/// clip given the other's sensors.
fn train(norm_weight: f64) -> Hidden {
    let mut cfg = SimulatorConfig::preset("tiny").unwrap();
    cfg.loss.norm = norm_weight;
    // These sensors read a level, constant over the clip: relative to the present it is zero.
    cfg.relative_actions.clear();
    let device = Default::default();
    AB::seed(&device, 0);
    let clips = Clips::new(cfg.clone());
    let opt =
        OptimConfig { learning_rate: 5e-3, all_dropout: 0.2, modality_dropout: 0.0, ..Default::default() };
    let mut trainer = Trainer::<AB>::new(cfg.init(&device), opt, 0);
    let train = clips.batch::<AB>(true, false, &device);
    for _ in 0..300 {
        trainer.step(&train);
    }
    let model = trainer.model.valid();
    let loss = |b: Batch<B>| {
        trainer
            .schedule
            .hiding(HIDING_SIGNAL)
            .iter()
            .map(|&ts| model.loss_at(&b, &trainer.schedule, &mut Noise::new(9), &[ts; 2]).vdm.into_scalar())
            .sum::<f32>()
    };
    let l = Hidden {
        with: loss(clips.batch(true, false, &device)),
        masked: loss(clips.batch(false, false, &device)),
        swapped: loss(clips.batch(true, true, &device)),
    };
    eprintln!("λ3 = {norm_weight}: with the sensors {}, masked {}, swapped {}", l.with, l.masked, l.swapped);
    l
}

/// The sensors are read: the loss with them is well below the masked one, and further below
/// the loss with each clip given the other's sensors.
fn assert_read(l: Hidden) {
    assert!(l.with < 0.8 * l.masked, "with the sensors {} is not 20 % below masked {}", l.with, l.masked);
    assert!(l.with < 0.6 * l.swapped, "with the sensors {} is not 40 % below swapped {}", l.with, l.swapped);
}

/// λ3 = 0. Measured (2026-12-21): with the sensors 2.57e-3, masked 4.40e-3, swapped 6.92e-3,
/// 0.59 of masked and 0.37 of swapped (2.35e-3, 3.82e-3, 6.43e-3 before the tokens were
/// centred, when two other initialisations gave 0.55 and 0.62 of masked, 0.39 and 0.42 of
/// swapped: docs/BENCHMARKS.md).
#[test]
fn the_sensors_carry_what_the_frames_cannot_show() {
    if !in_own_process(module_path!(), "the_sensors_carry_what_the_frames_cannot_show") {
        assert_read(train(0.0));
    }
}

/// The same at the paper's weight (λ3 = 0.1), where `L_NORM` pulls every interaction vector,
/// the tokens the UNet attends to, toward the frame change (0.003-0.011 here). Measured
/// (2026-12-21): 2.82e-3 with the sensors, 4.57e-3 masked, 6.69e-3 swapped. Before the UNet
/// centred its tokens (`TokenNorm`): 4.043e-3, 4.057e-3, 4.077e-3 — the sensors were silenced. Seeds 1 and 2 give
/// 0.57 and 0.45 of masked, 0.31 and 0.34 of swapped (λ3 = 0: 0.52 and 0.49, 0.35 and 0.33).
#[test]
fn the_sensors_carry_what_the_frames_cannot_show_at_the_papers_norm_weight() {
    if !in_own_process(
        module_path!(),
        "the_sensors_carry_what_the_frames_cannot_show_at_the_papers_norm_weight",
    ) {
        assert_read(train(0.1));
    }
}
