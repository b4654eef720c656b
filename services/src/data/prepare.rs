//! `mmsim prepare`: ActionSense recordings and their world-camera videos to a clip dataset.
//!
//! Per recording: the checks of `mmsim inspect`, the activities, the video frame clock (the
//! camera's frames nearest a uniform grid at `fps`, timed by
//! `eye-tracking-video-world/frame_timestamp`), every modality resampled at those frames, the
//! frames decoded (centre crop, area resize), and clips of `history + horizon` clock frames with
//! a stride inside each activity. Then the split (by subject, or each recording by time) and the
//! training statistics.
//! A recording none of whose activities is usable (every one rated Bad or Maybe, say) adds no
//! clip and is named in the summary; only if no recording has one is that an error.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use shared_types::Modality;

use super::DataError;
use super::clips::{self, Clip, ClipGeometry, SplitRule, Stats};
use super::features;
use super::layout::ACTIVITY_NAMES;
use super::recording::Recording;
use super::video;

/// A gap in a stream longer than this leaves the frames inside it without a value.
pub const MAX_GAP_S: f64 = 0.5;

#[derive(Debug, Clone)]
pub struct Options {
    pub size: usize,
    pub fps: f64,
    pub history: usize,
    pub horizon: usize,
    pub stride: usize,
    pub split: SplitRule,
}

impl Default for Options {
    fn default() -> Self {
        Self { size: 64, fps: 10.0, history: 4, horizon: 8, stride: 4, split: SplitRule::default() }
    }
}

/// One recording and its video.
#[derive(Debug, Clone)]
pub struct Source {
    pub recording: PathBuf,
    pub video: PathBuf,
    pub subject: u32,
}

/// The subject number in an ActionSense file name (`..._S05.hdf5`, `S05.hdf5`).
pub fn subject_from_name(path: &Path) -> Option<u32> {
    let stem = path.file_stem()?.to_str()?;
    let bytes = stem.as_bytes();
    (0..bytes.len()).rev().find_map(|i| {
        if bytes[i] != b'S' {
            return None;
        }
        let digits: String = stem[i + 1..].chars().take_while(|c| c.is_ascii_digit()).collect();
        if digits.is_empty() { None } else { digits.parse().ok() }
    })
}

/// What `prepare` made.
#[derive(Debug)]
pub struct Summary {
    pub clips: usize,
    pub per_split: BTreeMap<String, usize>,
    pub modalities: Vec<Modality>,
    pub stats: BTreeMap<Modality, Stats>,
    /// Recordings that hold no usable activity, so gave no clip.
    pub without_activities: Vec<PathBuf>,
}

/// Clip-clock frames: for each point of a uniform grid at `fps`, the nearest camera frame.
pub fn frame_clock(stamps: &[f64], fps: f64) -> Vec<(usize, f64)> {
    let mut out: Vec<(usize, f64)> = Vec::new();
    if stamps.is_empty() {
        return out;
    }
    let (t0, t1) = (stamps[0], stamps[stamps.len() - 1]);
    let mut j = 0;
    let mut k = 0;
    loop {
        let t = t0 + k as f64 / fps;
        if t > t1 {
            break;
        }
        while j + 1 < stamps.len() && (stamps[j + 1] - t).abs() <= (stamps[j] - t).abs() {
            j += 1;
        }
        if out.last().is_none_or(|l| l.0 != j) {
            out.push((j, stamps[j]));
        }
        k += 1;
    }
    out
}

/// The camera's frame rate: the inverse of its median frame interval.
fn camera_rate(stamps: &[f64]) -> Option<f64> {
    let mut gaps: Vec<f64> = stamps.windows(2).map(|p| p[1] - p[0]).filter(|g| *g > 0.0).collect();
    gaps.sort_by(f64::total_cmp);
    gaps.get(gaps.len() / 2).map(|g| 1.0 / g)
}

/// Whether consecutive clip-clock times keep the clock's pace: a camera that dropped frames
/// leaves a jump, which a clip must not span (its frames would not be 1/fps apart).
pub fn evenly_spaced(times: &[f64], fps: f64) -> bool {
    times.windows(2).all(|p| p[1] - p[0] <= 1.5 / fps)
}

pub fn prepare(
    sources: &[Source],
    out: &Path,
    opts: &Options,
    mut progress: impl FnMut(&str, usize, usize),
) -> Result<Summary, DataError> {
    let activity_names: Vec<String> = ACTIVITY_NAMES.iter().map(|s| s.to_string()).collect();
    let geometry = ClipGeometry {
        history: opts.history,
        horizon: opts.horizon,
        fps: opts.fps,
        height: opts.size,
        width: opts.size,
    };
    let t = geometry.frames();
    let mut all: Vec<Clip> = Vec::new();
    let mut modality_sets: Vec<BTreeSet<Modality>> = Vec::new();
    let mut without_activities = Vec::new();
    let mut no_activity_error = None;
    for src in sources {
        let rec = Recording::open(&src.recording)?;
        super::inspect::check_recording(&rec)?;
        let segments = match rec.activities() {
            Err(e @ DataError::NoActivities { .. }) => {
                tracing::warn!("{e}; the recording gives no clip");
                without_activities.push(src.recording.clone());
                no_activity_error.get_or_insert(e);
                continue;
            }
            r => r?,
        };
        let stamps = rec.frame_timestamps()?;
        if let Some(rate) = camera_rate(&stamps)
            && rate * 1.5 < opts.fps
        {
            tracing::warn!(
                recording = %src.recording.display(),
                camera_fps = format!("{rate:.1}"),
                fps = opts.fps,
                "the camera runs slower than the clip rate, so no clip keeps it: prepare with --fps at most the camera's"
            );
        }
        let clock = frame_clock(&stamps, opts.fps);
        let times: Vec<f64> = clock.iter().map(|c| c.1).collect();

        let mut per_modality = BTreeMap::new();
        for m in Modality::ALL {
            if let Some(f) = features::build(&rec, m, &segments, &activity_names)? {
                per_modality.insert(m, features::at_times(&f, &times, MAX_GAP_S));
            }
        }
        modality_sets.push(per_modality.keys().copied().collect());

        // Decode the video, keeping the clock frames (as CHW).
        let wanted: BTreeMap<usize, usize> = clock.iter().enumerate().map(|(pos, c)| (c.0, pos)).collect();
        let mut frames: Vec<Option<Vec<u8>>> = vec![None; clock.len()];
        let name = src.video.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let n_video = video::decode(&src.video, opts.size, |idx, hwc| {
            if let Some(&pos) = wanted.get(&idx) {
                frames[pos] = Some(hwc_to_chw(hwc, opts.size, opts.size));
            }
            if idx % 200 == 0 {
                progress(&name, idx, stamps.len());
            }
        })?;
        progress(&name, stamps.len(), stamps.len());
        if n_video > stamps.len() {
            tracing::warn!(
                video = %src.video.display(),
                frames = n_video,
                timestamps = stamps.len(),
                "the video holds more frames than the recording has timestamps; frames are paired with timestamps from the first, the rest are unused"
            );
        }
        if n_video < stamps.len() {
            return Err(DataError::VideoShort {
                video: src.video.clone(),
                file: src.recording.clone(),
                path: format!("/{}/{}", super::layout::VIDEO_WORLD.0, super::layout::VIDEO_WORLD.1),
                frames: n_video,
                timestamps: stamps.len(),
            });
        }

        // Clips inside each activity, where every modality and every frame is there.
        let span = (times.first().copied().unwrap_or(0.0), times.last().copied().unwrap_or(0.0));
        for seg in &segments {
            let inside: Vec<usize> =
                (0..clock.len()).filter(|&p| times[p] >= seg.start && times[p] <= seg.end).collect();
            let activity = activity_names.iter().position(|n| *n == seg.activity).unwrap_or(0) as u32;
            let mut w = 0;
            while w + t <= inside.len() {
                let window = &inside[w..w + t];
                let stamps: Vec<f64> = window.iter().map(|&p| times[p]).collect();
                let contiguous = evenly_spaced(&stamps, opts.fps);
                let complete = window
                    .iter()
                    .all(|&p| frames[p].is_some() && per_modality.values().all(|v| v[p].is_some()));
                let split = opts.split.of(src.subject, (stamps[0], stamps[t - 1]), span);
                if let Some(split) = split
                    && contiguous
                    && complete
                {
                    let mut signals = BTreeMap::new();
                    for (m, v) in &per_modality {
                        signals.insert(
                            *m,
                            window.iter().flat_map(|&p| v[p].clone().expect("complete")).collect(),
                        );
                    }
                    all.push(Clip {
                        frames: window.iter().flat_map(|&p| frames[p].clone().expect("complete")).collect(),
                        signals,
                        subject: src.subject,
                        activity,
                        start_time: times[window[0]],
                        split,
                    });
                }
                w += opts.stride;
            }
        }
    }
    if let Some(e) = no_activity_error
        && without_activities.len() == sources.len()
    {
        return Err(e);
    }
    // Only the modalities every recording has can be trained on together.
    let common: Vec<Modality> = modality_sets
        .iter()
        .skip(1)
        .fold(modality_sets.first().cloned().unwrap_or_default(), |a, b| a.intersection(b).copied().collect())
        .into_iter()
        .collect();
    for c in &mut all {
        c.signals.retain(|m, _| common.contains(m));
    }
    let stats = clips::write(out, geometry, &all, &common, &activity_names, &opts.split)?;
    let mut per_split = BTreeMap::new();
    for c in &all {
        *per_split.entry(format!("{:?}", c.split).to_lowercase()).or_insert(0) += 1;
    }
    Ok(Summary { clips: all.len(), per_split, modalities: common, stats, without_activities })
}

fn hwc_to_chw(hwc: &[u8], h: usize, w: usize) -> Vec<u8> {
    let mut out = vec![0u8; 3 * h * w];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                out[c * h * w + y * w + x] = hwc[(y * w + x) * 3 + c];
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_camera_dropout_breaks_the_clip_clock() {
        // A 30 fps camera that records nothing from 1.0 s to 2.0 s.
        let stamps: Vec<f64> = (0..90).map(|i| i as f64 / 30.0).filter(|t| !(1.0..2.0).contains(t)).collect();
        let clock = frame_clock(&stamps, 10.0);
        let times: Vec<f64> = clock.iter().map(|c| c.1).collect();
        assert!(evenly_spaced(&times[..10], 10.0), "before the dropout: {:?}", &times[..10]);
        let across = times.iter().position(|&t| t >= 2.0).unwrap();
        assert!(!evenly_spaced(&times[across - 2..across + 2], 10.0), "{:?}", &times[across - 2..across + 2]);
        assert!(evenly_spaced(&times[across..], 10.0));
        // The dropout is one interval: the camera still runs at 30 fps.
        assert!((camera_rate(&stamps).unwrap() - 30.0).abs() < 1e-6);
    }

    #[test]
    fn a_camera_slower_than_the_clip_rate_gives_no_even_clock() {
        let stamps: Vec<f64> = (0..50).map(|i| i as f64 / 5.0).collect();
        assert!((camera_rate(&stamps).unwrap() - 5.0).abs() < 1e-6);
        let times: Vec<f64> = frame_clock(&stamps, 10.0).iter().map(|c| c.1).collect();
        assert!(!evenly_spaced(&times, 10.0), "so prepare warns: {times:?}");
        assert_eq!(camera_rate(&[1.0]), None);
    }

    #[test]
    fn subjects_come_from_actionsense_names() {
        assert_eq!(
            subject_from_name(Path::new("2022-06-07_18-10-55_streamLog_actionNet-wearables_S05.hdf5")),
            Some(5)
        );
        assert_eq!(subject_from_name(Path::new("data/S03.hdf5")), Some(3));
        assert_eq!(subject_from_name(Path::new("recording.hdf5")), None);
    }

    #[test]
    fn the_clock_picks_the_nearest_frames_of_a_uniform_grid() {
        let stamps: Vec<f64> = (0..31).map(|i| 100.0 + i as f64 / 30.0).collect();
        let clock = frame_clock(&stamps, 10.0);
        let idx: Vec<usize> = clock.iter().map(|c| c.0).collect();
        assert_eq!(idx, vec![0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30]);
    }
}
