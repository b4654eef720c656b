//! `train-frames`, `train` and `model-info`.

use std::process::ExitCode;

use anyhow::{Result, anyhow};
use model::config::SimulatorConfig;
use model::frame_encoder::LatentSpread;

use crate::backend::{Checkpointing, DeviceSpec, dispatch_autodiff, training_settings};
use crate::cli::{ModelInfoArgs, QuickstartArgs, TrainArgs, TrainFramesArgs};
use crate::train::{FramesJob, TrainJob, read_config};

fn device(s: &str) -> Result<DeviceSpec> {
    s.parse().map_err(|e: String| anyhow!(e))
}

fn progress() -> bool {
    std::io::IsTerminal::is_terminal(&std::io::stderr())
}

pub fn train_frames(args: TrainFramesArgs) -> Result<ExitCode> {
    let spec = device(&args.device)?;
    let job = FramesJob {
        data: args.data,
        out: args.out.clone(),
        preset: args.preset,
        steps: args.steps,
        batch_size: args.batch_size,
        learning_rate: args.learning_rate,
        seed: args.seed,
        progress: progress(),
        kernels: training_settings(spec),
    };
    let r = dispatch_autodiff(spec, Checkpointing::None, job)??;
    let z = r.spread;
    println!(
        "frame encoder: reconstruction loss {:.4} → {:.4}; z_x rms {:.3}, spread {:.3}, frame-to-frame change {:.3}; written to {}",
        r.first,
        r.last,
        z.rms,
        z.spread,
        z.change,
        args.out.display()
    );
    if z.collapsed() {
        tracing::warn!(
            "z_x hardly varies across frames (spread below {:.0} % of its size): the simulator cannot anchor its actions on it; train longer (`--steps`)",
            LatentSpread::COLLAPSED * 100.0
        );
    }
    Ok(ExitCode::SUCCESS)
}

pub fn train(args: TrainArgs) -> Result<ExitCode> {
    let (file, config) = read_config(&args.config)?;
    let steps = file.steps;
    let job = TrainJob {
        file,
        config,
        data: args.data,
        out: args.out.clone(),
        resume: args.resume,
        device: device(&args.device)?,
        devices: args.devices.iter().map(|d| device(d)).collect::<Result<_>>()?,
        progress: progress(),
    };
    let history = if job.devices.len() > 1 {
        anyhow::ensure!(
            args.checkpointing == Checkpointing::None,
            "`--checkpointing` is not implemented for several devices yet"
        );
        let specs = job.devices.clone();
        crate::backend::dispatch_autodiff_devices(&specs, job)??
    } else {
        let spec = job.devices.first().copied().unwrap_or(job.device);
        dispatch_autodiff(spec, args.checkpointing, TrainJob { device: spec, ..job })??
    };
    if let (Some(first), Some(last)) = (history.first(), history.last()) {
        println!(
            "trained to step {steps}: loss {:.4} → {:.4}; checkpoint in {}",
            first.total,
            last.total,
            args.out.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}

pub fn info(args: ModelInfoArgs) -> Result<ExitCode> {
    let cfg = SimulatorConfig::preset(&args.preset)?;
    let [experts, fusion, frame_encoder, unet] = cfg.param_counts();
    let total = experts + fusion + frame_encoder + unet;
    let flops = cfg.unet.flops(1);
    if args.json {
        let v = serde_json::json!({
            "preset": args.preset,
            "params": total,
            "flops_per_step": flops,
            "parts": { "experts": experts, "fusion": fusion, "frame_encoder": frame_encoder, "unet": unet },
            "image_size": cfg.image_size,
            "frames": cfg.horizon,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "preset `{}`: {}x{} frames, {} context → {} predicted",
            args.preset, cfg.image_size, cfg.image_size, cfg.history, cfg.horizon
        );
        println!("  experts and projections  {experts:>13}");
        println!("  fusion                   {fusion:>13}");
        println!("  frame encoder            {frame_encoder:>13}");
        println!("  video UNet               {unet:>13}");
        println!("  total parameters         {total:>13}");
        println!("  FLOPs per denoising step (batch 1): {:.2} GFLOP", flops as f64 / 1e9);
    }
    Ok(ExitCode::SUCCESS)
}

/// Runs `mmsim <args>` as a child, so each step shows its own progress bars.
fn step(what: &str, args: &[String]) -> Result<()> {
    eprintln!("==> {what}");
    let status = std::process::Command::new(std::env::current_exe()?).args(args).status()?;
    if !status.success() {
        anyhow::bail!("{what} failed ({status})");
    }
    Ok(())
}

pub fn quickstart(args: QuickstartArgs) -> Result<ExitCode> {
    let cfg = SimulatorConfig::preset(&args.preset)?;
    let s = |p: &std::path::Path| p.to_string_lossy().into_owned();
    let world = args.data.clone();
    let clips = args.data.join("clips.h5");
    let frames = args.runs.join("frames");
    let ckpt = args.runs.join(&args.preset);
    if !world.join("S00.hdf5").exists() {
        step(
            "synthetic world",
            &[
                "synth".into(),
                "--out".into(),
                s(&world),
                "--subjects".into(),
                args.subjects.to_string(),
                "--minutes".into(),
                args.minutes.to_string(),
                "--seed".into(),
                args.seed.to_string(),
            ],
        )?;
    }
    if !clips.exists() {
        step(
            "clip dataset",
            &[
                "prepare".into(),
                "--dir".into(),
                s(&world),
                "--out".into(),
                s(&clips),
                "--size".into(),
                cfg.image_size.to_string(),
                "--history".into(),
                cfg.history.to_string(),
                "--horizon".into(),
                cfg.horizon.to_string(),
            ],
        )?;
    }
    if !frames.join(model::checkpoint::Part::FrameEncoder.file_name()).exists() {
        step(
            "frame encoder",
            &[
                "train-frames".into(),
                "--data".into(),
                s(&clips),
                "--out".into(),
                s(&frames),
                "--preset".into(),
                args.preset.clone(),
                "--device".into(),
                args.device.clone(),
            ],
        )?;
    }
    let config = args
        .config
        .clone()
        .unwrap_or_else(|| std::path::PathBuf::from(format!("configs/{}.toml", args.preset)));
    // The configuration's frame encoder is the one just trained.
    let text =
        std::fs::read_to_string(&config).map_err(|e| anyhow!("cannot read `{}`: {e}", config.display()))?;
    let mut table: toml::Table = toml::from_str(&text)?;
    table.insert("frame_encoder".into(), toml::Value::String(s(&std::fs::canonicalize(&frames)?)));
    std::fs::create_dir_all(&ckpt)?;
    let resolved = ckpt.join("train.toml");
    std::fs::write(&resolved, toml::to_string(&table)?)?;
    step(
        &format!("training the `{}` preset", args.preset),
        &[
            "train".into(),
            "--config".into(),
            s(&resolved),
            "--data".into(),
            s(&clips),
            "--out".into(),
            s(&ckpt),
            "--resume".into(),
            "--device".into(),
            args.device.clone(),
            "--checkpointing".into(),
            clap::ValueEnum::to_possible_value(&args.checkpointing).expect("named").get_name().into(),
        ],
    )?;
    eprintln!("==> ready: `mmsim up` runs the simulator on `{}` with `{}`", clips.display(), ckpt.display());
    Ok(ExitCode::SUCCESS)
}
