//! Expert encoders `f_m` and decoders `d_m`, one pair per modality (paper §2.1, appendix
//! "Network Architecture Detail"), and the projection of each expert feature to the anchor
//! dimension `d`.
//!
//! - MLP expert: four linear layers, GELU, hidden and output 128, dropout 0.1, batch norm in the
//!   first two layers. The decoder mirrors it.
//! - Hand force (two 32 x 32 pressure maps): a small conv encoder and decoder, as the issue
//!   allows, with the same output width.
//! - Text: a learned embedding of the activity, or a fixed table loaded from a file; it has no
//!   decoder (nothing to reconstruct).
//! - Projection: MLP `[in, 512, 768, d]`, GELU, batch norm after the first layer.
//! - A paired sensor is one modality: both hands' poses, both arms' EMG and both gloves' maps go
//!   into one expert, as the paper's tables remove a modality's both sides together (the
//!   official code has an expert per side, seven in all).
//!
//! Derived from MMVidSim `src/video/models/model_modules.py`. NOTE: the official experts apply
//! batch norm to the input too and use QuickGELU; mmsim follows the paper's text.

use burn::module::Param;
use burn::nn::{BatchNorm, BatchNormConfig, Dropout, DropoutConfig};
use burn::prelude::*;
use burn::tensor::activation::gelu;
use serde::{Deserialize, Serialize};
use shared_types::Modality;

use crate::layers::{Conv2d, Dense, Kernels, conv_params, dense_params};

/// Sizes of the experts and projections.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExpertConfig {
    /// Hidden and output width of the experts (128 in the paper).
    pub width: usize,
    pub dropout: f64,
    /// Hidden widths of the projection MLP (`[512, 768]` in the paper).
    pub projection_hidden: [usize; 2],
    /// Activity vocabulary size, for the text modality.
    pub vocabulary: usize,
}

/// Linear, then (optionally) batch norm, GELU and dropout.
#[derive(Module, Debug)]
pub struct MlpLayer<B: Backend> {
    pub linear: Dense<B>,
    pub norm: Option<BatchNorm<B>>,
    pub dropout: Option<Dropout>,
    pub activation: bool,
}

impl<B: Backend> MlpLayer<B> {
    fn new(d_in: usize, d_out: usize, norm: bool, act: bool, dropout: f64, device: &B::Device) -> Self {
        Self {
            linear: Dense::new(d_in, d_out, true, device),
            norm: norm.then(|| BatchNormConfig::new(d_out).init(device)),
            dropout: (dropout > 0.0).then(|| DropoutConfig::new(dropout).init()),
            activation: act,
        }
    }

    /// # Shapes
    /// - `x`: `[N, d_in]` → `[N, d_out]`
    fn forward(&self, x: Tensor<B, 2>) -> Tensor<B, 2> {
        let mut x = self.linear.forward(x);
        if let Some(n) = &self.norm {
            x = n.forward(x);
        }
        if self.activation {
            x = gelu(x);
        }
        if let Some(d) = &self.dropout {
            x = d.forward(x);
        }
        x
    }
}

/// A stack of [`MlpLayer`]s.
#[derive(Module, Debug)]
pub struct Mlp<B: Backend> {
    pub layers: Vec<MlpLayer<B>>,
}

impl<B: Backend> Mlp<B> {
    /// `widths = [in, h1, ..., out]`; `norm[i]` puts batch norm after layer `i`; every layer but
    /// the last is followed by GELU (and dropout).
    fn new(widths: &[usize], norm: &[bool], dropout: f64, device: &B::Device) -> Self {
        let n = widths.len() - 1;
        let layers = (0..n)
            .map(|i| {
                let last = i + 1 == n;
                MlpLayer::new(
                    widths[i],
                    widths[i + 1],
                    norm[i],
                    !last,
                    if last { 0.0 } else { dropout },
                    device,
                )
            })
            .collect();
        Self { layers }
    }

    pub fn forward(&self, mut x: Tensor<B, 2>) -> Tensor<B, 2> {
        for l in &self.layers {
            x = l.forward(x);
        }
        x
    }
}

const MLP_NORM: [bool; 4] = [true, true, false, false];
// The decoder mirrors the encoder: batch norm after its two hidden layers nearest the signal,
// none on the reconstruction itself (which would tie each clip's output to its batch's).
const DECODER_NORM: [bool; 4] = [false, true, true, false];
const PROJECTION_NORM: [bool; 3] = [true, false, false];

/// The conv expert for the two 32 x 32 tactile maps: three stride-2 convolutions to 4 x 4,
/// then a linear layer to the expert width; its decoder mirrors it with nearest upsampling.
#[derive(Module, Debug)]
pub struct TactileEncoder<B: Backend> {
    pub convs: Vec<Conv2d<B>>,
    pub head: Dense<B>,
}

/// Channels of the tactile convolutions for an expert of `width`: 2 maps in, `width` at 4x4.
fn tactile_channels(width: usize) -> [usize; 4] {
    [2, (width / 4).max(1), (width / 2).max(1), width]
}

impl<B: Backend> TactileEncoder<B> {
    fn new(width: usize, device: &B::Device) -> Self {
        let ch = tactile_channels(width);
        let convs = (0..3).map(|i| Conv2d::new(ch[i], ch[i + 1], 3, 2, device)).collect();
        Self { convs, head: Dense::new(width * 16, width, true, device) }
    }

    fn forward(&self, x: Tensor<B, 2>) -> Tensor<B, 2> {
        let n = x.dims()[0];
        let mut h = x.reshape([n, 2, 32, 32]);
        for c in &self.convs {
            h = gelu(c.forward(h));
        }
        let w = h.dims()[1];
        self.head.forward(h.reshape([n, w * 16]))
    }
}

#[derive(Module, Debug)]
pub struct TactileDecoder<B: Backend> {
    pub head: Dense<B>,
    pub convs: Vec<Conv2d<B>>,
}

impl<B: Backend> TactileDecoder<B> {
    fn new(width: usize, device: &B::Device) -> Self {
        let ch = tactile_channels(width);
        let convs = (0..3).rev().map(|i| Conv2d::new(ch[i + 1], ch[i], 3, 1, device)).collect();
        Self { head: Dense::new(width, width * 16, true, device), convs }
    }

    fn forward(&self, z: Tensor<B, 2>) -> Tensor<B, 2> {
        let n = z.dims()[0];
        let w = self.head.weight.dims()[1] / 16;
        let mut h = gelu(self.head.forward(z)).reshape([n, w, 4, 4]);
        let last = self.convs.len() - 1;
        for (i, c) in self.convs.iter().enumerate() {
            h = crate::video::upsample2x(h);
            h = c.forward(h);
            if i != last {
                h = gelu(h);
            }
        }
        h.reshape([n, 2048])
    }
}

/// The expert of one modality.
#[derive(Module, Debug)]
pub enum Encoder<B: Backend> {
    Mlp(Mlp<B>),
    Tactile(TactileEncoder<B>),
    /// A learned embedding table `[vocabulary, width]`.
    Text(Param<Tensor<B, 2>>),
}

// One decoder per encoder service, so the size of the tactile variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Decoder<B: Backend> {
    Mlp(Mlp<B>),
    Tactile(TactileDecoder<B>),
}

/// Everything one encoder service loads: the expert, its decoder and its projection.
#[derive(Module, Debug)]
pub struct ModalityEncoder<B: Backend> {
    pub encoder: Encoder<B>,
    pub decoder: Option<Decoder<B>>,
    pub projection: Mlp<B>,
}

/// Output of a modality encoder for a batch of frames.
pub struct Encoded<B: Backend> {
    /// Expert feature `z_{t,m}`, `[N, width]`.
    pub expert: Tensor<B, 2>,
    /// Projected feature in the anchor space, `[N, d]`.
    pub projected: Tensor<B, 2>,
    /// Reconstruction `d_m(f_m(a))`, `[N, D_m]`, for modalities with a decoder.
    pub reconstruction: Option<Tensor<B, 2>>,
}

impl<B: Backend> ModalityEncoder<B> {
    pub fn new(m: Modality, cfg: &ExpertConfig, d: usize, device: &B::Device) -> Self {
        let w = cfg.width;
        let dim = m.frame_dim();
        let (encoder, decoder) = match m {
            Modality::HandForce => (
                Encoder::Tactile(TactileEncoder::new(w, device)),
                Some(Decoder::Tactile(TactileDecoder::new(w, device))),
            ),
            Modality::Text => (
                Encoder::Text(
                    burn::nn::Initializer::Normal { mean: 0.0, std: 1.0 }.init([cfg.vocabulary, w], device),
                ),
                None,
            ),
            _ => (
                Encoder::Mlp(Mlp::new(&[dim, w, w, w, w], &MLP_NORM, cfg.dropout, device)),
                Some(Decoder::Mlp(Mlp::new(&[w, w, w, w, dim], &DECODER_NORM, cfg.dropout, device))),
            ),
        };
        let [h1, h2] = cfg.projection_hidden;
        let projection = Mlp::new(&[w, h1, h2, d], &PROJECTION_NORM, 0.0, device);
        Self { encoder, decoder, projection }
    }

    /// Its convolutions (the tactile expert's and decoder's) computed as `k` says (see
    /// [`Conv2d::with_kernels`]).
    pub fn with_conv_kernels(mut self, k: Kernels) -> Self {
        let set = |convs: Vec<Conv2d<B>>| convs.into_iter().map(|c| c.with_kernels(k)).collect();
        if let Encoder::Tactile(t) = &mut self.encoder {
            t.convs = set(std::mem::take(&mut t.convs));
        }
        if let Some(Decoder::Tactile(t)) = &mut self.decoder {
            t.convs = set(std::mem::take(&mut t.convs));
        }
        self
    }

    /// Encodes a batch of single-frame signals.
    ///
    /// # Shapes
    /// - `signal`: `[N, D_m]` (normalized; the text modality's activity index as a float)
    pub fn forward(&self, signal: Tensor<B, 2>) -> Encoded<B> {
        let expert = match &self.encoder {
            Encoder::Mlp(mlp) => mlp.forward(signal),
            Encoder::Tactile(t) => t.forward(signal),
            Encoder::Text(table) => {
                let n = signal.dims()[0];
                let idx = signal.reshape([n]).int();
                table.val().select(0, idx)
            }
        };
        let reconstruction = self.decoder.as_ref().map(|d| match d {
            Decoder::Mlp(mlp) => mlp.forward(expert.clone()),
            Decoder::Tactile(t) => t.forward(expert.clone()),
        });
        let projected = self.projection.forward(expert.clone());
        Encoded { expert, projected, reconstruction }
    }
}

fn layer_params(d_in: usize, d_out: usize, norm: bool) -> usize {
    dense_params(d_in, d_out, true) + if norm { 4 * d_out } else { 0 }
}

fn mlp_params(widths: &[usize], norm: &[bool]) -> usize {
    (0..widths.len() - 1).map(|i| layer_params(widths[i], widths[i + 1], norm[i])).sum()
}

fn tactile_encoder_params(width: usize) -> usize {
    let ch = tactile_channels(width);
    (0..3).map(|i| conv_params(ch[i], ch[i + 1], 3)).sum::<usize>() + dense_params(width * 16, width, true)
}

fn tactile_decoder_params(width: usize) -> usize {
    let ch = tactile_channels(width);
    dense_params(width, width * 16, true) + (0..3).map(|i| conv_params(ch[i + 1], ch[i], 3)).sum::<usize>()
}

/// Parameters of a [`ModalityEncoder`] (batch-norm running statistics included, as burn
/// counts them), from its configuration alone.
pub fn modality_encoder_params(m: Modality, cfg: &ExpertConfig, d: usize) -> usize {
    let w = cfg.width;
    let dim = m.frame_dim();
    let [h1, h2] = cfg.projection_hidden;
    let (enc, dec) = match m {
        Modality::HandForce => (tactile_encoder_params(w), tactile_decoder_params(w)),
        Modality::Text => (cfg.vocabulary * w, 0),
        _ => (mlp_params(&[dim, w, w, w, w], &MLP_NORM), mlp_params(&[w, w, w, w, dim], &DECODER_NORM)),
    };
    enc + dec + mlp_params(&[w, h1, h2, d], &PROJECTION_NORM)
}

/// `L_SSL = ‖d_m(f_m(a)) − a‖²` (§2.1), the mean over frames and dimensions; the training loss
/// averages it over the modalities that have a decoder, so its weight does not grow with them.
pub fn ssl_loss<B: Backend>(reconstruction: Tensor<B, 2>, signal: Tensor<B, 2>) -> Tensor<B, 1> {
    (reconstruction - signal).square().mean()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TestBackend;

    fn cfg() -> ExpertConfig {
        ExpertConfig { width: 16, dropout: 0.1, projection_hidden: [24, 20], vocabulary: 21 }
    }

    #[test]
    fn every_modality_encodes_to_the_anchor_width_and_counts_its_parameters() {
        let device = Default::default();
        for m in Modality::ALL {
            let enc = ModalityEncoder::<TestBackend>::new(m, &cfg(), 12, &device);
            assert_eq!(enc.num_params(), modality_encoder_params(m, &cfg(), 12), "{m}");
            let x = if m == Modality::Text {
                Tensor::<TestBackend, 2>::from_floats([[3.0], [20.0], [0.0]], &device)
            } else {
                Tensor::random([3, m.frame_dim()], burn::tensor::Distribution::Normal(0.0, 1.0), &device)
            };
            let out = enc.forward(x);
            assert_eq!(out.projected.dims(), [3, 12], "{m}");
            assert_eq!(out.expert.dims(), [3, 16], "{m}");
            if let Some(r) = out.reconstruction {
                assert_eq!(r.dims(), [3, m.frame_dim()], "{m}");
            }
        }
    }
}
