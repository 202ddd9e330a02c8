//! Checks on the fowm binaries' command lines (clap), shared by their tests.

/// Every flag and positional argument of `command` and its subcommands that has no help text,
/// as `SUBCOMMAND --flag` (clap's own `--help` and `--version` aside).
pub fn arguments_without_help(command: &clap::Command) -> Vec<String> {
    fn walk(command: &clap::Command, path: &str, missing: &mut Vec<String>) {
        for arg in command.get_arguments() {
            let id = arg.get_id().as_str();
            if arg.get_help().is_none()
                && arg.get_long_help().is_none()
                && !["help", "version"].contains(&id)
            {
                let name = arg.get_long().map_or_else(|| id.to_owned(), |long| format!("--{long}"));
                missing.push(format!("{path} {name}").trim().to_owned());
            }
        }
        for sub in command.get_subcommands().filter(|s| s.get_name() != "help") {
            walk(sub, &format!("{path} {}", sub.get_name()), missing);
        }
    }
    let mut missing = Vec::new();
    walk(command, "", &mut missing);
    missing
}

/// Panics, naming them, if any argument of `command` has no help text (each binary's test).
pub fn assert_every_argument_has_help(command: &clap::Command) {
    let missing = arguments_without_help(command);
    assert!(missing.is_empty(), "arguments without help text: {missing:?}");
}
