//! Clips as model inputs: u8 frames to [-1, 1], normalized signals in the model's modality
//! order, the present-modality mask. Ingest's wire format and the trainer's batches use the
//! same conversions.

use burn::prelude::*;
use model::config::SimulatorConfig;
use model::simulator::Batch;

use crate::data::DataError;
use crate::data::clips::{Clip, ClipDataset};

/// u8 pixels to [-1, 1].
pub fn pixels_to_unit(p: &[u8]) -> Vec<f32> {
    p.iter().map(|&v| v as f32 / 127.5 - 1.0).collect()
}

/// [-1, 1] to u8 pixels (rounded, clamped).
pub fn unit_to_pixels(v: &[f32]) -> Vec<u8> {
    v.iter().map(|&x| ((x.clamp(-1.0, 1.0) + 1.0) * 127.5).round() as u8).collect()
}

/// Checks that a dataset can feed a model: same frame size and clip length, every modality there.
pub fn check_compatible(data: &ClipDataset, cfg: &SimulatorConfig) -> Result<(), DataError> {
    let g = data.geometry;
    let bad = |message: String| Err(DataError::Invalid { file: data.path.clone(), message });
    if g.height != cfg.image_size || g.width != cfg.image_size {
        return bad(format!(
            "frames are {}x{} but the `{}` model takes {}x{}; prepare the data with `--size {}`",
            g.width, g.height, cfg.preset, cfg.image_size, cfg.image_size, cfg.image_size
        ));
    }
    if g.history != cfg.history || g.horizon != cfg.horizon {
        return bad(format!(
            "clips are {} + {} frames but the model takes {} + {}; prepare with `--history {} --horizon {}`",
            g.history, g.horizon, cfg.history, cfg.horizon, cfg.history, cfg.horizon
        ));
    }
    if let Some(m) = cfg.modalities.iter().find(|m| !data.modalities.contains(m)) {
        return bad(format!(
            "the model uses `{m}`, which the dataset does not have (it has {:?})",
            data.modalities
        ));
    }
    Ok(())
}

/// Builds a batch from normalized clips; `present[i][m]` shows modality `m` to clip `i`.
pub fn batch<B: Backend>(
    clips: &[Clip],
    cfg: &SimulatorConfig,
    present: &[Vec<bool>],
    device: &B::Device,
) -> Batch<B> {
    let (b, t, s) = (clips.len(), cfg.history + cfg.horizon, cfg.image_size);
    let px: Vec<f32> = clips.iter().flat_map(|c| pixels_to_unit(&c.frames)).collect();
    let frames = Tensor::from_data(TensorData::new(px, [b, t, 3, s, s]), device);
    let signals = cfg
        .modalities
        .iter()
        .map(|m| {
            let v: Vec<f32> = clips.iter().flat_map(|c| c.signals[m].iter().copied()).collect();
            Tensor::from_data(TensorData::new(v, [b, t, m.frame_dim()]), device)
        })
        .collect();
    let mask: Vec<bool> = present.iter().flatten().copied().collect();
    let present = Tensor::from_bool(TensorData::new(mask, [b, cfg.modalities.len()]), device);
    Batch { frames, signals, present }
}
