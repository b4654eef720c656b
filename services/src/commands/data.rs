//! `synth`, `prepare` and `inspect`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Result, bail};
use indicatif::{ProgressBar, ProgressStyle};

use crate::cli::{InspectArgs, PrepareArgs, SplitBy, SynthArgs};
use crate::data::clips::{self, SplitRule};
use crate::data::{self, prepare::Source};

pub fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg:>24} [{bar:32}] {pos}/{len} {elapsed_precise} eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

pub fn synth(args: SynthArgs) -> Result<ExitCode> {
    if args.minutes <= 0.0 || args.subjects == 0 {
        bail!("`--minutes` and `--subjects` must be positive");
    }
    let pb = bar(args.subjects as u64, "subjects");
    let frames = bar((args.minutes * 60.0 * data::synth::VIDEO_FPS) as u64, "frames");
    let files = data::synth::synth(&args.out, args.subjects, args.minutes, args.seed, |_, i, _| {
        frames.set_position(i as u64);
        if i == 0 {
            pb.inc(1);
        }
    })?;
    frames.finish_and_clear();
    pb.finish_and_clear();
    for f in &files {
        println!("{}  {}", f.hdf5.display(), f.video.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// The recordings of `--dir`, or of the `--recording`/`--video` pairs.
fn sources(args: &PrepareArgs) -> Result<Vec<Source>> {
    let mut pairs: Vec<(PathBuf, PathBuf)> = Vec::new();
    if let Some(dir) = &args.dir {
        let mut found: Vec<PathBuf> = std::fs::read_dir(dir)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "hdf5"))
            .collect();
        found.sort();
        for r in found {
            let v = data::synth::video_path_for(&r);
            if !v.exists() {
                bail!("`{}` has no video beside it; expected `{}`", r.display(), v.display());
            }
            pairs.push((r, v));
        }
    }
    if args.recording.len() != args.video.len() {
        bail!(
            "{} `--recording` but {} `--video`; give one video per recording",
            args.recording.len(),
            args.video.len()
        );
    }
    pairs.extend(args.recording.iter().cloned().zip(args.video.iter().cloned()));
    if pairs.is_empty() {
        bail!("nothing to prepare; give `--recording FILE.hdf5 --video FILE.mp4` or `--dir DIR`");
    }
    pairs
        .into_iter()
        .map(|(recording, video)| {
            let subject = data::prepare::subject_from_name(&recording).ok_or_else(|| {
                anyhow::anyhow!("cannot tell the subject of `{}`; expected `S<number>` in its name, as ActionSense names files", recording.display())
            })?;
            Ok(Source { recording, video, subject })
        })
        .collect()
}

/// The split `prepare`'s flags ask for. A flag of the other rule is refused, not ignored.
fn split_rule(args: &PrepareArgs) -> Result<SplitRule> {
    let (this, other, given) = match args.split_by {
        SplitBy::Subject => (
            "subject",
            "time",
            [("--val-share", args.val_share.is_some()), ("--test-share", args.test_share.is_some())],
        ),
        SplitBy::Time => (
            "time",
            "subject",
            [
                ("--test-subjects", args.test_subjects.is_some()),
                ("--val-subjects", args.val_subjects.is_some()),
            ],
        ),
    };
    if let Some((flag, _)) = given.iter().find(|(_, g)| *g) {
        bail!("`{flag}` applies to `--split-by {other}` only, and this run splits by {this}");
    }
    Ok(match args.split_by {
        SplitBy::Subject => SplitRule::Subject {
            test_subjects: args.test_subjects.clone().unwrap_or_else(|| vec![clips::TEST_SUBJECT]),
            val_subjects: args.val_subjects.clone().unwrap_or_else(|| vec![clips::VAL_SUBJECT]),
        },
        SplitBy::Time => {
            let (val, test) = (args.val_share.unwrap_or(0.15), args.test_share.unwrap_or(0.15));
            if [val, test].iter().any(|s| !(0.0..1.0).contains(s)) || val + test >= 1.0 {
                bail!(
                    "`--val-share {val}` and `--test-share {test}`: expected each in [0, 1) and together under 1, so something trains"
                );
            }
            SplitRule::Time { val, test }
        }
    })
}

pub fn prepare(args: PrepareArgs) -> Result<ExitCode> {
    let split = split_rule(&args)?;
    let sources = sources(&args)?;
    // The dataset replaces `--out` when it is written: never a recording or video it reads.
    if let Ok(out) = args.out.canonicalize() {
        for s in &sources {
            for input in [&s.recording, &s.video] {
                if input.canonicalize().is_ok_and(|p| p == out) {
                    bail!(
                        "`--out {}` is one of the inputs; expected a new file for the clip dataset",
                        args.out.display()
                    );
                }
            }
        }
    }
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .map_err(|e| anyhow::anyhow!("cannot create `{}`: {e}", dir.display()))?;
    }
    let opts = data::prepare::Options {
        size: args.size,
        fps: args.fps,
        history: args.history,
        horizon: args.horizon,
        stride: args.stride,
        split,
    };
    if opts.size < 8 || opts.fps <= 0.0 || opts.history == 0 || opts.horizon == 0 || opts.stride == 0 {
        bail!("`--size` must be at least 8 and `--fps`, `--history`, `--horizon`, `--stride` positive");
    }
    let pb = bar(1, "");
    let summary = data::prepare::prepare(&sources, &args.out, &opts, |name, i, n| {
        pb.set_length(n as u64);
        pb.set_position(i as u64);
        pb.set_message(name.to_string());
    })?;
    pb.finish_and_clear();
    let mods: Vec<_> = summary.modalities.iter().map(|m| m.name()).collect();
    println!(
        "{}: {} clips {:?}; modalities {}",
        args.out.display(),
        summary.clips,
        summary.per_split,
        mods.join(", ")
    );
    for r in &summary.without_activities {
        println!("{}: no usable activity, no clip", r.display());
    }
    Ok(ExitCode::SUCCESS)
}

pub fn inspect(args: InspectArgs) -> Result<ExitCode> {
    match data::inspect::inspect(&args.file) {
        Ok(report) => {
            print!("{report}");
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => {
            eprintln!("error: {e}");
            Ok(ExitCode::FAILURE)
        }
    }
}
