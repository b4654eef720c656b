//! The learned parts of mmsim, in burn, generic over the backend.

pub mod checkpoint;
