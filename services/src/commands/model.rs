//! `train-frames`, `train` and `model-info`.

use std::process::ExitCode;

use anyhow::{Result, anyhow};
use model::config::SimulatorConfig;

use crate::backend::{DeviceSpec, dispatch_autodiff};
use crate::cli::{ModelInfoArgs, TrainArgs, TrainFramesArgs};
use crate::train::{FramesJob, TrainJob, read_config};

fn device(s: &str) -> Result<DeviceSpec> {
    s.parse().map_err(|e: String| anyhow!(e))
}

fn progress() -> bool {
    std::io::IsTerminal::is_terminal(&std::io::stderr())
}

pub fn train_frames(args: TrainFramesArgs) -> Result<ExitCode> {
    let job = FramesJob {
        data: args.data,
        out: args.out.clone(),
        preset: args.preset,
        steps: args.steps,
        batch_size: args.batch_size,
        learning_rate: args.learning_rate,
        seed: args.seed,
        progress: progress(),
    };
    let (first, last) = dispatch_autodiff(device(&args.device)?, job)??;
    println!("frame encoder: reconstruction loss {first:.4} → {last:.4}; written to {}", args.out.display());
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
        progress: progress(),
    };
    let history = dispatch_autodiff(job.device, job)??;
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
