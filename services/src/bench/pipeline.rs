//! `mmsim bench pipeline`: per-stage and end-to-end latency of the running process set, and
//! the pipeline's own overhead (end to end minus the stages' work on the critical path).
//!
//! Each preset gets a small synthetic world prepared at its geometry and a checkpoint of freshly
//! initialised weights (latency does not depend on what the weights learned). The default
//! `pipeline.toml` then streams one clip at a time: a short calibration run measures a clip's
//! end-to-end time, and the measured run paces ingest at 1.5 times that, so no clip queues behind
//! another and the overhead is transport and hand-over, not waiting.

use std::path::Path;
use std::process::ExitCode;

use anyhow::{Context as _, Result, bail};
use model::config::SimulatorConfig;
use serde::Serialize;
use shared_types::pipeline::{self, Pipeline, ServiceKind};

use crate::backend::Cpu;
use crate::cli::BenchPipelineArgs;
use crate::commands::runtime::run_pipeline;
use crate::service::quantiles;
use crate::service::scorer::{Latency, ScoresFile};

/// One line of the report.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub preset: String,
    pub stage: String,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub clips: usize,
}

pub fn run(args: BenchPipelineArgs) -> Result<ExitCode> {
    let presets = if args.preset.is_empty() {
        vec!["tiny".to_string(), "small".to_string()]
    } else {
        args.preset.clone()
    };
    let work = tempfile::Builder::new().prefix("mmsim-bench-pipeline-").tempdir()?;
    let world = work.path().join("world");
    step(&["synth", "--out", &s(&world), "--subjects", "3", "--minutes", "0.5", "--seed", "7"])?;
    let mut rows = Vec::new();
    for preset in &presets {
        let cfg = SimulatorConfig::preset(preset)?;
        let dir = work.path().join(preset);
        let data = dir.join("clips.h5");
        let size = cfg.image_size.to_string();
        let (history, horizon) = (cfg.history.to_string(), cfg.horizon.to_string());
        step(&[
            "prepare",
            "--dir",
            &s(&world),
            "--out",
            &s(&data),
            "--size",
            &size,
            "--history",
            &history,
            "--horizon",
            &horizon,
        ])?;
        let ckpt = dir.join("checkpoint");
        cfg.init::<Cpu>(&Default::default()).save(&ckpt)?;
        let base = load_pipeline(&args.pipeline, &data, &ckpt, args.steps)?;

        eprintln!("==> {preset}: calibrating");
        let calib = latencies(with_pacing(&base, 3, 0))?;
        let slowest = calib.iter().skip(1).map(|l| l.end_to_end_ms).fold(0.0, f64::max);
        let interval = (slowest * 1.5 + 20.0).ceil() as u64;
        eprintln!("==> {preset}: {} clips, one every {interval} ms", args.clips);
        let clips = latencies(with_pacing(&base, args.clips + 1, interval))?;
        // The first clip pays for each service's first forward pass.
        let clips = &clips[1.min(clips.len())..];
        if clips.is_empty() {
            bail!("the pipeline scored no clip; see the run's logs");
        }
        let mut stages: Vec<String> = clips[0].stages_ms.keys().cloned().collect();
        stages.sort_by_key(|s| ["ingest", "encoder", "fusion", "sampler"].iter().position(|x| x == s));
        let mut push = |stage: &str, v: Vec<f64>| {
            let clips = v.len();
            let [p50_ms, p99_ms] = quantiles(v, [0.5, 0.99]);
            rows.push(Row { preset: preset.clone(), stage: stage.into(), p50_ms, p99_ms, clips })
        };
        for st in &stages {
            push(st, clips.iter().map(|l| l.stages_ms.get(st).copied().unwrap_or(0.0)).collect());
        }
        push("end_to_end", clips.iter().map(|l| l.end_to_end_ms).collect());
        push("overhead", clips.iter().map(|l| l.overhead_ms).collect());
        for hop in clips[0].hops_ms.keys() {
            push(
                &format!("hop {hop}"),
                clips.iter().map(|l| l.hops_ms.get(hop).copied().unwrap_or(0.0)).collect(),
            );
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!("| preset | stage | p50 ms | p99 ms | clips |\n|---|---|---|---|---|");
        for r in &rows {
            println!("| {} | {} | {:.3} | {:.3} | {} |", r.preset, r.stage, r.p50_ms, r.p99_ms, r.clips);
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn s(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

fn step(args: &[&str]) -> Result<()> {
    let out = std::process::Command::new(std::env::current_exe()?).args(args).output()?;
    if !out.status.success() {
        bail!("`mmsim {}` failed:\n{}", args.join(" "), String::from_utf8_lossy(&out.stderr));
    }
    Ok(())
}

/// The pipeline file with its data and checkpoint replaced, every clip of the dataset eligible.
fn load_pipeline(file: &Path, data: &Path, ckpt: &Path, steps: Option<u32>) -> Result<Pipeline> {
    let text = std::fs::read_to_string(file).with_context(|| format!("cannot read `{}`", file.display()))?;
    let mut p = pipeline::parse(&file.display().to_string(), &text)?;
    p.run.data = Some(data.to_path_buf());
    p.run.checkpoint = Some(ckpt.to_path_buf());
    p.run.split = "all".into();
    p.run.report = None;
    for svc in &mut p.services {
        if svc.kind == ServiceKind::Recorder {
            svc.enabled = false;
        }
        if let (ServiceKind::Sampler, Some(n)) = (svc.kind, steps) {
            svc.steps = n;
        }
    }
    Ok(p)
}

fn with_pacing(p: &Pipeline, clips: usize, interval_ms: u64) -> Pipeline {
    let mut p = p.clone();
    p.run.clips = Some(clips as u64);
    for svc in p.services.iter_mut().filter(|s| s.kind == ServiceKind::Ingest) {
        svc.interval_ms = interval_ms;
    }
    p
}

/// Runs the pipeline and returns each scored clip's latencies, in clip order.
fn latencies(p: Pipeline) -> Result<Vec<Latency>> {
    let (code, run) = run_pipeline(p, true)?;
    if code != ExitCode::SUCCESS {
        bail!("a service failed; see the logs in {}", run.path.display());
    }
    let scores: ScoresFile = run.read_json("scores.json")?;
    let mut clips = scores.clips;
    clips.sort_by_key(|c| c.scores.clip_id);
    Ok(clips.into_iter().map(|c| c.latency).collect())
}
