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
    ];
    for (args, needle) in cases {
        let (ok, stderr) = server(args);
        assert!(!ok, "{args:?} should fail");
        assert!(stderr.contains(needle), "{args:?}: {stderr:?} should mention {needle:?}");
    }
}

#[test]
fn json_logs_are_one_object_per_line_with_fields() {
    use std::io::{BufRead, BufReader};
    let endpoint = format!("tcp/127.0.0.1:{}", fowm_tests::free_port());
    let mut child = Command::new(workspace_binary("fowm-server"))
        .args([
            "--listen",
            &endpoint,
            "--name",
            "jsonlogs",
            "--namespace",
            &fowm_tests::unique_namespace(),
            "--log-format",
            "json",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let mut ready = String::new();
    stdout.read_line(&mut ready).unwrap();
    assert!(ready.contains(" ready "), "{ready}");
    let _ = Command::new("kill").args(["-TERM", &child.id().to_string()]).status();
    assert!(child.wait().unwrap().success());
    let lines: Vec<serde_json::Value> = BufReader::new(child.stderr.take().unwrap())
        .lines()
        .map(|l| serde_json::from_str(&l.unwrap()).expect("each log line is JSON"))
        .collect();
    let serving = lines
        .iter()
        .find(|l| l["message"].as_str().is_some_and(|m| m.starts_with("serving")))
        .expect("a serving line");
    assert_eq!(serving["server"], "jsonlogs");
    assert!(lines.iter().any(|l| l["message"] == "stopped"), "{lines:?}");
}
