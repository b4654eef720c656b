//! The tensor sizes of a run, read from its clip dataset and its checkpoint.

use anyhow::{Context as _, Result};
use shared_types::pipeline::{Pipeline, ServiceKind};

use crate::data::clips::ClipDataset;
use crate::plan::Geometry;

/// The geometry the pipeline's model topics need, or `None` when it has none.
pub fn of_pipeline(p: &Pipeline) -> Result<Option<Geometry>> {
    let uses_clips = p.enabled().any(|s| s.kind == ServiceKind::Ingest);
    let checkpoint = p
        .enabled()
        .find(|s| s.kind.needs_checkpoint())
        .and_then(|s| s.checkpoint.clone().or_else(|| p.run.checkpoint.clone()));
    if !uses_clips && checkpoint.is_none() {
        return Ok(None);
    }
    let mut g = Geometry { history: 0, horizon: 0, height: 0, width: 0, feature_dim: 0, condition_tokens: 0 };
    if let Some(data) = &p.run.data {
        let ds = ClipDataset::open(data)?;
        g.history = ds.geometry.history;
        g.horizon = ds.geometry.horizon;
        g.height = ds.geometry.height;
        g.width = ds.geometry.width;
    }
    if let Some(dir) = checkpoint {
        let cfg = model::checkpoint::load_config(&dir)
            .with_context(|| format!("checkpoint `{}`", dir.display()))?;
        if g.height == 0 {
            g.history = cfg.history;
            g.horizon = cfg.horizon;
            g.height = cfg.image_size;
            g.width = cfg.image_size;
        }
        g.feature_dim = cfg.feature_dim;
        g.condition_tokens = cfg.condition_tokens();
        if let Some(data) = &p.run.data {
            let ds = ClipDataset::open(data)?;
            crate::batches::check_compatible(&ds, &cfg)?;
        }
    }
    Ok(Some(g))
}
