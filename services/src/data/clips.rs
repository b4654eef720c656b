//! The clip dataset: what `mmsim prepare` writes and ingest and the trainer read.
//!
//! One HDF5 file:
//! - `/frames` u8 `[N, T, 3, H, W]` and `/signals/<modality>` f32 `[N, T, D]` (raw features);
//! - `/subject`, `/activity` (index into `/activity_names`), `/start_time_s`, `/split`
//!   (0 train, 1 val, 2 test) per clip;
//! - `/stats/<modality>/{mean, std}` f32 `[D]`, computed on the training split only, so every
//!   consumer normalizes with the training statistics;
//! - root attributes `schema`, `history`, `horizon`, `fps`, `height`, `width`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use hdf5::types::VarLenUnicode;
use ndarray::{Array1, Array2, Array3, Array5, s};
use serde::{Deserialize, Serialize};
use shared_types::Modality;

use super::DataError;

pub const SCHEMA: &str = "mmsim.clips.v1";

/// Which part of the data a clip belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train = 0,
    Val = 1,
    Test = 2,
}

impl Split {
    pub fn from_code(c: u8) -> Option<Self> {
        [Split::Train, Split::Val, Split::Test].into_iter().find(|s| *s as u8 == c)
    }

    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "train" => Some(Split::Train),
            "val" => Some(Split::Val),
            "test" => Some(Split::Test),
            _ => None,
        }
    }
}

/// How clips are divided into training, validation and test: deterministic, written into the
/// dataset's `split_rule` attribute.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "by", rename_all = "lowercase")]
pub enum SplitRule {
    /// Held-out test and validation subjects, the rest train: the paper's protocol.
    Subject { test_subjects: Vec<u32>, val_subjects: Vec<u32> },
    /// Every recording in time: its first part trains, the next `val` share of its span
    /// validates and the last `test` share tests. A clip that crosses a boundary is dropped, so
    /// no frame is in two splits.
    Time { val: f64, test: f64 },
}

/// The paper's test subject.
pub const TEST_SUBJECT: u32 = 5;
/// The subject that validates.
pub const VAL_SUBJECT: u32 = 4;

impl Default for SplitRule {
    fn default() -> Self {
        Self::Subject { test_subjects: vec![TEST_SUBJECT], val_subjects: vec![VAL_SUBJECT] }
    }
}

impl SplitRule {
    /// The split of a clip of `subject` covering `clip` (first and last frame times) in a
    /// recording whose clock covers `recording`; `None` for a clip across a time boundary.
    pub fn of(&self, subject: u32, clip: (f64, f64), recording: (f64, f64)) -> Option<Split> {
        match self {
            Self::Subject { test_subjects, val_subjects } => Some(if test_subjects.contains(&subject) {
                Split::Test
            } else if val_subjects.contains(&subject) {
                Split::Val
            } else {
                Split::Train
            }),
            Self::Time { val, test } => {
                let span = recording.1 - recording.0;
                let val_from = recording.0 + (1.0 - val - test) * span;
                let test_from = recording.0 + (1.0 - test) * span;
                // Each split ends where the next begins; the last one with a share runs to the end.
                let train = clip.1 < val_from || val + test == 0.0;
                let in_val = *val > 0.0 && clip.0 >= val_from && (clip.1 < test_from || *test == 0.0);
                let in_test = *test > 0.0 && clip.0 >= test_from;
                [(train, Split::Train), (in_val, Split::Val), (in_test, Split::Test)]
                    .into_iter()
                    .find_map(|(inside, split)| inside.then_some(split))
            }
        }
    }
}

/// Mean and standard deviation of each feature dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Stats {
    /// Statistics over `rows` (each `dim` long); a dimension that never varies gets std 1.
    pub fn of_rows<'a>(rows: impl Iterator<Item = &'a [f32]>, dim: usize) -> Self {
        let (mut n, mut sum, mut sq) = (0f64, vec![0f64; dim], vec![0f64; dim]);
        for r in rows {
            n += 1.0;
            for (d, &v) in r.iter().enumerate() {
                sum[d] += v as f64;
                sq[d] += (v as f64) * (v as f64);
            }
        }
        let n = n.max(1.0);
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let std = sq
            .iter()
            .zip(&mean)
            .map(|(q, m)| {
                let s = (q / n - m * m).max(0.0).sqrt();
                if s < 1e-6 { 1.0 } else { s as f32 }
            })
            .collect();
        Self { mean: mean.into_iter().map(|m| m as f32).collect(), std }
    }

    /// The identity (for the text modality's indices).
    pub fn identity(dim: usize) -> Self {
        Self { mean: vec![0.0; dim], std: vec![1.0; dim] }
    }

    /// Normalizes rows of `values` in place.
    pub fn apply(&self, values: &mut [f32]) {
        let dim = self.mean.len();
        for row in values.chunks_mut(dim) {
            for (d, v) in row.iter_mut().enumerate() {
                *v = (*v - self.mean[d]) / self.std[d];
            }
        }
    }
}

/// One clip in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct Clip {
    /// `[T, 3, H, W]`.
    pub frames: Vec<u8>,
    /// Raw features, `[T, D]` per modality.
    pub signals: BTreeMap<Modality, Vec<f32>>,
    pub subject: u32,
    pub activity: u32,
    pub start_time: f64,
    pub split: Split,
}

/// Sizes shared by every clip of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClipGeometry {
    pub history: usize,
    pub horizon: usize,
    pub fps: f64,
    pub height: usize,
    pub width: usize,
}

impl ClipGeometry {
    pub fn frames(&self) -> usize {
        self.history + self.horizon
    }

    pub fn frame_len(&self) -> usize {
        3 * self.height * self.width
    }
}

/// Computes the training statistics of `clips` and writes the dataset. It is written beside
/// `path` and renamed into place, so a failed write leaves an earlier dataset as it was.
pub fn write(
    path: &Path,
    geometry: ClipGeometry,
    clips: &[Clip],
    modalities: &[Modality],
    activity_names: &[String],
    rule: &SplitRule,
) -> Result<BTreeMap<Modality, Stats>, DataError> {
    let mut partial = path.as_os_str().to_owned();
    partial.push(".partial");
    let partial = PathBuf::from(partial);
    let _ = std::fs::remove_file(&partial);
    let written = write_at(&partial, path, geometry, clips, modalities, activity_names, rule);
    if written.is_ok() {
        std::fs::rename(&partial, path).map_err(|e| DataError::Write {
            file: path.into(),
            path: "/".into(),
            cause: format!("cannot move `{}` into place: {e}", partial.display()),
        })?;
    } else {
        let _ = std::fs::remove_file(&partial);
    }
    written
}

/// [`write`]'s work, into the file `at`; errors name `path`, the file the user asked for.
fn write_at(
    at_file: &Path,
    path: &Path,
    geometry: ClipGeometry,
    clips: &[Clip],
    modalities: &[Modality],
    activity_names: &[String],
    rule: &SplitRule,
) -> Result<BTreeMap<Modality, Stats>, DataError> {
    let werr = |at: &str, e: hdf5::Error| DataError::Write {
        file: path.into(),
        path: at.into(),
        cause: e.to_string(),
    };
    let train: Vec<&Clip> = clips.iter().filter(|c| c.split == Split::Train).collect();
    if train.is_empty() {
        return Err(DataError::Invalid {
            file: path.into(),
            message: format!("no training clips: the split {rule:?} leaves none to train on"),
        });
    }
    let mut stats = BTreeMap::new();
    for &m in modalities {
        let dim = m.frame_dim();
        let st = if m == Modality::Text {
            Stats::identity(dim)
        } else {
            Stats::of_rows(train.iter().flat_map(|c| c.signals[&m].chunks(dim)), dim)
        };
        stats.insert(m, st);
    }

    let file = hdf5::File::create(at_file)
        .map_err(|e| DataError::Open { file: path.into(), cause: e.to_string() })?;
    let (n, t) = (clips.len(), geometry.frames());
    let (h, w) = (geometry.height, geometry.width);
    let mut frames = Array5::<u8>::zeros((n, t, 3, h, w));
    for (i, c) in clips.iter().enumerate() {
        frames
            .slice_mut(s![i, .., .., .., ..])
            .as_slice_mut()
            .expect("contiguous")
            .copy_from_slice(&c.frames);
    }
    file.new_dataset_builder()
        .chunk((1, t, 3, h, w))
        .deflate(3)
        .with_data(&frames)
        .create("frames")
        .map_err(|e| werr("/frames", e))?;
    let signals = file.create_group("signals").map_err(|e| werr("/signals", e))?;
    let stats_group = file.create_group("stats").map_err(|e| werr("/stats", e))?;
    for &m in modalities {
        let dim = m.frame_dim();
        let mut a = Array3::<f32>::zeros((n, t, dim));
        for (i, c) in clips.iter().enumerate() {
            a.slice_mut(s![i, .., ..]).as_slice_mut().expect("contiguous").copy_from_slice(&c.signals[&m]);
        }
        signals
            .new_dataset_builder()
            .chunk(((4096 / (t * dim)).clamp(1, n.max(1)), t, dim))
            .deflate(3)
            .with_data(&a)
            .create(m.name())
            .map_err(|e| werr(&format!("/signals/{m}"), e))?;
        let g = stats_group.create_group(m.name()).map_err(|e| werr(&format!("/stats/{m}"), e))?;
        let st = &stats[&m];
        g.new_dataset_builder()
            .with_data(&Array1::from(st.mean.clone()))
            .create("mean")
            .map_err(|e| werr(&format!("/stats/{m}/mean"), e))?;
        g.new_dataset_builder()
            .with_data(&Array1::from(st.std.clone()))
            .create("std")
            .map_err(|e| werr(&format!("/stats/{m}/std"), e))?;
    }
    let col = |name: &str, v: Array1<u32>| {
        file.new_dataset_builder().with_data(&v).create(name).map(|_| ()).map_err(|e| werr(name, e))
    };
    col("subject", clips.iter().map(|c| c.subject).collect())?;
    col("activity", clips.iter().map(|c| c.activity).collect())?;
    file.new_dataset_builder()
        .with_data(&clips.iter().map(|c| c.split as u8).collect::<Array1<u8>>())
        .create("split")
        .map_err(|e| werr("/split", e))?;
    file.new_dataset_builder()
        .with_data(&clips.iter().map(|c| c.start_time).collect::<Array1<f64>>())
        .create("start_time_s")
        .map_err(|e| werr("/start_time_s", e))?;
    let names: Vec<VarLenUnicode> = activity_names.iter().map(|s| s.parse().expect("unicode")).collect();
    file.new_dataset_builder()
        .with_data(&Array1::from(names))
        .create("activity_names")
        .map_err(|e| werr("/activity_names", e))?;
    let attr_u = |k: &str, v: usize| {
        file.new_attr::<u64>()
            .shape(())
            .create(k)
            .and_then(|a| a.write_scalar(&(v as u64)))
            .map_err(|e| werr(k, e))
    };
    attr_u("history", geometry.history)?;
    attr_u("horizon", geometry.horizon)?;
    attr_u("height", h)?;
    attr_u("width", w)?;
    file.new_attr::<f64>()
        .shape(())
        .create("fps")
        .and_then(|a| a.write_scalar(&geometry.fps))
        .map_err(|e| werr("fps", e))?;
    let schema: VarLenUnicode = SCHEMA.parse().expect("ascii");
    file.new_attr::<VarLenUnicode>()
        .shape(())
        .create("schema")
        .and_then(|a| a.write_scalar(&schema))
        .map_err(|e| werr("schema", e))?;
    let rule_json: VarLenUnicode = serde_json::to_string(rule).expect("json").parse().expect("ascii");
    file.new_attr::<VarLenUnicode>()
        .shape(())
        .create("split_rule")
        .and_then(|a| a.write_scalar(&rule_json))
        .map_err(|e| werr("split_rule", e))?;
    Ok(stats)
}

/// A clip dataset opened for reading.
pub struct ClipDataset {
    pub path: PathBuf,
    file: hdf5::File,
    pub geometry: ClipGeometry,
    pub modalities: Vec<Modality>,
    pub stats: BTreeMap<Modality, Stats>,
    pub subject: Vec<u32>,
    pub activity: Vec<u32>,
    pub split: Vec<Split>,
    pub start_time: Vec<f64>,
    pub activity_names: Vec<String>,
}

impl ClipDataset {
    pub fn open(path: &Path) -> Result<Self, DataError> {
        let file = hdf5::File::open(path)
            .map_err(|e| DataError::Open { file: path.into(), cause: e.to_string() })?;
        let missing = |at: &str, expected: &str| DataError::Missing {
            file: path.into(),
            path: at.into(),
            expected: expected.into(),
        };
        let rerr = |at: &str, e: hdf5::Error| DataError::Read {
            file: path.into(),
            path: at.into(),
            cause: e.to_string(),
        };
        let schema = file.attr("schema").and_then(|a| a.read_scalar::<VarLenUnicode>()).map_err(|_| {
            missing(
                "/ (attribute `schema`)",
                &format!("a clip dataset written by `mmsim prepare` (`{SCHEMA}`)"),
            )
        })?;
        if schema.as_str() != SCHEMA {
            return Err(DataError::Invalid {
                file: path.into(),
                message: format!("schema is `{}`; this build reads `{SCHEMA}`", schema.as_str()),
            });
        }
        let attr = |k: &str| {
            file.attr(k)
                .and_then(|a| a.read_scalar::<u64>())
                .map(|v| v as usize)
                .map_err(|_| missing(&format!("/ (attribute `{k}`)"), "an integer"))
        };
        let geometry = ClipGeometry {
            history: attr("history")?,
            horizon: attr("horizon")?,
            height: attr("height")?,
            width: attr("width")?,
            fps: file
                .attr("fps")
                .and_then(|a| a.read_scalar::<f64>())
                .map_err(|_| missing("/ (attribute `fps`)", "a number"))?,
        };
        let frames = file.dataset("frames").map_err(|_| missing("/frames", "u8 [N, T, 3, H, W]"))?;
        let n = frames.shape().first().copied().unwrap_or(0);
        let want = vec![n, geometry.frames(), 3, geometry.height, geometry.width];
        if frames.shape() != want {
            return Err(DataError::Shape {
                file: path.into(),
                path: "/frames".into(),
                found: frames.shape(),
                expected: format!("{want:?}"),
            });
        }
        let mut modalities = Vec::new();
        let mut stats = BTreeMap::new();
        let signals = file.group("signals").map_err(|_| missing("/signals", "one dataset per modality"))?;
        for name in signals.member_names().unwrap_or_default() {
            let Ok(m) = name.parse::<Modality>() else { continue };
            let at = format!("/signals/{name}");
            let ds = signals.dataset(&name).map_err(|e| rerr(&at, e))?;
            let want = vec![n, geometry.frames(), m.frame_dim()];
            if ds.shape() != want {
                return Err(DataError::Shape {
                    file: path.into(),
                    path: at,
                    found: ds.shape(),
                    expected: format!("{want:?}"),
                });
            }
            let read_stat = |k: &str| -> Result<Vec<f32>, DataError> {
                let at = format!("/stats/{name}/{k}");
                let v: Vec<f32> = file
                    .dataset(&at)
                    .and_then(|d| d.read_raw())
                    .map_err(|_| missing(&at, "training-split statistics"))?;
                if v.len() != m.frame_dim() {
                    return Err(DataError::Shape {
                        file: path.into(),
                        path: at,
                        found: vec![v.len()],
                        expected: format!("[{}]", m.frame_dim()),
                    });
                }
                Ok(v)
            };
            stats.insert(m, Stats { mean: read_stat("mean")?, std: read_stat("std")? });
            modalities.push(m);
        }
        modalities.sort();
        let col = |k: &str| -> Result<Vec<u32>, DataError> {
            let v: Vec<u32> = file
                .dataset(k)
                .and_then(|d| d.read_raw())
                .map_err(|_| missing(&format!("/{k}"), "one value per clip"))?;
            if v.len() != n {
                return Err(DataError::Shape {
                    file: path.into(),
                    path: format!("/{k}"),
                    found: vec![v.len()],
                    expected: format!("[{n}]"),
                });
            }
            Ok(v)
        };
        let subject = col("subject")?;
        let activity = col("activity")?;
        let split: Vec<u8> =
            file.dataset("split").and_then(|d| d.read_raw()).map_err(|_| missing("/split", "u8 per clip"))?;
        let split = split
            .iter()
            .map(|&c| {
                Split::from_code(c).ok_or_else(|| DataError::Invalid {
                    file: path.into(),
                    message: format!("`/split` holds {c}; expected 0, 1 or 2"),
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let start_time: Vec<f64> = file
            .dataset("start_time_s")
            .and_then(|d| d.read_raw())
            .map_err(|_| missing("/start_time_s", "f64 per clip"))?;
        for (at, len) in [("/split", split.len()), ("/start_time_s", start_time.len())] {
            if len != n {
                return Err(DataError::Shape {
                    file: path.into(),
                    path: at.into(),
                    found: vec![len],
                    expected: format!("[{n}]"),
                });
            }
        }
        let activity_names = file
            .dataset("activity_names")
            .and_then(|d| d.read_raw::<VarLenUnicode>())
            .map(|v| v.iter().map(|s| s.as_str().to_string()).collect())
            .map_err(|_| missing("/activity_names", "the activity vocabulary"))?;
        Ok(Self {
            path: path.into(),
            file,
            geometry,
            modalities,
            stats,
            subject,
            activity,
            split,
            start_time,
            activity_names,
        })
    }

    pub fn len(&self) -> usize {
        self.subject.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Clip indices of `split` (`None` = all), in order.
    pub fn indices(&self, split: Option<Split>) -> Vec<usize> {
        (0..self.len()).filter(|&i| split.is_none_or(|s| self.split[i] == s)).collect()
    }

    /// Reads clip `i` (raw features).
    pub fn read(&self, i: usize) -> Result<Clip, DataError> {
        let rerr = |at: &str, e: hdf5::Error| DataError::Read {
            file: self.path.clone(),
            path: at.into(),
            cause: e.to_string(),
        };
        let frames = self
            .file
            .dataset("frames")
            .and_then(|d| d.read_slice::<u8, _, ndarray::Ix4>(s![i, .., .., .., ..]))
            .map_err(|e| rerr("/frames", e))?
            .into_raw_vec_and_offset()
            .0;
        let mut signals = BTreeMap::new();
        for &m in &self.modalities {
            let at = format!("/signals/{m}");
            let v: Array2<f32> =
                self.file.dataset(&at).and_then(|d| d.read_slice(s![i, .., ..])).map_err(|e| rerr(&at, e))?;
            let v = v.into_raw_vec_and_offset().0;
            if let Some(k) = v.iter().position(|x| !x.is_finite()) {
                return Err(DataError::Invalid {
                    file: self.path.clone(),
                    message: format!(
                        "`{at}` clip {i} frame {} holds a non-finite value; expected finite features",
                        k / m.frame_dim()
                    ),
                });
            }
            signals.insert(m, v);
        }
        Ok(Clip {
            frames,
            signals,
            subject: self.subject[i],
            activity: self.activity[i],
            start_time: self.start_time[i],
            split: self.split[i],
        })
    }

    /// Reads clip `i` with every signal normalized by the training statistics.
    pub fn read_normalized(&self, i: usize) -> Result<Clip, DataError> {
        let mut c = self.read(i)?;
        for (m, v) in &mut c.signals {
            self.stats[m].apply(v);
        }
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_time_split_holds_out_the_end_of_a_recording_and_drops_clips_across_a_boundary() {
        let rule = SplitRule::Time { val: 0.2, test: 0.2 };
        let recording = (100.0, 200.0);
        let of = |clip| rule.of(3, clip, recording);
        assert_eq!(of((100.0, 110.0)), Some(Split::Train));
        assert_eq!(of((161.0, 170.0)), Some(Split::Val));
        assert_eq!(of((181.0, 200.0)), Some(Split::Test));
        assert_eq!(of((155.0, 165.0)), None, "across train and val");
        assert_eq!(of((175.0, 185.0)), None, "across val and test");
        // The last split with a share runs to the recording's end.
        let no_test = SplitRule::Time { val: 0.2, test: 0.0 };
        assert_eq!(no_test.of(3, (190.0, 200.0), recording), Some(Split::Val));
        assert_eq!(
            SplitRule::Time { val: 0.0, test: 0.0 }.of(3, (190.0, 200.0), recording),
            Some(Split::Train)
        );
        let no_val = SplitRule::Time { val: 0.0, test: 0.2 };
        assert_eq!(no_val.of(3, (175.0, 185.0), recording), None);
        assert_eq!(no_val.of(3, (181.0, 200.0), recording), Some(Split::Test));
        // By subject, time does not matter.
        let by_subject = SplitRule::default();
        let of = |subject| by_subject.of(subject, (155.0, 165.0), recording);
        assert_eq!((of(5), of(4), of(1)), (Some(Split::Test), Some(Split::Val), Some(Split::Train)));
    }
}
