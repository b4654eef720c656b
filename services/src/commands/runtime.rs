//! `up`, `ps`, `top`, `stop`, `swap` and `service`: the commands of the runtime.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result, bail};
use iceoryx2::prelude::*;
use shared_types::pipeline::{Pipeline, ServiceKind};
use shared_types::topic;

use crate::cli::{
    EvalArgs, ReplayArgs, ResumeArgs, RunSelect, ServiceArgs, StopArgs, SwapArgs, TopArgs, UpArgs,
};
use crate::plan::TopicPlan;
use crate::run_dir::{self, RunDir, RunLock, STATE_FILE};
use crate::service::{self, Context, Ipc, ServiceStats};
use crate::status_table;
use crate::supervisor::{self, Request, RunState, ServiceState, Supervisor, UpOptions};
use crate::transport::TensorSubscriber;

fn select_run(run: &Option<PathBuf>) -> Result<RunDir> {
    Ok(match run {
        Some(p) => RunDir::open(p)?,
        None => RunDir::latest(&run_dir::base_dir())?,
    })
}

/// The pipeline of `mmsim up`, with the command line's overrides applied.
pub fn prepare_pipeline(args: &UpArgs) -> Result<Pipeline> {
    let mut pipeline = crate::pipeline_file::load(&args.pipeline)?;
    if let Some(n) = args.clips {
        if n == 0 {
            bail!("`--clips` must be at least 1");
        }
        pipeline.run.clips = Some(n);
    }
    // Absolute, as the run keeps them: `mmsim resume` may be run from another directory.
    let absolute =
        |p: &PathBuf| std::path::absolute(p).with_context(|| format!("cannot resolve `{}`", p.display()));
    if let Some(dir) = &args.report {
        pipeline.run.report = Some(absolute(dir)?);
    }
    if let Some(dir) = &args.weights {
        let dir = absolute(dir)?;
        for s in pipeline.services.iter_mut().filter(|s| s.kind == ServiceKind::Scorer) {
            s.weights = Some(dir.clone());
        }
    }
    if let Some(file) = &args.record {
        let file = &absolute(file)?;
        // Its continuations too: a restarted recorder would number its file after theirs.
        if let Some(old) = crate::service::recorder::existing_files(file).first() {
            bail!(
                "`{}` exists; mmsim does not overwrite a recording, nor continue an earlier one: move it away or name another file for `--record`",
                old.display()
            );
        }
        match pipeline.services.iter_mut().find(|s| s.kind == ServiceKind::Recorder) {
            Some(rec) => {
                rec.enabled = true;
                rec.output = Some(file.clone());
            }
            None => bail!(
                "`--record` needs a recorder service in `{}`; add a `[[service]]` with `kind = \"recorder\"` and `inputs = [\"*\"]`",
                args.pipeline.display()
            ),
        }
    }
    Ok(pipeline)
}

pub fn up(args: UpArgs) -> Result<ExitCode> {
    let pipeline = prepare_pipeline(&args)?;
    run_pipeline(pipeline, args.quiet).map(|(code, _)| code)
}

/// Runs a prepared pipeline to its end; returns the exit code and the run directory.
pub fn run_pipeline(pipeline: Pipeline, quiet: bool) -> Result<(ExitCode, RunDir)> {
    run_pipeline_with(pipeline, quiet, |_| {})
}

/// [`run_pipeline`], calling `started` with the run directory once the services are spawned.
pub fn run_pipeline_with(
    pipeline: Pipeline,
    quiet: bool,
    started: impl FnOnce(&RunDir),
) -> Result<(ExitCode, RunDir)> {
    let geometry = crate::geometry::of_pipeline(&pipeline)?;
    let plan = TopicPlan::derive(&pipeline, geometry.as_ref())?;
    let run = RunDir::create(&run_dir::base_dir())?;
    let lock = run.lock()?;
    supervise_in(run, lock, pipeline, &plan, quiet, started)
}

/// Supervises `pipeline`'s services in `run` to the end of the run.
fn supervise_in(
    run: RunDir,
    lock: RunLock,
    pipeline: Pipeline,
    plan: &TopicPlan,
    quiet: bool,
    started: impl FnOnce(&RunDir),
) -> Result<(ExitCode, RunDir)> {
    tracing::info!(run = %run.path.display(), "starting {} services", pipeline.enabled().count());
    let exe = std::env::current_exe().context("cannot find the running `mmsim` executable")?;
    let live = !quiet && std::io::IsTerminal::is_terminal(&std::io::stderr());
    let dir = run.clone();
    let resumable = !multi_pass(&pipeline);
    let sup = Supervisor::new(run, lock, pipeline, plan, UpOptions { exe, live })?;
    started(&dir);
    let sup_state = run_supervisor(sup)?;
    let failed: Vec<_> = sup_state
        .services
        .iter()
        .filter(|s| s.state == ServiceState::Failed)
        .map(|s| s.name.as_str())
        .collect();
    eprintln!("{}", status_table::render_table(&sup_state));
    if sup_state.interrupted && resumable {
        eprintln!("interrupted: `mmsim resume --run {}` goes on where it stopped", dir.path.display());
    }
    if failed.is_empty() {
        Ok((ExitCode::SUCCESS, dir))
    } else {
        eprintln!("error: failed services: {}", failed.join(", "));
        Ok((ExitCode::FAILURE, dir))
    }
}

/// `mmsim resume`: the services of a run that has ended (finished, stopped by Ctrl-C, or its
/// supervisor killed) started again in the run's own directory, with its pipeline. Ingest goes
/// on after the clips the run has scored, streaming again those it had streamed but that never
/// came back scored; the scorer keeps its scores (`scores.jsonl`); a recorder continues in the
/// next `F.N.mcap`; logs are appended to.
pub fn resume(args: ResumeArgs) -> Result<ExitCode> {
    let run = select_run(&args.run)?;
    let shown = run.path.display();
    let lock = match run.lock() {
        Err(run_dir::RunDirError::Locked(_)) => {
            bail!("run `{shown}` is still running; stop it (Ctrl-C where it runs) before resuming it")
        }
        other => other?,
    };
    let state: Option<RunState> = run.read_json(STATE_FILE).ok();
    // Services of a supervisor that was killed hold no lock: they may still be streaming.
    let orphans: Vec<String> = state
        .iter()
        .flat_map(|s| &s.services)
        .filter_map(|s| s.pid.filter(|&p| runs_in(p, &run)).map(|p| format!("{} (pid {p})", s.instance)))
        .collect();
    if !orphans.is_empty() {
        bail!(
            "run `{shown}` has services its supervisor left running: {}; end them before resuming it",
            orphans.join(", ")
        );
    }
    let pipeline = run.pipeline()?;
    if multi_pass(&pipeline) {
        bail!("run `{shown}` streamed several passes for `mmsim robustness`: run that again instead");
    }
    if run.file("scores.json").exists() && !run.file(service::scorer::JOURNAL).exists() {
        bail!(
            "run `{shown}` has a `scores.json` but no `{}` (an mmsim before 2026-12-21 scored it); resuming would replace its scores: start a new run",
            service::scorer::JOURNAL
        );
    }
    let geometry = crate::geometry::of_pipeline(&pipeline)?;
    let plan = TopicPlan::derive(&pipeline, geometry.as_ref())?;
    let requeued = match service::scorer::scored_clips(&run)? {
        Some(scored) => service::ingest::forget_unscored(&run, &scored)?,
        None => 0,
    };
    let ended_by_itself = state.as_ref().is_some_and(|s| !s.running && !s.interrupted);
    let streamed_all =
        run.read_json::<service::ingest::IngestReport>("ingest.json").is_ok_and(|r| r.passes_done >= 1);
    if ended_by_itself && streamed_all && requeued == 0 {
        bail!("run `{shown}` finished: every clip it streamed is scored, so there is nothing to resume");
    }
    run.reopen()?;
    tracing::info!(requeued, "resuming run {}", run.id);
    supervise_in(run, lock, pipeline, &plan, args.quiet, |_| {}).map(|(code, _)| code)
}

/// Whether `pipeline` streams several passes (a `mmsim robustness` run, which is not resumed).
fn multi_pass(pipeline: &Pipeline) -> bool {
    pipeline.services.iter().any(|s| s.enabled && s.kind == ServiceKind::Ingest && s.passes > 1)
}

/// Whether `pid` is a live process of `run`: its command line names the run's directory (by
/// its id, whichever path led there); a process that took the pid of one that ended does not.
fn runs_in(pid: u32, run: &RunDir) -> bool {
    let needle = format!("/{}", run.id);
    std::fs::read(format!("/proc/{pid}/cmdline"))
        .is_ok_and(|c| c.split(|&b| b == 0).any(|arg| arg.ends_with(needle.as_bytes())))
}

pub fn replay(args: ReplayArgs) -> Result<ExitCode> {
    let up = UpArgs {
        pipeline: args.pipeline.clone(),
        clips: None,
        record: args.record.clone(),
        report: args.report.clone(),
        weights: None,
        quiet: args.quiet,
    };
    let mut pipeline = prepare_pipeline(&up)?;
    let ingest = pipeline
        .services
        .iter_mut()
        .find(|s| s.kind == ServiceKind::Ingest)
        .with_context(|| format!("`{}` has no ingest service to replace", args.pipeline.display()))?;
    ingest.replay = Some(
        std::fs::canonicalize(&args.file)
            .with_context(|| format!("cannot find `{}`", args.file.display()))?,
    );
    ingest.rate = match args.rate.as_str() {
        "fast" => shared_types::pipeline::Rate::Fast,
        "recorded" => shared_types::pipeline::Rate::Multiple(1.0),
        other => bail!("unknown rate `{other}`; expected fast or recorded"),
    };
    run_pipeline(pipeline, args.quiet).map(|(code, _)| code)
}

pub fn eval(args: EvalArgs) -> Result<ExitCode> {
    let report = args.report.clone().unwrap_or_else(|| PathBuf::from(format!("reports/eval-{}", args.split)));
    let up = UpArgs {
        pipeline: args.pipeline.clone(),
        clips: args.clips,
        record: None,
        report: Some(report.clone()),
        weights: None,
        quiet: args.quiet,
    };
    let mut pipeline = prepare_pipeline(&up)?;
    pipeline.run.split = args.split.clone();
    let (code, run) = run_pipeline(pipeline, args.quiet)?;
    let scores: crate::service::scorer::ScoresFile = run.read_json("scores.json")?;
    let s = &scores.summary;
    println!("{} clips of `{}`: MSE {}  PSNR {}  SSIM {}", s.clips, args.split, s.mse, s.psnr, s.ssim);
    println!("report: {}", report.join("report.md").display());
    Ok(code)
}

fn run_supervisor(mut sup: Supervisor) -> Result<RunState> {
    let state = sup.run();
    // The supervisor's node must be gone before the run's leftovers are removed.
    let run = sup.finish();
    tracing::info!(run = %run.path.display(), "run ended");
    Ok(state?)
}

pub fn ps(args: RunSelect) -> Result<ExitCode> {
    let run = select_run(&args.run)?;
    let state: RunState = run.read_json(STATE_FILE)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&state)?);
    } else {
        println!(
            "run {} ({}, supervisor pid {})",
            state.run_id,
            match (state.running, state.interrupted) {
                (true, _) => "running",
                (false, true) if !run.pipeline().is_ok_and(|p| multi_pass(&p)) => {
                    "interrupted; `mmsim resume` goes on with it"
                }
                (false, true) => "interrupted",
                (false, false) => "ended",
            },
            state.supervisor_pid
        );
        print!("{}", status_table::render_services(&state.services));
    }
    Ok(ExitCode::SUCCESS)
}

pub fn top(args: TopArgs) -> Result<ExitCode> {
    let run = select_run(&args.run)?;
    let plan = run.plan()?;
    let cfg = run.iceoryx_config()?;
    let node = NodeBuilder::new()
        .name(&NodeName::new("top").expect("valid"))
        .config(&cfg)
        .create::<Ipc>()
        .map_err(|e| anyhow::anyhow!("cannot join run {}: {e:?}", run.id))?;
    let spec = plan.get(topic::STATS).context("the run has no stats topic")?;
    let sub = TensorSubscriber::<u8>::open(&node, spec, None)?;
    let mut latest = std::collections::BTreeMap::<String, ServiceStats>::new();
    let mut shown = 0;
    let mut next = Instant::now() + Duration::from_secs(1);
    loop {
        if let Some(r) = sub.receive_timeout(next.saturating_duration_since(Instant::now()))?
            && let Ok(doc) = serde_json::from_slice::<ServiceStats>(r.payload())
        {
            latest.insert(doc.instance.clone(), doc);
        }
        if Instant::now() < next {
            continue;
        }
        next += Duration::from_secs(1);
        println!("{}", status_table::render_topics(latest.values()));
        shown += 1;
        if args.count.is_some_and(|c| shown >= c) || node.wait(Duration::ZERO).is_err() {
            return Ok(ExitCode::SUCCESS);
        }
        let state: Option<RunState> = run.read_json(STATE_FILE).ok();
        if state.is_some_and(|s| !s.running) {
            println!("the run has ended");
            return Ok(ExitCode::SUCCESS);
        }
    }
}

pub fn stop(args: StopArgs) -> Result<ExitCode> {
    let run = select_run(&args.run)?;
    let reply = supervisor::request(&run, &Request::Stop { service: args.service }, Duration::from_secs(10))?;
    report_reply(reply)
}

pub fn swap(args: SwapArgs) -> Result<ExitCode> {
    let run = select_run(&args.run)?;
    let reply = supervisor::request(
        &run,
        &Request::Swap { service: args.service, with: args.with },
        Duration::from_secs(330),
    )?;
    report_reply(reply)
}

fn report_reply(reply: supervisor::Reply) -> Result<ExitCode> {
    if reply.ok {
        println!("{}", reply.message);
        Ok(ExitCode::SUCCESS)
    } else {
        eprintln!("error: {}", reply.message);
        Ok(ExitCode::FAILURE)
    }
}

pub fn service(args: ServiceArgs) -> Result<ExitCode> {
    let run = RunDir::open(&args.run_dir)?;
    let instance = args.instance.clone().unwrap_or_else(|| args.name.clone());
    let ctx = Context::load(run, &args.name, &instance)?;
    let expected = args.kind;
    if ctx.config.kind != expected {
        bail!("service `{}` is a {} in the pipeline, not a {}", args.name, ctx.config.kind, expected);
    }
    let served = match expected {
        ServiceKind::PatternSource => service::pattern::run_source(&ctx),
        ServiceKind::Relay => service::pattern::run_relay(&ctx),
        ServiceKind::PatternSink => service::pattern::run_sink(&ctx),
        ServiceKind::Ingest => service::ingest::run(&ctx),
        ServiceKind::Encoder => service::encoder::run(&ctx),
        ServiceKind::Fusion => service::fusion::run(&ctx),
        ServiceKind::Sampler => service::sampler::run(&ctx),
        ServiceKind::Scorer => service::scorer::run(&ctx),
        ServiceKind::Recorder => service::recorder::run(&ctx),
    };
    match served {
        Ok(()) => Ok(ExitCode::SUCCESS),
        Err(e @ service::ServiceError::Shape { .. }) => {
            eprintln!("error: {e}");
            Ok(ExitCode::from(service::EXIT_BAD_INPUT))
        }
        Err(e) => Err(e.into()),
    }
}
