//! Checkpoints: one safetensors file per part, so each service loads only its own.

use shared_types::Modality;

/// The model configuration saved beside the parts.
pub const CONFIG_FILE: &str = "config.json";

/// A separately loadable part of the simulator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Part {
    /// Expert encoder, decoder and projection of one modality.
    Encoder(Modality),
    /// The frozen frame encoder that gives z_x.
    FrameEncoder,
    /// Fusion and interaction (the parameters they have, e.g. the concat ablation's projection).
    Fusion,
    /// The video diffusion UNet.
    Unet,
}

impl Part {
    pub fn file_name(self) -> String {
        match self {
            Part::Encoder(m) => format!("encoder_{m}.safetensors"),
            Part::FrameEncoder => "frame_encoder.safetensors".into(),
            Part::Fusion => "fusion.safetensors".into(),
            Part::Unet => "unet.safetensors".into(),
        }
    }
}
