//! Data: ActionSense recordings in, clip datasets out, and the synthetic world.
//!
//! # Layout
//! - [`layout`]: the ActionSense stream paths, segment order and skeleton chains.
//! - [`recording`]: reads a recording file, cleans its timestamps, pairs its activities.
//! - [`features`]: the paper's per-modality features from the raw streams.
//! - [`resample`]: streams onto the video frame clock.
//! - [`clips`]: the clip dataset (HDF5): writer, reader, normalization statistics, splits.
//! - [`prepare`]: `mmsim prepare`, recording + video to clip dataset.
//! - [`inspect`]: `mmsim inspect`.
//! - [`video`]: ffmpeg decode and encode.
//! - [`synth`]: `mmsim synth`, the synthetic world.

pub mod clips;
pub mod features;
pub mod inspect;
pub mod layout;
pub mod prepare;
pub mod recording;
pub mod resample;
pub mod synth;
pub mod video;

use std::path::{Path, PathBuf};

/// A problem with a data file; each names the file and, inside it, the path.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("cannot open `{}` as HDF5 (missing, truncated or not an HDF5 file): {cause}", .file.display())]
    Open { file: PathBuf, cause: String },
    #[error("`{}`: `{path}` is missing; expected {expected}", .file.display())]
    Missing { file: PathBuf, path: String, expected: String },
    #[error("`{}`: `{path}` has shape {found:?}; expected {expected}", .file.display())]
    Shape { file: PathBuf, path: String, found: Vec<usize>, expected: String },
    #[error("`{}`: cannot read `{path}`: {cause}", .file.display())]
    Read { file: PathBuf, path: String, cause: String },
    #[error("`{}`: cannot write `{path}`: {cause}", .file.display())]
    Write { file: PathBuf, path: String, cause: String },
    #[error(
        "`{}`: `{path}` goes back in time at row {row} ({prev:.6} then {next:.6}); expected non-decreasing timestamps",
        .file.display()
    )]
    NonMonotonic { file: PathBuf, path: String, row: usize, prev: f64, next: f64 },
    #[error(
        "`{}`: `{path}` has a run of {len} rows with NaN starting at row {row}; at most {max} are repaired by interpolation",
        .file.display()
    )]
    NanRun { file: PathBuf, path: String, row: usize, len: usize, max: usize },
    #[error("`{}`: `{path}` holds no usable activity (every Start/Stop pair is missing or rated Bad/Maybe)", .file.display())]
    NoActivities { file: PathBuf, path: String },
    #[error(
        "video `{}` has {frames} frames but `{path}` in `{}` lists {timestamps} timestamps; expected at least as many frames as timestamps",
        .video.display(), .file.display()
    )]
    VideoShort { video: PathBuf, file: PathBuf, path: String, frames: usize, timestamps: usize },
    #[error("`{}`: {message}", .file.display())]
    Invalid { file: PathBuf, message: String },
    #[error(transparent)]
    Video(#[from] video::VideoError),
    #[error("`{}`", .0.display())]
    Io(PathBuf, #[source] std::io::Error),
}

impl DataError {
    pub fn io(path: &Path, e: std::io::Error) -> Self {
        DataError::Io(path.to_path_buf(), e)
    }
}
