//! `fowm-agent`: the learning process. This build offers `info`; `train`, `eval`, `collect`, `dataset`
//! and `bench` arrive with the agent-core and dataset issues.

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "fowm-agent", version, about = "Offline-to-online finetuning of TD-MPC world models")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print the libtorch runtime this build uses (devices, threads) and check that it computes.
    Info,
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Info => {
            let info = fowm_agent::runtime::probe();
            println!("fowm-agent {}", env!("CARGO_PKG_VERSION"));
            println!("device: {:?} (CUDA devices: {})", info.default_device, info.cuda_devices);
            println!("CPU threads: {}", info.cpu_threads);
            anyhow::ensure!(info.matmul_ok, "libtorch smoke matmul gave a wrong result");
            println!("libtorch: ok");
        }
    }
    Ok(())
}
