//! Can the `tiny` model learn a camera pan that only its sensors announce, for images it has
//! never seen?
//!
//! Every clip is a random texture. The context frames stand still; the future pans by `d` px a
//! frame, `d` drawn per clip, and every sensor reads the pan so far (`d` times the frames since
//! the context, through a fixed random weight per channel), as body pose reads the torso turn
//! in the synthetic world. Every `EVERY` steps it prints, on 16 clips it never trains on: the
//! denoising loss where the noise hides the future, and the sampled MSE (DPM-Solver++, 10
//! steps; frames in [0, 1]), with the sensors and with every modality masked, beside copying
//! the last context frame.
//!
//! Knobs (environment), each bringing the clips closer to the synthetic world's:
//! - `PAN=D`: `d` from [-D, D] (default 1.5).
//! - `HEADING=H`: the sensors also read a heading drawn from [-H, H] px per clip, so the pan is
//!   the difference between the future's readings and the context's, as body pose gives the
//!   torso's absolute yaw (default 0: the pan alone).
//! - `MOVING=P`: only that share of the clips pans; the others stand still (default 1).
//! - `CLIPS=N`: batches drawn from N clips made once, as from a dataset (default: every batch
//!   new).
//!
//!   cargo run --release -p model --example pan_probe -- [STEPS] [BASE_CHANNELS]   (1000, 8)

use burn::backend::{Autodiff, Flex};
use burn::prelude::*;
use model::config::SimulatorConfig;
use model::diffusion::{HIDING_SIGNAL, Noise, SamplerConfig};
use model::simulator::Batch;
use model::training::{OptimConfig, Trainer};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use shared_types::pipeline::SamplerKind;

type B = Flex;
type AB = Autodiff<Flex>;
const EVERY: usize = 250;

/// Clips of random textures panned by what the sensors say.
struct Clips {
    cfg: SimulatorConfig,
    /// A fixed weight per modality and channel: how each sensor reads the pan.
    weights: Vec<Vec<f32>>,
    rng: ChaCha8Rng,
    /// The range of the random heading the sensors read besides the pan (0: the pan alone).
    heading: f32,
    /// The share of clips that pan.
    moving: f64,
    /// The largest pan, px a frame.
    pan: f32,
}

impl Clips {
    fn new(cfg: SimulatorConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(1234);
        let weights = cfg
            .modalities
            .iter()
            .map(|m| (0..m.frame_dim()).map(|_| rng.random_range(-1.0..1.0f32)).collect())
            .collect();
        let env = |k: &str, default: f64| std::env::var(k).map_or(default, |v| v.parse().expect(k));
        let (heading, moving, pan) = (env("HEADING", 0.0) as f32, env("MOVING", 1.0), env("PAN", 1.5) as f32);
        Self { cfg, weights, rng: ChaCha8Rng::seed_from_u64(seed), heading, moving, pan }
    }

    fn batch<Bk: Backend>(&mut self, n: usize, device: &Bk::Device) -> Batch<Bk> {
        let (h, t, s) = (self.cfg.history, self.cfg.history + self.cfg.horizon, self.cfg.image_size);
        let mut frames = Vec::with_capacity(n * t * 3 * s * s);
        let mut signals: Vec<Vec<f32>> = vec![Vec::new(); self.weights.len()];
        for _ in 0..n {
            // Four plane waves per channel: a smooth texture that is defined at any shift.
            let waves: Vec<[f32; 4]> = (0..12)
                .map(|_| {
                    let r = &mut self.rng;
                    [r.random_range(-1.2..1.2), r.random_range(-1.2..1.2), r.random_range(0.0..6.3), 0.2]
                })
                .collect();
            let d: f32 = self.rng.random_range(-self.pan..self.pan);
            let d = if self.moving < 1.0 && !self.rng.random_bool(self.moving) { 0.0 } else { d };
            let heading =
                if self.heading > 0.0 { self.rng.random_range(-self.heading..self.heading) } else { 0.0 };
            for f in 0..t {
                let shift = d * f.saturating_sub(h - 1) as f32;
                for c in 0..3 {
                    for y in 0..s {
                        for x in 0..s {
                            let v: f32 = waves[c * 4..c * 4 + 4]
                                .iter()
                                .map(|w| w[3] * (w[0] * (x as f32 + shift) + w[1] * y as f32 + w[2]).sin())
                                .sum();
                            frames.push(v);
                        }
                    }
                }
                for (m, w) in self.weights.iter().enumerate() {
                    signals[m].extend(w.iter().map(|w| w * (heading + shift)));
                }
            }
        }
        let m = self.weights.len();
        Batch {
            frames: Tensor::from_data(TensorData::new(frames, [n, t, 3, s, s]), device),
            signals: signals
                .into_iter()
                .zip(&self.weights)
                .map(|(v, w)| Tensor::from_data(TensorData::new(v, [n, t, w.len()]), device))
                .collect(),
            present: Tensor::from_bool(TensorData::new(vec![true; n * m], [n, m]), device),
        }
    }
}

fn masked(b: &Batch<B>) -> Batch<B> {
    Batch { frames: b.frames.clone(), signals: b.signals.clone(), present: b.present.clone().bool_not() }
}

fn main() {
    let mut args = std::env::args().skip(1);
    let steps: usize = args.next().map_or(1000, |a| a.parse().expect("STEPS: a number"));
    let width: usize = args.next().map_or(8, |a| a.parse().expect("BASE_CHANNELS: a number"));
    let mut cfg = SimulatorConfig::preset("tiny").unwrap();
    cfg.unet.base_channels = width;
    // The knobs decide what the sensors read (`HEADING` an absolute heading); the preset's
    // relative readings would take the heading out of two of the four.
    cfg.relative_actions.clear();
    let device = Default::default();
    AB::seed(&device, 0);
    let opt = OptimConfig { learning_rate: 3e-3, ema_after: 50, ..Default::default() };
    let mut trainer = Trainer::<AB>::new(cfg.init(&device), opt, 0);
    let mut train = Clips::new(cfg.clone(), 1);
    let pool: Option<Vec<Batch<AB>>> = std::env::var("CLIPS")
        .ok()
        .map(|n| (0..n.parse().expect("CLIPS: a number")).map(|_| train.batch::<AB>(1, &device)).collect());
    let mut pick = ChaCha8Rng::seed_from_u64(3);
    let test = Clips::new(cfg.clone(), 2).batch::<B>(16, &device);
    let h = cfg.history;
    let future = test.frames.clone().slice(s![.., h.., .., .., ..]);
    let last = test.frames.clone().slice(s![.., h - 1..h, .., .., ..]).repeat_dim(1, cfg.horizon);
    // [-1, 1] → [0, 1] divides squared errors by 4.
    let mse = |a: Tensor<B, 5>| (a - future.clone()).powi_scalar(2).mean().into_scalar() / 4.0;
    println!("copy the last context frame: sampled-frame MSE {:.5}", mse(last));
    println!("step | hidden loss, sensors / masked | sampled MSE, sensors / masked");
    for step in 1..=steps {
        let batch = match &pool {
            Some(p) => {
                Batch::cat(&(0..8).map(|_| p[pick.random_range(0..p.len())].clone()).collect::<Vec<_>>())
            }
            None => train.batch::<AB>(8, &device),
        };
        trainer.step(&batch);
        if step % EVERY == 0 || step == steps {
            let mut model = trainer.ema.clone();
            model.config = trainer.model.config.clone();
            let hidden = |b: &Batch<B>| {
                trainer
                    .schedule
                    .hiding(HIDING_SIGNAL)
                    .iter()
                    .map(|&t| {
                        model.loss_at(b, &trainer.schedule, &mut Noise::new(9), &[t; 16]).vdm.into_scalar()
                    })
                    .sum::<f32>()
            };
            let sampler = SamplerConfig { kind: SamplerKind::DpmSolver2M, steps: 10, eta: 0.0 };
            let sampled =
                |b: &Batch<B>| mse(model.predict(b, &trainer.schedule, sampler, &mut Noise::new(11)));
            let off = masked(&test);
            println!(
                "{step} | {:.4} / {:.4} | {:.5} / {:.5}",
                hidden(&test),
                hidden(&off),
                sampled(&test),
                sampled(&off)
            );
        }
    }
}
