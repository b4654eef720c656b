//! What each `mmsim` subcommand does. `main` parses the command line and calls [`run`].

pub(crate) mod data;
mod model;
pub(crate) mod runtime;

use std::process::ExitCode;

use anyhow::Result;

use crate::cli::{BenchCommand, Cli, Command};

/// Runs one command line; errors are printed by `main`.
pub fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Up(args) => runtime::up(args),
        Command::Resume(args) => runtime::resume(args),
        Command::Replay(args) => runtime::replay(args),
        Command::Eval(args) => runtime::eval(args),
        Command::Compare(args) => crate::compare::run(&args.a, &args.b, args.json),
        Command::Robustness(args) => {
            let pipeline = crate::pipeline_file::load(&args.pipeline)?;
            let path = crate::robustness::run(pipeline, args.clips, &args.out, args.quiet)?;
            println!("robustness tables: {}", path.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Ps(args) => runtime::ps(args),
        Command::Top(args) => runtime::top(args),
        Command::Stop(args) => runtime::stop(args),
        Command::Swap(args) => runtime::swap(args),
        Command::Doctor(args) => crate::doctor::run(args),
        Command::Synth(args) => data::synth(args),
        Command::Prepare(args) => data::prepare(args),
        Command::Inspect(args) => data::inspect(args),
        Command::TrainFrames(args) => model::train_frames(args),
        Command::Train(args) => model::train(args),
        Command::ModelInfo(args) => model::info(args),
        Command::Quickstart(args) => model::quickstart(args),
        Command::Weights(args) => crate::weights::run(args),
        Command::Service(args) => runtime::service(args),
        Command::Bench(BenchCommand::Transport(args)) => crate::bench::transport::run(args),
        Command::Bench(BenchCommand::TransportPeer(args)) => crate::bench::transport::peer(args),
        Command::Bench(BenchCommand::Model(args)) => crate::bench::run_model(args),
        Command::Bench(BenchCommand::Ops(args)) => crate::bench::run_ops(args),
        Command::Bench(BenchCommand::Pipeline(args)) => crate::bench::pipeline::run(args),
    }
}
