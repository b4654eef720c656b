//! `mmsim train` and `mmsim train-frames`: the training loops around the model crate's
//! trainer, with progress bars, a CSV loss log, a PNG loss curve and resumable checkpoints.
//!
//! Checkpoint directory:
//! - `config.json` and one safetensors file per part: the EMA weights, which the services load;
//! - `train/step-N/`: what resuming needs: the online weights (same parts), the EMA weights
//!   (`ema/`), the optimizer state (`optimizer.mpk`, keyed by parameter path in
//!   `optimizer_paths.json`); `train/state.json` (step, EMA updates, that directory) commits it;
//! - `loss.csv`, `loss.png`;
//! - `samples/step_<n>.png`: at every checkpoint, the EMA model's prediction of one held-out clip.

use std::collections::HashMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context as _, Result, bail};
use burn::module::{AutodiffModule, Module, ParamId};
use burn::optim::Optimizer;
use burn::prelude::*;
use burn::record::{FullPrecisionSettings, NamedMpkFileRecorder, Recorder};
use burn::tensor::backend::AutodiffBackend;
use burn_store::ModuleSnapshot;
use model::checkpoint::{self, Part};
use model::config::SimulatorConfig;
use model::diffusion::{HIDING_SIGNAL, Noise, SamplerConfig};
use model::frame_encoder::{FrameEncoder, LatentSpread, latent_spread};
use model::metrics::{self, ClipPixels};
use model::parallel::DataParallel;
use model::simulator::{Batch, Simulator};
use model::training::{OptimConfig, StepLosses, Trainer};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use shared_types::pipeline::SamplerKind;

use crate::backend::{DeviceSpec, OnAutodiff, OnAutodiffDevices};
use crate::batches::{batch, check_compatible, unit_to_pixels};
use crate::data::clips::{Clip, ClipDataset, Split};
use crate::plot::{Series, line_plot};

/// The training configuration file (TOML).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainFile {
    /// `tiny`, `small` or `paper`.
    pub preset: String,
    pub steps: usize,
    pub batch_size: usize,
    #[serde(default)]
    pub seed: u64,
    #[serde(default = "default_every")]
    pub checkpoint_every: usize,
    #[serde(default = "default_every")]
    pub validate_every: usize,
    /// Validation clips (the first of the val split).
    #[serde(default = "default_val_clips")]
    pub val_clips: usize,
    /// A directory written by `mmsim train-frames`, or a safetensors file of a frame encoder.
    pub frame_encoder: Option<PathBuf>,
    #[serde(default)]
    pub optim: OptimConfig,
    /// Overrides of the preset's model configuration: any of its keys, nested tables merged.
    #[serde(default)]
    pub model: toml::Table,
}

fn default_every() -> usize {
    250
}
fn default_val_clips() -> usize {
    16
}

/// Reads a training file and the model configuration it describes.
pub fn read_config(path: &Path) -> Result<(TrainFile, SimulatorConfig)> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read `{}`", path.display()))?;
    let file: TrainFile = toml::from_str(&text).map_err(|e| {
        let line = e.span().map(|r| shared_types::pipeline::line_of(&text, r.start));
        anyhow::anyhow!(
            "`{}`{}: {}",
            path.display(),
            line.map(|l| format!(" line {l}")).unwrap_or_default(),
            e.message()
        )
    })?;
    for (key, value) in [
        ("steps", file.steps),
        ("batch_size", file.batch_size),
        ("validate_every", file.validate_every),
        ("checkpoint_every", file.checkpoint_every),
    ] {
        if value == 0 {
            bail!("`{}`: `{key}` is 0; expected a positive number", path.display());
        }
    }
    let cfg = model_config(&file.preset, &file.model)
        .with_context(|| format!("`{}`: `[model]`", path.display()))?;
    Ok((file, cfg))
}

/// The preset with `overrides` merged in, checked.
pub fn model_config(preset: &str, overrides: &toml::Table) -> Result<SimulatorConfig> {
    let base = SimulatorConfig::preset(preset)?;
    let mut value = serde_json::to_value(&base)?;
    let over = serde_json::to_value(overrides)?;
    merge(&mut value, &over, "")?;
    let cfg: SimulatorConfig = serde_json::from_value(value).context("an override has the wrong type")?;
    cfg.check()?;
    Ok(cfg)
}

fn merge(base: &mut serde_json::Value, over: &serde_json::Value, at: &str) -> Result<()> {
    let (Some(b), Some(o)) = (base.as_object_mut(), over.as_object()) else {
        *base = over.clone();
        return Ok(());
    };
    for (k, v) in o {
        let path = if at.is_empty() { k.clone() } else { format!("{at}.{k}") };
        match b.get_mut(k) {
            Some(slot) if slot.is_object() && v.is_object() => merge(slot, v, &path)?,
            Some(slot) => *slot = v.clone(),
            None => {
                let keys: Vec<&String> = b.keys().collect();
                bail!("unknown key `{path}`; expected one of {keys:?}");
            }
        }
    }
    Ok(())
}

/// `train/state.json`: the commit point of a checkpoint. It is replaced whole (written beside,
/// then renamed) once everything it names is written, so a run killed while saving resumes from
/// the previous checkpoint, never from a mix of two.
#[derive(Debug, Serialize, Deserialize)]
struct TrainState {
    step: usize,
    ema_updates: usize,
    /// The directory under `train/` with this step's online and EMA weights and optimizer
    /// state; absent in checkpoints written before it existed, which keep them in `train/`
    /// and the EMA weights in the run directory.
    #[serde(default)]
    dir: Option<String>,
}

type OptimRecord<B> =
    <burn::optim::adaptor::OptimizerAdaptor<burn::optim::Adam, Simulator<B>, B> as Optimizer<
        Simulator<B>,
        B,
    >>::Record;

const TRAIN_DIR: &str = "train";
const OPTIMIZER: &str = "optimizer";
const OPTIMIZER_PATHS: &str = "optimizer_paths.json";

/// Parameter path of every parameter id.
fn paths_of<B: Backend, M: ModuleSnapshot<B>>(m: &M) -> HashMap<u64, String> {
    m.collect(None, None, false)
        .into_iter()
        .filter_map(|s| s.tensor_id.map(|id| (id.val(), s.full_path())))
        .collect()
}

/// What `mmsim train` runs.
pub struct TrainJob {
    pub file: TrainFile,
    pub config: SimulatorConfig,
    pub data: PathBuf,
    pub out: PathBuf,
    pub resume: bool,
    pub device: DeviceSpec,
    /// Several devices: data parallelism ([`model::parallel`]); empty or one: `device`.
    pub devices: Vec<DeviceSpec>,
    pub progress: bool,
}

impl OnAutodiff for TrainJob {
    type Output = Result<Vec<StepLosses>>;

    fn run<B: AutodiffBackend>(self, device: B::Device) -> Self::Output {
        train::<B>(self, vec![device])
    }
}

impl OnAutodiffDevices for TrainJob {
    type Output = Result<Vec<StepLosses>>;

    fn run<B: AutodiffBackend>(self, devices: Vec<B::Device>) -> Self::Output {
        train::<B>(self, devices)
    }
}

/// The trainer, or its replicas on several devices; it derefs to the lead replica, whose
/// model is validated, sampled and saved (all replicas hold the same weights).
enum Engine<B: AutodiffBackend> {
    One(Box<Trainer<B>>),
    Many(DataParallel<B>),
}

impl<B: AutodiffBackend> std::ops::Deref for Engine<B> {
    type Target = Trainer<B>;
    fn deref(&self) -> &Trainer<B> {
        match self {
            Engine::One(t) => t,
            Engine::Many(p) => &p.replicas[0],
        }
    }
}

impl<B: AutodiffBackend> std::ops::DerefMut for Engine<B> {
    fn deref_mut(&mut self) -> &mut Trainer<B> {
        match self {
            Engine::One(t) => t,
            Engine::Many(p) => &mut p.replicas[0],
        }
    }
}

impl<B: AutodiffBackend> Engine<B> {
    /// One step on `clips`; with several devices each takes an equal share.
    fn train_step(
        &mut self,
        clips: &[Clip],
        present: &[Vec<bool>],
        device: &B::Device,
    ) -> Result<StepLosses> {
        match self {
            Engine::One(t) => {
                let b = batch::<B>(clips, &t.model.config, present, device);
                Ok(t.step(&b))
            }
            Engine::Many(p) => {
                let k = clips.len() / p.replicas.len();
                let cfg = p.replicas[0].model.config.clone();
                let per = p
                    .step(|i, d| {
                        batch::<B>(&clips[i * k..(i + 1) * k], &cfg, &present[i * k..(i + 1) * k], d)
                    })
                    .map_err(|e| anyhow::anyhow!("the gradient all-reduce failed: {e:?}"))?;
                let n = per.len() as f32;
                let mean = |f: fn(&StepLosses) -> f32| per.iter().map(f).sum::<f32>() / n;
                Ok(StepLosses {
                    total: mean(|l| l.total),
                    vdm: mean(|l| l.vdm),
                    ssl: mean(|l| l.ssl),
                    norm: mean(|l| l.norm),
                    align: mean(|l| l.align),
                    grad_norm: per[0].grad_norm,
                })
            }
        }
    }
}

fn train<B: AutodiffBackend>(job: TrainJob, devices: Vec<B::Device>) -> Result<Vec<StepLosses>> {
    let device = devices[0].clone();
    let data = ClipDataset::open(&job.data)?;
    // The kernels of the devices it runs on (`--devices` when given, else `--device`).
    let spec = job.devices.first().copied().unwrap_or(job.device);
    let cfg = job.config.clone().with_kernels(crate::backend::training_settings(spec));
    check_compatible(&data, &cfg)?;
    let train_idx = data.indices(Some(Split::Train));
    if train_idx.is_empty() {
        bail!("`{}` has no training clips", job.data.display());
    }
    let val_idx: Vec<usize> = data.indices(Some(Split::Val)).into_iter().take(job.file.val_clips).collect();
    // Read once: every validation scores the same clips.
    let val_clips = val_idx.iter().map(|&i| data.read_normalized(i)).collect::<Result<Vec<_>, _>>()?;
    std::fs::create_dir_all(job.out.join(TRAIN_DIR))?;

    // burn draws initial weights and dropout masks from each device's generator: the run's seed
    // makes them reproducible too, not only the trainer's noise, masks and clip order.
    for (i, d) in devices.iter().enumerate() {
        B::seed(d, job.file.seed.wrapping_add(i as u64));
    }
    let mut sim: Simulator<B> = cfg.init(&device);
    match &job.file.frame_encoder {
        Some(p) => {
            let file = if p.is_dir() { p.join(Part::FrameEncoder.file_name()) } else { p.clone() };
            sim.frame_encoder = checkpoint::load_module(sim.frame_encoder, &file)?;
            let spread = spread_on(&sim.frame_encoder.valid(), &cfg, &data, &train_idx, &device)?;
            tracing::info!(file = %file.display(), ?spread, "frame encoder loaded (frozen)");
            if spread.collapsed() {
                tracing::warn!(
                    file = %file.display(),
                    "z_x hardly varies across frames (spread {:.4} of size {:.4}): the anchor and L_NORM carry no signal and the model will not learn to use the actions; train the frame encoder longer (`mmsim train-frames --steps`)",
                    spread.spread,
                    spread.rms
                );
            }
        }
        None => tracing::warn!(
            "no `frame_encoder` in the training file: z_x comes from an untrained, frozen encoder; run `mmsim train-frames` first"
        ),
    }
    let train_dir = job.out.join(TRAIN_DIR);
    let resuming = job.resume && train_dir.join("state.json").exists();
    if !job.resume && train_dir.join("state.json").exists() {
        bail!(
            "`{}` holds a training run with a checkpoint; pass `--resume` to continue it, or choose another `--out` (nothing is overwritten)",
            job.out.display()
        );
    }
    let mut trainer = if devices.len() > 1 {
        if !job.file.batch_size.is_multiple_of(devices.len()) {
            bail!("batch_size {} does not split evenly over {} devices", job.file.batch_size, devices.len());
        }
        if resuming {
            bail!(
                "resuming a run on several devices is not implemented yet (the replicas' optimizer state is not restored); resume on one device, or start a new `--out`"
            );
        }
        tracing::info!(
            devices = devices.len(),
            per_device = job.file.batch_size / devices.len(),
            "data parallel"
        );
        let p = DataParallel::new(sim, job.file.optim.clone(), job.file.seed, devices)
            .map_err(|e| anyhow::anyhow!("cannot set up the devices' collective: {e:?}"))?;
        Engine::Many(p)
    } else {
        Engine::One(Box::new(Trainer::<B>::new(sim, job.file.optim.clone(), job.file.seed)))
    };
    let csv_path = job.out.join("loss.csv");
    if resuming {
        resume(&mut trainer, &job.out)?;
        // (On one device: a run on several is not resumed.)
        B::seed(&device, model::training::seed_at(job.file.seed, trainer.step));
        let dropped = drop_rows_after(&csv_path, trainer.step)?;
        tracing::info!(
            step = trainer.step,
            dropped,
            "resumed (rows of the loss log after the checkpoint are dropped: those steps are run again)"
        );
    } else if csv_path.exists() {
        // No checkpoint to resume from: the log's rows belong to a run that left none.
        let dropped = drop_rows_after(&csv_path, 0)?;
        tracing::warn!(dropped, "starting afresh: the loss log of a run that saved no checkpoint is cleared");
    }
    let mut csv = std::fs::OpenOptions::new().create(true).append(true).open(&csv_path)?;
    // A header for a new log only: a resumed or cleared one keeps its own.
    if csv.metadata()?.len() == 0 {
        writeln!(csv, "step,split,total,vdm,ssl,norm,align,grad_norm,seconds")?;
    }
    let pb = crate::commands::data::bar(job.file.steps as u64, "training");
    if !job.progress {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    pb.set_position(trainer.step as u64);
    // A resumed run starts a new clip order, as its trainer starts new noise.
    let mut rng = ChaCha8Rng::seed_from_u64(model::training::seed_at(job.file.seed, trainer.step) ^ 0xba7c);
    let mut order: Vec<usize> = Vec::new();
    let start = Instant::now();
    let mut history = Vec::new();
    while trainer.step < job.file.steps {
        let mut clips = Vec::with_capacity(job.file.batch_size);
        for _ in 0..job.file.batch_size {
            if order.is_empty() {
                order = train_idx.clone();
                order.shuffle(&mut rng);
            }
            clips.push(data.read_normalized(order.pop().expect("refilled"))?);
        }
        let present = trainer.dropout_mask(clips.len());
        let l = trainer.train_step(&clips, &present, &device)?;
        history.push(l);
        let secs = start.elapsed().as_secs_f64();
        writeln!(
            csv,
            "{},train,{},{},{},{},{},{},{secs:.1}",
            trainer.step, l.total, l.vdm, l.ssl, l.norm, l.align, l.grad_norm
        )?;
        pb.set_position(trainer.step as u64);
        pb.set_message(format!("loss {:.3} (vdm {:.4} ssl {:.3})", l.total, l.vdm, l.ssl));
        if !l.total.is_finite() {
            bail!("the loss is not finite at step {} ({l:?}); lower the learning rate", trainer.step);
        }
        let last = trainer.step == job.file.steps;
        if !val_idx.is_empty() && (trainer.step % job.file.validate_every == 0 || last) {
            let spread: Vec<i64> =
                (0..val_clips.len()).map(|i| (i * 97 % trainer.schedule.len()) as i64).collect();
            let [v, blind] =
                [true, false].map(|sensors| validate(&trainer, &val_clips, sensors, &spread, &device));
            let (v, blind) = (v?, blind?);
            for (split, l) in [("val", &v), ("val_no_action", &blind)] {
                writeln!(
                    csv,
                    "{},{split},{},{},{},{},{},0,{secs:.1}",
                    trainer.step, l.total, l.vdm, l.ssl, l.norm, l.align
                )?;
            }
            // How much the sensors lower the denoising loss: zero while the model ignores them.
            let gain = |v: &StepLosses, blind: &StepLosses| 1.0 - v.vdm / blind.vdm.max(f32::MIN_POSITIVE);
            let action_gain = gain(&v, &blind);
            // The same where the noisy clip hides its future, so only the sensors can tell it:
            // the spread timesteps are dominated by light noise, where the frames show it.
            let hiding = trainer.schedule.hiding(HIDING_SIGNAL);
            let [h, h_blind] =
                [true, false].map(|sensors| validate(&trainer, &val_clips, sensors, &hiding, &device));
            let action_gain_hidden = gain(&h?, &h_blind?);
            // What a user sees: sampled clips, which a small denoising gain need not improve.
            let [sampled, sampled_blind] =
                [true, false].map(|sensors| sampled_mse(&trainer, &val_clips, sensors, &device));
            tracing::info!(
                step = trainer.step,
                val_loss = v.total,
                val_vdm = v.vdm,
                val_vdm_no_action = blind.vdm,
                action_gain,
                action_gain_hidden,
                val_sampled_mse = sampled?,
                val_sampled_mse_no_action = sampled_blind?,
                "validation"
            );
        }
        if trainer.step % job.file.checkpoint_every == 0 || last {
            save(&trainer, &job.out)?;
            plot_losses(&csv_path, &job.out.join("loss.png"))?;
            let shown = val_idx.first().copied().unwrap_or(train_idx[0]);
            write_sample(&trainer, &data, shown, &job.out, &device)?;
        }
    }
    pb.finish_and_clear();
    Ok(history)
}

/// The EMA model's loss on the validation clips, clip `i` at timestep `ts[i % ts.len()]` with
/// fixed noise, with every modality present (`sensors`) or every one masked (the no-action
/// baseline).
fn validate<B: AutodiffBackend>(
    trainer: &Trainer<B>,
    clips: &[Clip],
    sensors: bool,
    ts: &[i64],
    device: &B::Device,
) -> Result<StepLosses> {
    let cfg = &trainer.model.config;
    let mut sum = StepLosses::default();
    for (k, chunk) in clips.chunks(4).enumerate() {
        let present = vec![vec![sensors; cfg.modalities.len()]; chunk.len()];
        let b = batch::<B::InnerBackend>(chunk, cfg, &present, device);
        let ts: Vec<i64> = (0..chunk.len()).map(|i| ts[(k * 4 + i) % ts.len()]).collect();
        let l = trainer.evaluate(&b, &ts, 1234 + k as u64);
        let w = chunk.len() as f32 / clips.len() as f32;
        sum.total += l.total * w;
        sum.vdm += l.vdm * w;
        sum.ssl += l.ssl * w;
        sum.norm += l.norm * w;
        sum.align += l.align * w;
    }
    Ok(sum)
}

/// Validation clips sampled by the EMA model (up to 8; DPM-Solver++ at 10 steps, fixed noise),
/// with every modality present (`sensors`) or every one masked: the MSE of the predicted
/// frames as 8-bit pixels, computed as the scorer computes it.
fn sampled_mse<B: AutodiffBackend>(
    trainer: &Trainer<B>,
    clips: &[Clip],
    sensors: bool,
    device: &B::Device,
) -> Result<f64> {
    let clips = &clips[..clips.len().min(8)];
    let (b, pred) = ema_predict(trainer, clips, sensors, 10, 11, device)?;
    let target = b.frames.slice(s![.., trainer.model.config.history.., .., .., ..]);
    Ok(metrics::mse(&metrics::to_unit(&pred), &metrics::to_unit(&pixels(target)?)))
}

/// The EMA model's predictions of `clips` as 8-bit pixels (DPM-Solver++ at `steps`, noise from
/// `seed`), with every modality present (`sensors`) or every one masked, and the batch they
/// were made from.
fn ema_predict<B: AutodiffBackend>(
    trainer: &Trainer<B>,
    clips: &[Clip],
    sensors: bool,
    steps: usize,
    seed: u64,
    device: &B::Device,
) -> Result<(Batch<B::InnerBackend>, Vec<u8>)> {
    let sim = ema_model(trainer);
    let present = vec![vec![sensors; sim.config.modalities.len()]; clips.len()];
    let b = batch::<B::InnerBackend>(clips, &sim.config, &present, device);
    let sampler = SamplerConfig { kind: SamplerKind::DpmSolver2M, steps, eta: 0.0 };
    let pred = pixels(sim.predict(&b, &trainer.schedule, sampler, &mut Noise::new(seed)))?;
    Ok((b, pred))
}

/// The EMA weights with the run's configuration: what is saved, sampled and validated.
fn ema_model<B: AutodiffBackend>(trainer: &Trainer<B>) -> Simulator<B::InnerBackend> {
    let mut sim = trainer.ema.clone();
    sim.config = trainer.model.config.clone();
    sim
}

/// Frames in [-1, 1] as 8-bit pixels.
fn pixels<Bk: Backend>(x: Tensor<Bk, 5>) -> Result<Vec<u8>> {
    let v = x.into_data().convert::<f32>().to_vec::<f32>().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok(unit_to_pixels(&v))
}

/// `samples/step_<n>.png`: the EMA model's prediction of `clip` with every modality present
/// (DPM-Solver++ at 20 steps, fixed noise), so a run shows what it has learned as it goes.
fn write_sample<B: AutodiffBackend>(
    trainer: &Trainer<B>,
    data: &ClipDataset,
    clip: usize,
    out: &Path,
    device: &B::Device,
) -> Result<()> {
    let cfg = &trainer.model.config;
    let (h, t, size) = (cfg.history, cfg.history + cfg.horizon, cfg.image_size);
    let (b, pred) = ema_predict(trainer, &[data.read_normalized(clip)?], true, 20, 7, device)?;
    let context = pixels(b.frames.clone().slice(s![.., 0..h, .., .., ..]))?;
    let truth = pixels(b.frames.slice(s![.., h..t, .., .., ..]))?;
    let dir = out.join("samples");
    std::fs::create_dir_all(&dir)?;
    let title = format!("step {}  clip {clip}", trainer.step);
    let path = dir.join(format!("step_{:06}.png", trainer.step));
    let pixels = ClipPixels {
        context: Some(&context),
        predicted: &pred,
        truth: &truth,
        frames: cfg.horizon,
        height: size,
        width: size,
    };
    crate::report::write_strip(&path, &title, &pixels)
        .with_context(|| format!("cannot write `{}`", path.display()))
}

/// Saves what resuming needs into `train/step-N/`, commits it by replacing `train/state.json`,
/// removes the older step directories, then puts the EMA weights the services load into `out`.
fn save<B: AutodiffBackend>(trainer: &Trainer<B>, out: &Path) -> Result<()> {
    let train = out.join(TRAIN_DIR);
    let name = format!("step-{:08}", trainer.step);
    let dir = train.join(&name);
    let _ = std::fs::remove_dir_all(&dir);
    trainer.model.valid().save(&dir)?;
    ema_model(trainer).save(&dir.join("ema"))?;
    let recorder = NamedMpkFileRecorder::<FullPrecisionSettings>::new();
    recorder
        .record(trainer.optim.to_record(), dir.join(OPTIMIZER))
        .map_err(|e| anyhow::anyhow!("cannot save the optimizer state: {e}"))?;
    let paths = paths_of::<B, _>(&trainer.model);
    std::fs::write(dir.join(OPTIMIZER_PATHS), serde_json::to_string(&paths)?)?;
    let state = TrainState { step: trainer.step, ema_updates: trainer.ema_updates, dir: Some(name.clone()) };
    let partial = train.join("state.json.partial");
    std::fs::write(&partial, serde_json::to_string_pretty(&state)?)?;
    std::fs::rename(&partial, train.join("state.json"))?;
    for entry in std::fs::read_dir(&train)?.flatten() {
        let n = entry.file_name().to_string_lossy().into_owned();
        if n.starts_with("step-") && n != name {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
    // The services' copy: written beside, then each file renamed in. A kill while writing
    // leaves the previous step's set; only one between two renames (microseconds) mixes steps.
    let staging = out.join(".ema.partial");
    let _ = std::fs::remove_dir_all(&staging);
    ema_model(trainer).save(&staging)?;
    for entry in std::fs::read_dir(&staging)? {
        let entry = entry?;
        std::fs::rename(entry.path(), out.join(entry.file_name()))?;
    }
    std::fs::remove_dir(&staging)?;
    Ok(())
}

fn resume<B: AutodiffBackend>(trainer: &mut Trainer<B>, out: &Path) -> Result<()> {
    let train_dir = out.join(TRAIN_DIR);
    let device = trainer.model.devices().first().cloned().expect("a device");
    let state: TrainState = serde_json::from_str(&std::fs::read_to_string(train_dir.join("state.json"))?)?;
    let (train_dir, ema_dir) = match &state.dir {
        Some(d) => (train_dir.join(d), train_dir.join(d).join("ema")),
        None => (train_dir, out.to_path_buf()),
    };
    let cfg = trainer.model.config.clone();
    let parts = Part::all(&cfg.modalities);
    let online = Simulator::<B::InnerBackend>::load_parts_into(cfg.init(&device), &train_dir, &parts)?;
    let ema = Simulator::<B::InnerBackend>::load_parts_into(cfg.init(&device), &ema_dir, &parts)?;
    let model = model::training::trainable(Simulator::<B>::from_inner(online).fork(&device));
    // The optimizer state is keyed by parameter id; ids are new after loading, paths are not.
    let recorder = NamedMpkFileRecorder::<FullPrecisionSettings>::new();
    let record: OptimRecord<B> = recorder.load(train_dir.join(OPTIMIZER), &device).map_err(|e| {
        anyhow::anyhow!("cannot load the optimizer state `{}`: {e}", train_dir.join(OPTIMIZER).display())
    })?;
    let old_paths: HashMap<u64, String> =
        serde_json::from_str(&std::fs::read_to_string(train_dir.join(OPTIMIZER_PATHS))?)?;
    let new_ids: HashMap<String, u64> = paths_of::<B, _>(&model).into_iter().map(|(id, p)| (p, id)).collect();
    let rekeyed: OptimRecord<B> = record
        .into_iter()
        .filter_map(|(old, v)| {
            old_paths.get(&old.val()).and_then(|p| new_ids.get(p)).map(|new| (ParamId::from(*new), v))
        })
        .collect();
    trainer.optim =
        std::mem::replace(&mut trainer.optim, burn::optim::AdamConfig::new().init()).load_record(rekeyed);
    trainer.model = model;
    trainer.ema = ema;
    trainer.resume_at(state.step, state.ema_updates);
    Ok(())
}

/// Keeps the header and the complete rows of steps up to `step` in the loss log at `csv`, and
/// returns how many rows it dropped (those of steps a resumed run does again, and a row cut
/// short by a kill).
fn drop_rows_after(csv: &Path, step: usize) -> Result<usize> {
    let Ok(text) = std::fs::read_to_string(csv) else { return Ok(0) };
    let mut lines = text.lines();
    let header = lines.next().unwrap_or_default();
    let fields = header.split(',').count();
    let (mut kept, mut dropped) = (format!("{header}\n"), 0);
    for line in lines {
        let row_step = line.split(',').next().and_then(|s| s.parse::<usize>().ok());
        if line.split(',').count() == fields && row_step.is_some_and(|s| s <= step) {
            kept.push_str(line);
            kept.push('\n');
        } else {
            dropped += 1;
        }
    }
    let tmp = csv.with_extension("csv.tmp");
    std::fs::write(&tmp, kept)?;
    std::fs::rename(&tmp, csv)?;
    Ok(dropped)
}

/// Redraws the loss curve from the CSV log.
pub fn plot_losses(csv: &Path, png: &Path) -> Result<()> {
    let text = std::fs::read_to_string(csv)?;
    let (mut train, mut val, mut blind, mut vdm) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() < 4 {
            continue;
        }
        let (Ok(step), Ok(total), Ok(v)) = (f[0].parse::<f64>(), f[2].parse::<f64>(), f[3].parse::<f64>())
        else {
            continue;
        };
        if f[1] == "val" {
            val.push((step, total));
        } else if f[1] == "val_no_action" {
            blind.push((step, total));
        } else {
            train.push((step, total));
            vdm.push((step, v * 10.0));
        }
    }
    // Smooth the per-step training loss over a window so its trend shows.
    let window = (train.len() / 50).max(1);
    let smooth = |v: &[(f64, f64)]| -> Vec<(f64, f64)> {
        v.chunks(window)
            .map(|c| (c[c.len() - 1].0, c.iter().map(|p| p.1).sum::<f64>() / c.len() as f64))
            .collect()
    };
    let series = [
        Series { label: "train loss", points: smooth(&train) },
        Series { label: "train 10 L_VDM", points: smooth(&vdm) },
        Series { label: "val loss (EMA)", points: val },
        Series { label: "val loss, no action", points: blind },
    ];
    line_plot(png, "mmsim training loss", "step", &series, true)?;
    Ok(())
}

/// `mmsim train-frames`: pretrains the frame encoder as an autoencoder on the dataset's frames.
pub struct FramesJob {
    pub data: PathBuf,
    pub out: PathBuf,
    pub preset: String,
    pub steps: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub seed: u64,
    pub progress: bool,
    /// How its convolutions are computed (the device's training choice).
    pub kernels: model::layers::Kernels,
}

/// What `mmsim train-frames` reports: the reconstruction loss at the first and last step, and
/// the trained latent's spread over the training clips.
pub struct FramesReport {
    pub first: f32,
    pub last: f32,
    pub spread: LatentSpread,
}

/// `z_x`'s spread over (up to 64 of) the training clips.
pub fn spread_on<B: Backend>(
    fe: &FrameEncoder<B>,
    cfg: &SimulatorConfig,
    data: &ClipDataset,
    idx: &[usize],
    device: &B::Device,
) -> Result<LatentSpread> {
    let clips = idx.iter().take(64).map(|&i| data.read(i)).collect::<Result<Vec<_>, _>>()?;
    let (t, s) = (cfg.history + cfg.horizon, cfg.image_size);
    let px: Vec<f32> = clips.iter().flat_map(|c| crate::batches::pixels_to_unit(&c.frames)).collect();
    let frames = Tensor::<B, 5>::from_data(TensorData::new(px, [clips.len(), t, 3, s, s]), device);
    Ok(latent_spread(model::simulator::frame_features(fe, cfg, frames)))
}

impl OnAutodiff for FramesJob {
    type Output = Result<FramesReport>;

    fn run<B: AutodiffBackend>(self, device: B::Device) -> Self::Output {
        let cfg = SimulatorConfig::preset(&self.preset)?;
        let data = ClipDataset::open(&self.data)?;
        check_compatible(&data, &cfg)?;
        let idx = data.indices(Some(Split::Train));
        if idx.is_empty() {
            bail!("`{}` has no training clips", self.data.display());
        }
        B::seed(&device, self.seed);
        let mut fe: FrameEncoder<B> =
            cfg.frame_encoder.init(&device).with_conv_kernels(self.kernels).fork(&device);
        let mut optim = burn::optim::AdamConfig::new().init::<B, FrameEncoder<B>>();
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let s = cfg.image_size;
        let pb = crate::commands::data::bar(self.steps as u64, "frame encoder");
        if !self.progress {
            pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
        }
        let (mut first, mut last) = (f32::NAN, f32::NAN);
        let t = cfg.history + cfg.horizon;
        for step in 0..self.steps {
            let mut px = Vec::new();
            for _ in 0..self.batch_size {
                let clip = data.read(idx[rng.random_range(0..idx.len())])?;
                let f = rng.random_range(0..t);
                let n = 3 * s * s;
                px.extend(crate::batches::pixels_to_unit(&clip.frames[f * n..(f + 1) * n]));
            }
            let x = Tensor::<B, 4>::from_data(TensorData::new(px, [self.batch_size, 3, s, s]), &device);
            let loss = fe.reconstruction_loss(x);
            let v = loss.clone().into_scalar().elem::<f32>();
            if step == 0 {
                first = v;
            }
            last = v;
            let grads = burn::optim::GradientsParams::from_grads(loss.backward(), &fe);
            fe = optim.step(self.learning_rate, fe, grads);
            pb.set_position(step as u64 + 1);
            pb.set_message(format!("reconstruction {v:.4}"));
        }
        pb.finish_and_clear();
        std::fs::create_dir_all(&self.out)?;
        let fe = fe.valid();
        checkpoint::save_module(&fe, &self.out.join(Part::FrameEncoder.file_name()))?;
        let spread = spread_on(&fe, &cfg, &data, &idx, &device)?;
        Ok(FramesReport { first, last, spread })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_training_files_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let mut files: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
        files.sort();
        assert!(files.len() >= 4, "{files:?}");
        for path in files {
            let (file, cfg) = read_config(&path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            assert_eq!(file.preset, cfg.preset, "{}", path.display());
        }
        let (paper, _) = read_config(&dir.join("paper.toml")).unwrap();
        assert_eq!((paper.batch_size, paper.optim.micro_batch), (18, Some(2)));
    }
}
