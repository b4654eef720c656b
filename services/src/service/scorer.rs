//! `scorer`: MSE, PSNR and SSIM of each clip's predicted frames against the true ones (the
//! context frames are not scored), published per clip on `metrics` (JSON); at the end of the
//! stream, the aggregate with confidence intervals in `scores.json` and, with `[run].report`,
//! the report. With a `weights` directory, also LPIPS per predicted frame and FVD per run
//! ([`crate::perceptual`]).
//!
//! Each clip's report is appended to `scores.jsonl` in the run directory as it is scored, so a
//! scorer restarted after a crash keeps the clips its predecessor scored.

use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

use model::metrics::{ClipPixels, ClipScores, score_clip};
use serde::{Deserialize, Serialize};
use shared_types::topic::TopicKind;
use shared_types::{DType, Stage, TensorHeader};

use super::waiting::Waiting;
use super::{Context, Flow, Handler, Inputs, Outputs, ServiceError, serve};
use crate::perceptual::{ClipFeatures, Perceptual};
use crate::run_dir::Journal;
use crate::transport::{AnyPublisher, AnySubscriber, now_ns};

/// Per-stage and end-to-end latency of one clip, in milliseconds.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Latency {
    pub stages_ms: BTreeMap<String, f64>,
    pub end_to_end_ms: f64,
    /// End to end minus the time some stage was working: transport, queueing, waiting.
    pub overhead_ms: f64,
    /// Where the overhead sits: from one stage's end to the next one's start (`encoder` spans
    /// from the first encoder to start to the last to finish: encoders that share a core are
    /// computing, and show up in the stage, not here).
    #[serde(default)]
    pub hops_ms: BTreeMap<String, f64>,
}

/// One clip's scores as the scorer publishes them.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ClipReport {
    #[serde(flatten)]
    pub scores: ClipScores,
    pub latency: Latency,
}

/// What the scorer writes at the end, `scores.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ScoresFile {
    pub clips: Vec<ClipReport>,
    pub summary: model::metrics::Summary,
}

/// Latencies from a predicted clip's header and the scorer's own stamps.
pub fn latency(h: &TensorHeader, scored_ns: u64) -> Latency {
    let mut l = Latency::default();
    // The time some stage was working: the union of the stages' spans, since a stage may start
    // before the previous one finished (an encoder on the first topic ingest sends).
    let (mut work_ns, mut covered_until) = (0u64, 0u64);
    // The previous stamped stage and its end, for the hop to the next.
    let mut last: Option<(Stage, u64)> = None;
    for s in Stage::ALL {
        let (a, b) = (h.started_ns[s as usize], h.finished_ns[s as usize]);
        if a == 0 {
            continue;
        }
        if b >= a {
            l.stages_ms.insert(s.name().to_string(), (b - a) as f64 / 1e6);
            work_ns += b.saturating_sub(a.max(covered_until));
            covered_until = covered_until.max(b);
        }
        if let Some((prev, end)) = last {
            l.hops_ms.insert(format!("{}→{}", prev.name(), s.name()), a.saturating_sub(end) as f64 / 1e6);
        }
        last = Some((s, b));
    }
    // (A clip the scorer stamped was scored when the scorer finished: no hop is left.)
    if let Some((prev, end)) = last
        && prev != Stage::Scorer
    {
        l.hops_ms.insert(format!("{}→scored", prev.name()), scored_ns.saturating_sub(end) as f64 / 1e6);
    }
    let start = h.started_ns[Stage::Ingest as usize];
    if start > 0 {
        l.end_to_end_ms = scored_ns.saturating_sub(start) as f64 / 1e6;
        l.overhead_ms = (l.end_to_end_ms - work_ns as f64 / 1e6).max(0.0);
    }
    l
}

/// Each clip's report as scored, a JSON line each, in the run directory.
pub const JOURNAL: &str = "scores.jsonl";
/// Each scored clip's I3D features (for FVD), a JSON line each, in the run directory.
const FEATURES: &str = "fvd-features.jsonl";

/// The records in `lines` of the run's journal `name`.
fn parse_journal<T: serde::de::DeserializeOwned>(
    run: &crate::run_dir::RunDir,
    name: &str,
    lines: &[String],
) -> Result<Vec<T>, ServiceError> {
    lines
        .iter()
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| {
                ServiceError::Failed(format!(
                    "{} line {}: not a record of this journal ({e}); move the file aside to score the run afresh",
                    run.file(name).display(),
                    i + 1
                ))
            })
        })
        .collect()
}

/// The clips a run's scorer has scored, from its journal (`None` where it has none).
pub fn scored_clips(run: &crate::run_dir::RunDir) -> Result<Option<BTreeSet<u64>>, ServiceError> {
    if !run.file(JOURNAL).exists() {
        return Ok(None);
    }
    let reports = parse_journal::<ClipReport>(run, JOURNAL, &run.journal_lines(JOURNAL)?)?;
    Ok(Some(reports.iter().map(|r| r.scores.clip_id).collect()))
}

pub fn run(ctx: &Context) -> Result<(), ServiceError> {
    let (journal, lines) = ctx.run.journal(JOURNAL)?;
    let (features, _) = ctx.run.journal(FEATURES)?;
    let reports = parse_journal::<ClipReport>(&ctx.run, JOURNAL, &lines)?;
    if !reports.is_empty() {
        tracing::warn!(clips = reports.len(), "an earlier scorer of this run scored these; keeping them");
    }
    // The weights load before subscribing (see `Context::ports`).
    let perceptual = match &ctx.config.weights {
        Some(dir) => Perceptual::load(dir).map_err(|e| ServiceError::Failed(format!("{e:#}")))?,
        None => Perceptual::off(
            "LPIPS and FVD not computed: the scorer has no `weights` directory (run `mmsim weights i3d lpips`, then set `weights = \"default\"` in its section)",
        ),
    };
    let (inputs, mut outputs) = ctx.ports()?;
    let mut scorer = Scorer {
        ctx,
        predicted_input: inputs
            .index_of_kind(TopicKind::VideoPredicted)
            .ok_or_else(|| ServiceError::Failed("the scorer needs `video/predicted`".into()))?,
        truth_input: inputs
            .index_of_kind(TopicKind::VideoTruth)
            .ok_or_else(|| ServiceError::Failed("the scorer needs `video/truth`".into()))?,
        predicted: Waiting::new("a prediction"),
        truth: Waiting::new("true frames"),
        context: Waiting::new("context frames"),
        unmatched: BTreeSet::new(),
        scored: reports.iter().map(|r| r.scores.clip_id).collect(),
        strips: reports.len().min(crate::report::MAX_STRIPS),
        journal,
        features,
        ended: false,
        perceptual,
    };
    ctx.mark_ready()?;
    outputs.handshake(&inputs, &ctx.node)?;
    serve(&inputs, &mut outputs, &mut scorer)?;
    scorer.finish(&mut outputs)
}

struct Scorer<'c> {
    ctx: &'c Context,
    predicted_input: usize,
    truth_input: usize,
    predicted: Waiting<(Vec<u8>, TensorHeader)>,
    truth: Waiting<Vec<u8>>,
    context: Waiting<Vec<u8>>,
    /// Predictions dropped without their true frames, which were skipped upstream.
    unmatched: BTreeSet<u64>,
    /// The clips this run has scored (in the journal).
    scored: BTreeSet<u64>,
    journal: Journal,
    /// The journal of each scored clip's features for FVD.
    features: Journal,
    /// Strips written by this run (a report directory may hold an earlier run's).
    strips: usize,
    ended: bool,
    perceptual: Perceptual,
}

impl Scorer<'_> {
    fn publish_json(
        &self,
        outputs: &mut Outputs,
        value: &impl Serialize,
        flags: u32,
    ) -> Result<(), ServiceError> {
        let bytes = serde_json::to_vec(value).expect("serializable");
        let mut h = TensorHeader::new(0, DType::U8, &[bytes.len()]);
        h.flags = flags;
        if let Some(AnyPublisher::U8(p)) = outputs.pubs.first_mut() {
            p.publish(h, &bytes)?;
        }
        Ok(())
    }

    /// Stop once the predictions have ended and none that has its true frames is left.
    fn flow(&self) -> Flow {
        if self.ended && self.next_ready().is_none() { Flow::Stop } else { Flow::Continue }
    }

    /// The first clip that has its prediction and its true frames.
    fn next_ready(&self) -> Option<u64> {
        self.predicted.clips().find(|&c| self.truth.contains(c))
    }

    /// Scores the next clip that has its prediction and its true frames, if one has.
    fn score_next(&mut self, outputs: &mut Outputs) -> Result<(), ServiceError> {
        let Some(clip) = self.next_ready() else { return Ok(()) };
        let (pred, h) = self.predicted.remove(clip).expect("listed");
        let truth = self.truth.remove(clip).expect("listed");
        let context = self.context.remove(clip);
        self.unmatched.extend(self.predicted.completed(clip));
        self.truth.completed(clip);
        self.context.completed(clip);
        if self.scored.contains(&clip) {
            // Streamed again by an ingest restarted before it could note the clip done.
            tracing::warn!(clip, "already scored; the repeat is not scored again");
            return Ok(());
        }
        let started = now_ns();
        let dims = h.shape();
        if truth.len() != pred.len() {
            return Err(ServiceError::Failed(format!(
                "clip {clip}: {} predicted values but {} true ones; the sampler and ingest disagree on the clip size",
                pred.len(),
                truth.len()
            )));
        }
        let pixels = ClipPixels {
            context: context.as_deref(),
            predicted: &pred,
            truth: &truth,
            frames: dims[0],
            height: dims[2],
            width: dims[3],
        };
        let mut scores = score_clip(clip, &pixels);
        scores.modalities = h.mask().to_string();
        scores.frame_lpips = self.perceptual.frame_lpips(&pixels);
        if let Some(features) = self.perceptual.add_clip(clip, &pixels) {
            self.features.append(&serde_json::to_string(&features).expect("serializable"))?;
        }
        let mut hdr = h;
        hdr.stamp_started(Stage::Scorer, started);
        let done = now_ns();
        hdr.stamp_finished(Stage::Scorer, done);
        let report = ClipReport { scores, latency: latency(&hdr, done) };
        self.publish_json(outputs, &report, 0)?;
        outputs.note_sent(0);
        outputs.note_stage(now_ns() - started);
        let report_dir = self.ctx.pipeline.run.report.as_ref();
        if let Some(dir) = report_dir.filter(|_| self.strips < crate::report::MAX_STRIPS) {
            self.strips += 1;
            crate::report::write_clip_strip(dir, &report.scores, &pixels)
                .map_err(|e| ServiceError::Failed(format!("cannot write the strip of clip {clip}: {e}")))?;
        }
        self.journal.append(&serde_json::to_string(&report).expect("serializable"))?;
        self.scored.insert(clip);
        Ok(())
    }

    fn finish(mut self, outputs: &mut Outputs) -> Result<(), ServiceError> {
        // The journals are the record of the run: they hold what earlier scorers of the run
        // scored, and what one swapped in beside this one did.
        let mut seen = BTreeSet::new();
        let mut reports =
            parse_journal::<ClipReport>(&self.ctx.run, JOURNAL, &self.ctx.run.journal_lines(JOURNAL)?)?;
        reports.retain(|r| seen.insert(r.scores.clip_id));
        self.scored = seen;
        // A features line that does not read costs FVD that clip (noted below), not the run's
        // scores.
        let mut features: Vec<ClipFeatures> = self
            .ctx
            .run
            .journal_lines(FEATURES)?
            .iter()
            .enumerate()
            .filter_map(|(i, l)| {
                serde_json::from_str(l)
                    .inspect_err(|e| tracing::warn!("{FEATURES} line {}: not a clip's features ({e})", i + 1))
                    .ok()
            })
            .collect();
        let mut with_features = BTreeSet::new();
        features.retain(|f| self.scored.contains(&f.clip_id) && with_features.insert(f.clip_id));
        self.perceptual.clear_features();
        for f in &features {
            self.perceptual.restore(f);
        }
        let clips: Vec<ClipScores> = reports.iter().map(|r| r.scores.clone()).collect();
        let mut summary = model::metrics::summarize(&clips);
        summary.fvd = self.perceptual.fvd();
        summary.notes = std::mem::take(&mut self.perceptual.notes);
        if summary.fvd.is_some() && features.len() < reports.len() {
            summary.notes.push(format!(
                "FVD leaves out {} scored clip(s) whose I3D features were not saved or do not read back (`{FEATURES}`)",
                reports.len() - features.len()
            ));
        }
        let without_truth: BTreeSet<u64> =
            self.predicted.clips().chain(self.unmatched.iter().copied()).collect();
        let ids: Vec<String> =
            without_truth.iter().filter(|c| !self.scored.contains(c)).map(u64::to_string).collect();
        if !ids.is_empty() {
            summary.notes.push(format!(
                "{} predicted clip(s) had no true frames by the end of the stream and are not scored: {}",
                ids.len(),
                ids.join(", ")
            ));
        }
        let lost = self.never_predicted()?;
        if !lost.is_empty() {
            let ids: Vec<String> = lost.iter().map(u64::to_string).collect();
            summary.notes.push(format!(
                "{} clip(s) that ingest streamed never reached the scorer predicted (a service on the way was down when they passed, or skipped them while its buffer stayed full: the run's SKIPPED column says where) and are not scored: {}",
                ids.len(),
                ids.join(", ")
            ));
        }
        let file = ScoresFile { clips: reports, summary: summary.clone() };
        self.ctx.run.write_json("scores.json", &file)?;
        if let Some(dir) = &self.ctx.pipeline.run.report {
            crate::report::write_report(dir, &file, &self.ctx.pipeline)
                .map_err(|e| ServiceError::Failed(format!("cannot write the report: {e}")))?;
        }
        self.publish_json(outputs, &summary, shared_types::header::FLAG_END_OF_STREAM)?;
        tracing::info!(clips = clips.len(), mse = summary.mse.mean, psnr = summary.psnr.mean, "scored");
        Ok(())
    }
}

impl Scorer<'_> {
    /// The clips ingest's journal lists that were neither scored nor predicted (none for a
    /// replay, or a run without ingest: it has no journal).
    fn never_predicted(&self) -> Result<Vec<u64>, ServiceError> {
        let streamed: BTreeSet<u64> = self
            .ctx
            .run
            .journal_lines(super::ingest::PROGRESS)?
            .iter()
            .filter_map(|l| l.parse().ok())
            .collect();
        Ok(streamed
            .into_iter()
            .filter(|&c| {
                !self.scored.contains(&c) && !self.predicted.contains(c) && !self.unmatched.contains(&c)
            })
            .collect())
    }
}

impl Handler for Scorer<'_> {
    fn on_input(&mut self, inputs: &Inputs, _outputs: &mut Outputs, i: usize) -> Result<Flow, ServiceError> {
        let AnySubscriber::U8(sub) = &inputs.subs[i] else {
            return Err(ServiceError::Failed("the scorer reads u8 video topics".into()));
        };
        self.take_in(inputs, i, sub)?;
        if self.ended {
            // The last predictions may have overtaken their true frames: take in what every
            // other input holds before the end.
            self.take_in_all(inputs)?;
        }
        Ok(self.flow())
    }

    fn next_timeout(&self) -> Option<Duration> {
        self.next_ready().map(|_| Duration::ZERO)
    }

    /// One clip a wake-up (LPIPS and I3D take seconds a clip on a CPU): between clips `serve`
    /// answers stop requests and signals, and what has arrived is taken in, so no publisher
    /// waits on a full buffer longer than one clip.
    fn on_timeout(&mut self, inputs: &Inputs, outputs: &mut Outputs) -> Result<Flow, ServiceError> {
        self.score_next(outputs)?;
        self.take_in_all(inputs)?;
        Ok(self.flow())
    }

    /// Scores what reached it, reading nothing more.
    fn on_stop(&mut self, inputs: &Inputs, outputs: &mut Outputs) -> Result<(), ServiceError> {
        self.take_in_all(inputs)?;
        while self.next_ready().is_some() {
            self.score_next(outputs)?;
        }
        Ok(())
    }
}

impl Scorer<'_> {
    /// Takes in the samples queued on every input.
    fn take_in_all(&mut self, inputs: &Inputs) -> Result<(), ServiceError> {
        for (i, sub) in inputs.subs.iter().enumerate() {
            if let AnySubscriber::U8(sub) = sub {
                self.take_in(inputs, i, sub)?;
            }
        }
        Ok(())
    }

    /// Takes in the samples queued on input `i`.
    fn take_in(
        &mut self,
        inputs: &Inputs,
        i: usize,
        sub: &crate::transport::TensorSubscriber<u8>,
    ) -> Result<(), ServiceError> {
        while let Some(r) = sub.receive()? {
            inputs.note(&r, sub.topic());
            let h = *r.header();
            if h.is_end_of_stream() {
                if i == self.predicted_input {
                    self.ended = true;
                }
                continue;
            }
            if i == self.predicted_input {
                self.predicted.insert(h.clip_id, (r.payload().to_vec(), h));
            } else if i == self.truth_input {
                self.truth.insert(h.clip_id, r.payload().to_vec());
            } else {
                self.context.insert(h.clip_id, r.payload().to_vec());
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latency_splits_a_clip_into_stage_work_and_the_hops_between() {
        let mut h = TensorHeader::new(0, DType::U8, &[1]);
        let ms = 1_000_000;
        // ingest 1-2 ms, encoder 3-5, fusion 5-6, sampler 8-20, scored at 21 (no scorer stamp).
        for (stage, a, b) in
            [(Stage::Ingest, 1, 2), (Stage::Encoder, 3, 5), (Stage::Fusion, 5, 6), (Stage::Sampler, 8, 20)]
        {
            h.stamp_started(stage, a * ms);
            h.stamp_finished(stage, b * ms);
        }
        let l = latency(&h, 21 * ms);
        assert_eq!(l.end_to_end_ms, 20.0);
        assert_eq!(l.overhead_ms, 20.0 - (1.0 + 2.0 + 1.0 + 12.0));
        let hops: Vec<(&str, f64)> = l.hops_ms.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        assert_eq!(
            hops,
            [
                ("encoder→fusion", 0.0),
                ("fusion→sampler", 2.0),
                ("ingest→encoder", 1.0),
                ("sampler→scored", 1.0)
            ]
        );
        // The hops add up to the overhead when the stages run one after another.
        assert_eq!(l.hops_ms.values().sum::<f64>(), l.overhead_ms);
    }

    #[test]
    fn a_clip_the_scorer_stamped_ends_with_the_hop_into_the_scorer() {
        let mut h = TensorHeader::new(0, DType::U8, &[1]);
        let ms = 1_000_000;
        for (stage, a, b) in [(Stage::Ingest, 1, 2), (Stage::Sampler, 3, 9), (Stage::Scorer, 10, 12)] {
            h.stamp_started(stage, a * ms);
            h.stamp_finished(stage, b * ms);
        }
        // As the scorer calls it: scored when it finished.
        let l = latency(&h, 12 * ms);
        let hops: Vec<&str> = l.hops_ms.keys().map(String::as_str).collect();
        assert_eq!(hops, ["ingest→sampler", "sampler→scorer"]);
        assert_eq!(l.overhead_ms, 2.0);
        assert_eq!(l.hops_ms.values().sum::<f64>(), l.overhead_ms);
    }

    #[test]
    fn overlapping_stages_count_their_shared_time_once() {
        let mut h = TensorHeader::new(0, DType::U8, &[1]);
        let ms = 1_000_000;
        // The first encoder starts at 2 ms, while ingest (1-3 ms) still sends.
        for (stage, a, b) in [(Stage::Ingest, 1, 3), (Stage::Encoder, 2, 5), (Stage::Sampler, 6, 10)] {
            h.stamp_started(stage, a * ms);
            h.stamp_finished(stage, b * ms);
        }
        let l = latency(&h, 12 * ms);
        assert_eq!(l.stages_ms["encoder"], 3.0);
        assert_eq!(l.hops_ms["ingest→encoder"], 0.0);
        // Working 1-5 and 6-10 ms of 1-12: the gaps before the sampler and the scorer.
        assert_eq!(l.overhead_ms, 3.0);
        assert_eq!(l.hops_ms.values().sum::<f64>(), l.overhead_ms);
    }
}
