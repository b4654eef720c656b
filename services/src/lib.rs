//! mmsim's runtime and services: everything that runs as a process.
//!
//! # Layout
//! - [`transport`]: typed tensor topics over iceoryx2 shared memory, with the start-up handshake.
//! - [`plan`]: each topic's element type, worst-case size and port counts, from `pipeline.toml`.
//! - [`run_dir`]: a run's private directory and the iceoryx2 configuration that isolates it.
//! - [`pipeline_file`]: loading `pipeline.toml`, with the checks that need the file system.
//! - [`supervisor`]: `mmsim up`: starts, reaps, restarts, swaps and stops the service processes.
//! - [`service`]: the service processes, one file each.
//! - [`data`]: ActionSense recordings, clip datasets and the synthetic world.
//! - [`robustness`]: `mmsim robustness`, the missing-modality study on a running pipeline.
//! - [`weights`]: `mmsim weights`, the pretrained networks of LPIPS and FVD.
//! - [`perceptual`]: the scorer's LPIPS and FVD with those networks.
//! - [`doctor`]: `mmsim doctor`.
//! - [`bench`]: `mmsim bench`.
//! - [`cli`], [`commands`]: the command line and what each subcommand does.

pub mod backend;
pub mod batches;
pub mod bench;
pub mod cli;
pub mod commands;
pub mod compare;
#[cfg(feature = "cuda")]
pub mod cuda_graph;
pub mod data;
pub mod doctor;
pub mod geometry;
pub mod perceptual;
pub mod pipeline_file;
pub mod plan;
pub mod plot;
pub mod record;
pub mod report;
pub mod robustness;
pub mod run_dir;
pub mod service;
pub mod status_table;
pub mod supervisor;
pub mod train;
pub mod transport;
pub mod weights;
