//! The whole simulator: experts and projections per modality, anchoring, fusion, interaction,
//! the frozen frame encoder and the video UNet, with the training loss (§2.3) and sampling.
//!
//! Time runs over the clip's `T = history + horizon` frames. Frame `t < history` is context.
//! Condition tokens are the interaction features `y'_t` of the last `action_history` context
//! frames and of every predicted frame; predicted frame `k` attends to the history tokens and
//! its own token.

use burn::prelude::*;
use burn::tensor::activation::log_softmax;
use shared_types::Modality;

use crate::anchor::{anchor, channel_attention};
use crate::config::{FeatureLearning, SimulatorConfig};
use crate::diffusion::{Noise, SamplerConfig, Schedule, q_sample, sample};
use crate::expert::{ModalityEncoder, modality_encoder_params, ssl_loss};
use crate::frame_encoder::FrameEncoder;
use crate::fusion::{Fusion, fusion_params};
use crate::interaction::{InteractionKind, interact, norm_loss};
use crate::video::unet::UNet3d;

#[derive(Module, Debug)]
pub struct Simulator<B: Backend> {
    /// One per modality, in the order of `config.modalities`.
    pub encoders: Vec<ModalityEncoder<B>>,
    pub fusion: Fusion<B>,
    pub frame_encoder: FrameEncoder<B>,
    pub unet: UNet3d<B>,
    #[module(skip)]
    pub config: SimulatorConfig,
}

impl SimulatorConfig {
    pub fn init<B: Backend>(&self, device: &B::Device) -> Simulator<B> {
        if let Err(e) = self.check() {
            panic!("{e}");
        }
        // Every convolution as the UNet's: the frame encoder's and the tactile expert's kept
        // burn's direct kernel on the GPU, 4 % of a profiled training step (docs/BENCHMARKS.md).
        let k = self.unet.kernels;
        Simulator {
            encoders: self
                .modalities
                .iter()
                .map(|m| {
                    ModalityEncoder::new(*m, &self.expert, self.feature_dim, device).with_conv_kernels(k)
                })
                .collect(),
            fusion: Fusion::new(self.fusion, self.modalities.len(), self.feature_dim, device),
            frame_encoder: self.frame_encoder.init(device).with_conv_kernels(k),
            unet: self.unet.init(device),
            config: self.clone(),
        }
    }

    /// Parameters per part, counted without allocating: (experts, fusion, frame encoder, UNet).
    pub fn param_counts(&self) -> [usize; 4] {
        [
            self.modalities.iter().map(|m| modality_encoder_params(*m, &self.expert, self.feature_dim)).sum(),
            fusion_params(self.fusion, self.modalities.len(), self.feature_dim),
            self.frame_encoder.param_count(),
            self.unet.param_count(),
        ]
    }
}

/// A training or evaluation batch.
#[derive(Clone)]
pub struct Batch<B: Backend> {
    /// `[B, T, 3, H, W]` in [-1, 1].
    pub frames: Tensor<B, 5>,
    /// Normalized signals `[B, T, D_m]`, in the order of `config.modalities`.
    pub signals: Vec<Tensor<B, 3>>,
    /// `[B, M]`: which modalities are present.
    pub present: Tensor<B, 2, Bool>,
}

impl<B: Backend> Batch<B> {
    /// `b` clips of random frames (uniform in [-1, 1]) and signals (standard normal), every
    /// modality present, from the backend's generator: for tests and benchmarks.
    pub fn random(cfg: &SimulatorConfig, b: usize, device: &B::Device) -> Self {
        use burn::tensor::Distribution;
        let (t, s, m) = (cfg.history + cfg.horizon, cfg.image_size, cfg.modalities.len());
        Self {
            frames: Tensor::random([b, t, 3, s, s], Distribution::Uniform(-1.0, 1.0), device),
            signals: cfg
                .modalities
                .iter()
                .map(|m| Tensor::random([b, t, m.frame_dim()], Distribution::Normal(0.0, 1.0), device))
                .collect(),
            present: Tensor::from_bool(TensorData::new(vec![true; b * m], [b, m]), device),
        }
    }

    /// Clips in the batch.
    pub fn len(&self) -> usize {
        self.frames.dims()[0]
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The batches' clips, in order.
    pub fn cat(parts: &[Self]) -> Self {
        let m = parts.first().map_or(0, |p| p.signals.len());
        Self {
            frames: Tensor::cat(parts.iter().map(|p| p.frames.clone()).collect(), 0),
            signals: (0..m)
                .map(|i| Tensor::cat(parts.iter().map(|p| p.signals[i].clone()).collect(), 0))
                .collect(),
            present: Tensor::cat(parts.iter().map(|p| p.present.clone()).collect(), 0),
        }
    }

    /// The clips `range` of the batch.
    pub fn slice(&self, range: std::ops::Range<usize>) -> Self {
        Self {
            frames: self.frames.clone().slice(s![range.clone(), .., .., .., ..]),
            signals: self.signals.iter().map(|x| x.clone().slice(s![range.clone(), .., ..])).collect(),
            present: self.present.clone().slice(s![range, ..]),
        }
    }
}

/// The loss and its parts.
pub struct Losses<B: Backend> {
    pub total: Tensor<B, 1>,
    pub vdm: Tensor<B, 1>,
    pub ssl: Tensor<B, 1>,
    pub norm: Tensor<B, 1>,
    pub align: Tensor<B, 1>,
}

/// What fusion hands to the sampler.
pub struct Conditioning<B: Backend> {
    /// `[B, action_history + horizon, d]`.
    pub tokens: Tensor<B, 3>,
    /// The fused feature before interaction, `[B, T, d]`.
    pub fused: Tensor<B, 3>,
    /// `y'_t` for every frame, `[B, T, d]`.
    pub interaction: Tensor<B, 3>,
}

impl<B: Backend> Simulator<B> {
    /// Encodes modality `index` for every frame; the reconstruction comes with the expert input
    /// it reconstructs (see [`expert_input`]).
    ///
    /// # Shapes
    /// - `signal`: `[B, T, D_m]` → projected `[B, T, d]`, reconstruction and input `[B·T, D_m]`
    pub fn encode(&self, index: usize, signal: Tensor<B, 3>) -> (Tensor<B, 3>, Option<[Tensor<B, 2>; 2]>) {
        let [b, t, dm] = signal.dims();
        let input = expert_input(&self.config, self.config.modalities[index], signal).reshape([b * t, dm]);
        let out = self.encoders[index].forward(input.clone());
        let d = self.config.feature_dim;
        (out.projected.reshape([b, t, d]), out.reconstruction.map(|r| [r, input]))
    }

    /// `z_x` of frames from the frozen frame encoder.
    pub fn frame_features(&self, frames: Tensor<B, 5>) -> Tensor<B, 3> {
        frame_features(&self.frame_encoder, &self.config, frames)
    }

    /// Anchoring, fusion and interaction (see [`condition`]).
    pub fn condition(
        &self,
        features: Tensor<B, 4>,
        present: Tensor<B, 2, Bool>,
        history: Tensor<B, 3>,
    ) -> Conditioning<B> {
        condition(&self.fusion, &self.config, features, present, history)
    }

    /// One denoising step's v-prediction (see [`denoise`]).
    pub fn denoise(
        &self,
        noisy: Tensor<B, 5>,
        context: Tensor<B, 5>,
        t: &[i64],
        tokens: Tensor<B, 3>,
    ) -> Tensor<B, 5> {
        denoise(&self.unet, &self.config, noisy, context, t, tokens)
    }

    /// `L = λ1 L_VDM + λ2 L_SSL + λ3 L_NORM`, plus a baseline's alignment loss (§2.3), at
    /// uniformly drawn timesteps.
    pub fn loss(&self, batch: &Batch<B>, schedule: &Schedule, noise: &mut Noise) -> Losses<B> {
        let b = batch.frames.dims()[0];
        let ts = noise.timesteps(b, schedule.len());
        self.loss_at(batch, schedule, noise, &ts)
    }

    /// The loss at the given timesteps, one per clip.
    pub fn loss_at(&self, batch: &Batch<B>, schedule: &Schedule, noise: &mut Noise, ts: &[i64]) -> Losses<B> {
        let c = &self.config;
        let device = batch.frames.device();
        let [b, t, _, hh, ww] = batch.frames.dims();
        let h = c.history;
        let z_x = self.frame_features(batch.frames.clone());

        let mut projected = Vec::with_capacity(c.modalities.len());
        let mut ssl = Tensor::<B, 1>::zeros([1], &device);
        let mut decoders = 0;
        for (i, signal) in batch.signals.iter().enumerate() {
            let (p, rec) = self.encode(i, signal.clone());
            if let Some([rec, input]) = rec {
                ssl = ssl + ssl_loss(rec, input);
                decoders += 1;
            }
            projected.push(p);
        }
        let ssl = ssl / decoders.max(1) as f32;
        let features = Tensor::stack::<4>(projected.clone(), 2);
        let cond = self.condition(features, batch.present.clone(), z_x.clone().slice(s![.., 0..h, ..]));

        // L_NORM on every frame with a predecessor.
        let norm = if c.interaction == InteractionKind::None {
            Tensor::zeros([1], &device)
        } else {
            let delta = z_x.clone().slice(s![.., 1..t, ..]) - z_x.clone().slice(s![.., 0..t - 1, ..]);
            norm_loss(cond.interaction.clone().slice(s![.., 1..t, ..]), delta)
        };

        let align = match c.feature_learning {
            FeatureLearning::Paper => Tensor::zeros([1], &device),
            FeatureLearning::ImageBind => {
                let losses: Vec<_> =
                    projected.iter().map(|p| info_nce(p.clone(), z_x.clone(), 0.07)).collect();
                Tensor::cat(losses, 0).mean()
            }
            FeatureLearning::Mutex => (cond.fused.clone().slice(s![.., h..t, ..])
                - z_x.clone().slice(s![.., h..t, ..]))
            .square()
            .mean(),
        };

        // L_VDM: v-prediction with min-SNR weights, uniform timesteps.
        let x0 = batch.frames.clone().slice(s![.., h..t, .., .., ..]);
        let context = batch.frames.clone().slice(s![.., 0..h, .., .., ..]);
        let eps = noise.normal::<B, 5>([b, t - h, 3, hh, ww], &device);
        let (x_t, v) = q_sample(schedule, x0, eps, ts);
        let pred = self.denoise(x_t, context, ts, cond.tokens);
        let weights: Vec<f32> =
            ts.iter().map(|&t| schedule.min_snr_weight(t, c.diffusion.min_snr_gamma) as f32).collect();
        let weights = Tensor::<B, 1>::from_floats(weights.as_slice(), &device);
        let per_sample = (pred - v).square().reshape([b, (t - h) * 3 * hh * ww]).mean_dim(1).reshape([b]);
        let vdm = (per_sample * weights).mean();

        let w = &c.loss;
        let total = vdm.clone() * w.vdm as f32
            + ssl.clone() * w.ssl as f32
            + norm.clone() * w.norm as f32
            + align.clone() * w.align as f32;
        Losses { total, vdm, ssl, norm, align }
    }

    /// The whole model on `batch`'s context frames and signals: encoders, anchoring, fusion and
    /// interaction, then the sampler. Output `[B, horizon, 3, H, W]` in [-1, 1].
    pub fn predict(
        &self,
        batch: &Batch<B>,
        schedule: &Schedule,
        cfg: SamplerConfig,
        noise: &mut Noise,
    ) -> Tensor<B, 5> {
        let h = self.config.history;
        let context = batch.frames.clone().slice(s![.., 0..h, .., .., ..]);
        let features: Vec<_> =
            batch.signals.iter().enumerate().map(|(i, x)| self.encode(i, x.clone()).0).collect();
        let cond = self.condition(
            Tensor::stack::<4>(features, 2),
            batch.present.clone(),
            self.frame_features(context.clone()),
        );
        self.sample(context, cond.tokens, schedule, cfg, noise)
    }

    /// Samples the predicted frames of a clip (see [`sample_clip`]).
    pub fn sample(
        &self,
        context: Tensor<B, 5>,
        tokens: Tensor<B, 3>,
        schedule: &Schedule,
        cfg: SamplerConfig,
        noise: &mut Noise,
    ) -> Tensor<B, 5> {
        let x_t = noise.normal(clip_shape(&self.config, &context), &context.device());
        sample_clip(&self.unet, &self.config, context, tokens, x_t, schedule, cfg, noise, || {})
    }
}

// The stages below are free functions of the parts they use, so each service holds only its
// own part: fusion the frame encoder and fusion, the sampler the UNet.

/// `z_x` of frames from the frozen frame encoder.
///
/// # Shapes
/// - `frames`: `[B, T, 3, H, W]` → `[B, T, d]`
pub fn frame_features<B: Backend>(
    fe: &FrameEncoder<B>,
    c: &SimulatorConfig,
    frames: Tensor<B, 5>,
) -> Tensor<B, 3> {
    let [b, t, ch, h, w] = frames.dims();
    let z = fe.encode(frames.reshape([b * t, ch, h, w])).detach();
    z.reshape([b, t, c.feature_dim])
}

/// What modality `m`'s expert reads of a clip's signal: the signal itself, or for a modality in
/// `relative_actions` each frame's reading minus the present's (the last context frame).
///
/// # Shapes
/// - `signal`: `[B, T, D_m]` → `[B, T, D_m]`
pub fn expert_input<B: Backend>(c: &SimulatorConfig, m: Modality, signal: Tensor<B, 3>) -> Tensor<B, 3> {
    if !c.relative_actions.contains(&m) {
        return signal;
    }
    let [b, t, dm] = signal.dims();
    let present = signal.clone().slice(s![.., c.history - 1..c.history, ..]);
    signal - present.expand([b, t, dm])
}

/// Anchoring, fusion and interaction.
///
/// # Shapes
/// - `features`: `[B, T, M, d]` projected modality features
/// - `present`: `[B, M]`
/// - `history`: `[B, history, d]`, `z_x` of the context frames
pub fn condition<B: Backend>(
    fusion: &Fusion<B>,
    c: &SimulatorConfig,
    features: Tensor<B, 4>,
    present: Tensor<B, 2, Bool>,
    history: Tensor<B, 3>,
) -> Conditioning<B> {
    let [b, t, m, d] = features.dims();
    let h = c.history;
    // The anchor averages the context frames the video model sees.
    let seen = history.clone().slice(s![.., h - c.context_frames..h, ..]);
    let anchor = anchor(seen);
    let z = if c.channel_attention {
        channel_attention(anchor.clone(), features.reshape([b, t * m, d])).reshape([b, t, m, d])
    } else {
        features
    };
    let fused = fusion.forward(z, present);
    // Context tokens meet their own frame; predicted tokens meet the anchor.
    let normals = Tensor::cat(vec![history, anchor.reshape([b, 1, d]).expand([b, t - h, d])], 1);
    let interaction = interact(c.interaction, fused.clone(), normals);
    let tokens = interaction.clone().slice(s![.., h - c.action_history..t, ..]);
    Conditioning { tokens, fused, interaction }
}

/// The tokens each predicted frame attends to: the history tokens and its own.
///
/// # Shapes
/// - `tokens`: `[B, h_a + F, d]` → `[B, F, h_a + 1, d]`
pub fn tokens_per_frame<B: Backend>(c: &SimulatorConfig, tokens: Tensor<B, 3>) -> Tensor<B, 4> {
    let [b, _, d] = tokens.dims();
    let (ha, f) = (c.action_history, c.horizon);
    let own = tokens.clone().slice(s![.., ha..ha + f, ..]).reshape([b, f, 1, d]);
    if ha == 0 {
        return own;
    }
    let hist = tokens.slice(s![.., 0..ha, ..]).reshape([b, 1, ha, d]).expand([b, f, ha, d]);
    Tensor::cat(vec![hist, own], 2)
}

/// One denoising step's v-prediction; the model sees the last `context_frames` of the history.
///
/// # Shapes
/// - `noisy`: `[B, F, 3, H, W]`, `context`: `[B, history, 3, H, W]`, `tokens`: `[B, h_a + F, d]`
pub fn denoise<B: Backend>(
    unet: &UNet3d<B>,
    c: &SimulatorConfig,
    noisy: Tensor<B, 5>,
    context: Tensor<B, 5>,
    t: &[i64],
    tokens: Tensor<B, 3>,
) -> Tensor<B, 5> {
    let device = noisy.device();
    let tv: Vec<f32> = t.iter().map(|&x| x as f32).collect();
    let t = Tensor::<B, 1>::from_floats(tv.as_slice(), &device);
    let h = context.dims()[1];
    let seen = context.slice(s![.., h - c.context_frames..h, .., .., ..]);
    unet.forward(noisy, seen, t, tokens_per_frame(c, tokens))
}

/// The shape of a clip's predicted frames, and of the noise its sampling starts from.
pub fn clip_shape<B: Backend>(c: &SimulatorConfig, context: &Tensor<B, 5>) -> [usize; 5] {
    let [b, _, _, h, w] = context.dims();
    [b, c.horizon, 3, h, w]
}

/// Samples the predicted frames of a clip from the noise `x_t` ([`clip_shape`]);
/// `between_steps` runs after each denoising step (the sampler service reads its inputs there,
/// so nothing waits for it a whole clip).
///
/// # Shapes
/// - `context`: `[B, history, 3, H, W]` in [-1, 1], `tokens`: `[B, h_a + F, d]`
/// - `x_t` and the output: `[B, F, 3, H, W]`, the output in [-1, 1]
#[allow(clippy::too_many_arguments)]
pub fn sample_clip<B: Backend>(
    unet: &UNet3d<B>,
    c: &SimulatorConfig,
    context: Tensor<B, 5>,
    tokens: Tensor<B, 3>,
    x_t: Tensor<B, 5>,
    schedule: &Schedule,
    cfg: SamplerConfig,
    noise: &mut Noise,
    mut between_steps: impl FnMut(),
) -> Tensor<B, 5> {
    let b = context.dims()[0];
    sample(schedule, cfg, x_t, noise, |x, t| {
        let v = denoise(unet, c, x, context.clone(), &vec![t; b], tokens.clone());
        between_steps();
        v
    })
}

/// InfoNCE between action features and frame features of the same frame (in-batch negatives),
/// the ImageBind-style alignment of Table 2.
///
/// # Shapes
/// - `a`, `z`: `[B, T, d]` → `[1]`
pub fn info_nce<B: Backend>(a: Tensor<B, 3>, z: Tensor<B, 3>, temperature: f32) -> Tensor<B, 1> {
    let [b, t, d] = a.dims();
    let n = b * t;
    let unit = |x: Tensor<B, 3>| {
        let x = x.reshape([n, d]);
        x.clone() / x.square().sum_dim(1).sqrt().clamp_min(1e-6)
    };
    let logits = unit(a).matmul(unit(z).transpose()) / temperature;
    let device = logits.device();
    let eye = Tensor::<B, 2>::eye(n, &device);
    let forward = -(log_softmax(logits.clone(), 1) * eye.clone()).sum_dim(1).mean();
    let backward = -(log_softmax(logits.transpose(), 1) * eye).sum_dim(1).mean();
    (forward + backward) / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TestBackend;
    use burn::tensor::Distribution;

    #[test]
    fn the_kernels_reach_the_frame_encoders_and_the_tactile_experts_convolutions() {
        use crate::expert::{Decoder, Encoder};
        use crate::layers::{ConvMode, Kernels};
        let k = Kernels { conv: ConvMode::Gemm, ..Kernels::default() };
        let c = SimulatorConfig::preset("tiny").unwrap().with_kernels(k);
        let m = c.init::<TestBackend>(&Default::default());
        let tactile = c.modality_index(Modality::HandForce).expect("the tiny preset has hand force");
        let e = &m.encoders[tactile];
        let (Encoder::Tactile(enc), Some(Decoder::Tactile(dec))) = (&e.encoder, &e.decoder) else {
            panic!("hand force has no tactile expert and decoder");
        };
        let fe = &m.frame_encoder;
        let convs: Vec<_> = [&fe.down, &fe.up, &enc.convs, &dec.convs].into_iter().flatten().collect();
        assert_eq!(convs.len(), 2 * (c.frame_encoder.image_size / 4).trailing_zeros() as usize + 2 + 6);
        assert!(convs.iter().all(|conv| conv.mode == ConvMode::Gemm));
    }

    #[test]
    fn a_relative_modality_reads_the_change_since_the_present() {
        let mut c = SimulatorConfig::preset("tiny").unwrap();
        c.relative_actions = vec![Modality::BodyPose];
        c.check().unwrap();
        let device = Default::default();
        let (t, dm) = (c.history + c.horizon, Modality::BodyPose.frame_dim());
        let x = Tensor::<TestBackend, 3>::random([2, t, dm], Distribution::Normal(0.0, 1.0), &device);
        let offset = Tensor::<TestBackend, 3>::random([2, 1, dm], Distribution::Normal(0.0, 5.0), &device);
        let moved = x.clone() + offset.expand([2, t, dm]);
        let rel = expert_input(&c, Modality::BodyPose, x.clone());
        // Where the wearer stands is gone; how they move since the present is all that is left.
        rel.clone().into_data().assert_approx_eq::<f32>(
            &expert_input(&c, Modality::BodyPose, moved.clone()).into_data(),
            burn::tensor::Tolerance::absolute(1e-5),
        );
        let present = rel.clone().slice(s![.., c.history - 1..c.history, ..]);
        assert_eq!(present.abs().max().into_scalar(), 0.0);
        let step = rel.slice(s![.., c.history..c.history + 1, ..]);
        let expected = x.clone().slice(s![.., c.history..c.history + 1, ..])
            - x.clone().slice(s![.., c.history - 1..c.history, ..]);
        step.into_data()
            .assert_approx_eq::<f32>(&expected.into_data(), burn::tensor::Tolerance::absolute(1e-5));
        // A modality not named reads as recorded.
        let hands_dim = Modality::HandPose.frame_dim();
        let hands =
            Tensor::<TestBackend, 3>::random([2, t, hands_dim], Distribution::Normal(0.0, 1.0), &device);
        assert_eq!(expert_input(&c, Modality::HandPose, hands.clone()).into_data(), hands.into_data());
    }

    #[test]
    fn relative_actions_must_name_a_modality_with_a_difference() {
        let mut c = SimulatorConfig::preset("tiny").unwrap();
        c.relative_actions = vec![Modality::Text];
        let e = c.check().unwrap_err().to_string();
        assert!(e.contains("`relative_actions`") && e.contains("`text`"), "{e}");
    }
}
