//! The tensor sizes of a run, read from its clip dataset and checkpoint.

use anyhow::{Result, bail};
use shared_types::pipeline::{Pipeline, ServiceKind};

use crate::plan::Geometry;

/// The geometry the pipeline's model topics need, or `None` when it has none.
pub fn of_pipeline(p: &Pipeline) -> Result<Option<Geometry>> {
    let needs = p.enabled().any(|s| {
        !matches!(
            s.kind,
            ServiceKind::PatternSource
                | ServiceKind::Relay
                | ServiceKind::PatternSink
                | ServiceKind::Recorder
        )
    });
    if !needs {
        return Ok(None);
    }
    bail!("model pipelines are not available in this build yet")
}
