//! `ingest`: reads a clip dataset and publishes each clip onto `sensor/<modality>`,
//! `video/context` and `video/truth`, as fast as the subscribers take them or paced at the
//! recording's rate (or a multiple of it). A modality the file does not have is not published;
//! every header says which modalities are.
//!
//! With `passes = N` the split is streamed N times (clip ids `pass · 1e6 + index`), each pass
//! started by a `go-<pass>` file in the run directory: `mmsim robustness` rearranges the
//! encoders between passes.
//!
//! Each clip's id is appended to `ingest.progress` in the run directory once the whole clip is
//! published, so an ingest restarted after a crash goes on after the last clip its predecessor
//! finished instead of streaming the run again.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use shared_types::pipeline::Rate;
use shared_types::topic::TopicKind;
use shared_types::{DType, Modality, ModalityMask, Stage, TensorHeader};

use super::{Context, ServiceError};
use crate::data::clips::{ClipDataset, Split};
use crate::run_dir::Journal;
use crate::transport::{AnyPublisher, TensorPublisher, now_ns};

/// Clip ids of pass `p` start at `p · PASS_STRIDE`.
pub const PASS_STRIDE: u64 = 1_000_000;

/// What ingest published, written to `ingest.json` in the run directory.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct IngestReport {
    pub clips: Vec<u64>,
    pub modalities: Vec<Modality>,
    /// Clips of the dataset that could not be read, and why: not streamed, the run goes on.
    pub skipped: Vec<(u64, String)>,
    /// Passes streamed to their end (`mmsim robustness` waits on it).
    pub passes_done: u32,
}

/// The ids of the clips this run has streamed whole, a line each, in the run directory.
pub const PROGRESS: &str = "ingest.progress";

/// The journal of streamed clips, with the report of what an earlier ingest of this run
/// streamed (empty for the first).
fn open_progress(ctx: &Context) -> Result<(Journal, IngestReport), ServiceError> {
    let (journal, lines) = ctx.run.journal(PROGRESS)?;
    let mut report = IngestReport::default();
    if !lines.is_empty() {
        report = ctx.run.read_json("ingest.json").unwrap_or_default();
        report.clips = lines.iter().filter_map(|l| l.parse().ok()).collect();
        tracing::warn!(
            clips = report.clips.len(),
            "an earlier ingest of this run streamed these; going on after them"
        );
    }
    Ok((journal, report))
}

/// Takes out of a run's progress file the clips not in `scored`, so that an ingest started
/// again streams them again; returns how many it took out.
pub fn forget_unscored(run: &crate::run_dir::RunDir, scored: &BTreeSet<u64>) -> Result<usize, ServiceError> {
    if !run.file(PROGRESS).exists() {
        return Ok(0);
    }
    let lines = run.journal_lines(PROGRESS)?;
    let keep: Vec<&str> =
        lines.iter().map(String::as_str).filter(|l| l.parse().is_ok_and(|c| scored.contains(&c))).collect();
    run.replace_journal(PROGRESS, &keep)?;
    Ok(lines.len() - keep.len())
}

/// One clip as ingest publishes it.
pub struct ClipMessage<'a> {
    pub clip_id: u64,
    pub mask: ModalityMask,
    pub signals: &'a BTreeMap<Modality, Vec<f32>>,
    /// `[T, 3, H, W]` u8.
    pub frames: &'a [u8],
    pub history: usize,
    pub frames_per_clip: usize,
    pub height: usize,
    pub width: usize,
}

fn send<T: shared_types::Element>(
    p: &mut TensorPublisher<T>,
    header: TensorHeader,
    data: &[T],
) -> Result<(), ServiceError> {
    p.publish(header, data)?;
    Ok(())
}

/// Publishes one clip on every output it has data for.
pub fn publish_clip(outputs: &mut super::Outputs, msg: &ClipMessage) -> Result<(), ServiceError> {
    let started = now_ns();
    let t = msg.frames_per_clip;
    let frame = 3 * msg.height * msg.width;
    for o in 0..outputs.pubs.len() {
        let topic = outputs.pubs[o].topic().to_string();
        let (shape, dtype): (Vec<usize>, DType) = match TopicKind::of(&topic) {
            TopicKind::Sensor(m) if msg.mask.contains(m) => {
                let mut s = vec![t];
                s.extend_from_slice(m.frame_shape());
                (s, DType::F32)
            }
            TopicKind::VideoContext => (vec![msg.history, 3, msg.height, msg.width], DType::U8),
            TopicKind::VideoTruth => (vec![t - msg.history, 3, msg.height, msg.width], DType::U8),
            _ => continue,
        };
        let mut h = TensorHeader::new(msg.clip_id, dtype, &shape);
        h.modality_mask = msg.mask.bits();
        h.stamp_started(Stage::Ingest, started);
        if let TopicKind::Sensor(m) = TopicKind::of(&topic) {
            h.modality = m.code();
        }
        h.stamp_finished(Stage::Ingest, now_ns());
        match (&mut outputs.pubs[o], TopicKind::of(&topic)) {
            (AnyPublisher::F32(p), TopicKind::Sensor(m)) => send(p, h, &msg.signals[&m])?,
            (AnyPublisher::U8(p), TopicKind::VideoContext) => send(p, h, &msg.frames[..msg.history * frame])?,
            (AnyPublisher::U8(p), TopicKind::VideoTruth) => send(p, h, &msg.frames[msg.history * frame..])?,
            _ => {
                return Err(ServiceError::Failed(format!(
                    "topic `{topic}` has the wrong element type for ingest"
                )));
            }
        }
        outputs.note_sent(o);
    }
    Ok(())
}

/// Sends end-of-stream on every output.
pub fn end_streams(outputs: &mut super::Outputs) -> Result<(), ServiceError> {
    for p in &mut outputs.pubs {
        p.publish_end()?;
    }
    Ok(())
}

/// Publishes the sensor and video messages of a recording again, with their recorded headers,
/// in the order they were recorded; at their recorded pace with `rate = "realtime"` (or a
/// multiple), else as fast as the subscribers take them.
fn replay(ctx: &Context, path: &std::path::Path) -> Result<(), ServiceError> {
    let records = crate::record::read_tensors(path).map_err(|e| ServiceError::Failed(e.to_string()))?;
    let (inputs, mut outputs) = ctx.ports()?;
    ctx.mark_ready()?;
    outputs.handshake(&inputs, &ctx.node)?;
    let mut report = IngestReport::default();
    let start = Instant::now();
    let t0 = records.first().map_or(0, |r| r.log_time);
    for r in &records {
        let Some(o) = outputs.index_of(&r.topic) else { continue };
        if r.header.is_end_of_stream() {
            continue;
        }
        if inputs.stop_or_signal(&ctx.node) {
            break;
        }
        if let Rate::Multiple(x) = ctx.config.rate {
            let due = start + Duration::from_secs_f64((r.log_time.saturating_sub(t0)) as f64 / 1e9 / x);
            if ctx.node.wait(due.saturating_duration_since(Instant::now())).is_err() {
                break;
            }
        }
        let mut h = r.header;
        h.started_ns = [0; shared_types::header::N_STAGES];
        h.finished_ns = [0; shared_types::header::N_STAGES];
        h.stamp_started(Stage::Ingest, now_ns());
        h.stamp_finished(Stage::Ingest, now_ns());
        match &mut outputs.pubs[o] {
            AnyPublisher::F32(p) => {
                let v: Vec<f32> = r
                    .data
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
                    .collect();
                p.publish(h, &v)?;
            }
            AnyPublisher::U8(p) => p.publish(h, &r.data)?,
            AnyPublisher::I32(p) => {
                let v: Vec<i32> = r
                    .data
                    .chunks_exact(4)
                    .map(|b| i32::from_le_bytes(b.try_into().expect("4 bytes")))
                    .collect();
                p.publish(h, &v)?;
            }
        }
        outputs.note_sent(o);
        if TopicKind::of(&r.topic) == TopicKind::VideoContext {
            report.clips.push(r.header.clip_id);
        }
        outputs.publish_stats_when_due(&inputs)?;
    }
    end_streams(&mut outputs)?;
    outputs.publish_final_stats(&inputs);
    ctx.run.write_json("ingest.json", &report)?;
    tracing::info!(clips = report.clips.len(), file = %path.display(), "replay done");
    Ok(())
}

pub fn run(ctx: &Context) -> Result<(), ServiceError> {
    if let Some(path) = &ctx.config.replay {
        return replay(ctx, path);
    }
    let run = &ctx.pipeline.run;
    let path = run.data.clone().ok_or_else(|| ServiceError::Failed("ingest needs `[run].data`".into()))?;
    let ds = ClipDataset::open(&path).map_err(|e| ServiceError::Failed(e.to_string()))?;
    let split = Split::from_name(&run.split);
    let mut idx = ds.indices(split);
    if let Some(n) = run.clips {
        idx.truncate(n as usize);
    }
    let (inputs, mut outputs) = ctx.ports()?;
    // Modalities this run publishes: declared as outputs and present in the file.
    let mut mask = ModalityMask::EMPTY;
    for p in &outputs.pubs {
        if let TopicKind::Sensor(m) = TopicKind::of(p.topic()) {
            if ds.modalities.contains(&m) {
                mask = mask.with(m);
            } else {
                tracing::warn!(topic = p.topic(), "the dataset has no `{m}`; this topic stays silent");
            }
        }
    }
    ctx.mark_ready()?;
    outputs.handshake(&inputs, &ctx.node)?;
    let g = ds.geometry;
    let (mut progress, mut report) = open_progress(ctx)?;
    let done: BTreeSet<u64> = report.clips.iter().copied().collect();
    report.modalities = mask.iter().collect();
    let passes = ctx.config.passes.max(1) as u64;
    // Every pass is walked: one an earlier ingest of this run finished has nothing left to
    // stream (its `go` file exists), and one whose clips were put back by `mmsim resume` has.
    report.passes_done = 0;
    'passes: for pass in 0..passes {
        if passes > 1 {
            // Wait for the driver to arrange the encoders for this pass.
            let go = ctx.run.file(&format!("go-{pass}"));
            while !go.exists() {
                if inputs.stop_requested() || ctx.node.wait(Duration::from_millis(20)).is_err() {
                    break 'passes;
                }
            }
        }
        let start = Instant::now();
        let todo: Vec<usize> =
            idx.iter().copied().filter(|&i| !done.contains(&(pass * PASS_STRIDE + i as u64))).collect();
        let t0 = todo.first().map_or(0.0, |&i| ds.start_time[i]);
        let interval = Duration::from_millis(ctx.config.interval_ms);
        // Sleeps until `due`; false when the process is told to end.
        let wait_until = |due: Instant| ctx.node.wait(due.saturating_duration_since(Instant::now())).is_ok();
        for (k, &i) in todo.iter().enumerate() {
            if inputs.stop_or_signal(&ctx.node) {
                break 'passes;
            }
            let due = if !interval.is_zero() {
                Some(start + interval * k as u32)
            } else if let Rate::Multiple(x) = ctx.config.rate {
                Some(start + Duration::from_secs_f64(((ds.start_time[i] - t0) / x).clamp(0.0, 1e6)))
            } else {
                None
            };
            if due.is_some_and(|due| !wait_until(due)) {
                break 'passes;
            }
            let clip_id = pass * PASS_STRIDE + i as u64;
            let clip = match ds.read_normalized(i) {
                Ok(clip) => clip,
                Err(e) => {
                    tracing::error!(clip = clip_id, "not streamed: {e}");
                    if !report.skipped.iter().any(|(c, _)| *c == clip_id) {
                        report.skipped.push((clip_id, e.to_string()));
                    }
                    continue;
                }
            };
            publish_clip(
                &mut outputs,
                &ClipMessage {
                    clip_id,
                    mask,
                    signals: &clip.signals,
                    frames: &clip.frames,
                    history: g.history,
                    frames_per_clip: g.frames(),
                    height: g.height,
                    width: g.width,
                },
            )?;
            report.clips.push(clip_id);
            progress.append(&clip_id.to_string())?;
            outputs.publish_stats_when_due(&inputs)?;
        }
        // A paced pass lasts one interval per clip: ending the streams at once would have the
        // services shut down beside the last clip still in flight, and time that instead.
        if !interval.is_zero() && !wait_until(start + interval * todo.len() as u32) {
            break 'passes;
        }
        report.passes_done = pass as u32 + 1;
        ctx.run.write_json("ingest.json", &report)?;
    }
    end_streams(&mut outputs)?;
    outputs.publish_final_stats(&inputs);
    ctx.run.write_json("ingest.json", &report)?;
    tracing::info!(clips = report.clips.len(), "ingest done");
    Ok(())
}
