//! The vocabulary every mmsim process agrees on. It holds types, not logic: no burn, and of
//! iceoryx2 only the `ZeroCopySend` marker that lets the header live in shared memory.
//!
//! # Layout
//! - [`header`]: the `#[repr(C)]` tensor header, element types, stage timestamps, schema version.
//! - [`modality`]: the action modalities and sets of them.
//! - [`topic`]: topic names of the dataflow.
//! - [`pipeline`]: the serde types of `pipeline.toml` and their validation.

pub mod header;
pub mod modality;
pub mod pipeline;
pub mod topic;

pub use header::{DType, Element, HeaderError, MAX_RANK, SCHEMA_VERSION, Stage, TensorHeader};
pub use modality::{Modality, ModalityMask};
