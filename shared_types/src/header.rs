//! The tensor header that travels in front of every payload in shared memory.

use iceoryx2::prelude::*;

use crate::modality::ModalityMask;

/// Version of the wire format: [`TensorHeader`]'s layout and the meaning of its fields.
///
/// Bump it on any change to the header. It is part of the header's iceoryx2 type name and of each
/// topic's attributes, so a process built with another version cannot open a topic (it gets a
/// clear error) instead of reading garbage.
pub const SCHEMA_VERSION: u32 = 1;

/// The iceoryx2 type name of [`TensorHeader`]; it carries [`SCHEMA_VERSION`].
pub const HEADER_TYPE_NAME: &str = "mmsim.TensorHeader.v1";

/// Largest tensor rank a header can describe.
pub const MAX_RANK: usize = 6;

/// Element type of a payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u32)]
pub enum DType {
    U8 = 1,
    I32 = 2,
    F32 = 3,
}

impl DType {
    pub const ALL: [DType; 3] = [DType::U8, DType::I32, DType::F32];

    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|d| *d as u32 == code)
    }

    pub fn name(self) -> &'static str {
        match self {
            DType::U8 => "u8",
            DType::I32 => "i32",
            DType::F32 => "f32",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|d| d.name() == name)
    }

    pub fn size_bytes(self) -> usize {
        match self {
            DType::U8 => 1,
            DType::I32 | DType::F32 => 4,
        }
    }
}

/// A Rust element type that can be a payload element.
pub trait Element: Copy + Default + ZeroCopySend + core::fmt::Debug + 'static {
    const DTYPE: DType;
}

impl Element for u8 {
    const DTYPE: DType = DType::U8;
}
impl Element for i32 {
    const DTYPE: DType = DType::I32;
}
impl Element for f32 {
    const DTYPE: DType = DType::F32;
}

/// A processing stage of the dataflow; each stamps when it started and finished a clip.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stage {
    Ingest = 0,
    Encoder = 1,
    Fusion = 2,
    Sampler = 3,
    Scorer = 4,
}

impl Stage {
    pub const ALL: [Stage; 5] = [Stage::Ingest, Stage::Encoder, Stage::Fusion, Stage::Sampler, Stage::Scorer];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Ingest => "ingest",
            Stage::Encoder => "encoder",
            Stage::Fusion => "fusion",
            Stage::Sampler => "sampler",
            Stage::Scorer => "scorer",
        }
    }
}

pub const N_STAGES: usize = Stage::ALL.len();

/// Header flag: the last message of a stream; no clip follows.
pub const FLAG_END_OF_STREAM: u32 = 1;

/// Metadata of one tensor message. Plain old data: no heap, no pointers, `#[repr(C)]`.
///
/// Timestamps are `CLOCK_MONOTONIC` nanoseconds, which every process on the machine shares.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("mmsim.TensorHeader.v1")]
#[repr(C)]
pub struct TensorHeader {
    /// [`SCHEMA_VERSION`] of the writer.
    pub schema_version: u32,
    /// [`DType`] code of the payload elements.
    pub dtype: u32,
    /// [`crate::Modality`] code for sensor and feature topics, [`NO_MODALITY`] otherwise.
    pub modality: u32,
    /// Number of used entries in `shape`.
    pub rank: u32,
    pub shape: [u32; MAX_RANK],
    /// The clip this message belongs to; every message of a clip carries the same id.
    pub clip_id: u64,
    /// Per-publisher message counter, starting at 0.
    pub sequence: u64,
    /// Modalities present in (or fused into) this message, one bit per [`crate::Modality`].
    pub modality_mask: u32,
    /// `FLAG_*` bits.
    pub flags: u32,
    /// When each stage began working on this clip (0 = not yet).
    pub started_ns: [u64; N_STAGES],
    /// When each stage finished and published this clip (0 = not yet).
    pub finished_ns: [u64; N_STAGES],
    /// When the publisher handed this sample to the transport (set by the transport at send).
    pub sent_ns: u64,
}

/// `TensorHeader::modality` of topics that are not per-modality.
pub const NO_MODALITY: u32 = u32::MAX;

impl Default for TensorHeader {
    fn default() -> Self {
        Self {
            schema_version: SCHEMA_VERSION,
            dtype: DType::F32 as u32,
            modality: NO_MODALITY,
            rank: 0,
            shape: [0; MAX_RANK],
            clip_id: 0,
            sequence: 0,
            modality_mask: 0,
            flags: 0,
            started_ns: [0; N_STAGES],
            finished_ns: [0; N_STAGES],
            sent_ns: 0,
        }
    }
}

impl TensorHeader {
    /// A header for a tensor of `shape` and element type `dtype`.
    ///
    /// # Panics
    /// If the rank exceeds [`MAX_RANK`] or a dimension does not fit in `u32`.
    pub fn new(clip_id: u64, dtype: DType, shape: &[usize]) -> Self {
        assert!(
            shape.len() <= MAX_RANK,
            "tensor rank {} exceeds the header's maximum of {MAX_RANK}",
            shape.len()
        );
        let mut dims = [0u32; MAX_RANK];
        for (d, &s) in dims.iter_mut().zip(shape) {
            *d = u32::try_from(s).expect("tensor dimension does not fit in u32");
        }
        Self { dtype: dtype as u32, rank: shape.len() as u32, shape: dims, clip_id, ..Self::default() }
    }

    pub fn shape(&self) -> Vec<usize> {
        let rank = (self.rank as usize).min(MAX_RANK);
        self.shape[..rank].iter().map(|&d| d as usize).collect()
    }

    pub fn num_elements(&self) -> usize {
        self.shape().iter().product()
    }

    pub fn dtype(&self) -> Option<DType> {
        DType::from_code(self.dtype)
    }

    pub fn mask(&self) -> ModalityMask {
        ModalityMask::from_bits(self.modality_mask)
    }

    pub fn is_end_of_stream(&self) -> bool {
        self.flags & FLAG_END_OF_STREAM != 0
    }

    pub fn stamp_started(&mut self, stage: Stage, now_ns: u64) {
        self.started_ns[stage as usize] = now_ns;
    }

    pub fn stamp_finished(&mut self, stage: Stage, now_ns: u64) {
        self.finished_ns[stage as usize] = now_ns;
    }

    /// Carries the stage timestamps of an upstream message into this one. A stage run by several
    /// services at once (the encoders) spans from the first of them to start to the last to
    /// finish; 0 is "not stamped".
    pub fn inherit_stamps(&mut self, upstream: &TensorHeader) {
        for s in 0..N_STAGES {
            self.started_ns[s] = match (self.started_ns[s], upstream.started_ns[s]) {
                (0, t) | (t, 0) => t,
                (a, b) => a.min(b),
            };
            self.finished_ns[s] = self.finished_ns[s].max(upstream.finished_ns[s]);
        }
    }

    /// Checks that the header describes a payload of `len` elements of `dtype`.
    pub fn validate(&self, dtype: DType, len: usize) -> Result<(), HeaderError> {
        if self.schema_version != SCHEMA_VERSION {
            return Err(HeaderError::SchemaVersion { found: self.schema_version });
        }
        if self.rank as usize > MAX_RANK {
            return Err(HeaderError::Rank { rank: self.rank });
        }
        if self.dtype != dtype as u32 {
            return Err(HeaderError::DType { found: self.dtype, expected: dtype });
        }
        let n = self.num_elements();
        if n != len {
            return Err(HeaderError::Length { shape: self.shape(), elements: n, payload: len });
        }
        Ok(())
    }
}

/// A header that does not describe the payload it came with.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum HeaderError {
    #[error("header schema version is {found}, this build speaks version {SCHEMA_VERSION}")]
    SchemaVersion { found: u32 },
    #[error("header rank {rank} exceeds the maximum of {MAX_RANK}")]
    Rank { rank: u32 },
    #[error("header dtype code {found} does not match the topic's element type `{}`", expected.name())]
    DType { found: u32, expected: DType },
    #[error("header shape {shape:?} has {elements} elements but the payload has {payload}")]
    Length { shape: Vec<usize>, elements: usize, payload: usize },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn type_name_carries_the_schema_version() {
        assert_eq!(unsafe { TensorHeader::type_name() }, HEADER_TYPE_NAME);
        assert!(HEADER_TYPE_NAME.ends_with(&format!(".v{SCHEMA_VERSION}")));
    }

    #[test]
    fn validate_rejects_a_payload_of_the_wrong_length() {
        let h = TensorHeader::new(7, DType::F32, &[2, 3]);
        assert_eq!(h.validate(DType::F32, 6), Ok(()));
        assert_eq!(
            h.validate(DType::F32, 5),
            Err(HeaderError::Length { shape: vec![2, 3], elements: 6, payload: 5 })
        );
        assert!(matches!(h.validate(DType::U8, 6), Err(HeaderError::DType { .. })));
    }

    #[test]
    fn validate_rejects_another_schema_version() {
        let mut h = TensorHeader::new(0, DType::U8, &[1]);
        h.schema_version = SCHEMA_VERSION + 1;
        let err = h.validate(DType::U8, 1).unwrap_err();
        assert!(err.to_string().contains("schema version"), "{err}");
    }

    #[test]
    fn inherit_spans_from_the_first_start_to_the_last_finish() {
        let mut a = TensorHeader::new(1, DType::F32, &[1]);
        let (mut b, unstamped) = (a, a);
        a.stamp_started(Stage::Encoder, 5);
        a.stamp_finished(Stage::Encoder, 10);
        b.stamp_started(Stage::Encoder, 3);
        b.stamp_finished(Stage::Encoder, 20);
        a.inherit_stamps(&b);
        a.inherit_stamps(&unstamped);
        assert_eq!((a.started_ns[Stage::Encoder as usize], a.finished_ns[Stage::Encoder as usize]), (3, 20));
        let mut c = unstamped;
        c.inherit_stamps(&a);
        assert_eq!(c.started_ns[Stage::Encoder as usize], 3);
    }
}
