//! The real-robot tasks through the server binary: a twin process (`fowm-server twin`) as the
//! controller, a server hosting `real/xarm7-reach` for a remote client, the emergency stop and the
//! operator's labels over zenoh, and the deployment's robot config.

use fowm_envs::{Env, EnvOptions, ErrorCode, ObsMode, RobotOptions};
use fowm_proto::{ClientKey, EnvId};
use fowm_tests::{workspace_binary, ServerProcess};
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};

/// A child process killed on drop (also when a test fails).
struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A `fowm-server twin` process on free ports: (child, command port, side port).
fn twin_process(scene: &str) -> (KillOnDrop, u16, u16) {
    let mut child = Command::new(workspace_binary("fowm-server"))
        .args(["twin", "--scene", scene, "--speed", "10"])
        .args(["--port", "0", "--report-port", "0", "--rich-port", "0", "--side-port", "0"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawn fowm-server twin");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    assert!(line.contains(" ready "), "{line}");
    let ports: Vec<u16> = line
        .split(':')
        .skip(1)
        .filter_map(|p| p.split(|c: char| !c.is_ascii_digit()).next()?.parse().ok())
        .collect();
    assert_eq!(ports.len(), 4, "{line}");
    (KillOnDrop(child), ports[0], ports[3])
}

fn robot_options(command: u16, side: u16, reward: &str) -> EnvOptions {
    EnvOptions {
        obs: ObsMode::All,
        image_size: 96,
        robot: RobotOptions {
            controller: Some(format!("127.0.0.1:{command}")),
            side_channel: Some(format!("127.0.0.1:{side}")),
            reward: Some(reward.into()),
            ..RobotOptions::default()
        },
        ..EnvOptions::default()
    }
}

#[test]
fn a_remote_client_runs_the_real_reach_task_on_a_twin_and_stops_the_arm() {
    let (_twin, command, side) = twin_process("reach");
    let server = ServerProcess::start();
    let client = server.client();
    let info = client.info(&server.name).unwrap();
    assert!(info.tasks.iter().any(|t| t == "real/xarm7-reach"), "{:?}", info.tasks);
    let options = robot_options(command, side, "twin");
    let mut env = client.make_with(Some(&server.name), "real/xarm7-reach", &options).unwrap();
    let reset = env.reset(Some(1)).unwrap();
    assert_eq!(reset.obs.get("rgb").unwrap().shape(), [3, 96, 96]);
    let mut solved = false;
    for _ in 0..30 {
        let action = env.expert_action().unwrap();
        let outcome = env.step(&action).unwrap();
        solved |= outcome.reward == 1.0;
        if solved {
            break;
        }
    }
    assert!(solved, "the expert reached the target through the server");
    // The arm is in use: a second env (any client) on the same controller is refused.
    let err =
        server.client().make_with(Some(&server.name), "real/xarm7-reach", &options).err().unwrap();
    assert_eq!(err.code, ErrorCode::Busy, "{err}");
    env.emergency_stop().unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap_err().code, ErrorCode::EpisodeOver);
    // A simulated env has no arm to stop.
    let mut sim = client.make(Some(&server.name), "xarm/reach").unwrap();
    assert_eq!(sim.emergency_stop().unwrap_err().code, ErrorCode::BadRequest);
}

#[test]
fn operator_labels_need_the_admin_key_and_become_the_reward() {
    let (_twin, command, side) = twin_process("reach");
    let dir = tempfile::tempdir().unwrap();
    let admin_text = EnvId::random().to_string();
    let admin_file = dir.path().join("admin.key");
    std::fs::write(&admin_file, format!("{admin_text}\n")).unwrap();
    let server = ServerProcess::start_with(&["--admin-key-file", admin_file.to_str().unwrap()]);
    let client = server.client();
    let mut env = client
        .make_with(
            Some(&server.name),
            "real/xarm7-reach",
            &robot_options(command, side, "operator"),
        )
        .unwrap();
    env.reset(Some(0)).unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 0.0);
    let err = client.label(&server.name, 1.0).unwrap_err();
    assert!(err.message.contains("admin key"), "{err}");
    let label = Command::new(workspace_binary("fowm-server"))
        .args(["label", "success", "--server", &server.name, "--namespace", &server.namespace])
        .args(["--connect", &server.endpoint, "--admin-key-file", admin_file.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(label.status.success(), "{}", String::from_utf8_lossy(&label.stderr));
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 1.0);
    let admin = server.client().with_key(admin_text.parse::<ClientKey>().unwrap());
    assert!(admin.label(&server.name, 0.7).unwrap_err().message.contains("0.7"));
    admin.label(&server.name, 0.5).unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 0.5);
}

#[test]
fn a_bad_robot_config_stops_the_server_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("robot.toml");
    std::fs::write(&path, "start_positions = [[2.0, 0.0]]\n").unwrap();
    let out = Command::new(workspace_binary("fowm-server"))
        .args(["--robot-config", path.to_str().unwrap(), "--listen", "tcp/127.0.0.1:0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("robot.toml") && stderr.contains("outside the safety cube"),
        "{stderr}"
    );
    // A config that does not allow this machine's twin: making an env on it is refused.
    std::fs::write(&path, "controllers = [\"192.168.1.207\"]\n").unwrap();
    let server = ServerProcess::start_with(&["--robot-config", path.to_str().unwrap()]);
    let err = server
        .client()
        .make_with(Some(&server.name), "real/xarm7-reach", &robot_options(502, 30010, "twin"))
        .err()
        .unwrap();
    assert_eq!(err.code, ErrorCode::BadRequest);
    assert!(err.message.contains("not one this server allows (192.168.1.207)"), "{err}");
}

#[test]
fn calibrate_shows_what_the_vision_reward_sees() {
    let (_twin, _command, side) = twin_process("reach");
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(workspace_binary("fowm-server"))
        .args(["calibrate", "--task", "reach", "--side-channel", &format!("127.0.0.1:{side}")])
        .args(["--out", dir.path().to_str().unwrap()])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("object (Red):") && stdout.contains("target (Blue):"), "{stdout}");
    assert!(stdout.contains("vision reward 0"), "the prism starts away from the target: {stdout}");
    for file in ["frame.png", "mask.png"] {
        let png = std::fs::read(dir.path().join(file)).unwrap();
        assert!(png.starts_with(b"\x89PNG") && png.len() > 100, "{file}");
    }
    let bad = Command::new(workspace_binary("fowm-server"))
        .args(["calibrate", "--camera", "/dev/sda", "--out", dir.path().to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("/dev/sda"));
}

#[test]
fn the_agent_collects_on_the_twin_and_finetunes_on_it() {
    let (_twin, command, side) = twin_process("reach");
    let server = ServerProcess::start();
    let dir = tempfile::tempdir().unwrap();
    let robot = [
        "--robot".to_owned(),
        format!("controller=127.0.0.1:{command}"),
        "--robot".to_owned(),
        format!("side_channel=127.0.0.1:{side}"),
    ];
    let remote = ["--connect", server.endpoint.as_str(), "--namespace", server.namespace.as_str()];
    let small = ["--set", "img_size=64"];
    let agent = |args: &[&str]| {
        let out = Command::new(workspace_binary("fowm-agent")).args(args).output().unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        (out.status.success(), text)
    };
    let robot: Vec<&str> = robot.iter().map(String::as_str).collect();
    let data = dir.path().join("data");
    let collect = [
        &[
            "collect",
            "--task",
            "real/xarm7-reach",
            "--obs",
            "all",
            "--policy",
            "scripted:noise=0.3",
        ][..],
        &["--episodes", "3", "--out", data.to_str().unwrap()],
        &remote,
        &robot,
        &["--image-size", "64", "--action-repeat", "1"],
    ]
    .concat();
    let (ok, text) = agent(&collect);
    assert!(ok, "{text}");
    let run = dir.path().join("run");
    let train = [
        &["train", "--task", "real/xarm7-reach", "--dataset", data.to_str().unwrap()][..],
        &["--out", run.to_str().unwrap()],
        &remote,
        &robot,
        &small,
        &["--set", "mlp_dim=32", "--set", "batch_size=16", "--set", "num_samples=16"],
        &["--set", "num_elites=4", "--set", "iterations=1", "--set", "eval_episodes=1"],
        &["--set", "offline_steps=10", "--set", "eval_freq=10", "--set", "train_steps=10"],
    ]
    .concat();
    let (ok, text) = agent(&train);
    assert!(ok, "{text}");
    assert!(text.contains("before training") && text.contains("after"), "{text}");
    assert!(run.join("checkpoint.safetensors").exists());
}
