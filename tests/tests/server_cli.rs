//! The `fowm-server` command line refuses bad flags with a message that names the problem.

use fowm_tests::workspace_binary;
use std::process::Command;

fn server(args: &[&str]) -> (bool, String) {
    let out =
        Command::new(workspace_binary("fowm-server")).args(args).output().expect("run fowm-server");
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn bad_flags_are_refused_by_name() {
    let cases: &[(&[&str], &str)] = &[
        (&["--mode", "bridge"], "bridge"),
        (&["--namespace", "lab/*", "--listen", "tcp/127.0.0.1:0"], "namespace"),
        (&["--name", "a/b", "--listen", "tcp/127.0.0.1:0"], "server name"),
        (&["--listen", "localhost"], "\"localhost\""),
        (&["--frobnicate"], "--frobnicate"),
        (&["--listen", "tcp/0.0.0.0:0"], "refusing to listen on tcp/0.0.0.0:0 without access"),
        (&["list", "--admin-key-file", "admin.key"], "list sends no admin key"),
    ];
    for (args, needle) in cases {
        let (ok, stderr) = server(args);
        assert!(!ok, "{args:?} should fail");
        assert!(stderr.contains(needle), "{args:?}: {stderr:?} should mention {needle:?}");
    }
}

#[test]
fn json_logs_are_one_object_per_line_with_fields() {
    let namespace = fowm_tests::unique_namespace();
    let (_, mut server) = fowm_tests::on_a_free_port("tcp/127.0.0.1", |endpoint| {
        let mut command = Command::new(workspace_binary("fowm-server"));
        command.args(["--listen", endpoint, "--name", "jsonlogs", "--namespace", &namespace]);
        fowm_tests::ReadyProcess::spawn(command.args(["--log-format", "json"]), " ready ")
    });
    assert!(server.terminate().success());
    let log = server.log();
    let lines: Vec<serde_json::Value> =
        log.lines().map(|l| serde_json::from_str(l).expect("each log line is JSON")).collect();
    let serving = lines
        .iter()
        .find(|l| l["message"].as_str().is_some_and(|m| m.starts_with("serving")))
        .expect("a serving line");
    assert_eq!(serving["server"], "jsonlogs");
    assert!(lines.iter().any(|l| l["message"] == "stopped"), "{lines:?}");
}

#[test]
fn listening_beyond_loopback_needs_access_control_or_insecure() {
    let dir = tempfile::tempdir().unwrap();
    let guarded = dir.path().join("acl.json5");
    std::fs::write(
        &guarded,
        "{ access_control: { enabled: true, default_permission: \"allow\", rules: [], \
         subjects: [], policies: [] }, scouting: { multicast: { enabled: false } } }",
    )
    .unwrap();
    let namespace = fowm_tests::unique_namespace();
    for extra in [vec!["--insecure"], vec!["--zenoh-config", guarded.to_str().unwrap()]] {
        let (_, mut server) = fowm_tests::on_a_free_port("tcp/0.0.0.0", |endpoint| {
            let mut command = Command::new(workspace_binary("fowm-server"));
            command.args(["--listen", endpoint, "--name", "open", "--namespace", &namespace]);
            fowm_tests::ReadyProcess::spawn(command.args(&extra), " ready ")
        });
        assert!(server.terminate().success(), "{extra:?}");
    }
}
