//! Rollouts spread over every server of a namespace (two servers and a router on loopback), and
//! a server that disappears mid-run: only its unfinished episodes are lost, its envs are made again
//! on the others, and collection and training finish with nothing lost.

use fowm_client::{Client, SessionOptions};
use fowm_tests::{eventually, router_and_servers, workspace_binary, ServerProcess};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

/// A router and two servers (`left`, `right`) connected to it; the router serves envs too.
fn network() -> (String, String, ServerProcess, Vec<ServerProcess>) {
    router_and_servers(&["left", "right"])
}

fn episodes(dir: &Path) -> u64 {
    std::fs::read_to_string(dir.join("manifest.json"))
        .ok()
        .and_then(|m| serde_json::from_str::<serde_json::Value>(&m).ok())
        .and_then(|m| m["episodes"].as_u64())
        .unwrap_or(0)
}

fn steps_of(server: &ServerProcess, client: &Client) -> u64 {
    client.status(&server.name).map(|s| s.steps).unwrap_or(0)
}

#[test]
fn collection_spreads_over_the_servers_and_survives_losing_one() {
    let (endpoint, namespace, router, mut servers) = network();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let child = Command::new(workspace_binary("fowm-agent"))
        .args(["collect", "--task", "xarm/reach", "--policy", "scripted:noise=0.2"])
        .args(["--episodes", "60", "--envs", "3", "--seed", "4", "--out", data.to_str().unwrap()])
        .args(["--connect", &endpoint, "--namespace", &namespace])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let client = Client::open(&SessionOptions::connect_to(&endpoint), &namespace).unwrap();
    // Every server steps envs of the collection, then `left` dies mid-run.
    assert!(eventually(Duration::from_secs(60), || {
        servers.iter().all(|s| steps_of(s, &client) > 0) && steps_of(&router, &client) > 0
    }));
    let before = episodes(&data);
    servers[0].kill();
    let out = child.wait_with_output().unwrap();
    let text =
        format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{text}");
    assert!(before < 60, "the kill came before the end ({before} episodes)");
    assert!(text.contains("making it again elsewhere"), "{text}");
    assert_eq!(episodes(&data), 60);
    let check = Command::new(workspace_binary("fowm-agent"))
        .args(["dataset", "check", data.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&check.stdout).contains("ok (60 episodes"), "{check:?}");
    // The same seeds give the same data as a collection without a failure.
    let again = dir.path().join("again");
    let out = Command::new(workspace_binary("fowm-agent"))
        .args(["collect", "--task", "xarm/reach", "--policy", "scripted:noise=0.2"])
        .args(["--episodes", "60", "--seed", "4", "--out", again.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success());
    let chunk = "chunk-00000.safetensors";
    assert_eq!(std::fs::read(data.join(chunk)).unwrap(), std::fs::read(again.join(chunk)).unwrap());
}

#[test]
fn training_with_envs_on_every_server_goes_on_when_one_disappears() {
    let (endpoint, namespace, _router, mut servers) = network();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let out = Command::new(workspace_binary("fowm-agent"))
        .args(["collect", "--task", "xarm/reach", "--policy", "scripted:noise=mixed"])
        .args(["--episodes", "4", "--action-repeat", "2", "--out", data.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success());
    let run = dir.path().join("run");
    let tiny = [
        "mlp_dim=32",
        "batch_size=16",
        "num_samples=16",
        "num_elites=4",
        "iterations=1",
        "eval_episodes=1",
        "offline_steps=20",
        "eval_freq=100",
        "train_steps=400",
    ];
    let sets: Vec<String> = tiny.iter().flat_map(|s| ["--set".to_owned(), s.to_string()]).collect();
    let child = Command::new(workspace_binary("fowm-agent"))
        .args(["train", "--task", "xarm/reach", "--dataset", data.to_str().unwrap()])
        .args(["--out", run.to_str().unwrap(), "--connect", &endpoint, "--namespace", &namespace])
        .args(["--envs", "3"])
        .args(&sets)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Its three envs are spread over `left`, `right` and `router`; `left` dies once online steps
    // run there.
    let client = Client::open(&SessionOptions::connect_to(&endpoint), &namespace).unwrap();
    assert!(eventually(Duration::from_secs(120), || steps_of(&servers[0], &client) > 100));
    servers[0].kill();
    let out = child.wait_with_output().unwrap();
    let text =
        format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{text}");
    assert!(text.contains("making it again elsewhere"), "{text}");
    assert!(text.contains("after"), "{text}");
    assert!(steps_of(&servers[1], &client) > 0, "`right` stepped envs of the run");
    // Every online step counted once (none of the lost episode's): the final evaluation is at
    // 20 offline updates + 400 online steps (800 env steps at action repeat 2).
    let eval = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    assert!(eval.lines().last().unwrap().starts_with("420,800,online,"), "{eval}");
}
