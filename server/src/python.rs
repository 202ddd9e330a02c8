//! `fowm-server python-constants`: the protocol's constants, the server's default limits and the
//! task table as the Python module `clients/python/fowm/_wire.py`, so that the Python package and
//! its server take them from the Rust side instead of typing them twice. The module is checked
//! in; a test fails when it differs from what this generates (`make constants` regenerates it).

use crate::limits::HostLimits;
use fowm_proto::{BatchRequest, EnvOptions, ErrorCode, ObsMode};
use std::fmt::Write;

/// Where the generated module lives, from the repository root.
pub const PYTHON_MODULE: &str = "clients/python/fowm/_wire.py";

/// The module's text.
pub fn python_constants() -> String {
    let limits = HostLimits::default();
    let strings = |items: &[&str]| {
        let lines: String = items.iter().map(|s| format!("    {s:?},\n")).collect();
        format!("(\n{lines})")
    };
    let codes: Vec<&str> = ErrorCode::ALL.iter().map(|c| c.as_str()).collect();
    let modes: Vec<&str> = [ObsMode::State, ObsMode::Rgb, ObsMode::All].map(ObsMode::name).into();
    let tasks = fowm_envs::task_ids();
    let mut out = String::new();
    let mut line = |name: &str, value: String, doc: &str| {
        writeln!(out, "# {doc}\n{name} = {value}").expect("writing to a String");
    };
    line(
        "PROTOCOL_VERSION",
        format!("{:?}", fowm_proto::PROTOCOL_VERSION),
        "The protocol version servers report in info.",
    );
    line(
        "DEFAULT_NAMESPACE",
        format!("{:?}", fowm_proto::DEFAULT_NAMESPACE),
        "The namespace key expressions start with by default.",
    );
    line(
        "MAX_REQUEST_BYTES",
        fowm_proto::MAX_REQUEST_BYTES.to_string(),
        "The largest request body a server accepts, in bytes.",
    );
    line(
        "MAX_ATTACHMENT_BYTES",
        fowm_proto::MAX_ATTACHMENT_BYTES.to_string(),
        "The largest caller attachment a server accepts, in bytes.",
    );
    line(
        "MAX_TIMEOUT_MS",
        fowm_proto::MAX_TIMEOUT_MS.to_string(),
        "The longest timeout a caller may ask a server to honour, in ms.",
    );
    line(
        "ACCEPT_TIMEOUT_MS",
        fowm_proto::ACCEPT_TIMEOUT_MS.to_string(),
        "How long a listener waits for a new connection's handshake, in ms.",
    );
    line(
        "ACCEPT_PENDING",
        fowm_proto::ACCEPT_PENDING.to_string(),
        "Connections a listener lets be mid-handshake at once.",
    );
    line(
        "MAX_BATCH_ITEMS",
        BatchRequest::MAX_ITEMS.to_string(),
        "The most items one batch may hold.",
    );
    line(
        "MAX_IMAGE_SIZE",
        EnvOptions::MAX_IMAGE_SIZE.to_string(),
        "The largest image_size of make.",
    );
    line(
        "MAX_ACTION_REPEAT",
        EnvOptions::MAX_ACTION_REPEAT.to_string(),
        "The largest action_repeat of make.",
    );
    line(
        "MAX_FRAME_STACK",
        EnvOptions::MAX_FRAME_STACK.to_string(),
        "The largest frame_stack of make.",
    );
    line(
        "MAX_REPLY_BYTES",
        limits.max_message_bytes.to_string(),
        "A server's largest reply by default, in bytes.",
    );
    line(
        "MEMORY_BUDGET",
        limits.memory_budget.to_string(),
        "The memory a server's envs may hold together by default, in bytes.",
    );
    line(
        "CLIENT_MEMORY_BUDGET",
        limits.client_memory_budget.to_string(),
        "The memory one client's envs may hold by default, in bytes.",
    );
    line(
        "BASE_ENV_BYTES",
        crate::limits::BASE_ENV_BYTES.to_string(),
        "The memory an env is priced at before its frames, in bytes.",
    );
    line(
        "QUEUE_PER_ENV",
        limits.queue_per_env.to_string(),
        "Jobs that may wait in one env's queue by default.",
    );
    line(
        "QUEUED_PER_CLIENT",
        limits.queued_per_client.to_string(),
        "Jobs one client may have queued or running by default.",
    );
    line("OBS_MODES", strings(&modes), "The observation modes of make.");
    line("ERROR_CODES", strings(&codes), "The codes of error replies.");
    let steps: String = tasks
        .iter()
        .map(|t| {
            format!("    {t:?}: {},\n", fowm_envs::episode_steps(t).expect("a registered task"))
        })
        .collect();
    line(
        "EPISODE_STEPS",
        format!("{{\n{steps}}}"),
        "Env steps per episode of each task with the default options.",
    );
    line("TASKS", strings(&tasks), "The tasks every fowm-server hosts.");
    format!(
        "\"\"\"The wire's constants and the task table, generated from the Rust side.\n\n\
         From fowm-proto, fowm-envs and fowm-server's default limits, by `fowm-server \
         python-constants`: do not edit.\n`make constants` regenerates it; fowm-server's \
         `python::tests` fails while it is stale.\n\"\"\"\n\n{out}"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_checked_in_python_module_is_what_the_rust_side_generates() {
        let checked_in = include_str!("../../clients/python/fowm/_wire.py");
        assert!(
            checked_in == python_constants(),
            "{PYTHON_MODULE} is stale: run `make constants` (fowm-server python-constants) and \
             commit it"
        );
    }
}
