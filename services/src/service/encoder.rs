//! `encoder`: one modality's expert encoder and projection. Reads `sensor/<m>` (`[T, D_m]`),
//! writes `feature/<m>` (`[T, d]`). It loads only its own part of the checkpoint.

use burn::prelude::*;
use model::checkpoint::{self, Part};
use model::config::SimulatorConfig;
use model::expert::ModalityEncoder;
use model::simulator::expert_input;
use shared_types::{DType, Modality, ModalityMask, Stage, TensorHeader};

use super::{Context, Flow, Handler, Inputs, Outputs, ServiceError, expect_shape, serve};
use crate::backend::{OnBackend, dispatch};
use crate::transport::{AnyPublisher, AnySubscriber, now_ns};

/// The checkpoint directory a model service loads from.
pub fn checkpoint_dir(ctx: &Context) -> Result<std::path::PathBuf, ServiceError> {
    ctx.config
        .checkpoint
        .clone()
        .or_else(|| ctx.pipeline.run.checkpoint.clone())
        .ok_or_else(|| ServiceError::Failed(format!("`{}` needs a checkpoint", ctx.config.name)))
}

/// The device a model service runs on.
pub fn device_of(ctx: &Context) -> Result<crate::backend::DeviceSpec, ServiceError> {
    ctx.config.device.parse().map_err(ServiceError::Failed)
}

pub fn run(ctx: &Context) -> Result<(), ServiceError> {
    let spec = device_of(ctx)?;
    dispatch(spec, Job { ctx }).map_err(|e| ServiceError::Failed(e.to_string()))?
}

struct Job<'c> {
    ctx: &'c Context,
}

impl OnBackend for Job<'_> {
    type Output = Result<(), ServiceError>;

    fn run<B: Backend>(self, device: B::Device) -> Self::Output {
        let ctx = self.ctx;
        let m =
            ctx.config.modality.ok_or_else(|| ServiceError::Failed("an encoder needs `modality`".into()))?;
        let dir = checkpoint_dir(ctx)?;
        let cfg = checkpoint::load_config(&dir).map_err(|e| ServiceError::Failed(e.to_string()))?;
        if cfg.modality_index(m).is_none() {
            return Err(ServiceError::Failed(format!(
                "the checkpoint `{}` has no `{m}` encoder",
                dir.display()
            )));
        }
        let encoder = ModalityEncoder::<B>::new(m, &cfg.expert, cfg.feature_dim, &device);
        let encoder = checkpoint::load_module(encoder, &dir.join(Part::Encoder(m).file_name()))
            .map_err(|e| ServiceError::Failed(e.to_string()))?;
        let mut handler = Encoder { encoder, cfg, m, device, ended: false };
        // Warm up (kernels, allocations) before subscribing (see `Context::ports`).
        let t = handler.cfg.history + handler.cfg.horizon;
        let _ = handler.encode(vec![0.0; t * m.frame_dim()], t);
        let (inputs, mut outputs) = ctx.ports()?;
        ctx.mark_ready()?;
        outputs.handshake(&inputs, &ctx.node)?;
        serve(&inputs, &mut outputs, &mut handler)
    }
}

struct Encoder<B: Backend> {
    encoder: ModalityEncoder<B>,
    cfg: SimulatorConfig,
    m: Modality,
    device: B::Device,
    ended: bool,
}

impl<B: Backend> Encoder<B> {
    fn encode(&self, signal: Vec<f32>, t: usize) -> Vec<f32> {
        let dm = self.m.frame_dim();
        let x = Tensor::<B, 3>::from_data(TensorData::new(signal, [1, t, dm]), &self.device);
        let x = expert_input(&self.cfg, self.m, x).reshape([t, dm]);
        let out = self.encoder.forward(x).projected;
        out.into_data().convert::<f32>().to_vec::<f32>().expect("f32 data")
    }
}

impl<B: Backend> Handler for Encoder<B> {
    fn on_input(&mut self, inputs: &Inputs, outputs: &mut Outputs, i: usize) -> Result<Flow, ServiceError> {
        let AnySubscriber::F32(sub) = &inputs.subs[i] else {
            return Err(ServiceError::Failed("the sensor topic must carry f32".into()));
        };
        let AnyPublisher::F32(publisher) = &mut outputs.pubs[0] else {
            return Err(ServiceError::Failed("the feature topic must carry f32".into()));
        };
        let mut stages = Vec::new();
        while let Some(r) = sub.receive()? {
            inputs.note(&r, sub.topic());
            let h = *r.header();
            if h.is_end_of_stream() {
                publisher.publish(h, &[0.0])?;
                self.ended = true;
                continue;
            }
            let t = self.cfg.history + self.cfg.horizon;
            let expected: Vec<usize> =
                std::iter::once(t).chain(self.m.frame_shape().iter().copied()).collect();
            expect_shape(sub.topic(), &h, &expected, "frames of a clip x the modality's layout a frame")?;
            // A clip whose signal is not finite has no feature: fusion fuses it without this
            // modality, as if the sensor had dropped out, and the mask records it.
            if let Some(k) = r.payload().iter().position(|x| !x.is_finite()) {
                let (frame, value) = (k / self.m.frame_dim(), k % self.m.frame_dim());
                tracing::error!(
                    topic = sub.topic(),
                    clip = h.clip_id,
                    frame,
                    value,
                    "a non-finite value; the clip gets no feature from this modality"
                );
                continue;
            }
            let started = now_ns();
            let feature = self.encode(r.payload().to_vec(), t);
            let mut out = TensorHeader::new(h.clip_id, DType::F32, &[t, self.cfg.feature_dim]);
            out.modality = self.m.code();
            out.modality_mask = ModalityMask::EMPTY.with(self.m).bits();
            out.inherit_stamps(&h);
            out.stamp_started(Stage::Encoder, started);
            out.stamp_finished(Stage::Encoder, now_ns());
            publisher.publish(out, &feature)?;
            stages.push(now_ns() - started);
        }
        for s in stages {
            outputs.note_sent(0);
            outputs.note_stage(s);
        }
        Ok(if self.ended { Flow::Stop } else { Flow::Continue })
    }
}
