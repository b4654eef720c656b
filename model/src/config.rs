//! The simulator's configuration and its presets.
//!
//! The presets `tiny` (CPU tests: seconds), `small` (CPU demo: minutes) and `paper` (64x64,
//! base width 128, multipliers [1, 2, 3, 4], two residual blocks per level, attention at
//! 32/16/8 px) are saved configurations in `model/presets/`, not code branches.

use serde::{Deserialize, Serialize};
use shared_types::Modality;

use crate::diffusion::DiffusionConfig;
use crate::expert::ExpertConfig;
use crate::frame_encoder::FrameEncoderConfig;
use crate::fusion::FusionKind;
use crate::interaction::InteractionKind;
use crate::layers::Kernels;
use crate::video::unet::UNet3dConfig;

/// How the action features are learned (the paper's method, or a Table 2 baseline).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FeatureLearning {
    /// Channel-wise anchoring, fusion and interaction, trained through the video loss.
    #[default]
    Paper,
    /// ImageBind-style: each modality's feature is aligned to the frame feature of its frame
    /// by a contrastive InfoNCE loss.
    ImageBind,
    /// Mutex-style: the fused feature regresses the future frame features (L2).
    Mutex,
}

/// The weights of the training loss `L = λ1 L_VDM + λ2 L_SSL + λ3 L_NORM (+ λ4 L_align)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LossWeights {
    pub vdm: f64,
    pub ssl: f64,
    pub norm: f64,
    /// The baselines' alignment loss (InfoNCE or L2); unused by the paper's method.
    pub align: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimulatorConfig {
    pub preset: String,
    pub image_size: usize,
    /// Context frames of a clip.
    pub history: usize,
    /// Predicted frames of a clip.
    pub horizon: usize,
    /// Context frames the video model sees, `h(x)` (the last ones of the history).
    pub context_frames: usize,
    /// History action tokens in the condition, `h(x, a)` (0 = future actions only).
    pub action_history: usize,
    pub modalities: Vec<Modality>,
    /// Modalities whose experts read each frame relative to the present, the last context
    /// frame: `a_{k,m} − a_{t−1,m}` (empty: every reading as recorded, as in the paper). An
    /// expert sees one frame, so a turn read as an absolute pose is left for the UNet to
    /// difference; read as a change it is learnt far sooner (docs/BENCHMARKS.md, "Readings
    /// relative to the present"). A modality named here but not in `modalities` is ignored.
    #[serde(default)]
    pub relative_actions: Vec<Modality>,
    /// The anchor dimension `d`: frame features, projected action features, condition tokens.
    pub feature_dim: usize,
    pub expert: ExpertConfig,
    pub channel_attention: bool,
    pub fusion: FusionKind,
    pub interaction: InteractionKind,
    pub feature_learning: FeatureLearning,
    pub frame_encoder: FrameEncoderConfig,
    pub unet: UNet3dConfig,
    pub diffusion: DiffusionConfig,
    pub loss: LossWeights,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("unknown preset `{0}`; expected tiny, small or paper")]
    UnknownPreset(String),
    #[error("invalid model configuration: {0}")]
    Invalid(String),
    #[error("model configuration is not valid JSON: {0}")]
    Json(#[from] serde_json::Error),
}

const TINY: &str = include_str!("../presets/tiny.json");
const SMALL: &str = include_str!("../presets/small.json");
const PAPER: &str = include_str!("../presets/paper.json");

impl SimulatorConfig {
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        let text = match name {
            "tiny" => TINY,
            "small" => SMALL,
            "paper" => PAPER,
            other => return Err(ConfigError::UnknownPreset(other.into())),
        };
        let cfg: Self = serde_json::from_str(text)?;
        cfg.check()?;
        Ok(cfg)
    }

    /// The number of condition tokens fusion produces per clip.
    pub fn condition_tokens(&self) -> usize {
        self.action_history + self.horizon
    }

    /// Index of `m` in the model's modality order.
    pub fn modality_index(&self, m: Modality) -> Option<usize> {
        self.modalities.iter().position(|x| *x == m)
    }

    /// The implementation of the heavy operations: the UNet's, and the convolutions of the
    /// frame encoder and the tactile expert.
    pub fn with_kernels(mut self, k: Kernels) -> Self {
        self.unet.kernels = k;
        self
    }

    /// Checks that the parts agree with each other.
    pub fn check(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        let u = &self.unet;
        if self.modalities.is_empty() {
            return bad("`modalities` is empty; expected at least one".into());
        }
        if self.context_frames == 0 || self.context_frames > self.history {
            return bad(format!(
                "`context_frames` {} must be 1 to `history` ({})",
                self.context_frames, self.history
            ));
        }
        if self.relative_actions.contains(&Modality::Text) {
            return bad("`relative_actions` names `text`; an activity index has no difference".into());
        }
        if self.action_history > self.history {
            return bad(format!(
                "`action_history` {} exceeds `history` ({})",
                self.action_history, self.history
            ));
        }
        let pairs = [
            ("unet.image_size", u.image_size, "image_size", self.image_size),
            ("frame_encoder.image_size", self.frame_encoder.image_size, "image_size", self.image_size),
            ("unet.context_frames", u.context_frames, "context_frames", self.context_frames),
            ("unet.frames", u.frames, "horizon", self.horizon),
            ("unet.cond_dim", u.cond_dim, "feature_dim", self.feature_dim),
            ("frame_encoder.latent", self.frame_encoder.latent, "feature_dim", self.feature_dim),
            ("unet.cond_tokens", u.cond_tokens, "action_history + 1", self.action_history + 1),
        ];
        for (a, va, b, vb) in pairs {
            if va != vb {
                return bad(format!("`{a}` is {va} but `{b}` is {vb}; expected them equal"));
            }
        }
        u.check().map_err(ConfigError::Invalid)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_is_consistent() {
        for p in ["tiny", "small", "paper"] {
            let c = SimulatorConfig::preset(p).unwrap();
            assert_eq!(c.preset, p);
        }
        assert!(SimulatorConfig::preset("huge").is_err());
    }

    #[test]
    fn the_paper_preset_has_the_papers_video_model_size() {
        let c = SimulatorConfig::preset("paper").unwrap();
        assert_eq!((c.image_size, c.unet.base_channels, c.unet.layers_per_block), (64, 128, 2));
        assert_eq!(c.unet.channel_mults, vec![1, 2, 3, 4]);
        assert_eq!(c.unet.attention_resolutions, vec![32, 16, 8]);
        let n = c.unet.param_count();
        assert!((230_000_000..=280_000_000).contains(&n), "the UNet has {n} parameters");
    }

    #[test]
    fn inconsistent_parts_are_named() {
        let mut c = SimulatorConfig::preset("tiny").unwrap();
        c.unet.cond_dim += 1;
        let e = c.check().unwrap_err().to_string();
        assert!(e.contains("`unet.cond_dim`") && e.contains("`feature_dim`"), "{e}");
    }
}
