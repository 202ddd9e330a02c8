//! The `fowm-server` command line refuses bad flags with a message that names the problem.

use fowm_tests::workspace_binary;
use std::process::Command;

fn server(args: &[&str]) -> (bool, String) {
    let out = Command::new(workspace_binary("fowm-server")).args(args).output().expect("run fowm-server");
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
