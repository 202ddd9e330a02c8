//! The real-robot tasks through the server binary: a twin process (`fowm-server twin`) as the
//! controller, a server hosting `real/xarm7-reach` for a remote client, the emergency stop and the
//! operator's labels over zenoh, and the deployment's robot config.

use fowm_envs::{Env, EnvOptions, ErrorCode, ObsMode, RobotOptions};
use fowm_proto::{ClientKey, EnvId};
use fowm_tests::{workspace_binary, ServerProcess};
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};

/// A child process killed on drop (also when a test fails).
struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A `fowm-server twin` process on free ports, and the robot config it wrote for itself.
struct TwinProcess {
    _child: KillOnDrop,
    command: u16,
    robot_config: PathBuf,
    _dir: tempfile::TempDir,
}

impl TwinProcess {
    fn start(scene: &str) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let robot_config = dir.path().join("twin.toml");
        let out = ["--robot-config-out", robot_config.to_str().unwrap()];
        let (child, command) = twin_process(scene, &out);
        Self { _child: child, command, robot_config, _dir: dir }
    }

    /// A server whose robot config is the twin's.
    fn server(&self, extra: &[&str]) -> ServerProcess {
        let mut args = vec!["--robot-config", self.robot_config.to_str().unwrap()];
        args.extend(extra);
        ServerProcess::start_with(&args)
    }
}

/// A `fowm-server twin` process on free ports: (child, command port).
fn twin_process(scene: &str, extra: &[&str]) -> (KillOnDrop, u16) {
    let mut child = Command::new(workspace_binary("fowm-server"))
        .args(["twin", "--scene", scene, "--speed", "10"])
        .args(["--port", "0", "--report-port", "0", "--rich-port", "0", "--side-port", "0"])
        .args(extra)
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
    assert!(line.contains(", token "), "{line}");
    (KillOnDrop(child), ports[0])
}

fn robot_options(command: u16, reward: &str) -> EnvOptions {
    EnvOptions {
        obs: ObsMode::All,
        image_size: 96,
        robot: RobotOptions {
            controller: Some(format!("127.0.0.1:{command}")),
            reward: Some(reward.into()),
            ..RobotOptions::default()
        },
        ..EnvOptions::default()
    }
}

#[test]
fn a_remote_client_runs_the_real_reach_task_on_a_twin_and_stops_the_arm() {
    let twin = TwinProcess::start("reach");
    let server = twin.server(&[]);
    let client = server.client();
    let info = client.info(&server.name).unwrap();
    assert!(info.tasks.iter().any(|t| t == "real/xarm7-reach"), "{:?}", info.tasks);
    let options = robot_options(twin.command, "twin");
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
    let twin = TwinProcess::start("reach");
    let dir = tempfile::tempdir().unwrap();
    let admin_text = EnvId::random().to_string();
    let admin_file = dir.path().join("admin.key");
    std::fs::write(&admin_file, format!("{admin_text}\n")).unwrap();
    let server = twin.server(&["--admin-key-file", admin_file.to_str().unwrap()]);
    let client = server.client();
    let mut env = client
        .make_with(Some(&server.name), "real/xarm7-reach", &robot_options(twin.command, "operator"))
        .unwrap();
    env.reset(Some(0)).unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 0.0);
    let err = client.label(&server.name, 1.0, None).unwrap_err();
    assert!(err.message.contains("admin key"), "{err}");
    let label = Command::new(workspace_binary("fowm-server"))
        .args(["label", "success", "--server", &server.name, "--namespace", &server.namespace])
        .args(["--connect", &server.endpoint, "--admin-key-file", admin_file.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(label.status.success(), "{}", String::from_utf8_lossy(&label.stderr));
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 1.0);
    let admin = server.client().with_key(admin_text.parse::<ClientKey>().unwrap());
    assert!(admin.label(&server.name, 0.7, None).unwrap_err().message.contains("0.7"));
    admin.label(&server.name, 0.5, None).unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 0.5);
    // Another client's env (here a simulated one) resets without touching the arm's label.
    let mut other = server.client().make(Some(&server.name), "xarm/reach").unwrap();
    other.reset(Some(0)).unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 0.5);
    let arm = format!("127.0.0.1:{}", twin.command);
    admin.label(&server.name, 1.0, Some(&arm)).unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 1.0);
    let err = admin.label(&server.name, 1.0, Some("127.0.0.1:9")).unwrap_err();
    assert!(err.message.contains("no env labelled by the operator holds arm"), "{err}");
    // The episode's end ends its label: the next one starts at 0.
    env.reset(Some(0)).unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 0.0);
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
    // A host without its port is not an allowlist entry.
    std::fs::write(&path, "controllers = [\"192.168.1.207\"]\n").unwrap();
    let out = Command::new(workspace_binary("fowm-server"))
        .args(["--robot-config", path.to_str().unwrap(), "--listen", "tcp/127.0.0.1:0"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("must be host:port"));
    // A config that does not allow this machine's twin: making an env on it is refused.
    std::fs::write(&path, "controllers = [\"192.168.1.207:502\"]\n").unwrap();
    let server = ServerProcess::start_with(&["--robot-config", path.to_str().unwrap()]);
    let err = server
        .client()
        .make_with(Some(&server.name), "real/xarm7-reach", &robot_options(502, "operator"))
        .err()
        .unwrap();
    assert_eq!(err.code, ErrorCode::BadRequest);
    assert!(err.message.contains("not one this server allows (192.168.1.207:502)"), "{err}");
    // Without a robot config the server drives no arm.
    let bare = ServerProcess::start();
    let err = bare.client().make(Some(&bare.name), "real/xarm7-reach").err().unwrap();
    assert!(err.message.contains("drives no arm"), "{err}");
}

#[test]
fn calibrate_shows_what_the_vision_reward_sees() {
    let twin = TwinProcess::start("reach");
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(workspace_binary("fowm-server"))
        .args([
            "calibrate",
            "--task",
            "reach",
            "--robot-config",
            twin.robot_config.to_str().unwrap(),
        ])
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
    let twin = TwinProcess::start("reach");
    let server = twin.server(&[]);
    let dir = tempfile::tempdir().unwrap();
    let robot = ["--robot".to_owned(), format!("controller=127.0.0.1:{}", twin.command)];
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

#[test]
fn the_twins_robot_config_is_private_and_its_side_channel_wants_the_token() {
    use std::os::unix::fs::PermissionsExt;
    let twin = TwinProcess::start("reach");
    let mode = std::fs::metadata(&twin.robot_config).unwrap().permissions().mode();
    assert_eq!(mode & 0o777, 0o600, "it holds the token");
    let config = fowm_envs::real::RobotConfig::from_toml(
        &std::fs::read_to_string(&twin.robot_config).unwrap(),
    )
    .unwrap();
    assert!(config.twin);
    assert_eq!(config.controllers, [format!("127.0.0.1:{}", twin.command)]);
    let side = config.twin_side_channel.clone();
    assert!(side.starts_with("127.0.0.1:"), "{side}");
    let mut stranger = fowm_envs::real::sidecar::SideChannel::new(side.clone(), "f".repeat(32));
    assert!(stranger.truth().is_err(), "a process without the token is turned away");
    let mut insider =
        fowm_envs::real::sidecar::SideChannel::new(side, config.twin_token.clone().unwrap());
    assert_eq!(insider.truth().unwrap().scene, "reach");
}

/// A port on loopback whose accept queue is full: a connection to it hangs until the driver's
/// timeout. The listener and the queued connections returned with it hold it so while alive.
fn silent_controller() -> (std::net::SocketAddr, (std::net::TcpListener, Vec<std::net::TcpStream>))
{
    use std::net::{TcpListener, TcpStream};
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let address = listener.local_addr().unwrap();
    let mut queued = Vec::new();
    while let Ok(stream) =
        TcpStream::connect_timeout(&address, std::time::Duration::from_millis(200))
    {
        queued.push(stream);
        assert!(queued.len() < 10_000, "the accept queue never filled");
    }
    (address, (listener, queued))
}

#[test]
fn a_controller_that_never_answers_holds_up_no_other_request() {
    use std::time::Duration;
    let silent: Vec<_> =
        (0..=fowm_proto::MAX_MAKES_IN_FLIGHT).map(|_| silent_controller()).collect();
    let addresses: Vec<String> = silent.iter().map(|(a, _)| a.to_string()).collect();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("robot.toml");
    std::fs::write(&path, format!("controllers = {addresses:?}\n")).unwrap();
    let server = ServerProcess::start_with(&["--robot-config", path.to_str().unwrap()]);
    let on = |port: u16| robot_options(port, "operator");
    let makes: Vec<_> = silent[1..]
        .iter()
        .map(|(address, _)| {
            let (client, name, options) =
                (server.client(), server.name.clone(), on(address.port()));
            std::thread::spawn(move || {
                client.make_with(Some(&name), "real/xarm7-reach", &options).err()
            })
        })
        .collect();
    let other = server.client();
    // Each make holds one place; one more (on another arm) is told to come back.
    let full = fowm_tests::eventually(Duration::from_secs(10), || {
        other
            .make_with(Some(&server.name), "real/xarm7-reach", &on(silent[0].0.port()))
            .err()
            .is_some_and(|e| {
                e.code == ErrorCode::Busy && e.message.contains("makes are in progress")
            })
    });
    assert!(full, "the makes never ran side by side");
    // Meanwhile info and status answer.
    assert_eq!(other.info(&server.name).unwrap().server, server.name);
    other.status(&server.name).unwrap();
    assert!(makes.iter().any(|m| !m.is_finished()), "info waited for the makes");
    for (make, address) in makes.into_iter().zip(&addresses[1..]) {
        let err = make.join().unwrap().expect("no controller answered");
        assert_eq!(err.code, ErrorCode::RobotError, "{err}");
        assert_eq!(err.message, format!("cannot reach controller {address}"), "said alike");
    }
}
