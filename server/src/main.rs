//! `fowm-server`: serve environments until SIGINT or SIGTERM.

use clap::Parser;
use fowm_server::cli::{Cli, Command};
use fowm_server::Server;
use signal_hook::consts::{SIGINT, SIGTERM};
use std::io::Write;
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = Cli::parse();
    fowm_common::logging::init_logging(cli.serve.log_format);
    let (verb, result) = match &cli.command {
        Some(Command::Render(args)) => {
            ("render", fowm_server::snapshot::render(args).map_err(|e| e.to_string()))
        }
        Some(Command::List(args)) => ("list", fowm_server::cli::list(args)),
        Some(Command::Twin(args)) => ("twin", fowm_server::twin::run(args)),
        Some(Command::Label(args)) => ("label", fowm_server::cli::label(args)),
        Some(Command::Calibrate(args)) => {
            ("calibrate", fowm_server::calibrate::calibrate(args).map_err(|e| format!("{e:#}")))
        }
        Some(Command::Keygen(args)) => ("keygen", fowm_server::cli::keygen(args)),
        Some(Command::PythonConstants) => {
            print!("{}", fowm_server::python::python_constants());
            return ExitCode::SUCCESS;
        }
        None => return serve(&cli),
    };
    match result {
        Ok(summary) => {
            println!("{summary}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("fowm-server {verb}: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Serves until SIGINT or SIGTERM, then shuts down gracefully.
fn serve(cli: &Cli) -> ExitCode {
    let config = match cli.serve.config() {
        Ok(config) => config,
        Err(e) => {
            eprintln!("fowm-server: {e}");
            return ExitCode::FAILURE;
        }
    };
    let mut signals = match signal_hook::iterator::Signals::new([SIGINT, SIGTERM]) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("fowm-server: cannot install signal handlers: {e}");
            return ExitCode::FAILURE;
        }
    };
    if cli.serve.operator_terminal {
        fowm_server::twin::read_operator_labels(std::io::BufReader::new(std::io::stdin()));
    }
    let server = match Server::start(&config) {
        Ok(server) => server,
        Err(e) => {
            eprintln!("fowm-server: {e}");
            return ExitCode::FAILURE;
        }
    };
    // The ready line: scripts and tests wait for it before connecting.
    println!(
        "fowm-server {} ready (namespace {}, {}, identity {})",
        server.name(),
        config.namespace,
        config.session,
        server.identity()
    );
    let _ = std::io::stdout().flush();
    if let Some(signal) = signals.forever().next() {
        tracing::info!(signal, "shutting down (a second signal exits at once)");
    }
    // A second signal exits at once, whatever shutdown is waiting for.
    std::thread::spawn(move || {
        if let Some(signal) = signals.forever().next() {
            tracing::warn!(signal, "second signal: exiting now");
            std::process::exit(130);
        }
    });
    server.shutdown();
    ExitCode::SUCCESS
}
