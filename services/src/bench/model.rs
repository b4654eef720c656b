//! `mmsim bench model`: the model's speed on a device, warm, median of repeats, with the
//! achieved TFLOP/s from the counted FLOPs.
//!
//! - `denoise`: one UNet evaluation (a denoising step) at each batch size;
//! - `clip`: one clip sampled (history → horizon frames) at 10, 20 and 50 DPM-Solver++ steps,
//!   batch 1, fusion and encoders included; with `--cuda-graph`, also as one CUDA graph replayed
//!   (`crate::cuda_graph`), inputs written and output read back;
//! - `train`: one training step (forward, backward, Adam) at the training batch size.

use anyhow::Result;
use burn::module::Module;
use burn::prelude::*;
use burn::tensor::backend::AutodiffBackend;
use model::config::SimulatorConfig;
use model::diffusion::{Noise, SamplerConfig, Schedule};
use model::layers::Kernels;
use model::simulator::{Batch, Simulator};
use model::training::{OptimConfig, Trainer};
use serde::{Deserialize, Serialize};
use shared_types::pipeline::SamplerKind;

use super::host_profile::HostProfiler;
use super::{Timing, time_profiled};
use crate::backend::{DeviceSpec, OnAutodiff};

/// One measurement.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Row {
    pub preset: String,
    pub device: String,
    pub what: String,
    pub batch: usize,
    /// Median wall and host time. (A training step reads its gradient norm back for clipping,
    /// so there the host time includes device time.)
    #[serde(flatten)]
    pub timing: Timing,
    /// Counted FLOPs over the median time, when the FLOPs are counted.
    pub tflops: Option<f64>,
    #[serde(flatten)]
    pub kernels: Kernels,
}

pub struct ModelBench {
    pub preset: String,
    pub device: DeviceSpec,
    /// The kernels of the sampling rows, and of the training step.
    pub kernels: Kernels,
    pub train_kernels: Kernels,
    pub batches: Vec<usize>,
    pub train_batch: usize,
    pub clip_steps: Vec<usize>,
    /// Also time each clip as a replayed CUDA graph.
    pub cuda_graph: bool,
    /// Gradient accumulation in the training step ([`OptimConfig::micro_batch`]).
    pub micro_batch: Option<usize>,
    pub repeats: usize,
    /// Where to write a host profile of each row's timed calls.
    pub host_profile: Option<HostProfiler>,
}

impl ModelBench {
    fn profile<'a>(&'a self, name: &'a str) -> Option<(&'a HostProfiler, &'a str)> {
        self.host_profile.as_ref().map(|p| (p, name))
    }
}

impl OnAutodiff for ModelBench {
    type Output = Result<Vec<Row>>;

    fn run<AB: AutodiffBackend>(self, device: AB::Device) -> Self::Output {
        type Inner<AB> = <AB as AutodiffBackend>::InnerBackend;
        let cfg = SimulatorConfig::preset(&self.preset)?.with_kernels(self.kernels);
        let row = |what: &str, batch: usize, timing: Timing, flops: Option<u64>, kernels: Kernels| Row {
            preset: self.preset.clone(),
            device: self.device.to_string(),
            what: what.into(),
            batch,
            timing,
            tflops: flops.map(|f| f as f64 / (timing.ms / 1e3) / 1e12),
            kernels,
        };
        let mut rows = Vec::new();
        let sim: Simulator<Inner<AB>> = cfg.init(&device);
        let schedule = Schedule::cosine(cfg.diffusion.timesteps);
        for &b in &self.batches {
            let batch = Batch::<Inner<AB>>::random(&cfg, b, &device);
            let h = cfg.history;
            let t = h + cfg.horizon;
            let context = batch.frames.clone().slice(s![.., 0..h, .., .., ..]);
            let noisy = batch.frames.clone().slice(s![.., h..t, .., .., ..]);
            let tokens = Tensor::<Inner<AB>, 3>::zeros([b, cfg.condition_tokens(), cfg.feature_dim], &device);
            let name = format!("denoise-b{b}");
            let timing = time_profiled::<Inner<AB>, _>(&device, self.repeats, self.profile(&name), || {
                let _ = sim.denoise(noisy.clone(), context.clone(), &vec![500; b], tokens.clone());
            })?;
            rows.push(row("denoise", b, timing, Some(cfg.unet.flops(b)), self.kernels));
            tracing::info!(
                batch = b,
                ms = timing.ms,
                host_ms = timing.host_ms,
                host_cpu_ms = timing.host_cpu_ms,
                cpu_ms = timing.cpu_ms,
                "denoising step"
            );
        }
        // One clip, end to end through the model (encoders, fusion, sampling), batch 1.
        let batch = Batch::<Inner<AB>>::random(&cfg, 1, &device);
        for &steps in self.clip_steps.iter().filter(|&&s| s > 0) {
            let sampler = SamplerConfig { kind: SamplerKind::DpmSolver2M, steps, eta: 0.0 };
            let name = format!("clip-{steps}");
            let timing =
                time_profiled::<Inner<AB>, _>(&device, self.repeats.min(5), self.profile(&name), || {
                    let _ = sim.predict(&batch, &schedule, sampler, &mut Noise::new(3));
                })?;
            rows.push(row(
                &format!("clip@{steps}"),
                1,
                timing,
                Some(cfg.unet.flops(1) * steps as u64),
                self.kernels,
            ));
            tracing::info!(
                steps,
                ms = timing.ms,
                host_ms = timing.host_ms,
                host_cpu_ms = timing.host_cpu_ms,
                cpu_ms = timing.cpu_ms,
                "clip"
            );
            if self.cuda_graph {
                // `run_model` takes `--cuda-graph` for CUDA devices only, which need this feature.
                #[cfg(not(feature = "cuda"))]
                anyhow::bail!("CUDA graphs need a build with `--features cuda`");
                #[cfg(feature = "cuda")]
                {
                    let timing =
                        graph_clip(&sim, &cfg, &batch, &schedule, sampler, &device, self.repeats.min(5))?;
                    rows.push(row(
                        &format!("clip@{steps}, CUDA graph"),
                        1,
                        timing,
                        Some(cfg.unet.flops(1) * steps as u64),
                        self.kernels,
                    ));
                    tracing::info!(steps, ms = timing.ms, host_ms = timing.host_ms, "clip as a CUDA graph");
                }
            }
        }
        drop(sim);
        if self.train_batch > 0 {
            let model: Simulator<AB> = cfg.clone().with_kernels(self.train_kernels).init(&device);
            let optim = OptimConfig { micro_batch: self.micro_batch, ..OptimConfig::default() };
            let mut trainer = Trainer::<AB>::new(model, optim, 0);
            let batch = Batch::<AB>::random(&cfg, self.train_batch, &device);
            // The first step's update has no Adam moments yet; the second is the first to use
            // the update's kernels that read them, 5-11 s of first uses on the GPU (2026-12-20).
            // `time` warms up with one step: take the other here.
            trainer.step(&batch);
            let name = format!("train-b{}", self.train_batch);
            let timing = time_profiled::<AB, _>(&device, self.repeats.min(5), self.profile(&name), || {
                trainer.step(&batch);
            })?;
            // Forward, and backward at twice its cost.
            let what = match self.micro_batch {
                Some(m) if m < self.train_batch => format!("train step, micro-batches of {m}"),
                _ => "train step".into(),
            };
            rows.push(row(
                &what,
                self.train_batch,
                timing,
                Some(3 * cfg.unet.flops(self.train_batch)),
                self.train_kernels,
            ));
            tracing::info!(
                batch = self.train_batch,
                ms = timing.ms,
                host_cpu_ms = timing.host_cpu_ms,
                cpu_ms = timing.cpu_ms,
                params = trainer.model.num_params(),
                "training step"
            );
        }
        Ok(rows)
    }
}

/// One clip as a CUDA graph: captured once, checked against the clip run op by op on the
/// batch's inputs and on a second batch's, then timed. Each timed call writes the inputs,
/// launches and reads the predicted frames back.
#[cfg(feature = "cuda")]
fn graph_clip<B: Backend>(
    sim: &Simulator<B>,
    cfg: &SimulatorConfig,
    batch: &Batch<B>,
    schedule: &Schedule,
    sampler: SamplerConfig,
    device: &B::Device,
    repeats: usize,
) -> Result<Timing> {
    use std::any::Any;

    use crate::backend::Gpu;
    use crate::cuda_graph;
    // `--cuda-graph` runs on CUDA devices only (`run_model`), where `B` is `Gpu`.
    let (Some(sim), Some(batch), Some(device)) = (
        (sim as &dyn Any).downcast_ref::<Simulator<Gpu>>(),
        (batch as &dyn Any).downcast_ref::<Batch<Gpu>>(),
        (device as &dyn Any).downcast_ref::<burn::backend::cuda::CudaDevice>(),
    ) else {
        anyhow::bail!("a CUDA graph needs the CUDA backend");
    };
    // The frames and signals are the graph's inputs; which modalities are present is fixed.
    let inputs = |b: &Batch<Gpu>| -> Vec<TensorData> {
        let mut data = vec![b.frames.clone().into_data()];
        data.extend(b.signals.iter().map(|s| s.clone().into_data()));
        data
    };
    let eager = |b: &Batch<Gpu>| sim.predict(b, schedule, sampler, &mut Noise::new(3)).into_data();
    let present = batch.present.clone();
    // Read before the capture, which may not wait for the device.
    let data = inputs(batch);
    let mut graph = cuda_graph::capture(device, |rec| {
        let mut data = data.clone().into_iter();
        let frames = rec.input::<5>(data.next().expect("frames"));
        let signals = data.map(|s| rec.input::<3>(s)).collect();
        sim.predict(
            &Batch { frames, signals, present: present.clone() },
            schedule,
            sampler,
            &mut Noise::new(3),
        )
    })?;
    let other = Batch::<Gpu> { present: present.clone(), ..Batch::random(cfg, 1, device) };
    for (name, b, b_data) in
        [("the captured batch", batch, data.clone()), ("a second batch", &other, inputs(&other))]
    {
        let (want, got) = (eager(b), graph.run(&b_data)?);
        let diff = max_abs_diff(&want, &got);
        tracing::info!(nodes = graph.nodes(), diff, "graph replay on {name} against the clip op by op");
        anyhow::ensure!(
            diff <= 1e-3,
            "the CUDA graph's clip on {name} differs from the clip op by op by {diff}"
        );
    }
    super::time_profiled::<Gpu, _>(device, repeats, None, || {
        graph.run(&data).expect("a checked graph replays")
    })
}

#[cfg(feature = "cuda")]
fn max_abs_diff(a: &TensorData, b: &TensorData) -> f32 {
    let (a, b) = (a.to_vec::<f32>().expect("f32 frames"), b.to_vec::<f32>().expect("f32 frames"));
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(if a.len() == b.len() { 0.0 } else { f32::INFINITY }, f32::max)
}
