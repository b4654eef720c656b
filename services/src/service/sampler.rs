//! `sampler`: the video UNet and the chosen sampler. Joins each clip's `condition` with its
//! `video/context`, samples the predicted frames and publishes them as `video/predicted` (u8).
//! The noise of clip `c` is seeded by `[run].seed` and `c`, so a replay of the same inputs
//! reproduces the same frames bit for bit. With `cuda_graph = true` each clip is one launch
//! of a CUDA graph captured at start-up (`crate::cuda_graph`), its inputs the context frames,
//! the condition and the clip's noise; the inputs that arrive meanwhile are read after it.

use std::time::Duration;

use burn::prelude::*;
use model::checkpoint::{self, Part};
use model::config::SimulatorConfig;
use model::diffusion::{Noise, SamplerConfig, Schedule};
use model::simulator::sample_clip;
use model::video::unet::UNet3d;
use shared_types::topic::TopicKind;
use shared_types::{DType, Element, Stage, TensorHeader};

use super::encoder::{checkpoint_dir, device_of};
use super::waiting::Waiting;
use super::{Context, Flow, Handler, Inputs, Outputs, ServiceError, expect_shape, serve};
use crate::backend::{OnBackend, dispatch};
use crate::batches::{pixels_to_unit, unit_to_pixels};
use crate::transport::{AnyPublisher, AnySubscriber, Received as Sample, TensorSubscriber, now_ns};

pub fn run(ctx: &Context) -> Result<(), ServiceError> {
    let spec = device_of(ctx)?;
    dispatch(spec, Job { ctx, spec }).map_err(|e| ServiceError::Failed(e.to_string()))?
}

/// The seed of clip `clip`'s noise.
pub fn clip_seed(run_seed: u64, clip: u64) -> u64 {
    // SplitMix64 of the pair: nearby clip ids give unrelated streams.
    let mut z = run_seed ^ clip.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

struct Job<'c> {
    ctx: &'c Context,
    spec: crate::backend::DeviceSpec,
}

struct Sampler<B: Backend> {
    model: Model<B>,
    queue: Queue,
    /// Whether `video/predicted`'s end-of-stream marker is out.
    output_ended: bool,
}

/// The UNet and how it samples.
struct Model<B: Backend> {
    cfg: SimulatorConfig,
    unet: UNet3d<B>,
    schedule: Schedule,
    sampler: SamplerConfig,
    seed: u64,
    device: B::Device,
    /// The clip as a CUDA graph, when `cuda_graph` asks for one.
    graph: Option<ClipGraph>,
}

#[cfg(feature = "cuda")]
type ClipGraph = crate::cuda_graph::Graph<5>;
/// No CUDA graph without CUDA.
#[cfg(not(feature = "cuda"))]
enum ClipGraph {}

/// The clips received and not yet sampled. The sampler reads its inputs after every denoising
/// step, so what arrives while it samples waits here rather than in a full shared-memory
/// buffer, which a publisher waits for only `stall_timeout_ms` before it skips the subscriber.
/// It stops reading once [`MAX_READY`] clips are ready, but for one message of each input a
/// clip taken: so a publisher waits at most about the one clip in progress, also while one
/// input runs ahead of the other (its messages wait here unpaired, and a clip taken frees a
/// slot of its buffer), and a stop or a swap has about that many clips to finish.
struct Queue {
    condition_input: usize,
    /// `[tokens, width]` of a condition.
    condition_shape: [usize; 2],
    /// `[history, 3, size, size]` of a context.
    context_shape: [usize; 4],
    contexts: Waiting<Received<u8>>,
    conditions: Waiting<Received<f32>>,
    /// Per input, whether it may be read once more past the cap (since the last clip taken).
    credit: Vec<bool>,
    ended: bool,
}

/// A message's payload, copied out of shared memory, and its header.
type Received<T> = (Vec<T>, TensorHeader);

/// Clips with both their inputs that the queue holds before it stops reading.
const MAX_READY: usize = crate::plan::BUFFER;

impl OnBackend for Job<'_> {
    type Output = Result<(), ServiceError>;

    fn run<B: Backend>(self, device: B::Device) -> Self::Output {
        let ctx = self.ctx;
        let dir = checkpoint_dir(ctx)?;
        let fail = |e: checkpoint::CheckpointError| ServiceError::Failed(e.to_string());
        let cfg = checkpoint::load_config(&dir)
            .map_err(fail)?
            .with_kernels(crate::backend::fast_settings(self.spec));
        let unet = checkpoint::load_module(cfg.unet.init::<B>(&device), &dir.join(Part::Unet.file_name()))
            .map_err(fail)?;
        let mut model = Model {
            schedule: Schedule::cosine(cfg.diffusion.timesteps),
            sampler: SamplerConfig {
                kind: ctx.config.sampler,
                steps: ctx.config.steps as usize,
                eta: ctx.config.eta,
            },
            seed: ctx.pipeline.run.seed,
            cfg,
            unet,
            device,
            graph: None,
        };
        let (h, sz, k, d) =
            (model.cfg.history, model.cfg.image_size, model.cfg.condition_tokens(), model.cfg.feature_dim);
        // Warm up on zeros, before subscribing (see `Context::ports`): with one denoising step,
        // or with the whole clip that a CUDA graph captures next.
        let warm = match ctx.config.cuda_graph {
            true => model.sampler,
            false => SamplerConfig { steps: 1, ..model.sampler },
        };
        model.predict(&vec![0u8; h * 3 * sz * sz], &vec![0.0; k * d], 0, warm, || {})?;
        if ctx.config.cuda_graph {
            model.graph = Some(capture_clip(&model)?);
        }
        let (inputs, mut outputs) = ctx.ports()?;
        let condition_input = inputs
            .index_of_kind(TopicKind::Condition)
            .ok_or_else(|| ServiceError::Failed("the sampler needs `condition` as an input".into()))?;
        let queue = Queue {
            condition_input,
            condition_shape: [k, d],
            context_shape: [h, 3, sz, sz],
            contexts: Waiting::new("context frames"),
            conditions: Waiting::new("a condition"),
            credit: vec![false; inputs.subs.len()],
            ended: false,
        };
        let mut s = Sampler { model, queue, output_ended: false };
        ctx.mark_ready()?;
        outputs.handshake(&inputs, &ctx.node)?;
        serve(&inputs, &mut outputs, &mut s)
    }
}

impl<B: Backend> Model<B> {
    /// The predicted frames of one clip, as its graph when there is one.
    fn predict(
        &mut self,
        context: &[u8],
        tokens: &[f32],
        clip: u64,
        sampler: SamplerConfig,
        mut between_steps: impl FnMut(),
    ) -> Result<Vec<u8>, ServiceError> {
        let c = &self.cfg;
        let (h, s) = (c.history, c.image_size);
        let context = TensorData::new(pixels_to_unit(context), [1, h, 3, s, s]);
        let tokens = TensorData::new(tokens.to_vec(), [1, c.condition_tokens(), c.feature_dim]);
        let mut noise = Noise::new(clip_seed(self.seed, clip));
        let x_t = noise.normal_data([1, c.horizon, 3, s, s]);
        let out = match &mut self.graph {
            Some(graph) => {
                let out = run_graph(graph, &[context, tokens, x_t])?;
                between_steps();
                out
            }
            None => sample_clip(
                &self.unet,
                c,
                Tensor::<B, 5>::from_data(context, &self.device),
                Tensor::<B, 3>::from_data(tokens, &self.device),
                Tensor::<B, 5>::from_data(x_t, &self.device),
                &self.schedule,
                sampler,
                &mut noise,
                between_steps,
            )
            .into_data(),
        };
        Ok(unit_to_pixels(&out.convert::<f32>().to_vec::<f32>().expect("f32 data")))
    }
}

/// Captures [`Model::predict`]'s sampling as a CUDA graph, on zeros (it has just run it).
#[cfg(feature = "cuda")]
fn capture_clip<B: Backend>(model: &Model<B>) -> Result<ClipGraph, ServiceError> {
    use std::any::Any;

    use crate::backend::Gpu;
    // `cuda_graph` is valid on CUDA devices only (`pipeline.toml`'s checks), where `B` is `Gpu`.
    let (Some(unet), Some(device)) = (
        (&model.unet as &dyn Any).downcast_ref::<UNet3d<Gpu>>(),
        (&model.device as &dyn Any).downcast_ref::<burn::backend::cuda::CudaDevice>(),
    ) else {
        return Err(ServiceError::Failed("`cuda_graph` needs a CUDA device".into()));
    };
    let c = &model.cfg;
    let (h, s) = (c.history, c.image_size);
    let graph = crate::cuda_graph::capture(device, |rec| {
        let context = rec.input::<5>(TensorData::zeros::<f32, _>([1, h, 3, s, s]));
        let tokens = rec.input::<3>(TensorData::zeros::<f32, _>([1, c.condition_tokens(), c.feature_dim]));
        let x_t = rec.input::<5>(TensorData::zeros::<f32, _>([1, c.horizon, 3, s, s]));
        // A deterministic sampler (checked with `cuda_graph`) draws no noise of its own.
        sample_clip(unet, c, context, tokens, x_t, &model.schedule, model.sampler, &mut Noise::new(0), || {})
    })
    .map_err(|e| ServiceError::Failed(e.to_string()))?;
    tracing::info!(nodes = graph.nodes(), steps = model.sampler.steps, "clips are sampled as a CUDA graph");
    Ok(graph)
}

#[cfg(not(feature = "cuda"))]
fn capture_clip<B: Backend>(_: &Model<B>) -> Result<ClipGraph, ServiceError> {
    Err(ServiceError::Failed("`cuda_graph` needs a build with `--features cuda`".into()))
}

#[cfg(feature = "cuda")]
fn run_graph(graph: &mut ClipGraph, inputs: &[TensorData]) -> Result<TensorData, ServiceError> {
    graph.run(inputs).map_err(|e| ServiceError::Failed(e.to_string()))
}

#[cfg(not(feature = "cuda"))]
fn run_graph(graph: &mut ClipGraph, _: &[TensorData]) -> Result<TensorData, ServiceError> {
    match *graph {}
}

impl Queue {
    /// Takes what waits on every input, until `cap` clips are ready: the conditions first, so
    /// that the context frames of every condition read, published before it, are read too.
    fn receive(&mut self, inputs: &Inputs, cap: usize) -> Result<(), ServiceError> {
        let first = self.condition_input;
        for i in std::iter::once(first).chain((0..inputs.subs.len()).filter(|&i| i != first)) {
            match &inputs.subs[i] {
                AnySubscriber::F32(sub) if i == self.condition_input => {
                    while let Some(r) = self.next(i, cap, sub)? {
                        inputs.note(&r, sub.topic());
                        let h = *r.header();
                        if h.is_end_of_stream() {
                            self.ended = true;
                        } else {
                            expect_shape(
                                sub.topic(),
                                &h,
                                &self.condition_shape,
                                "condition tokens x the feature width",
                            )?;
                            self.conditions.insert(h.clip_id, (r.payload().to_vec(), h));
                        }
                    }
                }
                AnySubscriber::U8(sub) => {
                    while let Some(r) = self.next(i, cap, sub)? {
                        inputs.note(&r, sub.topic());
                        let h = *r.header();
                        if !h.is_end_of_stream() {
                            expect_shape(
                                sub.topic(),
                                &h,
                                &self.context_shape,
                                "the model's context frames, RGB, at its image size",
                            )?;
                            self.contexts.insert(h.clip_id, (r.payload().to_vec(), h));
                        }
                    }
                }
                _ => {
                    return Err(ServiceError::Failed(
                        "the sampler reads `condition` (f32) and `video/context` (u8)".into(),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The next message of input `i`, while fewer than `cap` clips are ready or the input has
    /// its credit (then used up).
    fn next<T: Element>(
        &mut self,
        i: usize,
        cap: usize,
        sub: &TensorSubscriber<T>,
    ) -> Result<Option<Sample<T>>, ServiceError> {
        let past_cap = self.ready() >= cap;
        if past_cap && !self.credit[i] {
            return Ok(None);
        }
        let r = sub.receive()?;
        if past_cap && r.is_some() {
            self.credit[i] = false;
        }
        Ok(r)
    }

    /// The clips that have both their condition and their context.
    fn ready_clips(&self) -> impl Iterator<Item = u64> + '_ {
        self.conditions.clips().filter(|&c| self.contexts.contains(c))
    }

    fn ready(&self) -> usize {
        self.ready_clips().count()
    }

    /// The first ready clip, taken off the queue.
    fn take_ready(&mut self) -> Option<(u64, Received<f32>, Received<u8>)> {
        let clip = self.ready_clips().next()?;
        let ready = (clip, self.conditions.remove(clip)?, self.contexts.remove(clip)?);
        self.credit.fill(true);
        self.conditions.completed(clip);
        self.contexts.completed(clip);
        Some(ready)
    }
}

impl<B: Backend> Sampler<B> {
    /// Samples one clip and publishes its frames. Between denoising steps it keeps the
    /// statistics going and, if `read`, takes in what has arrived.
    fn sample(
        &mut self,
        (clip, (tokens, ch), (context, xh)): (u64, Received<f32>, Received<u8>),
        inputs: &Inputs,
        outputs: &mut Outputs,
        read: bool,
    ) -> Result<(), ServiceError> {
        let started = now_ns();
        let mut failed = None;
        let (queue, stats) = (&mut self.queue, &mut *outputs);
        let frames = self.model.predict(&context, &tokens, clip, self.model.sampler, || {
            if failed.is_none() {
                let received = if read { queue.receive(inputs, MAX_READY) } else { Ok(()) };
                failed = received.and_then(|()| stats.publish_stats_when_due(inputs).map(drop)).err();
            }
        })?;
        let c = &self.model.cfg;
        let mut h = TensorHeader::new(clip, DType::U8, &[c.horizon, 3, c.image_size, c.image_size]);
        h.inherit_stamps(&xh);
        h.inherit_stamps(&ch);
        h.modality_mask = ch.modality_mask;
        h.stamp_started(Stage::Sampler, started);
        h.stamp_finished(Stage::Sampler, now_ns());
        let AnyPublisher::U8(p) = &mut outputs.pubs[0] else {
            return Err(ServiceError::Failed("`video/predicted` must carry u8".into()));
        };
        p.publish(h, &frames)?;
        outputs.note_sent(0);
        outputs.note_stage(now_ns() - started);
        // The clip is out; an input that failed meanwhile ends the service now.
        failed.map_or(Ok(()), Err)
    }

    /// Once the conditions have ended and each has been sampled, ends the output too (once).
    ///
    /// It is called after the queue has read every input to the end or to its cap: once the
    /// conditions have ended, every clip's context frames, published before its condition, are
    /// in, and a condition still without them had them skipped on the way here.
    fn end_when_done(&mut self, outputs: &mut Outputs) -> Result<Flow, ServiceError> {
        if !(self.queue.ended && self.queue.ready() == 0) {
            return Ok(Flow::Continue);
        }
        if !self.queue.conditions.is_empty() {
            let clips: Vec<u64> = self.queue.conditions.clips().collect();
            tracing::warn!(
                ?clips,
                "conditions whose context frames never came (skipped upstream) are not sampled"
            );
        }
        if !self.output_ended {
            outputs.pubs[0].publish_end()?;
            self.output_ended = true;
        }
        Ok(Flow::Stop)
    }
}

/// One clip a wake-up: `serve` answers stop requests, signals and handshakes between clips.
impl<B: Backend> Handler for Sampler<B> {
    fn on_input(&mut self, inputs: &Inputs, outputs: &mut Outputs, _i: usize) -> Result<Flow, ServiceError> {
        self.queue.receive(inputs, MAX_READY)?;
        self.end_when_done(outputs)
    }

    fn next_timeout(&self) -> Option<Duration> {
        (self.queue.ready() > 0).then_some(Duration::ZERO)
    }

    fn on_timeout(&mut self, inputs: &Inputs, outputs: &mut Outputs) -> Result<Flow, ServiceError> {
        if let Some(clip) = self.queue.take_ready() {
            self.sample(clip, inputs, outputs, true)?;
        }
        self.queue.receive(inputs, MAX_READY)?;
        self.end_when_done(outputs)
    }

    /// Finishes every clip that reached it, in its queue and in its buffers, then reads nothing
    /// more: a sampler swapped out ends after those (at most [`MAX_READY`] and a buffer's worth),
    /// and one asked to finish once its upstream has ended has all the rest of the stream there.
    fn on_stop(&mut self, inputs: &Inputs, outputs: &mut Outputs) -> Result<(), ServiceError> {
        self.queue.receive(inputs, usize::MAX)?;
        while let Some(clip) = self.queue.take_ready() {
            self.sample(clip, inputs, outputs, false)?;
        }
        self.end_when_done(outputs).map(drop)
    }
}
