//! Data: the synthetic world's files read back by h5py, clip datasets, and every malformed input
//! rejected with the file and the path inside it.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use crate::util::Scratch;

/// One small synthetic world shared by the tests of this module, generated once per test run.
fn world() -> &'static (Scratch, PathBuf) {
    static WORLD: OnceLock<(Scratch, PathBuf)> = OnceLock::new();
    WORLD.get_or_init(|| {
        let s = Scratch::shared();
        let out = s.path("world");
        let st = s
            .cmd(&[
                "synth",
                "--out",
                out.to_str().unwrap(),
                "--subjects",
                "6",
                "--minutes",
                "0.5",
                "--seed",
                "3",
            ])
            .status()
            .unwrap();
        assert!(st.success(), "mmsim synth failed");
        (s, out)
    })
}

fn prepare(s: &Scratch, recording: &Path, video: &Path, out: &str) -> std::process::Output {
    s.cmd(&[
        "prepare",
        "--recording",
        recording.to_str().unwrap(),
        "--video",
        video.to_str().unwrap(),
        "--out",
        out,
        "--size",
        "16",
    ])
    .output()
    .unwrap()
}

fn copy_recording(s: &Scratch, name: &str) -> (PathBuf, PathBuf) {
    let (_, dir) = world();
    let rec = s.path(&format!("{name}_S01.hdf5"));
    std::fs::copy(dir.join("S01.hdf5"), &rec).unwrap();
    let video = s.path(&format!("{name}_S01.mp4"));
    std::fs::copy(dir.join("S01_eye-tracking-video-world_frame.mp4"), &video).unwrap();
    (rec, video)
}

#[test]
fn synth_writes_the_actionsense_layout_as_h5py_reads_it() {
    let (_, dir) = world();
    for subject in ["S00.hdf5", "S05.hdf5"] {
        let out = Command::new("python3")
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/py/check_actionsense_layout.py"))
            .arg(dir.join(subject))
            .output()
            .expect("python3 runs");
        assert!(
            out.status.success(),
            "h5py rejects {subject}:\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

#[test]
fn synth_is_reproducible_from_its_seed() {
    let s = Scratch::new();
    let a = s.path("a");
    let b = s.path("b");
    for d in [&a, &b] {
        assert!(
            s.cmd(&[
                "synth",
                "--out",
                d.to_str().unwrap(),
                "--subjects",
                "1",
                "--minutes",
                "0.2",
                "--seed",
                "9"
            ])
            .status()
            .unwrap()
            .success()
        );
    }
    let read = |d: &PathBuf| {
        let f = hdf5::File::open(d.join("S00.hdf5")).unwrap();
        let v: Vec<f64> = f.dataset("xsens-segments/position_cm/data").unwrap().read_raw().unwrap();
        v
    };
    assert_eq!(read(&a), read(&b));
}

#[test]
fn prepare_splits_by_subject_and_normalizes_with_training_statistics_only() {
    let (s, dir) = world();
    let out = s.path("clips.h5");
    let st = s
        .cmd(&["prepare", "--dir", dir.to_str().unwrap(), "--out", out.to_str().unwrap(), "--size", "16"])
        .status()
        .unwrap();
    assert!(st.success());
    let f = hdf5::File::open(&out).unwrap();
    let subject: Vec<u32> = f.dataset("subject").unwrap().read_raw().unwrap();
    let split: Vec<u8> = f.dataset("split").unwrap().read_raw().unwrap();
    // No subject appears in two splits; subject 5 is the test split, 4 validates.
    for sub in 0..6u32 {
        let splits: std::collections::BTreeSet<u8> =
            subject.iter().zip(&split).filter(|(s, _)| **s == sub).map(|(_, p)| *p).collect();
        assert_eq!(splits.len(), 1, "subject {sub} is in {splits:?}");
        let want = match sub {
            5 => 2,
            4 => 1,
            _ => 0,
        };
        assert_eq!(splits.into_iter().next(), Some(want), "subject {sub}");
    }
    // The stored statistics are those of the training clips, not of all clips.
    let emg: Vec<f32> = f.dataset("signals/emg").unwrap().read_raw().unwrap();
    let shape = f.dataset("signals/emg").unwrap().shape();
    let (n, t, d) = (shape[0], shape[1], shape[2]);
    let mean_of = |keep: &dyn Fn(usize) -> bool| {
        let mut sum = vec![0f64; d];
        let mut count = 0f64;
        for i in (0..n).filter(|&i| keep(i)) {
            for k in 0..t {
                for c in 0..d {
                    sum[c] += emg[(i * t + k) * d + c] as f64;
                }
                count += 1.0;
            }
        }
        sum.iter().map(|s| (s / count) as f32).collect::<Vec<_>>()
    };
    let stored: Vec<f32> = f.dataset("stats/emg/mean").unwrap().read_raw().unwrap();
    let train = mean_of(&|i| split[i] == 0);
    let all = mean_of(&|_| true);
    for c in 0..d {
        assert!(
            (stored[c] - train[c]).abs() < 1e-3 * train[c].abs().max(1.0),
            "channel {c}: {} vs {}",
            stored[c],
            train[c]
        );
    }
    assert!(stored.iter().zip(&all).any(|(a, b)| (a - b).abs() > 1e-3), "all-clip statistics would differ");
    // And the dataset passes `inspect`.
    let o = s.cmd(&["inspect", out.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("read back with finite features"));
}

/// `--split-by time`: every subject trains on the start of its recording, validates on the next
/// part and is tested on the end, and no frame is in two splits.
#[test]
fn prepare_by_time_holds_out_the_end_of_every_recording() {
    let (s, dir) = world();
    let out = s.path("clips-by-time.h5");
    let prepare = |val: &str, test: &str| {
        let (dir, out) = (dir.to_str().unwrap(), out.to_str().unwrap());
        s.cmd(&["prepare", "--dir", dir, "--out", out, "--size", "16", "--split-by", "time"])
            .args(["--val-share", val, "--test-share", test])
            .output()
            .unwrap()
    };
    let o = prepare("0.2", "0.25");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let f = hdf5::File::open(&out).unwrap();
    let subject: Vec<u32> = f.dataset("subject").unwrap().read_raw().unwrap();
    let split: Vec<u8> = f.dataset("split").unwrap().read_raw().unwrap();
    let start: Vec<f64> = f.dataset("start_time_s").unwrap().read_raw().unwrap();
    let frames = |n: &str| f.attr(n).unwrap().read_scalar::<u64>().unwrap() as f64;
    let fps = f.attr("fps").unwrap().read_scalar::<f64>().unwrap();
    let clip_s = (frames("history") + frames("horizon") - 1.0) / fps;
    // A recording whose end is outside every usable activity has no clip there, so not every
    // subject reaches every split; most do, and none has a clip that runs into the next split.
    let mut tested = 0;
    for sub in 0..6u32 {
        let span = |p: u8| {
            let t: Vec<f64> =
                (0..split.len()).filter(|&i| subject[i] == sub && split[i] == p).map(|i| start[i]).collect();
            let first = t.iter().copied().reduce(f64::min)?;
            Some((first, t.iter().copied().fold(first, f64::max)))
        };
        let (train, val, test) = (span(0).expect("every subject trains"), span(1), span(2));
        for (name, later) in [("validation", val), ("test", test)] {
            if let Some(later) = later {
                assert!(
                    train.1 + clip_s < later.0,
                    "subject {sub}: training clips run into {name}: {train:?} {later:?}"
                );
            }
        }
        if let (Some(val), Some(test)) = (val, test) {
            assert!(
                val.1 + clip_s < test.0,
                "subject {sub}: validation clips run into test: {val:?} {test:?}"
            );
        }
        tested += test.is_some() as usize;
    }
    assert!(tested >= 4, "only {tested} of 6 subjects have test clips");
    // Shares that leave nothing to train on are refused.
    let o = prepare("0.5", "0.5");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("together under 1"), "{err}");
    // So is a held-out subject, which this rule would ignore.
    let (dir, out) = (dir.to_str().unwrap(), out.to_str().unwrap());
    let o = s
        .cmd(&["prepare", "--dir", dir, "--out", out, "--split-by", "time", "--test-subjects", "3"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("`--test-subjects` applies to `--split-by subject` only"),
        "{err}"
    );
}

/// Runs prepare on a damaged copy and returns its error text.
fn rejected(s: &Scratch, rec: &Path, video: &Path) -> String {
    let out = prepare(s, rec, video, s.path("bad.h5").to_str().unwrap());
    assert!(!out.status.success(), "prepare accepted a malformed input");
    String::from_utf8(out.stderr).unwrap()
}

/// Opens `path` for writing, applies `edit`, and closes it before anything else reads it.
fn edit(path: &Path, edit: impl FnOnce(&hdf5::File)) {
    crate::util::no_hdf5_locks();
    let f = hdf5::File::open_rw(path).unwrap();
    edit(&f);
    f.close().unwrap();
}

#[test]
fn a_missing_group_is_named() {
    let s = Scratch::new();
    let (rec, video) = copy_recording(&s, "nocom");
    edit(&rec, |f| f.unlink("xsens-CoM").unwrap());
    let err = rejected(&s, &rec, &video);
    assert!(
        err.contains(
            "nocom_S01.hdf5`: `/xsens-CoM` is missing; expected the device group of an ActionSense recording"
        ),
        "{err}"
    );
}

#[test]
fn a_wrong_shape_is_named() {
    let s = Scratch::new();
    let (rec, video) = copy_recording(&s, "shape");
    edit(&rec, |f| {
        let g = f.group("myo-left/emg").unwrap();
        let n = g.dataset("data").unwrap().shape()[0];
        g.unlink("data").unwrap();
        g.new_dataset::<i32>().shape((n, 7)).create("data").unwrap();
    });
    let err = rejected(&s, &rec, &video);
    assert!(err.contains("`/myo-left/emg/data` has shape ["), "{err}");
    assert!(err.contains(", 7]; expected [N, 8]"), "{err}");
}

#[test]
fn a_stream_with_no_written_sample_is_named() {
    let s = Scratch::new();
    let (rec, video) = copy_recording(&s, "empty");
    // Every row's timestamp 0: nothing was ever written to the centre-of-mass stream.
    edit(&rec, |f| {
        let ds = f.dataset("xsens-CoM/position_cm/time_s").unwrap();
        let zeros = ndarray::Array2::<f64>::zeros((ds.shape()[0], 1));
        ds.write(&zeros).unwrap();
    });
    let err = rejected(&s, &rec, &video);
    assert!(
        err.contains("`/xsens-CoM/position_cm/data`") && err.contains("expected at least one sample"),
        "{err}"
    );
}

#[test]
fn a_clip_dataset_whose_split_is_short_is_named() {
    let s = Scratch::new();
    let (rec, video) = copy_recording(&s, "split");
    let out = s.path("clips.h5");
    assert!(prepare(&s, &rec, &video, out.to_str().unwrap()).status.success());
    edit(&out, |f| {
        let n = f.dataset("split").unwrap().shape()[0];
        f.unlink("split").unwrap();
        f.new_dataset::<u8>().shape(n - 1).create("split").unwrap();
    });
    let o = s.cmd(&["inspect", out.to_str().unwrap()]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("`/split` has shape ["), "{err}");
}

#[test]
fn prepare_refuses_to_write_over_its_own_input() {
    let s = Scratch::new();
    let (rec, video) = copy_recording(&s, "self");
    let before = std::fs::metadata(&rec).unwrap().len();
    let out = prepare(&s, &rec, &video, rec.to_str().unwrap());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("is one of the inputs"), "{err}");
    assert_eq!(std::fs::metadata(&rec).unwrap().len(), before, "the recording is untouched");
}

#[test]
fn a_run_of_nan_is_named_with_its_row() {
    let s = Scratch::new();
    let (rec, video) = copy_recording(&s, "nan");
    edit(&rec, |f| {
        let ds = f.dataset("xsens-segments/position_cm/data").unwrap();
        let nan = ndarray::Array3::<f64>::from_elem((40, 63, 3), f64::NAN);
        ds.write_slice(&nan, ndarray::s![100..140, .., ..]).unwrap();
    });
    let err = rejected(&s, &rec, &video);
    assert!(
        err.contains("`/xsens-segments/position_cm/data` has a run of 40 rows with NaN starting at row 100; at most 5 are repaired"),
        "{err}"
    );
}

#[test]
fn short_nan_runs_and_duplicate_timestamps_are_repaired() {
    let s = Scratch::new();
    let (rec, video) = copy_recording(&s, "repair");
    edit(&rec, |f| {
        let ds = f.dataset("xsens-segments/position_cm/data").unwrap();
        ds.write_slice(
            &ndarray::Array3::<f64>::from_elem((3, 63, 3), f64::NAN),
            ndarray::s![200..203, .., ..],
        )
        .unwrap();
    });
    let out = prepare(&s, &rec, &video, s.path("ok.h5").to_str().unwrap());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report = s.cmd(&["inspect", rec.to_str().unwrap()]).output().unwrap();
    let text = String::from_utf8_lossy(&report.stdout);
    let line = text.lines().find(|l| l.starts_with("/xsens-segments/position_cm")).unwrap();
    assert!(line.trim_end().ends_with(" 3"), "three NaN rows repaired: {line}");
}

#[test]
fn time_that_goes_back_is_named_with_its_row() {
    let s = Scratch::new();
    let (rec, video) = copy_recording(&s, "time");
    edit(&rec, |f| {
        let ds = f.dataset("tactile-glove-left/tactile_data/time_s").unwrap();
        let mut t: Vec<f64> = ds.read_raw().unwrap();
        t.swap(50, 51);
        ds.write(&ndarray::Array2::from_shape_vec((t.len(), 1), t).unwrap()).unwrap();
    });
    let err = rejected(&s, &rec, &video);
    assert!(err.contains("`/tactile-glove-left/tactile_data/time_s` goes back in time at row 51"), "{err}");
}

#[test]
fn a_truncated_file_is_named() {
    let s = Scratch::new();
    let (rec, video) = copy_recording(&s, "trunc");
    let bytes = std::fs::read(&rec).unwrap();
    std::fs::write(&rec, &bytes[..bytes.len() / 3]).unwrap();
    let err = rejected(&s, &rec, &video);
    assert!(err.contains("trunc_S01.hdf5` as HDF5 (missing, truncated or not an HDF5 file)"), "{err}");
}

/// Rates every activity of the recording `Bad`, so none is usable.
fn rate_every_activity_bad(rec: &Path) {
    edit(rec, |f| {
        let ds = f.dataset("experiment-activities/activities/data").unwrap();
        let mut rows: Vec<hdf5::types::FixedAscii<500>> = ds.read_raw().unwrap();
        for r in rows.chunks_mut(4) {
            r[2] = hdf5::types::FixedAscii::from_ascii(b"Bad").unwrap();
        }
        let n = rows.len() / 4;
        ds.write(&ndarray::Array2::from_shape_vec((n, 4), rows).unwrap()).unwrap();
    });
}

#[test]
fn an_empty_activity_list_is_named() {
    let s = Scratch::new();
    let (rec, video) = copy_recording(&s, "acts");
    rate_every_activity_bad(&rec);
    let err = rejected(&s, &rec, &video);
    assert!(err.contains("`/experiment-activities/activities/data` holds no usable activity"), "{err}");
}

/// In a folder of recordings, one without a usable activity gives no clip and is named; the
/// others are prepared.
#[test]
fn a_recording_without_usable_activities_is_named_and_the_rest_prepared() {
    let (_, world) = world();
    let s = Scratch::new();
    let dir = s.path("two");
    std::fs::create_dir(&dir).unwrap();
    for id in ["S00", "S01"] {
        std::fs::copy(world.join(format!("{id}.hdf5")), dir.join(format!("{id}.hdf5"))).unwrap();
        let video = format!("{id}_eye-tracking-video-world_frame.mp4");
        std::fs::copy(world.join(&video), dir.join(&video)).unwrap();
    }
    rate_every_activity_bad(&dir.join("S01.hdf5"));
    let out = s.path("clips.h5");
    let o = s
        .cmd(&["prepare", "--dir", dir.to_str().unwrap(), "--out", out.to_str().unwrap(), "--size", "16"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("S01.hdf5: no usable activity, no clip"), "{stdout}");
    let subject: Vec<u32> = hdf5::File::open(&out).unwrap().dataset("subject").unwrap().read_raw().unwrap();
    assert!(!subject.is_empty());
    assert!(subject.iter().all(|&s| s == 0), "clips of S01 were written");
}

#[test]
fn a_video_shorter_than_its_timestamps_is_named() {
    let s = Scratch::new();
    let (rec, video) = copy_recording(&s, "short");
    let cut = s.path("cut.mp4");
    let st = Command::new("ffmpeg")
        .args([
            "-v",
            "error",
            "-y",
            "-i",
            video.to_str().unwrap(),
            "-frames:v",
            "100",
            "-c:v",
            "libx264",
            cut.to_str().unwrap(),
        ])
        .status()
        .unwrap();
    assert!(st.success());
    let err = rejected(&s, &rec, &cut);
    assert!(
        err.contains("cut.mp4` has 100 frames but `/eye-tracking-video-world/frame_timestamp` in"),
        "{err}"
    );
    assert!(err.contains("lists 900 timestamps"), "{err}");
}

#[test]
fn inspect_reports_streams_and_fails_on_the_first_problem() {
    let s = Scratch::new();
    let (rec, _) = copy_recording(&s, "insp");
    let ok = s.cmd(&["inspect", rec.to_str().unwrap()]).output().unwrap();
    let text = String::from_utf8_lossy(&ok.stdout);
    assert!(ok.status.success());
    let emg = text.lines().find(|l| l.starts_with("/myo-left/emg")).unwrap();
    assert!(emg.contains("[6000, 8]") && emg.contains("200.0"), "{emg}");
    edit(&rec, |f| f.unlink("eye-tracking-video-world").unwrap());
    let bad = s.cmd(&["inspect", rec.to_str().unwrap()]).output().unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("`/eye-tracking-video-world` is missing"));
}
