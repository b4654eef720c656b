//! Named f32 tensors of a pretrained network's weight file (safetensors, or a PyTorch `.pth`),
//! taken one by one with the shape the network expects: a missing tensor or a wrong shape is an
//! error naming the file, the tensor and what was expected.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use burn::prelude::*;

use crate::checkpoint::CheckpointError;

/// Tensors by name: shape and values.
type Tensors = HashMap<String, (Vec<usize>, Vec<f32>)>;

pub struct WeightFile {
    pub file: PathBuf,
    tensors: Tensors,
}

impl WeightFile {
    /// Reads a safetensors file, or a PyTorch state dict when the name ends in `.pth` or `.pt`.
    pub fn open(file: &Path) -> Result<Self, CheckpointError> {
        if !file.is_file() {
            return Err(CheckpointError::Io {
                file: file.into(),
                source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
            });
        }
        let pytorch = matches!(file.extension().and_then(|e| e.to_str()), Some("pth" | "pt"));
        let tensors = if pytorch { read_pytorch(file)? } else { read_safetensors(file)? };
        Ok(Self { file: file.into(), tensors })
    }

    /// The tensor `name`, which must have `shape`.
    pub fn take(&mut self, name: &str, shape: &[usize]) -> Result<Vec<f32>, CheckpointError> {
        let (found, data) = self.tensors.remove(name).ok_or_else(|| CheckpointError::Missing {
            file: self.file.clone(),
            tensor: name.into(),
            expected: shape.to_vec(),
        })?;
        if found != shape {
            return Err(CheckpointError::Shape {
                file: self.file.clone(),
                tensor: name.into(),
                found,
                expected: shape.to_vec(),
            });
        }
        Ok(data)
    }

    /// [`WeightFile::take`] as a tensor on `device`.
    pub fn tensor<B: Backend, const D: usize>(
        &mut self,
        name: &str,
        shape: [usize; D],
        device: &B::Device,
    ) -> Result<Tensor<B, D>, CheckpointError> {
        let data = self.take(name, &shape)?;
        Ok(Tensor::from_data(TensorData::new(data, shape), device))
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }
}

fn read_safetensors(file: &Path) -> Result<Tensors, CheckpointError> {
    let bytes = std::fs::read(file).map_err(|source| CheckpointError::Io { file: file.into(), source })?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| CheckpointError::Corrupt { file: file.into(), cause: e.to_string() })?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(CheckpointError::DType {
                file: file.into(),
                tensor: name,
                found: format!("{:?}", view.dtype()),
            });
        }
        let data =
            view.data().chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))).collect();
        out.insert(name, (view.shape().to_vec(), data));
    }
    Ok(out)
}

fn read_pytorch(file: &Path) -> Result<Tensors, CheckpointError> {
    let reader = burn_store::pytorch::PytorchReader::new(file)
        .map_err(|e| CheckpointError::Corrupt { file: file.into(), cause: e.to_string() })?;
    let mut out = HashMap::new();
    for (name, snap) in reader.into_tensors() {
        let data = snap.to_data().map_err(|e| CheckpointError::Corrupt {
            file: file.into(),
            cause: format!("tensor `{name}`: {e:?}"),
        })?;
        let shape = data.shape.to_vec();
        let values = data.convert::<f32>().to_vec::<f32>().map_err(|e| CheckpointError::Corrupt {
            file: file.into(),
            cause: format!("tensor `{name}`: {e:?}"),
        })?;
        out.insert(name, (shape, values));
    }
    Ok(out)
}
