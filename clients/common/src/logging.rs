//! Logging setup shared by the fowm binaries (`fowm-server`, `fowm-agent`): one `tracing` subscriber
//! that writes to stderr, filtered by `FOWM_LOG`, as text or as one JSON object per line.

/// The environment variable that holds the log filter (`tracing_subscriber::EnvFilter` syntax).
pub const LOG_ENV: &str = "FOWM_LOG";

/// The filter used when [`LOG_ENV`] is unset or does not parse: zenoh's own warnings (a failed
/// connection, with its source locations) are left to the errors fowm reports in plain words.
pub const DEFAULT_FILTER: &str = "info,zenoh=error";

/// How log lines are written (the `--log-format` flag of the fowm binaries).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    // No doc comments on the variants: clap would print them in `--help`.
    #[default]
    Text,
    Json,
}

/// The `--log-format` flag, global to every subcommand; flatten it into a binary's command line.
#[derive(Clone, Copy, Debug, Default, clap::Args)]
pub struct LogArgs {
    /// Log lines on stderr as text or as one JSON object each (levels: FOWM_LOG, e.g. debug)
    #[arg(long, value_enum, default_value_t = LogFormat::Text, global = true)]
    pub log_format: LogFormat,
}

impl LogArgs {
    /// Installs the global subscriber in this format ([`init_logging`]).
    pub fn init(self) {
        init_logging(self.log_format)
    }
}

/// Installs the global `tracing` subscriber: stderr, filter from [`LOG_ENV`] (default
/// [`DEFAULT_FILTER`]), text or JSON with the event's fields flattened into the object. Text has
/// ANSI colours only on a terminal, and not with `NO_COLOR` set (files and CI logs stay plain).
///
/// # Panics
///
/// If a global subscriber is already set; call it once, first thing in `main`.
pub fn init_logging(format: LogFormat) {
    use std::io::IsTerminal;
    let colour = std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none();
    let logs = tracing_subscriber::fmt()
        .with_env_filter(filter())
        .with_writer(std::io::stderr)
        .with_ansi(colour);
    match format {
        LogFormat::Text => logs.init(),
        LogFormat::Json => logs.json().flatten_event(true).init(),
    }
}

/// zenoh's targets that print the whole session config (its user/password among it) at debug
/// and trace: held at warn whatever [`LOG_ENV`] asks for (their info lines, a session opened or
/// closed, are noise besides).
pub const SECRET_LOGGING_TARGETS: [&str; 2] = ["zenoh::api::session", "zenoh::api::scouting"];

/// The filter from [`LOG_ENV`] (or [`DEFAULT_FILTER`]), with [`SECRET_LOGGING_TARGETS`] capped.
fn filter() -> tracing_subscriber::EnvFilter {
    let filter = tracing_subscriber::EnvFilter::try_from_env(LOG_ENV)
        .unwrap_or_else(|_| DEFAULT_FILTER.into());
    SECRET_LOGGING_TARGETS.iter().fold(filter, |filter, target| {
        filter.add_directive(format!("{target}=warn").parse().expect("a valid directive"))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::ValueEnum;

    #[test]
    fn formats_have_their_command_line_names() {
        assert_eq!(LogFormat::from_str("text", false), Ok(LogFormat::Text));
        assert_eq!(LogFormat::from_str("json", false), Ok(LogFormat::Json));
        assert!(LogFormat::from_str("yaml", false).is_err());
        assert_eq!(LogFormat::default(), LogFormat::Text);
    }
}
