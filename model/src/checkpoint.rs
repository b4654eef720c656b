//! Checkpoints: the model configuration and one safetensors file per part, so each service
//! loads only its own part (an encoder service its modality's expert, fusion the frame encoder
//! and fusion, the sampler the UNet).
//!
//! Loading checks every tensor against the module it is loaded into before anything is
//! applied: a missing tensor, an unexpected one, a wrong shape or dtype, and a truncated or
//! corrupt file each give an error naming the file and the tensor.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn_store::{ModuleSnapshot, SafetensorsStore};
use shared_types::Modality;

use crate::config::SimulatorConfig;
use crate::simulator::Simulator;

/// The model configuration saved beside the parts.
pub const CONFIG_FILE: &str = "config.json";

/// A separately loadable part of the simulator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Part {
    /// Expert encoder, decoder and projection of one modality.
    Encoder(Modality),
    /// The frozen frame encoder that gives z_x.
    FrameEncoder,
    /// Fusion and interaction (the parameters they have, e.g. the concat ablation's layer).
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

    /// Every part of a model with `modalities`.
    pub fn all(modalities: &[Modality]) -> Vec<Part> {
        let mut v: Vec<Part> = modalities.iter().map(|m| Part::Encoder(*m)).collect();
        v.extend([Part::FrameEncoder, Part::Fusion, Part::Unet]);
        v
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("cannot read checkpoint `{}`", .file.display())]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("checkpoint `{}` is truncated or not a safetensors file: {cause}", .file.display())]
    Corrupt { file: PathBuf, cause: String },
    #[error("checkpoint `{}` has no tensor `{tensor}`; expected one of shape {expected:?} (is it a checkpoint of another model configuration?)", .file.display())]
    Missing { file: PathBuf, tensor: String, expected: Vec<usize> },
    #[error("checkpoint `{}`: tensor `{tensor}` has shape {found:?}; expected {expected:?}", .file.display())]
    Shape { file: PathBuf, tensor: String, found: Vec<usize>, expected: Vec<usize> },
    #[error("checkpoint `{}`: tensor `{tensor}` is {found}; expected F32", .file.display())]
    DType { file: PathBuf, tensor: String, found: String },
    #[error("checkpoint `{}` holds tensor `{tensor}`, which this model does not have; expected a checkpoint of the same configuration", .file.display())]
    Unexpected { file: PathBuf, tensor: String },
    #[error("checkpoint `{}`: {cause}", .file.display())]
    Store { file: PathBuf, cause: String },
    #[error("model configuration `{}`: {cause}", .file.display())]
    Config { file: PathBuf, cause: String },
}

/// Writes `module` to `path` (through a temporary file, so a crash leaves the old file whole).
pub fn save_module<B: Backend, M: Module<B> + ModuleSnapshot<B>>(
    module: &M,
    path: &Path,
) -> Result<(), CheckpointError> {
    let tmp = path.with_extension("safetensors.tmp");
    let mut store = SafetensorsStore::from_file(&tmp).overwrite(true);
    module
        .save_into(&mut store)
        .map_err(|e| CheckpointError::Store { file: path.into(), cause: e.to_string() })?;
    std::fs::rename(&tmp, path).map_err(|source| CheckpointError::Io { file: path.into(), source })
}

/// Loads `path` into `module`, after checking every tensor against it.
pub fn load_module<B: Backend, M: Module<B> + ModuleSnapshot<B>>(
    mut module: M,
    path: &Path,
) -> Result<M, CheckpointError> {
    let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io { file: path.into(), source })?;
    {
        let file = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| CheckpointError::Corrupt { file: path.into(), cause: e.to_string() })?;
        let mut expected: Vec<(String, Vec<usize>)> =
            module.collect(None, None, false).iter().map(|s| (s.full_path(), s.shape.to_vec())).collect();
        expected.sort();
        for (name, shape) in &expected {
            let t = file.tensor(name).map_err(|_| CheckpointError::Missing {
                file: path.into(),
                tensor: name.to_string(),
                expected: shape.clone(),
            })?;
            if t.shape() != shape.as_slice() {
                return Err(CheckpointError::Shape {
                    file: path.into(),
                    tensor: name.to_string(),
                    found: t.shape().to_vec(),
                    expected: shape.clone(),
                });
            }
            if t.dtype() != safetensors::Dtype::F32 {
                return Err(CheckpointError::DType {
                    file: path.into(),
                    tensor: name.to_string(),
                    found: format!("{:?}", t.dtype()),
                });
            }
        }
        let mut names: Vec<String> = file.names().into_iter().map(String::from).collect();
        names.sort();
        if let Some(extra) =
            names.iter().find(|n| expected.binary_search_by(|(e, _)| e.as_str().cmp(n)).is_err())
        {
            return Err(CheckpointError::Unexpected { file: path.into(), tensor: extra.clone() });
        }
    }
    let mut store = SafetensorsStore::from_bytes(Some(bytes));
    module
        .load_from(&mut store)
        .map_err(|e| CheckpointError::Store { file: path.into(), cause: e.to_string() })?;
    Ok(module)
}

pub fn save_config(cfg: &SimulatorConfig, dir: &Path) -> Result<(), CheckpointError> {
    let file = dir.join(CONFIG_FILE);
    let text = serde_json::to_string_pretty(cfg).expect("serializable");
    std::fs::write(&file, text).map_err(|source| CheckpointError::Io { file, source })
}

pub fn load_config(dir: &Path) -> Result<SimulatorConfig, CheckpointError> {
    let file = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&file)
        .map_err(|source| CheckpointError::Io { file: file.clone(), source })?;
    let cfg: SimulatorConfig = serde_json::from_str(&text)
        .map_err(|e| CheckpointError::Config { file: file.clone(), cause: e.to_string() })?;
    cfg.check().map_err(|e| CheckpointError::Config { file, cause: e.to_string() })?;
    Ok(cfg)
}

impl<B: Backend> Simulator<B> {
    /// Saves every part and the configuration into `dir`.
    pub fn save(&self, dir: &Path) -> Result<(), CheckpointError> {
        std::fs::create_dir_all(dir).map_err(|source| CheckpointError::Io { file: dir.into(), source })?;
        save_config(&self.config, dir)?;
        for (i, m) in self.config.modalities.iter().enumerate() {
            save_module(&self.encoders[i], &dir.join(Part::Encoder(*m).file_name()))?;
        }
        save_module(&self.frame_encoder, &dir.join(Part::FrameEncoder.file_name()))?;
        save_module(&self.fusion, &dir.join(Part::Fusion.file_name()))?;
        save_module(&self.unet, &dir.join(Part::Unet.file_name()))
    }

    /// Loads the parts in `parts` from `dir` into a model built from its saved configuration;
    /// the other parts keep their initial values (a service loads only its own).
    pub fn load_parts(dir: &Path, parts: &[Part], device: &B::Device) -> Result<Self, CheckpointError> {
        let cfg = load_config(dir)?;
        Self::load_parts_into(cfg.init(device), dir, parts)
    }

    pub fn load_parts_into(mut sim: Self, dir: &Path, parts: &[Part]) -> Result<Self, CheckpointError> {
        for part in parts {
            let file = dir.join(part.file_name());
            match part {
                Part::Encoder(m) => {
                    let i = sim.config.modality_index(*m).ok_or_else(|| CheckpointError::Config {
                        file: dir.join(CONFIG_FILE),
                        cause: format!("the model has no `{m}` encoder"),
                    })?;
                    let enc = sim.encoders.remove(i);
                    sim.encoders.insert(i, load_module(enc, &file)?);
                }
                Part::FrameEncoder => sim.frame_encoder = load_module(sim.frame_encoder, &file)?,
                Part::Fusion => sim.fusion = load_module(sim.fusion, &file)?,
                Part::Unet => sim.unet = load_module(sim.unet, &file)?,
            }
        }
        Ok(sim)
    }

    /// Loads every part.
    pub fn load(dir: &Path, device: &B::Device) -> Result<Self, CheckpointError> {
        let cfg = load_config(dir)?;
        let parts = Part::all(&cfg.modalities);
        Self::load_parts_into(cfg.init(device), dir, &parts)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TestBackend;
    use crate::diffusion::Noise;

    fn tiny() -> Simulator<TestBackend> {
        SimulatorConfig::preset("tiny").unwrap().init(&Default::default())
    }

    fn outputs(sim: &Simulator<TestBackend>) -> Vec<f32> {
        let d = Default::default();
        let c = &sim.config;
        // The crate's own generator: burn's is shared with the tests running beside this one.
        let mut noise = Noise::new(5);
        let x = noise.normal::<TestBackend, 2>([3, c.modalities[0].frame_dim()], &d);
        let enc = sim.encoders[0].forward(x).projected;
        let frames = noise.normal::<TestBackend, 4>([2, 3, c.image_size, c.image_size], &d);
        let z = sim.frame_encoder.encode(frames);
        enc.into_data()
            .to_vec::<f32>()
            .unwrap()
            .into_iter()
            .chain(z.into_data().to_vec::<f32>().unwrap())
            .collect()
    }

    #[test]
    fn save_then_load_gives_identical_outputs() {
        let dir = tempfile::tempdir().unwrap();
        let sim = tiny();
        sim.save(dir.path()).unwrap();
        let back = Simulator::<TestBackend>::load(dir.path(), &Default::default()).unwrap();
        assert_eq!(outputs(&sim), outputs(&back));
        assert_eq!(sim.num_params(), back.num_params());
    }

    #[test]
    fn a_truncated_checkpoint_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        tiny().save(dir.path()).unwrap();
        let f = dir.path().join(Part::Unet.file_name());
        let bytes = std::fs::read(&f).unwrap();
        std::fs::write(&f, &bytes[..bytes.len() / 2]).unwrap();
        let e = Simulator::<TestBackend>::load(dir.path(), &Default::default()).err().unwrap().to_string();
        assert!(e.contains("unet.safetensors` is truncated or not a safetensors file"), "{e}");
        std::fs::write(&f, b"not a checkpoint").unwrap();
        let e = Simulator::<TestBackend>::load(dir.path(), &Default::default()).err().unwrap().to_string();
        assert!(e.contains("unet.safetensors` is truncated or not a safetensors file"), "{e}");
    }

    #[test]
    fn a_mismatched_checkpoint_names_the_tensor() {
        let dir = tempfile::tempdir().unwrap();
        tiny().save(dir.path()).unwrap();
        // The UNet of a wider model in place of the tiny one.
        let mut wide = SimulatorConfig::preset("tiny").unwrap();
        wide.unet.base_channels *= 2;
        let unet = wide.unet.init::<TestBackend>(&Default::default());
        save_module(&unet, &dir.path().join(Part::Unet.file_name())).unwrap();
        let e = Simulator::<TestBackend>::load(dir.path(), &Default::default()).err().unwrap().to_string();
        assert!(e.contains("unet.safetensors`: tensor `") && e.contains("has shape"), "{e}");
        // An encoder file of another modality is missing this one's tensors.
        let emg = dir.path().join(Part::Encoder(Modality::Emg).file_name());
        std::fs::copy(dir.path().join(Part::Encoder(Modality::HandForce).file_name()), &emg).unwrap();
        let e = Simulator::<TestBackend>::load_parts(
            dir.path(),
            &[Part::Encoder(Modality::Emg)],
            &Default::default(),
        )
        .err()
        .unwrap()
        .to_string();
        assert!(
            e.contains("encoder_emg.safetensors` has no tensor `decoder.Mlp.layers.0.linear.bias`"),
            "{e}"
        );
    }

    #[test]
    fn a_bad_configuration_file_is_named() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(CONFIG_FILE), "{\"preset\": 3}").unwrap();
        let e = load_config(dir.path()).unwrap_err().to_string();
        assert!(e.contains("config.json`: invalid type"), "{e}");
    }
}
