//! `fowm-data`: collect datasets with scripted or random policies and inspect them, without
//! libtorch (`fowm-agent collect` adds trained agents as policies).

use clap::{Parser, Subcommand};
use fowm_common::logging::LogArgs;
use fowm_data::cli::{self, CollectArgs, DatasetCommand};
use std::process::ExitCode;

#[derive(Debug, Parser)]
#[command(name = "fowm-data", version, about = "Collect and inspect fowm offline datasets")]
struct Cli {
    #[command(flatten)]
    log: LogArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Collect a dataset by running a policy in envs (in-process, or on a server with --connect).
    Collect(CollectArgs),
    /// Inspect datasets.
    #[command(subcommand)]
    Dataset(DatasetCommand),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    cli.log.init();
    let result = match cli.command {
        Command::Collect(args) => cli::run_collect(args, None).map(|()| ExitCode::SUCCESS),
        Command::Dataset(command) => cli::run_dataset(command),
    };
    result.unwrap_or_else(|e| {
        eprintln!("fowm-data: error: {e:#}");
        ExitCode::FAILURE
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_argument_has_help_text() {
        use clap::CommandFactory;
        fowm_common::cli::assert_every_argument_has_help(&Cli::command());
    }
}
