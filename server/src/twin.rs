//! `fowm-server twin`: the xArm controller twin (see `fowm_envs::real::twin`) on loopback, until
//! SIGINT or SIGTERM; and the operator's terminal labels of `fowm-server --operator-terminal`.

use fowm_envs::real::config::RobotConfig;
use fowm_envs::real::twin::{Twin, TwinConfig, TwinScene};
use signal_hook::consts::{SIGINT, SIGTERM};
use std::io::Write;

/// Where the twin listens and what it simulates.
#[derive(Debug, Clone, clap::Args)]
pub struct TwinArgs {
    /// Address to listen on (loopback by default: the twin has no authentication, like the
    /// controller it stands in for)
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Command port (the controller's is 502; 0 picks a free port)
    #[arg(long, default_value_t = 502)]
    pub port: u16,
    /// Normal report stream port
    #[arg(long, default_value_t = 30001)]
    pub report_port: u16,
    /// Rich report stream port (the official SDK's default report)
    #[arg(long, default_value_t = 30002)]
    pub rich_port: u16,
    /// Side channel: camera frames, ground truth, arranging objects
    #[arg(long, default_value_t = fowm_envs::real::sidecar::DEFAULT_PORT)]
    pub side_port: u16,
    /// Scene: reach, reach-two-prisms, reach-ketchup, pick, pick-distractors, pick-octagon
    #[arg(long, default_value = "reach", value_parser = TwinScene::parse)]
    pub scene: TwinScene,
    /// Simulated seconds per wall-clock second
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Seed of the first arrangement of the objects
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the robot config that serves this twin (its controller address, side channel and
    /// token; mode 0600) to FILE, for `fowm-server --robot-config FILE`
    #[arg(long, value_name = "FILE")]
    pub robot_config_out: Option<std::path::PathBuf>,
}

/// Runs the twin until a signal; prints a ready line with the ports it listens on.
pub fn run(args: &TwinArgs) -> Result<String, String> {
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM])
        .map_err(|e| format!("cannot install signal handlers: {e}"))?;
    let twin = Twin::start(&TwinConfig {
        host: args.host.clone(),
        command_port: args.port,
        report_port: args.report_port,
        rich_port: args.rich_port,
        side_port: args.side_port,
        scene: args.scene,
        speed: args.speed,
        seed: args.seed,
        ..TwinConfig::default()
    })
    .map_err(|e| e.message)?;
    if let Some(path) = &args.robot_config_out {
        let config = RobotConfig::for_twin(
            &twin.command_address().to_string(),
            &twin.side_address().to_string(),
            twin.side_token(),
        );
        let text = toml::to_string(&config).map_err(|e| format!("robot config: {e}"))?;
        let header = "# The robot config of a `fowm-server twin`: pass it as --robot-config.\n";
        fowm_common::write_atomically(path, (header.to_owned() + &text).as_bytes())
            .map_err(|e| format!("cannot write {}: {e:#}", path.display()))?;
    }
    println!(
        "fowm-server twin ready (scene {}, commands {}, reports {} normal {} rich, side channel {}, \
         token {})",
        args.scene.name(),
        twin.command_address(),
        twin.report_address(),
        twin.rich_report_address(),
        twin.side_address(),
        twin.side_token()
    );
    let _ = std::io::stdout().flush();
    signals.forever().next();
    twin.shutdown();
    Ok("fowm-server twin stopped".into())
}

/// Reads operator labels, one per line, on a thread of their own; a bad line is answered on stderr
/// and reading goes on.
pub fn read_operator_labels(input: impl std::io::BufRead + Send + 'static) {
    use fowm_envs::real::reward::OperatorBoard;
    std::thread::spawn(move || {
        for line in input.lines().map_while(Result::ok) {
            if line.trim().is_empty() {
                continue;
            }
            match OperatorBoard::parse(&line)
                .and_then(|l| OperatorBoard::label(None, l).map(|arm| (l, arm)))
            {
                Ok((label, arm)) => eprintln!("operator label {label} for arm {arm}"),
                Err(e) => eprintln!("{}", e.message),
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use fowm_envs::real::reward::OperatorBoard;

    #[test]
    fn terminal_labels_set_the_operator_board_and_bad_lines_are_skipped() {
        let board = OperatorBoard::for_arm("127.0.0.1:5020");
        read_operator_labels(std::io::Cursor::new("maybe\n\n0.5\nsuccess\n"));
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
        while board.get() != 1.0 && std::time::Instant::now() < deadline {
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        assert_eq!(board.get(), 1.0, "the last good line wins");
    }
}
