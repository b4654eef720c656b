//! `fusion`: frame encoder → anchor, channel attention, masked softmax fusion, interaction.
//!
//! For each clip it waits for the features of the modalities that are both in the clip (the
//! context header says which) and alive (their feature topic has a publisher), up to
//! `[run].deadline_ms` after it first heard of the clip; then it fuses what has arrived, so a
//! killed or stopped encoder never stalls the pipeline. The header of the condition records the
//! modalities fused. A feature that arrives after its clip was fused is dropped; the first of
//! two features of one clip and modality (a swap's old and new encoder) wins.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use burn::prelude::*;
use model::checkpoint::{self, Part};
use model::config::SimulatorConfig;
use model::frame_encoder::FrameEncoder;
use model::fusion::Fusion;
use model::simulator::{condition, frame_features};
use shared_types::topic::TopicKind;
use shared_types::{DType, ModalityMask, Stage, TensorHeader};

use super::encoder::{checkpoint_dir, device_of};
use super::waiting::Waiting;
use super::{Context, Flow, Handler, Inputs, Outputs, ServiceError, expect_shape, serve};
use crate::backend::{OnBackend, dispatch};
use crate::batches::pixels_to_unit;
use crate::transport::{AnyPublisher, AnySubscriber, now_ns};

pub fn run(ctx: &Context) -> Result<(), ServiceError> {
    dispatch(device_of(ctx)?, Job { ctx }).map_err(|e| ServiceError::Failed(e.to_string()))?
}

struct Job<'c> {
    ctx: &'c Context,
}

struct Pending {
    context: Option<(Vec<u8>, TensorHeader)>,
    features: Vec<Option<(Vec<f32>, TensorHeader)>>,
    first_seen: Instant,
}

struct FusionService<B: Backend> {
    cfg: SimulatorConfig,
    fusion: Fusion<B>,
    frame_encoder: FrameEncoder<B>,
    device: B::Device,
    /// Input index → model modality index, for feature topics.
    feature_inputs: BTreeMap<usize, usize>,
    context_input: usize,
    /// The clips heard of and not yet fused. One without context frames, which were skipped on
    /// the way here, is dropped once later clips overtake it.
    pending: Waiting<Pending>,
    fused: BTreeSet<u64>,
    deadline: Duration,
    ended: bool,
}

impl OnBackend for Job<'_> {
    type Output = Result<(), ServiceError>;

    fn run<B: Backend>(self, device: B::Device) -> Self::Output {
        let ctx = self.ctx;
        let dir = checkpoint_dir(ctx)?;
        let fail = |e: checkpoint::CheckpointError| ServiceError::Failed(e.to_string());
        let cfg = checkpoint::load_config(&dir).map_err(fail)?;
        let fusion = Fusion::<B>::new(cfg.fusion, cfg.modalities.len(), cfg.feature_dim, &device);
        let fusion = checkpoint::load_module(fusion, &dir.join(Part::Fusion.file_name())).map_err(fail)?;
        let frame_encoder = cfg.frame_encoder.init::<B>(&device);
        let frame_encoder = checkpoint::load_module(frame_encoder, &dir.join(Part::FrameEncoder.file_name()))
            .map_err(fail)?;
        let mut service = FusionService {
            deadline: Duration::from_millis(ctx.pipeline.run.deadline_ms),
            cfg,
            fusion,
            frame_encoder,
            device,
            feature_inputs: BTreeMap::new(),
            context_input: 0, // set once subscribed, below
            pending: Waiting::new("features"),
            fused: BTreeSet::new(),
            ended: false,
        };
        // Warm up on an empty clip, before subscribing (see `Context::ports`).
        let (h, s) = (service.cfg.history, service.cfg.image_size);
        let _ = service.fuse_tensors(&vec![0u8; h * 3 * s * s], &vec![None; service.cfg.modalities.len()]);
        let (inputs, mut outputs) = ctx.ports()?;
        for (i, s) in inputs.subs.iter().enumerate() {
            match TopicKind::of(s.topic()) {
                TopicKind::Feature(m) => match service.cfg.modality_index(m) {
                    Some(k) => {
                        service.feature_inputs.insert(i, k);
                    }
                    None => tracing::warn!(
                        topic = s.topic(),
                        "the model has no `{m}` encoder; its features are ignored"
                    ),
                },
                TopicKind::VideoContext => {}
                _ => tracing::warn!(topic = s.topic(), "fusion ignores this input"),
            }
        }
        service.context_input = inputs
            .index_of_kind(TopicKind::VideoContext)
            .ok_or_else(|| ServiceError::Failed("fusion needs `video/context` as an input".into()))?;
        ctx.mark_ready()?;
        outputs.handshake(&inputs, &ctx.node)?;
        serve(&inputs, &mut outputs, &mut service)
    }
}

impl<B: Backend> FusionService<B> {
    /// The condition tokens of one clip from its context frames and the features present.
    fn fuse_tensors(&self, context: &[u8], features: &[Option<Vec<f32>>]) -> Vec<f32> {
        let c = &self.cfg;
        let (h, s, d, t) = (c.history, c.image_size, c.feature_dim, c.history + c.horizon);
        let frames = Tensor::<B, 5>::from_data(
            TensorData::new(pixels_to_unit(context), [1, h, 3, s, s]),
            &self.device,
        );
        let history = frame_features(&self.frame_encoder, c, frames);
        let m = c.modalities.len();
        let mut values = Vec::with_capacity(t * m * d);
        // [1, T, M, d], absent modalities zero (the mask removes them from the fusion).
        for ti in 0..t {
            for f in features {
                match f {
                    Some(v) => values.extend_from_slice(&v[ti * d..(ti + 1) * d]),
                    None => values.extend(std::iter::repeat_n(0.0, d)),
                }
            }
        }
        let feats = Tensor::<B, 4>::from_data(TensorData::new(values, [1, t, m, d]), &self.device);
        let present: Vec<bool> = features.iter().map(Option::is_some).collect();
        let present = Tensor::<B, 2, Bool>::from_bool(TensorData::new(present, [1, m]), &self.device);
        let cond = condition(&self.fusion, c, feats, present, history);
        cond.tokens.into_data().convert::<f32>().to_vec::<f32>().expect("f32 data")
    }

    fn pending(&mut self, clip: u64) -> Option<&mut Pending> {
        if self.fused.contains(&clip) {
            return None;
        }
        let m = self.cfg.modalities.len();
        Some(self.pending.get_or_insert_with(clip, || Pending {
            context: None,
            features: vec![None; m],
            first_seen: Instant::now(),
        }))
    }

    /// Takes in everything queued on every input, then fuses every clip that is complete, or
    /// whose deadline has passed.
    ///
    /// Liveness is read before the queues are drained: an encoder that sends its last feature
    /// and exits (at the end of a stream, or when stopped) is seen as gone only once that
    /// feature is already in its queue, so it is taken in here rather than missed.
    fn flush(&mut self, inputs: &Inputs, outputs: &mut Outputs, force: bool) -> Result<(), ServiceError> {
        // A feature topic without a publisher has no encoder alive: nothing to wait for.
        let alive: Vec<bool> = (0..self.cfg.modalities.len())
            .map(|k| self.feature_inputs.iter().any(|(&i, &kk)| kk == k && inputs.subs[i].publishers() > 0))
            .collect();
        for i in 0..inputs.subs.len() {
            self.receive(inputs, i)?;
        }
        let now = Instant::now();
        let ready: Vec<u64> = self
            .pending
            .iter()
            .filter(|(_, p)| {
                let Some((_, ctx_header)) = &p.context else { return false };
                let in_clip = ctx_header.mask();
                let complete = self
                    .cfg
                    .modalities
                    .iter()
                    .enumerate()
                    .all(|(k, m)| p.features[k].is_some() || !in_clip.contains(*m) || !alive[k]);
                complete || force || now.duration_since(p.first_seen) >= self.deadline
            })
            .map(|(c, _)| c)
            .collect();
        for clip in ready {
            let p = self.pending.remove(clip).expect("listed");
            let started = now_ns();
            let (context, ctx_header) = p.context.expect("filtered");
            let features: Vec<Option<Vec<f32>>> =
                p.features.iter().map(|f| f.as_ref().map(|(v, _)| v.clone())).collect();
            let tokens = self.fuse_tensors(&context, &features);
            let mut mask = ModalityMask::EMPTY;
            let mut header =
                TensorHeader::new(clip, DType::F32, &[self.cfg.condition_tokens(), self.cfg.feature_dim]);
            header.inherit_stamps(&ctx_header);
            for (k, f) in p.features.iter().enumerate() {
                if let Some((_, fh)) = f {
                    mask = mask.with(self.cfg.modalities[k]);
                    header.inherit_stamps(fh);
                }
            }
            header.modality_mask = mask.bits();
            header.stamp_started(Stage::Fusion, started);
            header.stamp_finished(Stage::Fusion, now_ns());
            let AnyPublisher::F32(publisher) = &mut outputs.pubs[0] else {
                return Err(ServiceError::Failed("the condition topic must carry f32".into()));
            };
            publisher.publish(header, &tokens)?;
            outputs.note_sent(0);
            outputs.note_stage(now_ns() - started);
            if mask.len() < self.cfg.modalities.len() {
                tracing::info!(clip, fused = %mask, "fused without every modality");
            }
            self.fused.insert(clip);
            self.pending.completed(clip);
            if self.fused.len() > 100_000 {
                let first = *self.fused.iter().next().expect("non-empty");
                self.fused.remove(&first);
            }
        }
        Ok(())
    }

    fn send_end(&self, outputs: &mut Outputs) -> Result<(), ServiceError> {
        Ok(outputs.pubs[0].publish_end()?)
    }

    /// Takes in the samples queued on input `i`.
    fn receive(&mut self, inputs: &Inputs, i: usize) -> Result<(), ServiceError> {
        if i == self.context_input {
            let AnySubscriber::U8(sub) = &inputs.subs[i] else {
                return Err(ServiceError::Failed("`video/context` must carry u8".into()));
            };
            while let Some(r) = sub.receive()? {
                inputs.note(&r, sub.topic());
                let h = *r.header();
                if h.is_end_of_stream() {
                    self.ended = true;
                    continue;
                }
                let (hist, s) = (self.cfg.history, self.cfg.image_size);
                expect_shape(
                    sub.topic(),
                    &h,
                    &[hist, 3, s, s],
                    "the model's context frames, RGB, at its image size",
                )?;
                if let Some(p) = self.pending(h.clip_id) {
                    p.context = Some((r.payload().to_vec(), h));
                }
            }
        } else if let Some(&k) = self.feature_inputs.get(&i) {
            let AnySubscriber::F32(sub) = &inputs.subs[i] else {
                return Err(ServiceError::Failed("feature topics must carry f32".into()));
            };
            while let Some(r) = sub.receive()? {
                inputs.note(&r, sub.topic());
                let h = *r.header();
                if h.is_end_of_stream() {
                    continue;
                }
                let t = self.cfg.history + self.cfg.horizon;
                expect_shape(
                    sub.topic(),
                    &h,
                    &[t, self.cfg.feature_dim],
                    "frames of a clip x the feature width",
                )?;
                match self.pending(h.clip_id) {
                    Some(p) if p.features[k].is_none() => p.features[k] = Some((r.payload().to_vec(), h)),
                    Some(_) => {}
                    None => tracing::debug!(
                        clip = h.clip_id,
                        "a feature arrived after its clip was fused; dropped"
                    ),
                }
            }
        } else if let AnySubscriber::F32(s) = &inputs.subs[i] {
            while s.receive()?.is_some() {}
        }
        Ok(())
    }

    /// Fuses what is ready; once the stream has ended and every clip with context is fused,
    /// passes the end on. (Clips without context can never be fused.)
    fn advance(&mut self, inputs: &Inputs, outputs: &mut Outputs) -> Result<Flow, ServiceError> {
        self.flush(inputs, outputs, false)?;
        if self.ended && self.pending.iter().all(|(_, p)| p.context.is_none()) {
            self.send_end(outputs)?;
            return Ok(Flow::Stop);
        }
        Ok(Flow::Continue)
    }
}

impl<B: Backend> Handler for FusionService<B> {
    fn on_input(&mut self, inputs: &Inputs, outputs: &mut Outputs, _: usize) -> Result<Flow, ServiceError> {
        self.advance(inputs, outputs)
    }

    fn on_timeout(&mut self, inputs: &Inputs, outputs: &mut Outputs) -> Result<Flow, ServiceError> {
        self.advance(inputs, outputs)
    }

    fn next_timeout(&self) -> Option<Duration> {
        let now = Instant::now();
        self.pending
            .iter()
            .filter(|(_, p)| p.context.is_some())
            .map(|(_, p)| (p.first_seen + self.deadline).saturating_duration_since(now))
            .min()
            // Re-check liveness now and then: an encoder may die while a clip waits for it.
            .map(|d| d.min(Duration::from_millis(50)))
    }

    fn on_stop(&mut self, inputs: &Inputs, outputs: &mut Outputs) -> Result<(), ServiceError> {
        self.flush(inputs, outputs, true)
    }
}
