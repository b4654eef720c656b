//! The streaming simulator as separate processes on a tiny trained model: a full run, an
//! encoder killed mid-stream, a live swap, MCAP recording read by Python's `mcap`, and replay.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use nix::sys::signal::Signal;
use serde_json::Value;

use crate::util::{Scratch, cpu_to_itself, pid_of, service, signal, wait_child};

/// A tiny world, its clip dataset and a briefly trained tiny checkpoint, made once.
struct Fixture {
    _scratch: Scratch,
    data: PathBuf,
    frames: PathBuf,
    checkpoint: PathBuf,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let s = Scratch::shared();
        let run = |args: &[&str]| {
            let out = s.cmd(args).output().unwrap();
            assert!(out.status.success(), "mmsim {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
        };
        let world = s.path("world");
        run(&[
            "synth",
            "--out",
            world.to_str().unwrap(),
            "--subjects",
            "6",
            "--minutes",
            "0.4",
            "--seed",
            "1",
        ]);
        let data = s.path("clips.h5");
        run(&[
            "prepare",
            "--dir",
            world.to_str().unwrap(),
            "--out",
            data.to_str().unwrap(),
            "--size",
            "16",
            "--history",
            "2",
            "--horizon",
            "4",
        ]);
        let frames = s.path("frames");
        run(&[
            "train-frames",
            "--data",
            data.to_str().unwrap(),
            "--out",
            frames.to_str().unwrap(),
            "--preset",
            "tiny",
            "--steps",
            "300",
            "--batch-size",
            "8",
        ]);
        let cfg = s.write(
            "train.toml",
            &format!(
                "preset = \"tiny\"\nsteps = 12\nbatch_size = 4\nval_clips = 4\nframe_encoder = \"{}\"\n",
                frames.display()
            ),
        );
        let ckpt = s.path("ckpt");
        run(&[
            "train",
            "--config",
            cfg.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--out",
            ckpt.to_str().unwrap(),
        ]);
        Fixture { _scratch: s, data, frames, checkpoint: ckpt }
    })
}

/// The steps of the `train` rows of a run's loss log, in file order.
fn logged_train_steps(out: &Path) -> Vec<usize> {
    let csv = std::fs::read_to_string(out.join("loss.csv")).unwrap_or_default();
    csv.lines()
        .filter(|l| l.split(',').nth(1) == Some("train"))
        .filter_map(|l| l.split(',').next()?.parse().ok())
        .collect()
}

/// A `tiny` training config on the fixture's frame encoder, with `extra` settings.
fn tiny_train_config(f: &Fixture, steps: usize, extra: &str) -> String {
    format!(
        "preset = \"tiny\"\nsteps = {steps}\nbatch_size = 2\nval_clips = 2\n{extra}frame_encoder = \"{}\"\n",
        f.frames.display()
    )
}

/// `mmsim train` of `config` on the fixture's clips into `out`.
fn train_cmd(s: &Scratch, f: &Fixture, config: &Path, out: &Path) -> Command {
    let mut c = s.cmd(&["train", "--config", config.to_str().unwrap(), "--data", f.data.to_str().unwrap()]);
    c.arg("--out").arg(out);
    c
}

#[test]
fn a_killed_training_run_resumes_from_its_last_checkpoint() {
    let f = fixture();
    let s = Scratch::new();
    let out = s.path("run");
    let config = |steps: usize| {
        s.write("train.toml", &tiny_train_config(f, steps, "checkpoint_every = 4\nvalidate_every = 1000\n"))
    };
    let log = s.path("train.log");
    let train = |steps: usize, resume: bool| {
        let mut cmd = train_cmd(&s, f, &config(steps), &out);
        if resume {
            cmd.arg("--resume");
        }
        let err = std::fs::OpenOptions::new().create(true).append(true).open(&log).unwrap();
        cmd.stdout(std::process::Stdio::null()).stderr(err).spawn().unwrap()
    };
    // Killed a step after a checkpoint, so the log holds a row the resumed run does again.
    let mut first = train(1000, false);
    let state = out.join("train/state.json");
    let deadline = std::time::Instant::now() + Duration::from_secs(240);
    while !(state.exists() && logged_train_steps(&out).last().is_some_and(|s| s % 4 == 1)) {
        assert!(
            std::time::Instant::now() < deadline,
            "no checkpoint in time:\n{}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    first.kill().unwrap();
    first.wait().unwrap();
    let saved: Value = serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    let k = saved["step"].as_u64().unwrap() as usize;
    assert!(logged_train_steps(&out).iter().any(|&s| s > k), "killed after step {k}'s checkpoint");

    let mut second = train(k + 3, true);
    let log = || std::fs::read_to_string(&log).unwrap_or_default();
    let status = wait_child(&mut second, Duration::from_secs(240), log);
    assert!(status.success(), "{}", log());
    assert!(log().contains("resumed"), "{}", log());
    let resumed: Value = serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    assert_eq!(resumed["step"], k + 3);
    // One committed checkpoint is kept: the directory its state names.
    let dirs: Vec<String> = std::fs::read_dir(out.join("train"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("step-"))
        .collect();
    assert_eq!(dirs, [resumed["dir"].as_str().unwrap()]);
    assert_eq!(logged_train_steps(&out), (1..=k + 3).collect::<Vec<_>>(), "each step logged once, in order");
}

#[test]
fn a_run_killed_before_its_first_checkpoint_starts_afresh_with_one_loss_log() {
    let f = fixture();
    let s = Scratch::new();
    let out = s.path("run");
    let train = |steps: usize| {
        let cfg = s.write("train.toml", &tiny_train_config(f, steps, "validate_every = 1000\n"));
        train_cmd(&s, f, &cfg, &out).stderr(std::process::Stdio::null()).spawn().unwrap()
    };
    let mut first = train(1000);
    let start = Instant::now();
    while logged_train_steps(&out).len() < 2 {
        assert!(start.elapsed() < Duration::from_secs(240), "no training step logged in time");
        std::thread::sleep(Duration::from_millis(5));
    }
    first.kill().unwrap();
    first.wait().unwrap();
    assert!(!out.join("train/state.json").exists(), "killed before any checkpoint");
    let status = wait_child(&mut train(3), Duration::from_secs(240), String::new);
    assert!(status.success());
    let csv = std::fs::read_to_string(out.join("loss.csv")).unwrap();
    assert_eq!(csv.lines().filter(|l| l.starts_with("step,")).count(), 1, "{csv}");
    assert!(csv.starts_with("step,"), "{csv}");
    assert_eq!(logged_train_steps(&out), [1, 2, 3], "only the new run's steps: {csv}");
}

#[test]
fn a_training_run_is_reproducible_from_its_seed_and_never_overwritten() {
    let f = fixture();
    let s = Scratch::new();
    let cfg = s.write("train.toml", &tiny_train_config(f, 3, "seed = 7\n"));
    let train = |out: &str| train_cmd(&s, f, &cfg, &s.path(out)).output().unwrap();
    // The losses without the wall-clock column.
    let losses = |out: &str| -> Vec<String> {
        let csv = std::fs::read_to_string(s.path(out).join("loss.csv")).unwrap();
        csv.lines().map(|l| l.rsplit_once(',').unwrap().0.to_string()).collect()
    };
    for out in ["a", "b"] {
        let o = train(out);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    assert_eq!(losses("a"), losses("b"), "same seed, same initial weights, dropout, noise and clips");
    // A finished run is not overwritten by a new one without `--resume`.
    let o = train("a");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("pass `--resume`"), "{err}");
    assert_eq!(losses("a"), losses("b"));
}

/// The default pipeline on the fixture, with `rate` for ingest and `extra` appended.
fn pipeline(f: &Fixture, rate: &str, restart: &str, extra: &str) -> String {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../pipeline.toml")).unwrap();
    text.replace("data/synth/clips.h5", f.data.to_str().unwrap())
        .replace("runs/small", f.checkpoint.to_str().unwrap())
        .replace("rate = \"fast\"", &format!("rate = {rate}"))
        .replace("steps = 20", "steps = 3")
        .replace("deadline_ms = 2000", "deadline_ms = 600")
        .replace("kind = \"encoder\"\n", &format!("kind = \"encoder\"\nrestart = \"{restart}\"\n"))
        // LPIPS and FVD (CPU-heavy I3D) only in the test that is about them.
        .replace("weights = \"default\"", "")
        + extra
}

fn scores(s: &Scratch) -> Value {
    s.run_json("scores.json")
}

fn ingested(s: &Scratch) -> Vec<u64> {
    s.run_json("ingest.json")["clips"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect()
}

fn scored_ids(scores: &Value) -> Vec<u64> {
    let mut v: Vec<u64> =
        scores["clips"].as_array().unwrap().iter().map(|c| c["clip_id"].as_u64().unwrap()).collect();
    v.sort_unstable();
    v
}

/// A backlog at the sampler loses no clip. With ingest at full speed the sampler holds clips
/// waiting while it samples; it keeps reading its inputs between denoising steps and samples one
/// clip a wake-up, so no buffer stays full for a whole stall timeout. (Before, it sampled every
/// clip it held before it read again: ingest skipped it, and the main job on two cores lost 14
/// of its 32 clips this way.)
#[test]
fn a_backlog_at_the_sampler_loses_no_clip() {
    let f = fixture();
    let _cpu = cpu_to_itself();
    let s = Scratch::new();
    // Forty denoising steps take the tiny sampler 0.6-1.07 s a clip on two cores: the test holds
    // while four clips waiting outlast the stall timeout and one clip (what a publisher waits
    // for at most) does not, a window of 0.4-1.6 s a clip, so a machine up to 1.4x faster or
    // slower than this one still passes. (At 2.5 s a clip of 0.6 s fell out of it.)
    let stall_ms = 1600.0;
    let text = pipeline(f, "\"fast\"", "on-failure", "")
        .replace("steps = 3", "steps = 40")
        .replace("[run]\n", &format!("[run]\nstall_timeout_ms = {stall_ms}\n"));
    let p = s.write("pipeline.toml", &text);
    let mut up = s.up(&p, &["--clips", "16"]);
    let status = wait_child(&mut up, Duration::from_secs(240), || s.up_log());
    assert!(status.success(), "{}", s.up_log());
    let mut ids = ingested(&s);
    ids.sort_unstable();
    assert_eq!(ids.len(), 16);
    let sc = scores(&s);
    assert_eq!(scored_ids(&sc), ids, "every streamed clip is scored:\n{}", s.up_log());
    let mut per_clip: Vec<f64> = sc["clips"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["latency"]["stages_ms"]["sampler"].as_f64().unwrap())
        .collect();
    per_clip.sort_by(f64::total_cmp);
    let median = per_clip[per_clip.len() / 2];
    assert!(4.0 * median > stall_ms, "four clips must outlast the stall timeout: {median} ms a clip");
}

#[test]
fn a_full_run_scores_every_clip_and_writes_the_report() {
    let f = fixture();
    let s = Scratch::new();
    let p = s.write("pipeline.toml", &pipeline(f, "\"fast\"", "on-failure", ""));
    let report = s.path("report");
    let mut up = s.up(&p, &["--clips", "6", "--report", report.to_str().unwrap()]);
    let status = wait_child(&mut up, Duration::from_secs(180), || s.up_log());
    assert!(status.success(), "{}", s.up_log());
    let sc = scores(&s);
    let mut ids = ingested(&s);
    ids.sort_unstable();
    assert_eq!(ids.len(), 6);
    assert_eq!(scored_ids(&sc), ids, "every ingested clip has its metrics");
    for c in sc["clips"].as_array().unwrap() {
        assert_eq!(c["frame_mse"].as_array().unwrap().len(), 4, "one MSE per predicted frame");
        assert_eq!(c["modalities"], "hand_pose+hand_force+body_pose+emg");
        let psnr = c["psnr"].as_f64().unwrap();
        assert!(psnr > 3.0 && psnr < 100.0, "a real prediction, not a copy: {psnr}");
    }
    assert!(sc["summary"]["mse"]["ci95"].as_f64().unwrap() > 0.0);
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(md.contains("| MSE ↓ |") && md.contains("Temporal drift"), "{md}");
    assert!(report.join("drift.png").is_file());
    assert_eq!(std::fs::read_dir(report.join("strips")).unwrap().count(), 6);
    // `mmsim compare` pairs the report with itself clip by clip: no difference, no wins.
    let out =
        s.cmd(&["compare", report.to_str().unwrap(), report.to_str().unwrap(), "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let c: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(c["paired"], 6);
    for m in c["metrics"].as_array().unwrap() {
        assert_eq!(m["difference"]["mean"], 0.0, "{m}");
        assert_eq!((m["a_better"].as_u64(), m["b_better"].as_u64()), (Some(0), Some(0)), "{m}");
    }
    let out = s.cmd(&["compare", report.to_str().unwrap(), p.to_str().unwrap()]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("pipeline.toml` is not a scores file"), "{err}");
}

#[test]
fn a_killed_encoder_never_stalls_the_pipeline_and_the_masks_record_it() {
    let f = fixture();
    let s = Scratch::new();
    // Clips about 0.1 s apart; the EMG encoder is not restarted. A generous deadline, so that
    // on a loaded machine no live encoder's feature misses it (the dead one is not waited for:
    // its topic has no publisher left).
    let p = s.write(
        "pipeline.toml",
        &pipeline(f, "4.0", "never", "").replace("deadline_ms = 600", "deadline_ms = 3000"),
    );
    let mut up = s.up(&p, &["--clips", "24"]);
    let state = s.wait_state(Duration::from_secs(120), |st| {
        st["stats"].get("scorer").is_some_and(|sc| {
            sc["inputs"].as_array().is_some_and(|i| {
                i.iter().any(|t| t["topic"] == "video/predicted" && t["count"].as_u64() >= Some(4))
            })
        })
    });
    signal(pid_of(&state, "encoder-emg").unwrap(), Signal::SIGKILL);
    let status = wait_child(&mut up, Duration::from_secs(180), || s.up_log());
    assert!(!status.success(), "a failed service makes `up` report failure");
    let state = s.state().unwrap();
    assert_eq!(service(&state, "encoder-emg")["state"], "failed");
    assert_eq!(service(&state, "encoder-emg")["last_exit"], "signal SIGKILL");
    let sc = scores(&s);
    let mut ids = ingested(&s);
    ids.sort_unstable();
    assert_eq!(scored_ids(&sc), ids, "no clip is dropped by the pipeline");
    let clips = sc["clips"].as_array().unwrap();
    let without: Vec<&Value> =
        clips.iter().filter(|c| !c["modalities"].as_str().unwrap().contains("emg")).collect();
    assert!(!without.is_empty(), "clips after the kill are fused without EMG");
    assert!(
        clips.iter().any(|c| c["modalities"] == "hand_pose+hand_force+body_pose+emg"),
        "clips before it had every modality"
    );
    for c in &without {
        assert_eq!(
            c["modalities"],
            "hand_pose+hand_force+body_pose",
            "only EMG is missing; log:\n{}",
            s.up_log()
        );
    }
}

/// Ingest SIGKILLed mid-stream is restarted and goes on after the last clip it finished: every
/// clip is streamed and scored once.
#[test]
fn a_restarted_ingest_goes_on_where_it_stopped() {
    let f = fixture();
    let s = Scratch::new();
    // Clips about 0.4 s apart, so that ingest is killed with most of them still to stream.
    let p = s.write("pipeline.toml", &pipeline(f, "1.0", "on-failure", ""));
    let mut up = s.up(&p, &["--clips", "12"]);
    let state = s.wait_state(Duration::from_secs(120), |st| predicted_count(st) >= 3);
    signal(pid_of(&state, "ingest").unwrap(), Signal::SIGKILL);
    let status = wait_child(&mut up, Duration::from_secs(180), || s.up_log());
    assert!(status.success(), "{}", s.up_log());
    assert_eq!(service(&s.state().unwrap(), "ingest")["restarts"], 1);
    let log = std::fs::read_to_string(s.run_dir().join("logs/ingest@1.log")).unwrap();
    assert!(log.contains("going on after them"), "{log}");
    let ids = ingested(&s);
    let mut unique = ids.clone();
    unique.sort_unstable();
    unique.dedup();
    assert_eq!((ids.len(), unique.len()), (12, 12), "each clip streamed once: {ids:?}");
    assert_eq!(scored_ids(&scores(&s)), unique, "each clip scored once");
}

/// The scorer SIGKILLed mid-stream is restarted and keeps the clips its predecessor scored
/// (from `scores.jsonl`); the clips that passed while it was down are named, not dropped
/// silently.
#[test]
fn a_restarted_scorer_keeps_what_it_had_scored() {
    let f = fixture();
    let s = Scratch::new();
    let p = s.write("pipeline.toml", &pipeline(f, "1.0", "on-failure", ""));
    let mut up = s.up(&p, &["--clips", "12"]);
    let state = s.wait_state(Duration::from_secs(120), |st| predicted_count(st) >= 3);
    signal(pid_of(&state, "scorer").unwrap(), Signal::SIGKILL);
    let before: Vec<u64> = std::fs::read_to_string(s.run_dir().join("scores.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap()["clip_id"].as_u64().unwrap())
        .collect();
    assert!(!before.is_empty(), "the scorer journals each clip as it scores it");
    let status = wait_child(&mut up, Duration::from_secs(180), || s.up_log());
    assert!(status.success(), "{}", s.up_log());
    assert_eq!(service(&s.state().unwrap(), "scorer")["restarts"], 1);
    let log = std::fs::read_to_string(s.run_dir().join("logs/scorer@1.log")).unwrap();
    assert!(log.contains("keeping them"), "{log}");
    let sc = scores(&s);
    let scored = scored_ids(&sc);
    let mut unique = scored.clone();
    unique.dedup();
    assert_eq!(scored, unique, "no clip scored twice");
    assert!(before.iter().all(|c| scored.contains(c)), "{before:?} were scored before the kill: {scored:?}");
    let ids = ingested(&s);
    assert_eq!(scored.last(), ids.iter().max(), "the replacement scores the clips after the kill");
    // Every clip ingest streamed is scored or named as not scored (a prediction that came
    // without its true frames, or a clip that never came).
    let mut named: Vec<u64> = sc["summary"]["notes"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|n| n.as_str()?.split_once("are not scored: ").map(|(_, ids)| ids.to_string()))
        .flat_map(|ids| ids.split(", ").map(|c| c.parse::<u64>().unwrap()).collect::<Vec<_>>())
        .collect();
    named.sort_unstable();
    let lost: Vec<u64> = ids.into_iter().filter(|c| !scored.contains(c)).collect();
    assert_eq!(named, lost, "{}", sc["summary"]["notes"]);
}

/// A run stopped by Ctrl-C part way is resumed in its own directory: refused while it runs,
/// then every clip is streamed and scored once over the two, and the report covers them all.
#[test]
fn an_interrupted_run_resumes_where_it_stopped() {
    let f = fixture();
    let s = Scratch::new();
    let p = s.write("pipeline.toml", &pipeline(f, "1.0", "on-failure", ""));
    let mcap = s.path("run.mcap");
    let mut up = s.up(&p, &["--clips", "12", "--record", mcap.to_str().unwrap()]);
    s.wait_state(Duration::from_secs(120), |st| predicted_count(st) >= 3);
    let run = s.run_dir();
    let run_arg = run.to_str().unwrap();
    let resume =
        |name: &str| s.run_logged(&["resume", "--run", run_arg, "--quiet"], name, Duration::from_secs(180));
    let (status, said) = resume("resume-while-running");
    assert!(!status.success() && said.contains("is still running"), "{said}");
    signal(up.id() as i32, Signal::SIGINT);
    wait_child(&mut up, Duration::from_secs(60), || s.up_log());
    assert!(s.up_log().contains(&format!("mmsim resume --run {run_arg}")), "{}", s.up_log());
    let first = scored_ids(&scores(&s));
    assert!(!first.is_empty() && first.len() < 12, "interrupted part way: {first:?}");
    let (status, said) = resume("resume");
    assert!(status.success(), "{said}");
    assert_eq!(s.run_dir(), run, "the same run directory");
    let log = std::fs::read_to_string(run.join("logs/ingest.log")).unwrap();
    assert!(log.contains("going on after them"), "{log}");
    let ids = ingested(&s);
    let mut unique = ids.clone();
    unique.sort_unstable();
    unique.dedup();
    assert_eq!(unique.len(), 12, "{ids:?}");
    assert_eq!(scored_ids(&scores(&s)), unique, "each clip scored once over the two");
    assert!(first.iter().all(|c| unique.contains(c)));
    assert!(mcap.is_file() && s.path("run.1.mcap").is_file(), "the recording continues in a file of its own");
    // A finished run has nothing to resume, and is left as it is.
    let before = std::fs::read(run.join("scores.json")).unwrap();
    let (status, said) = resume("resume-finished");
    assert!(!status.success() && said.contains("nothing to resume"), "{said}");
    assert_eq!(std::fs::read(run.join("scores.json")).unwrap(), before);
    assert!(!s.path("run.2.mcap").exists(), "no empty recording");
}

/// Ingest streams every clip while the sampler is frozen (its buffer full, so the rest pass it
/// by), and the run is stopped with Ctrl-C: ingest had finished its pass, but most clips were
/// never scored. The resumed run streams those again, and every clip ends up scored once.
#[test]
fn a_resumed_run_streams_again_the_clips_that_were_never_scored() {
    let f = fixture();
    let s = Scratch::new();
    // No watchdog: the frozen sampler is to stay frozen, not be killed and restarted.
    let text = pipeline(f, "\"fast\"", "on-failure", "")
        .replace("deadline_ms = 600", "deadline_ms = 600\nstall_timeout_ms = 300")
        .replace("hang_timeout_ms = 30000", "hang_timeout_ms = 0");
    let p = s.write("pipeline.toml", &text);
    let mut up = s.up(&p, &["--clips", "12"]);
    let state = s.wait_state(Duration::from_secs(120), |st| pid_of(st, "sampler").is_some());
    let run = s.run_dir();
    // Frozen once it has attached its inputs, so that its full buffers are passed by.
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    while !run.join("ready/sampler").exists() {
        assert!(std::time::Instant::now() < deadline, "the sampler never got ready:\n{}", s.up_log());
        std::thread::sleep(Duration::from_millis(20));
    }
    signal(pid_of(&state, "sampler").unwrap(), Signal::SIGSTOP);
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    while s.run_json_opt("ingest.json").is_none_or(|r| r["passes_done"] != 1) {
        assert!(std::time::Instant::now() < deadline, "ingest did not finish its pass:\n{}", s.up_log());
        std::thread::sleep(Duration::from_millis(50));
    }
    signal(up.id() as i32, Signal::SIGINT);
    wait_child(&mut up, Duration::from_secs(60), || s.up_log());
    assert_eq!(service(&s.state().unwrap(), "sampler")["restarts"], 0, "frozen, not restarted");
    let first = scored_ids(&scores(&s));
    assert!(first.len() < 12, "{first:?}");
    // The resumed run keeps the run's pipeline: give it back the default stall timeout, so a
    // busy machine's sampler is not passed by again.
    let stored = run.join("pipeline.json");
    let mut stored_pipeline: Value =
        serde_json::from_str(&std::fs::read_to_string(&stored).unwrap()).unwrap();
    stored_pipeline["run"]["stall_timeout_ms"] = 10_000.into();
    std::fs::write(&stored, serde_json::to_string(&stored_pipeline).unwrap()).unwrap();
    let run_arg = run.to_str().unwrap();
    let (status, said) =
        s.run_logged(&["resume", "--run", run_arg, "--quiet"], "resume", Duration::from_secs(180));
    assert!(status.success(), "{said}");
    let mut ids = ingested(&s);
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), 12);
    assert_eq!(scored_ids(&scores(&s)), ids, "{}", scores(&s)["summary"]["notes"]);
}

/// The scorer's count of predicted clips in a `state.json`.
fn predicted_count(state: &Value) -> u64 {
    state["stats"]
        .get("scorer")
        .and_then(|sc| {
            sc["inputs"].as_array()?.iter().find(|t| t["topic"] == "video/predicted")?["count"].as_u64()
        })
        .unwrap_or(0)
}

/// Starts the fixture's pipeline for `clips` clips about 0.4 s apart (so that ingest still
/// streams while a test plays with an encoder), a 1.5 s stall timeout, encoders restarted by
/// `restart` and the watchdog at `hang_ms`; once `after` clips are predicted, freezes
/// `encoder-emg` with SIGSTOP. Returns `mmsim up`, the frozen pid and the count at the freeze.
fn freeze_emg(s: &Scratch, restart: &str, hang_ms: u64, clips: u64, after: u64) -> (Child, i32, u64) {
    let text = pipeline(fixture(), "1.0", restart, "")
        .replace("deadline_ms = 600", "deadline_ms = 600\nstall_timeout_ms = 1500")
        .replace("hang_timeout_ms = 30000", &format!("hang_timeout_ms = {hang_ms}"));
    let up = s.up(&s.write("pipeline.toml", &text), &["--clips", &clips.to_string()]);
    let state = s.wait_state(Duration::from_secs(120), |st| predicted_count(st) >= after);
    let pid = pid_of(&state, "encoder-emg").unwrap();
    signal(pid, Signal::SIGSTOP);
    (up, pid, predicted_count(&state))
}

/// The scores of every clip in clip order, asserting that every ingested clip has them.
fn scored_in_order(s: &Scratch) -> Vec<Value> {
    let sc = scores(s);
    let mut ids = ingested(s);
    ids.sort_unstable();
    assert_eq!(scored_ids(&sc), ids, "no clip is dropped by the pipeline");
    let mut clips = sc["clips"].as_array().unwrap().clone();
    clips.sort_by_key(|c| c["clip_id"].as_u64());
    clips
}

const ALL: &str = "hand_pose+hand_force+body_pose+emg";
const NO_EMG: &str = "hand_pose+hand_force+body_pose";

#[test]
fn a_frozen_encoder_stalls_ingest_once_and_rejoins_when_it_thaws() {
    let s = Scratch::new();
    // A stopped process keeps its ports: ingest finds its buffer full and waits the stall
    // timeout, once; fusion waits the deadline for its features, clip after clip.
    let (mut up, emg, frozen_at) = freeze_emg(&s, "never", 30_000, 30, 4);
    let state = s.wait_state(Duration::from_secs(120), |st| predicted_count(st) >= frozen_at + 8);
    assert_eq!(service(&state, "encoder-emg")["state"], "suspended", "{state}");
    signal(emg, Signal::SIGCONT);
    s.wait_state(Duration::from_secs(30), |st| service(st, "encoder-emg")["state"] == "running");
    let status = wait_child(&mut up, Duration::from_secs(180), || s.up_log());
    assert!(status.success(), "{}", s.up_log());
    let clips = scored_in_order(&s);
    let without: Vec<&Value> = clips.iter().filter(|c| c["modalities"] != ALL).collect();
    assert!(without.len() >= 3, "clips while it was frozen are fused without EMG");
    assert!(without.iter().all(|c| c["modalities"] == NO_EMG), "only EMG is missing");
    assert_eq!(clips.last().unwrap()["modalities"], ALL, "thawed, it rejoins; log:\n{}", s.up_log());
    // Ingest skipped it for several clips but waited for it once.
    let state = s.state().unwrap();
    let skipped: u64 = state["stats"]["ingest"]["skipped"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e[0] == "sensor/emg" && e[1] == "encoder-emg")
        .map(|e| e[2].as_u64().unwrap())
        .sum();
    assert!(skipped >= 3, "{state}");
    let log = std::fs::read_to_string(s.run_dir().join("logs/ingest.log")).unwrap();
    let waits = log.lines().filter(|l| l.contains("kept its buffer full")).count();
    assert_eq!(waits, 1, "ingest waited the stall timeout once:\n{log}");
}

#[test]
fn a_hung_encoder_is_killed_by_the_watchdog_and_restarted() {
    let s = Scratch::new();
    // Frozen for good: no statistics, no CPU time. The watchdog kills it after 3 s, and
    // `restart = "on-failure"` brings a new one.
    let (mut up, _, _) = freeze_emg(&s, "on-failure", 3000, 30, 4);
    let status = wait_child(&mut up, Duration::from_secs(180), || s.up_log());
    assert!(status.success(), "the restarted encoder ended with the stream; log:\n{}", s.up_log());
    let emg = service(&s.state().unwrap(), "encoder-emg").clone();
    assert_eq!(emg["restarts"], 1, "{emg}");
    assert!(s.up_log().contains("hung: stopped by a signal"), "{}", s.up_log());
    let clips = scored_in_order(&s);
    assert!(clips.iter().any(|c| c["modalities"] == NO_EMG), "fused without EMG while hung");
    assert_eq!(clips.last().unwrap()["modalities"], ALL, "the new encoder serves");
}

#[test]
fn a_service_whose_streams_have_ended_is_not_restarted() {
    let s = Scratch::new();
    // Frozen until after ingest has sent its 12 clips (about 5 s): the watchdog kills it then,
    // and a new encoder would wait for a stream that has ended.
    let (mut up, _, _) = freeze_emg(&s, "on-failure", 8000, 12, 2);
    let status = wait_child(&mut up, Duration::from_secs(120), || s.up_log());
    assert!(!status.success(), "the killed encoder failed the run");
    let state = s.state().unwrap();
    let emg = service(&state, "encoder-emg");
    assert_eq!((emg["state"].as_str(), emg["restarts"].as_u64()), (Some("failed"), Some(0)), "{emg}");
    assert_eq!(service(&state, "ingest")["state"], "exited", "ingest had ended before the kill");
    assert!(s.up_log().contains("not restarted: every service it reads from has ended"), "{}", s.up_log());
    scored_in_order(&s);
}

#[test]
fn an_encoder_thawed_after_the_stream_ended_is_asked_to_finish() {
    let s = Scratch::new();
    // Frozen through the end of the stream, it misses the end marker; thawed, it would wait for
    // it for good (it publishes statistics again, so it is not hung).
    let (mut up, emg, _) = freeze_emg(&s, "never", 30_000, 10, 2);
    s.wait_state(Duration::from_secs(120), |st| service(st, "ingest")["state"] == "exited");
    signal(emg, Signal::SIGCONT);
    let status = wait_child(&mut up, Duration::from_secs(120), || s.up_log());
    assert!(status.success(), "{}", s.up_log());
    assert!(
        s.up_log().contains("every service it reads from has ended; asking it to finish"),
        "{}",
        s.up_log()
    );
    assert_eq!(service(&s.state().unwrap(), "encoder-emg")["state"], "exited");
    scored_in_order(&s);
}

#[test]
fn a_live_swap_loses_no_clip() {
    let f = fixture();
    let s = Scratch::new();
    let p = s.write("pipeline.toml", &pipeline(f, "4.0", "on-failure", ""));
    let mut up = s.up(&p, &["--clips", "24"]);
    s.wait_state(Duration::from_secs(120), |st| {
        st["stats"].get("scorer").is_some_and(|sc| {
            sc["inputs"].as_array().is_some_and(|i| {
                i.iter().any(|t| t["topic"] == "video/predicted" && t["count"].as_u64() >= Some(3))
            })
        })
    });
    let with = format!("checkpoint = \"{}\"", f.checkpoint.display());
    let out = s.cmd(&["swap", "encoder-hand_pose", "--with", &with]).output().unwrap();
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "swap failed: {}{}", said, String::from_utf8_lossy(&out.stderr));
    assert!(said.contains("now runs as `encoder-hand_pose@1`"), "{said}");
    let status = wait_child(&mut up, Duration::from_secs(180), || s.up_log());
    assert!(status.success(), "{}", s.up_log());
    let state = s.state().unwrap();
    let svc = service(&state, "encoder-hand_pose");
    assert_eq!(svc["instance"], "encoder-hand_pose@1");
    assert_eq!(svc["history"].as_array().unwrap().len(), 2);
    let sc = scores(&s);
    let mut ids = ingested(&s);
    ids.sort_unstable();
    assert_eq!(scored_ids(&sc), ids, "every clip is scored");
    for c in sc["clips"].as_array().unwrap() {
        assert!(
            c["modalities"].as_str().unwrap().contains("hand_pose"),
            "make-before-break: clip {} lost hand pose",
            c["clip_id"]
        );
    }
}

fn py_json(args: &[&str]) -> Value {
    let out = Command::new("python3")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/py/mcap_summary.py"))
        .args(args)
        .output()
        .expect("python3 runs");
    assert!(out.status.success(), "python mcap: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn predicted(file: &Path) -> Vec<(u64, Vec<u8>)> {
    let mut v: Vec<(u64, Vec<u8>)> = services::record::read_tensors(file)
        .unwrap()
        .into_iter()
        .filter(|r| r.topic == "video/predicted" && !r.header.is_end_of_stream())
        .map(|r| (r.header.clip_id, r.data))
        .collect();
    v.sort();
    v
}

#[test]
fn the_recording_reads_in_python_and_replays_bit_for_bit() {
    let f = fixture();
    let s = Scratch::new();
    let p = s.write("pipeline.toml", &pipeline(f, "\"fast\"", "on-failure", ""));
    let first = s.path("first.mcap");
    let mut up = s.up(&p, &["--clips", "5", "--record", first.to_str().unwrap()]);
    assert!(wait_child(&mut up, Duration::from_secs(180), || s.up_log()).success(), "{}", s.up_log());

    let summary = py_json(&[first.to_str().unwrap()]);
    let ch = &summary["channels"];
    // Six tensor messages (five clips and the end of stream) on every data topic.
    for t in [
        "/sensor/hand_pose",
        "/sensor/emg",
        "/feature/emg",
        "/video/context",
        "/condition",
        "/video/predicted",
    ] {
        assert_eq!(ch[t]["count"], 6, "{t}: {ch}");
        assert_eq!(ch[t]["schema"], "mmsim.Tensor");
        assert_eq!(ch[t]["message_encoding"], "protobuf");
    }
    assert_eq!(ch["/video/predicted/image"]["schema"], "foxglove.RawImage");
    assert_eq!(ch["/video/predicted/image"]["count"], 5 * 4, "one image per predicted frame");
    assert_eq!(ch["/video/context/image"]["count"], 5 * 2);
    assert_eq!(ch["/metrics"]["message_encoding"], "json");
    assert_eq!(summary["compression"], serde_json::json!(["zstd"]));
    let again = s.cmd(&["up", p.to_str().unwrap(), "--record", first.to_str().unwrap()]).output().unwrap();
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(!again.status.success() && err.contains("does not overwrite a recording"), "{err}");
    // Nor does it number a new run's files after an earlier run's continuation.
    std::fs::write(s.path("third.3.mcap"), b"").unwrap();
    let third = s.path("third.mcap");
    let again = s.cmd(&["up", p.to_str().unwrap(), "--record", third.to_str().unwrap()]).output().unwrap();
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(!again.status.success() && err.contains("third.3.mcap` exists"), "{err}");

    let second = s.path("second.mcap");
    let out = s
        .cmd(&[
            "replay",
            first.to_str().unwrap(),
            "--pipeline",
            p.to_str().unwrap(),
            "--record",
            second.to_str().unwrap(),
            "--quiet",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "replay: {}", String::from_utf8_lossy(&out.stderr));
    let (a, b) = (predicted(&first), predicted(&second));
    assert_eq!(a.len(), 5);
    assert_eq!(a, b, "the replay reproduces every predicted frame bit for bit");
}

/// Writes `records` as an MCAP file of `mmsim.Tensor` messages, one channel per topic.
fn write_tensors(path: &Path, records: &[services::record::Recorded]) {
    use prost::Message;
    let mut w = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(path).unwrap())).unwrap();
    let schema = w
        .add_schema(services::record::TENSOR_SCHEMA, "protobuf", &services::record::tensor_schema())
        .unwrap();
    let mut channels = std::collections::BTreeMap::new();
    for (seq, r) in records.iter().enumerate() {
        let ch = *channels.entry(r.topic.clone()).or_insert_with(|| {
            w.add_channel(schema, &format!("/{}", r.topic), "protobuf", &Default::default()).unwrap()
        });
        let msg = services::record::Tensor::from_parts(&r.header, r.data.clone()).encode_to_vec();
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: seq as u32,
            log_time: r.log_time,
            publish_time: r.log_time,
        };
        w.write_to_known_channel(&header, &msg).unwrap();
    }
    w.finish().unwrap();
}

/// The default pipeline's file, and the tensors of a recorded run of `clips` clips.
fn recorded_run(f: &Fixture, s: &Scratch, clips: u32) -> (PathBuf, Vec<services::record::Recorded>) {
    let p = s.write("pipeline.toml", &pipeline(f, "\"fast\"", "on-failure", ""));
    let first = s.path("first.mcap");
    let mut up = s.up(&p, &["--clips", &clips.to_string(), "--record", first.to_str().unwrap()]);
    assert!(wait_child(&mut up, Duration::from_secs(180), || s.up_log()).success(), "{}", s.up_log());
    (p, services::record::read_tensors(&first).unwrap())
}

#[test]
fn a_replayed_clip_of_the_wrong_size_stops_fusion_with_the_topic_and_both_shapes() {
    let f = fixture();
    let s = Scratch::new();
    let (p, mut records) = recorded_run(f, &s, 2);
    // Context frames at half the model's size, as from a recording of another geometry.
    for r in records.iter_mut().filter(|r| r.topic == "video/context" && !r.header.is_end_of_stream()) {
        let mut h = shared_types::TensorHeader::new(r.header.clip_id, shared_types::DType::U8, &[2, 3, 8, 8]);
        h.modality_mask = r.header.modality_mask;
        r.header = h;
        r.data.truncate(2 * 3 * 8 * 8);
    }
    let small = s.path("small.mcap");
    write_tensors(&small, &records);
    let out = s
        .cmd(&["replay", small.to_str().unwrap(), "--pipeline", p.to_str().unwrap(), "--quiet"])
        .output()
        .unwrap();
    assert!(!out.status.success(), "the run fails");
    // Not restarted: a new process would meet the same stream.
    let fusion = service(&s.state().unwrap(), "fusion").clone();
    assert_eq!((&fusion["state"], &fusion["restarts"]), (&"failed".into(), &0.into()), "{fusion}");
    assert!(fusion["last_exit"].as_str().unwrap().contains("bad input"), "{fusion}");
    let log = std::fs::read_to_string(s.run_dir().join("logs/fusion.log")).unwrap();
    assert!(
        log.contains("a tensor of shape [2, 3, 8, 8]; expected [2, 3, 16, 16]")
            && log.contains("`video/context` clip"),
        "{log}"
    );
}

#[test]
fn a_non_finite_sensor_value_in_a_replay_costs_that_clip_its_modality_only() {
    let f = fixture();
    let s = Scratch::new();
    let (p, mut records) = recorded_run(f, &s, 4);
    let emg = records
        .iter_mut()
        .filter(|r| r.topic == "sensor/emg" && !r.header.is_end_of_stream())
        .nth(1)
        .unwrap();
    emg.data[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
    let bad = emg.header.clip_id;
    let nan = s.path("nan.mcap");
    write_tensors(&nan, &records);
    let out = s
        .cmd(&["replay", nan.to_str().unwrap(), "--pipeline", p.to_str().unwrap(), "--quiet"])
        .output()
        .unwrap();
    assert!(out.status.success(), "replay: {}", String::from_utf8_lossy(&out.stderr));
    let clips = scored_in_order(&s);
    assert_eq!(clips.len(), 4, "every clip is predicted and scored");
    for c in &clips {
        let expected = if c["clip_id"] == bad { NO_EMG } else { ALL };
        assert_eq!(c["modalities"], expected, "{c}");
    }
    let log = std::fs::read_to_string(s.run_dir().join("logs/encoder-emg.log")).unwrap();
    assert!(log.contains("a non-finite value") && log.contains(&format!("clip={bad}")), "{log}");
}

/// The default pipeline on a copy of the fixture's dataset whose second test clip has a NaN
/// in its EMG (written by h5py), and that clip's index.
fn with_a_bad_clip(f: &Fixture, s: &Scratch) -> (String, u64) {
    let data = s.path("clips.h5");
    std::fs::copy(&f.data, &data).unwrap();
    let py = "import h5py, sys, numpy as np\nf = h5py.File(sys.argv[1], 'r+')\ni = int(np.flatnonzero(f['split'][:] == 2)[1])\nf['signals/emg'][i, 0, 0] = np.nan\nprint(i)";
    let out = Command::new("python3").args(["-c", py, data.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let bad = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
    let text =
        pipeline(f, "\"fast\"", "on-failure", "").replace(f.data.to_str().unwrap(), data.to_str().unwrap());
    (text, bad)
}

#[test]
fn a_clip_that_cannot_be_read_is_named_and_skipped_and_the_run_goes_on() {
    let f = fixture();
    let s = Scratch::new();
    let (text, bad) = with_a_bad_clip(f, &s);
    let mut up = s.up(&s.write("pipeline.toml", &text), &["--clips", "5"]);
    assert!(wait_child(&mut up, Duration::from_secs(180), || s.up_log()).success(), "{}", s.up_log());
    let report = s.run_json("ingest.json");
    let skipped = report["skipped"].as_array().unwrap();
    assert_eq!(skipped.len(), 1, "{report}");
    assert_eq!(skipped[0][0], bad);
    let why = skipped[0][1].as_str().unwrap();
    assert!(
        why.contains("/signals/emg") && why.contains(&format!("clip {bad}")) && why.contains("non-finite"),
        "{why}"
    );
    let clips = scored_in_order(&s);
    assert_eq!(clips.len(), 4, "the other clips are streamed and scored");
    assert!(clips.iter().all(|c| c["clip_id"] != bad));
}

#[test]
fn after_a_sigkill_the_recording_is_recoverable_and_the_restarted_recorder_continues_in_a_new_file() {
    let f = fixture();
    let s = Scratch::new();
    let p = s.write(
        "pipeline.toml",
        &pipeline(f, "4.0", "on-failure", "")
            .replace("enabled = false", "enabled = true\nrestart = \"on-failure\""),
    );
    let file = s.path("killed.mcap");
    let mut up = s.up(&p, &["--clips", "40", "--record", file.to_str().unwrap()]);
    s.wait_state(Duration::from_secs(120), |st| {
        st["stats"].get("recorder").is_some_and(|r| {
            r["inputs"].as_array().is_some_and(|i| {
                i.iter().any(|t| t["topic"] == "video/predicted" && t["count"].as_u64() >= Some(6))
            })
        })
    });
    // At least one chunk closes a second after the first writes.
    std::thread::sleep(Duration::from_millis(1500));
    let state = s.state().unwrap();
    signal(pid_of(&state, "recorder").unwrap(), Signal::SIGKILL);
    wait_child(&mut up, Duration::from_secs(180), || s.up_log());
    let streamed = py_json(&["--stream", file.to_str().unwrap()]);
    let n = streamed["channels"]["/video/predicted"]["count"].as_u64().unwrap_or(0);
    assert!(n >= 3, "Python's streaming reader recovers the closed chunks: {streamed}");
    let ours = services::record::read_tensors(&file).unwrap();
    let pred = ours.iter().filter(|r| r.topic == "video/predicted").count() as u64;
    assert_eq!(pred, n, "both readers recover the same messages");
    // The restarted recorder wrote the rest of the run to a file of its own, complete.
    let rest = s.path("killed.1.mcap");
    let summary = py_json(&[rest.to_str().unwrap()]);
    let m = summary["channels"]["/video/predicted"]["count"].as_u64().unwrap_or(0);
    assert!(
        m >= 1 && n + m <= 41,
        "the rest of the run, each message once at most: {summary}\n{}",
        s.up_log()
    );
}

#[test]
fn the_robustness_study_stops_and_starts_encoders_of_one_running_pipeline() {
    let f = fixture();
    let s = Scratch::new();
    // Three clips a pass are asked for; one cannot be read, so each pass streams two.
    let p = s.write("pipeline.toml", &with_a_bad_clip(f, &s).0);
    let out = s.path("robustness");
    let log = std::fs::File::create(s.path("up.log")).unwrap();
    let status = s
        .cmd(&["robustness", p.to_str().unwrap(), "--clips", "3", "--out", out.to_str().unwrap(), "--quiet"])
        .stderr(log)
        .status()
        .unwrap();
    assert!(status.success(), "{}", s.up_log());
    let rows: Vec<Value> =
        serde_json::from_str(&std::fs::read_to_string(out.join("robustness.json")).unwrap()).unwrap();
    assert_eq!(rows.len(), 15, "all sensors, four removed, four alone, six pairs");
    let order = ["hand_pose", "hand_force", "body_pose", "emg"];
    for row in &rows {
        let mut wanted: Vec<&str> =
            row["wanted"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
        wanted.sort_by_key(|m| order.iter().position(|o| o == m));
        let fused = row["fused"].as_array().unwrap();
        assert_eq!(fused.len(), 2, "{}: every clip of the pass is scored", row["condition"]);
        for f in fused {
            assert_eq!(
                f.as_str().unwrap(),
                wanted.join("+"),
                "{}: fused exactly the running encoders; log:\n{}",
                row["condition"],
                s.up_log()
            );
        }
    }
    // One process set served every pass: the run has a single scorer whose clips span all passes.
    assert_eq!(scored_ids(&scores(&s)).len(), 30);
    let md = std::fs::read_to_string(out.join("robustness.md")).unwrap();
    assert!(md.contains("| Hand pose only | hand_pose | 2 |"), "{md}");
}

#[test]
fn a_robustness_pass_whose_sampler_fails_for_good_ends_the_study_with_its_name() {
    let f = fixture();
    let s = Scratch::new();
    let text = pipeline(f, "\"fast\"", "on-failure", "")
        .replace("kind = \"sampler\"\n", "kind = \"sampler\"\nrestart = \"never\"\n");
    let p = s.write("pipeline.toml", &text);
    let log = std::fs::File::create(s.path("up.log")).unwrap();
    let mut study = s
        .cmd(&[
            "robustness",
            p.to_str().unwrap(),
            "--clips",
            "3",
            "--out",
            s.path("out").to_str().unwrap(),
            "--quiet",
        ])
        .stderr(log)
        .spawn()
        .unwrap();
    // Once the first pass has begun, the sampler dies and is not restarted.
    let start = Instant::now();
    while !s.runs().join("latest/go-0").exists() {
        assert!(start.elapsed() < Duration::from_secs(120), "the first pass did not begin:\n{}", s.up_log());
        std::thread::sleep(Duration::from_millis(50));
    }
    let state = s.state().unwrap();
    signal(pid_of(&state, "sampler").unwrap(), Signal::SIGKILL);
    let status = wait_child(&mut study, Duration::from_secs(120), || s.up_log());
    assert!(!status.success(), "{}", s.up_log());
    let log = s.up_log();
    assert!(log.contains("cannot finish: `sampler` ended (signal SIGKILL)"), "{log}");
}

/// Issue 4: the actions matter. A tiny model trained on the synthetic world predicts the
/// held-out subject better with its sensors than the same net with every modality masked (which
/// training also sees, through whole-action dropout).
///
/// 500 steps, since `tiny` reads hand and body pose relative to the present
/// (`relative_actions`): 0.004607 with the sensors against 0.004728 masked (0.97), better on 48
/// of the 51 clips. The gain is this world's, not every world's: the same recipe gave 0.93 on a
/// second world (seed 2) and parity, 0.99, on a third (seed 3); 300 steps gave 0.98 here. With
/// the readings as recorded the sensors made it worse (docs/BENCHMARKS.md, "Readings relative
/// to the present", and the sections before it for every recipe that failed).
#[test]
fn a_briefly_trained_model_beats_its_no_action_baseline_on_the_held_out_subject() {
    let f = fixture();
    let _cpu = cpu_to_itself();
    let s = Scratch::new();
    let frames = &f.frames;
    let cfg = s.write(
        "train.toml",
        &format!(
            "preset = \"tiny\"\nsteps = 500\nbatch_size = 8\nval_clips = 4\ncheckpoint_every = 500\nvalidate_every = 500\nframe_encoder = \"{}\"\n\n[optim]\nlearning_rate = 3e-3\nema_after = 50\n",
            frames.display()
        ),
    );
    let ckpt = s.path("ckpt");
    let out = s
        .cmd(&[
            "train",
            "--config",
            cfg.to_str().unwrap(),
            "--data",
            f.data.to_str().unwrap(),
            "--out",
            ckpt.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let fixture_with = Fixture {
        _scratch: Scratch::new(),
        data: f.data.clone(),
        frames: f.frames.clone(),
        checkpoint: ckpt,
    };
    let eval = |name: &str, text: String| -> f64 {
        let p = s.write(&format!("{name}.toml"), &text);
        let report = s.path(name);
        let out = s
            .cmd(&[
                "eval",
                p.to_str().unwrap(),
                "--split",
                "test",
                "--report",
                report.to_str().unwrap(),
                "--quiet",
            ])
            .output()
            .unwrap();
        assert!(out.status.success(), "{name}: {}", String::from_utf8_lossy(&out.stderr));
        let sc: Value =
            serde_json::from_str(&std::fs::read_to_string(report.join("scores.json")).unwrap()).unwrap();
        sc["summary"]["mse"]["mean"].as_f64().unwrap()
    };
    let with_sensors =
        pipeline(&fixture_with, "\"fast\"", "on-failure", "").replace("steps = 3", "steps = 10");
    // The same pipeline without encoders: fusion gets no features and fuses none.
    let mut without = with_sensors.replace("kind = \"encoder\"\n", "kind = \"encoder\"\nenabled = false\n");
    without = without.replace(
        "inputs = [\"video/context\", \"feature/hand_pose\", \"feature/hand_force\", \"feature/body_pose\", \"feature/emg\"]",
        "inputs = [\"video/context\"]",
    );
    assert_ne!(with_sensors, without);
    let mse_with = eval("with-sensors", with_sensors);
    let mse_without = eval("no-action", without);
    eprintln!("held-out MSE: {mse_with:.6} with the sensors, {mse_without:.6} with none");
    assert!(
        mse_with < 0.98 * mse_without,
        "held-out MSE with sensors {mse_with:.5} is not 2 % below the no-action baseline's {mse_without:.5}"
    );
}

/// Issue 7: with the weights of `mmsim weights` installed, the scorer loads them and says why
/// it cannot use them on these clips: the tiny fixture's 16x16 frames are below AlexNet's
/// 31x31, and its 6-frame clips below I3D's 9 frames. (The metrics themselves are checked in
/// `model/tests/perceptual.rs` and `services::perceptual`'s test on 32x32, 12-frame clips.)
#[test]
fn with_the_weights_installed_the_scorer_says_why_small_clips_get_no_lpips_or_fvd() {
    let dir = std::env::var_os("MMSIM_WEIGHTS").map(PathBuf::from);
    let installed = dir
        .as_ref()
        .is_some_and(|d| d.join("alexnet.safetensors").is_file() || d.join("alexnet.pth").is_file());
    if !installed {
        assert!(
            std::env::var_os("MMSIM_REQUIRE_WEIGHTS").is_none(),
            "MMSIM_WEIGHTS has no LPIPS weights; run `mmsim weights lpips`"
        );
        eprintln!("SKIPPED: set MMSIM_WEIGHTS to a directory filled by `mmsim weights i3d lpips`");
        return;
    }
    let f = fixture();
    let s = Scratch::new();
    let p = s.write("pipeline.toml", &pipeline(f, "\"fast\"", "on-failure", ""));
    let report = s.path("report");
    let weights = dir.unwrap();
    let mut up = s.up(
        &p,
        &["--clips", "3", "--report", report.to_str().unwrap(), "--weights", weights.to_str().unwrap()],
    );
    let status = wait_child(&mut up, Duration::from_secs(180), || s.up_log());
    assert!(status.success(), "{}", s.up_log());
    assert!(!s.up_log().contains("scorer@1"), "the scorer was restarted:\n{}", s.up_log());
    let sc = scores(&s);
    assert_eq!(scored_ids(&sc).len(), 3);
    assert!(sc["clips"].as_array().unwrap().iter().all(|c| c.get("frame_lpips").is_none()));
    let notes = sc["summary"]["notes"].to_string();
    assert!(notes.contains("at least 31x31") && notes.contains("at least 9 frames"), "{notes}");
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(md.contains("| LPIPS ↓ | not computed") && md.contains("at least 31x31"), "{md}");
}
