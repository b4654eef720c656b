//! The `mmsim` command line. Every clap definition lives here; the doc comments are the help.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

/// mmsim: a multisensory action-conditioned video world simulator.
///
/// From a few past first-person frames plus hand pose, body pose, muscle EMG and hand force, it
/// predicts the next frames with a video diffusion model, run as a dataflow of processes that
/// share tensors over iceoryx2 shared memory.
#[derive(Debug, Parser)]
#[command(name = "mmsim", version, propagate_version = true)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Start every service of a pipeline and watch over them until the run ends or Ctrl-C
    Up(UpArgs),
    /// List the services of the latest (or given) run: state, PID, restarts
    Ps(RunSelect),
    /// Show per-topic rate and hop latency of a running pipeline, live
    Top(TopArgs),
    /// Stop one service of a running pipeline (it is not restarted)
    Stop(StopArgs),
    /// Replace a service of a running pipeline, make-before-break
    Swap(SwapArgs),
    /// Check this machine for what mmsim needs, and find resources of crashed runs
    Doctor(DoctorArgs),
    /// Run one service process (the supervisor starts these)
    Service(ServiceArgs),
    /// Measure the transport or the model
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Debug, Args)]
pub struct UpArgs {
    /// The pipeline to run
    #[arg(default_value = "pipeline.toml")]
    pub pipeline: PathBuf,
    /// End the run after this many clips
    #[arg(long)]
    pub clips: Option<u64>,
    /// Record every topic to this MCAP file
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Write a report (metric table, frame strips, drift plot) into this directory
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Do not print the live view
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, Args)]
pub struct RunSelect {
    /// Run directory (default: the latest run)
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// Print JSON instead of a table
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct TopArgs {
    /// Run directory (default: the latest run)
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// Print this many refreshes, then exit (default: until Ctrl-C)
    #[arg(long)]
    pub count: Option<u32>,
}

#[derive(Debug, Args)]
pub struct StopArgs {
    /// The service to stop
    pub service: String,
    /// Run directory (default: the latest run)
    #[arg(long)]
    pub run: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct SwapArgs {
    /// The service to replace
    pub service: String,
    /// What to change, as TOML `key = value` pairs separated by `;`, e.g.
    /// `checkpoint = "runs/other"; device = "cuda"`
    #[arg(long = "with")]
    pub with: String,
    /// Run directory (default: the latest run)
    #[arg(long)]
    pub run: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct DoctorArgs {
    /// The pipeline whose shared-memory needs to check
    #[arg(default_value = "pipeline.toml")]
    pub pipeline: PathBuf,
    /// Remove the stale resources of crashed runs that are found
    #[arg(long)]
    pub fix: bool,
}

#[derive(Debug, Args)]
pub struct ServiceArgs {
    /// What the service does
    #[arg(value_enum)]
    pub kind: ServiceKindArg,
    /// The run directory the supervisor prepared
    #[arg(long)]
    pub run_dir: PathBuf,
    /// The service's name in the pipeline
    #[arg(long)]
    pub name: String,
    /// This process's instance name (default: the service name)
    #[arg(long)]
    pub instance: Option<String>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ServiceKindArg {
    Ingest,
    Encoder,
    Fusion,
    Sampler,
    Scorer,
    Recorder,
    PatternSource,
    Relay,
    PatternSink,
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// One-way hop latency and throughput between two processes: iceoryx2 against a Unix socket
    Transport(BenchTransportArgs),
    /// The receiving side of `bench transport` (started by it)
    #[command(hide = true)]
    TransportPeer(TransportPeerArgs),
}

#[derive(Debug, Args)]
pub struct BenchTransportArgs {
    /// Latency samples per payload size
    #[arg(long, default_value_t = 3000)]
    pub samples: usize,
    /// Messages per throughput measurement
    #[arg(long, default_value_t = 2000)]
    pub messages: usize,
    /// Also measure the spin-then-block receive mode (for when a core is free)
    #[arg(long)]
    pub spin: bool,
    /// Print JSON
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct TransportPeerArgs {
    #[arg(long)]
    pub run_dir: PathBuf,
    #[arg(long)]
    pub socket: PathBuf,
}
