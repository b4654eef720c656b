//! `mmsim inspect`: what a recording or clip dataset holds, and its first unrecoverable problem.

use std::fmt::Write as _;
use std::path::Path;

use super::DataError;
use super::clips::{ClipDataset, SCHEMA, Split};
use super::layout;
use super::recording::Recording;

/// Reads and cleans every stream mmsim uses that the recording has; the world camera's frame
/// timestamps are required. (The activities are read by each caller, which decides what a
/// recording without a usable one means.)
pub fn check_recording(rec: &Recording) -> Result<(), DataError> {
    rec.frame_timestamps()?;
    let optional = layout::EMG
        .iter()
        .chain(layout::TACTILE.iter())
        .chain([layout::SEGMENTS, layout::COM, layout::GAZE].iter());
    for (device, stream) in optional {
        if rec.has_stream(device, stream) {
            rec.stream(device, stream, None)?;
        }
    }
    Ok(())
}

fn is_numeric(file: &hdf5::File, at: &str) -> bool {
    file.dataset(at)
        .and_then(|d| d.dtype())
        .map(|t| {
            !matches!(
                t.to_descriptor(),
                Ok(hdf5::types::TypeDescriptor::FixedAscii(_))
                    | Ok(hdf5::types::TypeDescriptor::FixedUnicode(_))
                    | Ok(hdf5::types::TypeDescriptor::VarLenAscii)
                    | Ok(hdf5::types::TypeDescriptor::VarLenUnicode)
            )
        })
        .unwrap_or(false)
}

/// A human-readable report of `path`, or its first unrecoverable problem.
pub fn inspect(path: &Path) -> Result<String, DataError> {
    let file =
        hdf5::File::open(path).map_err(|e| DataError::Open { file: path.into(), cause: e.to_string() })?;
    let is_clips = file
        .attr("schema")
        .and_then(|a| a.read_scalar::<hdf5::types::VarLenUnicode>())
        .is_ok_and(|s| s.as_str() == SCHEMA);
    drop(file);
    if is_clips { inspect_clips(path) } else { inspect_recording(path) }
}

fn inspect_recording(path: &Path) -> Result<String, DataError> {
    let rec = Recording::open(path)?;
    let raw =
        hdf5::File::open(path).map_err(|e| DataError::Open { file: path.into(), cause: e.to_string() })?;
    let mut out = format!("recording `{}`\n\n", path.display());
    let _ = writeln!(
        out,
        "{:<48} {:<16} {:<10} {:>9} {:>10} {:>5} {:>9}",
        "STREAM", "SHAPE", "DTYPE", "RATE Hz", "DURATION s", "GAPS", "NaN ROWS"
    );
    for (device, stream) in rec.stream_paths() {
        if !is_numeric(&raw, &format!("{device}/{stream}/data")) {
            continue;
        }
        let s = rec.stream(&device, &stream, None)?;
        let mut shape = vec![s.time.len()];
        shape.extend(&s.row_shape);
        let _ = writeln!(
            out,
            "{:<48} {:<16} {:<10} {:>9.2} {:>10.1} {:>5} {:>9}",
            s.path,
            format!("{shape:?}"),
            s.dtype.chars().take(10).collect::<String>(),
            s.rate_hz(),
            s.duration_s(),
            s.gaps(),
            s.repaired_nan_rows
        );
    }
    let segments = rec.activities()?;
    let _ = writeln!(out, "\n{} usable activities (Bad and Maybe excluded):", segments.len());
    for s in segments.iter().take(30) {
        let _ = writeln!(
            out,
            "  {:>8.1} s  {:>6.1} s  {}",
            s.start - segments[0].start,
            s.end - s.start,
            s.activity
        );
    }
    check_recording(&rec)?;
    Ok(out)
}

fn inspect_clips(path: &Path) -> Result<String, DataError> {
    let ds = ClipDataset::open(path)?;
    let g = ds.geometry;
    let mut out = format!(
        "clip dataset `{}`: {} clips of {} + {} frames at {} fps, {}x{} pixels\n",
        path.display(),
        ds.len(),
        g.history,
        g.horizon,
        g.fps,
        g.width,
        g.height
    );
    for split in [Split::Train, Split::Val, Split::Test] {
        let idx = ds.indices(Some(split));
        let mut subjects: Vec<u32> = idx.iter().map(|&i| ds.subject[i]).collect();
        subjects.sort_unstable();
        subjects.dedup();
        let _ = writeln!(
            out,
            "  {:<5} {:>6} clips, subjects {subjects:?}",
            format!("{split:?}").to_lowercase(),
            idx.len()
        );
    }
    let _ = writeln!(out, "\n{:<12} {:>6} {:>12} {:>12}", "MODALITY", "DIM", "MEAN(mean)", "MEAN(std)");
    for m in &ds.modalities {
        let st = &ds.stats[m];
        let mean = st.mean.iter().sum::<f32>() / st.mean.len() as f32;
        let std = st.std.iter().sum::<f32>() / st.std.len() as f32;
        let _ = writeln!(out, "{:<12} {:>6} {:>12.4} {:>12.4}", m.name(), m.frame_dim(), mean, std);
    }
    // Every clip is read once: shapes and finiteness are checked on the way.
    for i in 0..ds.len() {
        ds.read(i)?;
    }
    let _ = writeln!(out, "\nall {} clips read back with finite features", ds.len());
    Ok(out)
}
