//! Loading a `pipeline.toml`: the checks of `shared_types::pipeline`, then the checks that need
//! the file system (binaries, the clip dataset, the checkpoint parts each service loads).
//! Relative paths are resolved against the directory of the pipeline file.

use std::path::{Path, PathBuf};

use shared_types::pipeline::{self, Pipeline, PipelineError, Problems, Seg, ServiceKind};

/// The checkpoint files a service of `kind` loads (the encoder's depends on its modality).
pub fn checkpoint_parts(kind: ServiceKind, modality: Option<shared_types::Modality>) -> Vec<String> {
    let mut parts = vec![model::checkpoint::CONFIG_FILE.to_string()];
    match kind {
        ServiceKind::Encoder => {
            if let Some(m) = modality {
                parts.push(model::checkpoint::Part::Encoder(m).file_name());
            }
        }
        ServiceKind::Fusion => {
            parts.push(model::checkpoint::Part::FrameEncoder.file_name());
            parts.push(model::checkpoint::Part::Fusion.file_name());
        }
        ServiceKind::Sampler => parts.push(model::checkpoint::Part::Unet.file_name()),
        _ => return Vec::new(),
    }
    parts
}

/// Reads, parses and checks `path`; every problem is reported at once.
pub fn load(path: &Path) -> Result<Pipeline, PipelineError> {
    let shown = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| PipelineError {
        file: shown.clone(),
        problems: vec![pipeline::Problem {
            path: "(file)".into(),
            line: None,
            message: format!("cannot read the file: {e}"),
        }],
    })?;
    let mut p = pipeline::parse(&shown, &text)?;
    let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
    resolve_paths(&mut p, &base);
    let mut problems = Problems::new(&text);
    check_files(&p, &mut problems);
    problems.into_result(&shown, p)
}

fn resolve(base: &Path, p: &mut PathBuf) {
    if p.is_relative() {
        *p = base.join(&*p);
    }
}

fn resolve_paths(p: &mut Pipeline, base: &Path) {
    for path in [&mut p.run.data, &mut p.run.checkpoint, &mut p.run.report].into_iter().flatten() {
        resolve(base, path);
    }
    for s in &mut p.services {
        for path in [&mut s.binary, &mut s.checkpoint, &mut s.output, &mut s.replay].into_iter().flatten() {
            resolve(base, path);
        }
        if let Some(w) = &mut s.weights {
            if w.as_os_str() == "default" {
                *w = crate::weights::default_dir();
            } else {
                resolve(base, w);
            }
        }
    }
}

fn is_executable(path: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    path.metadata().map(|m| m.is_file() && m.permissions().mode() & 0o111 != 0).unwrap_or(false)
}

fn check_files(p: &Pipeline, problems: &mut Problems) {
    use Seg::{Index, Key};
    let needs_data = p.enabled().any(|s| s.kind == ServiceKind::Ingest);
    match &p.run.data {
        Some(data) if needs_data && !data.is_file() => problems.push(
            &[Key("run"), Key("data")],
            format!(
                "clip dataset `{}` does not exist; expected a file written by `mmsim synth` or `mmsim prepare`",
                data.display()
            ),
        ),
        None if needs_data => problems.push(
            &[Key("run")],
            "an ingest service is declared but `data` is not set; expected the path of a clip dataset",
        ),
        _ => {}
    }
    for s in p.enabled() {
        let i = s.index;
        if let Some(bin) = &s.binary
            && !is_executable(bin)
        {
            problems.push(
                &[Key("service"), Index(i), Key("binary")],
                format!("`{}` is not an executable file; expected a built `mmsim`", bin.display()),
            );
        }
        if !s.kind.needs_checkpoint() {
            continue;
        }
        let (dir, at) = match (&s.checkpoint, &p.run.checkpoint) {
            (Some(d), _) => (d, vec![Key("service"), Index(i), Key("checkpoint")]),
            (None, Some(d)) => (d, vec![Key("run"), Key("checkpoint")]),
            (None, None) => {
                problems.push(
                    &[Key("service"), Index(i), Key("kind")],
                    format!("a {} loads part of a checkpoint, but no `checkpoint` is set in `[run]` or in the service", s.kind),
                );
                continue;
            }
        };
        // A checkpoint trained on some modalities has no encoder for the others: say so.
        // (Only encoders read the checkpoint's configuration here.)
        if s.kind == ServiceKind::Encoder
            && let Some(m) = s.modality
            && let Ok(cfg) = model::checkpoint::load_config(dir)
            && !cfg.modalities.contains(&m)
        {
            let names: Vec<&str> = cfg.modalities.iter().map(|m| m.name()).collect();
            problems.push(
                &[Key("service"), Index(i), Key("modality")],
                format!(
                    "the checkpoint `{}` was trained without `{m}` (its modalities: {}); expected `enabled = false` for `{}`, or a checkpoint trained with `{m}`",
                    dir.display(),
                    names.join(", "),
                    s.name
                ),
            );
            continue;
        }
        for part in checkpoint_parts(s.kind, s.modality) {
            let file = dir.join(&part);
            if !file.is_file() {
                problems.push(
                    &at,
                    format!(
                        "model file `{}` (needed by `{}`) does not exist; expected a checkpoint written by `mmsim train`",
                        file.display(),
                        s.name
                    ),
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::Modality;

    /// An encoder for a modality the checkpoint was not trained on is refused with the reason,
    /// the checkpoint's modalities and the fix.
    #[test]
    fn an_encoder_the_checkpoint_was_not_trained_with_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = model::config::SimulatorConfig::preset("tiny").unwrap();
        cfg.modalities = vec![Modality::HandPose, Modality::BodyPose];
        std::fs::create_dir(dir.path().join("ckpt")).unwrap();
        model::checkpoint::save_config(&cfg, &dir.path().join("ckpt")).unwrap();
        let file = dir.path().join("pipeline.toml");
        std::fs::write(
            &file,
            "[run]\ncheckpoint = \"ckpt\"\n\n[[service]]\nname = \"source\"\nkind = \"pattern-source\"\noutputs = [\"sensor/emg\"]\nshapes = [[12, 16]]\n\n[[service]]\nname = \"encoder-emg\"\nkind = \"encoder\"\nmodality = \"emg\"\ninputs = [\"sensor/emg\"]\noutputs = [\"feature/emg\"]\n",
        )
        .unwrap();
        let err = load(&file).unwrap_err().to_string();
        assert!(
            err.contains("`service[1].modality`: the checkpoint `")
                && err.contains("ckpt` was trained without `emg` (its modalities: hand_pose, body_pose); expected `enabled = false` for `encoder-emg`"),
            "{err}"
        );
        assert!(!err.contains("does not exist"), "one problem, not two: {err}");
    }
}
