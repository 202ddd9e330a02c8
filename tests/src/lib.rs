//! Helpers for cross-process tests: run a real `fowm-server` binary on a free loopback port.

use fowm_client::{Client, SessionOptions};
use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::Duration;

/// A binary of this workspace, next to the running test executable (target/<profile>/NAME).
pub fn workspace_binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let profile_dir =
        exe.parent().and_then(|deps| deps.parent()).expect("target/<profile>/deps layout");
    let path = profile_dir.join(name);
    assert!(
        path.exists(),
        "{} is missing: run `cargo build --release --workspace` first",
        path.display()
    );
    path
}

/// A TCP port on 127.0.0.1 that was free a moment ago.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).expect("a free port").port()
}

/// Waits up to `limit` for `done`, polling every 50 ms; whether it came true.
pub fn eventually(limit: Duration, mut done: impl FnMut() -> bool) -> bool {
    let deadline = std::time::Instant::now() + limit;
    while std::time::Instant::now() < deadline {
        if done() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    done()
}

/// A namespace no other test of this run uses.
pub fn unique_namespace() -> String {
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    format!("fowmtest/{}-{}", std::process::id(), COUNTER.fetch_add(1, Ordering::Relaxed))
}

/// A `fowm-server` child process, killed on drop.
pub struct ServerProcess {
    child: Child,
    pub endpoint: String,
    pub namespace: String,
    pub name: String,
    /// Everything it wrote on stderr so far (also passed on to the test's stderr).
    log: Arc<Mutex<String>>,
}

impl ServerProcess {
    /// Starts a server listening on a fresh loopback port and waits for its ready line.
    pub fn start() -> Self {
        Self::start_with(&[])
    }

    /// Starts a server with extra command-line arguments.
    pub fn start_with(extra: &[&str]) -> Self {
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let mut args = vec!["--listen", &endpoint];
        args.extend(extra);
        Self::spawn(&endpoint, &unique_namespace(), &format!("srv{}", free_port()), &args)
    }

    /// Starts `fowm-server --namespace NAMESPACE --name NAME ARGS...`, which clients reach at
    /// `endpoint` (its own listen endpoint, or a router's), and waits for its ready line.
    pub fn spawn(endpoint: &str, namespace: &str, name: &str, args: &[&str]) -> Self {
        Self::spawn_with_env(endpoint, namespace, name, args, &[])
    }

    /// [`ServerProcess::spawn`] with extra environment variables.
    pub fn spawn_with_env(
        endpoint: &str,
        namespace: &str,
        name: &str,
        args: &[&str],
        vars: &[(&str, &str)],
    ) -> Self {
        let (endpoint, namespace, name) =
            (endpoint.to_owned(), namespace.to_owned(), name.to_owned());
        let mut child = Command::new(workspace_binary("fowm-server"))
            .args(["--namespace", &namespace, "--name", &name])
            .args(args)
            .envs(vars.iter().copied())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn fowm-server");
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if line.contains(" ready ") {
                    let _ = tx.send(());
                }
            }
        });
        let log = Arc::new(Mutex::new(String::new()));
        let stderr = child.stderr.take().unwrap();
        let sink = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                eprintln!("{line}");
                let mut log = sink.lock().unwrap();
                log.push_str(&line);
                log.push('\n');
            }
        });
        rx.recv_timeout(Duration::from_secs(60)).expect("fowm-server printed its ready line");
        Self { child, endpoint, namespace, name, log }
    }

    /// What the server wrote on stderr so far.
    pub fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    /// A client connected to this server.
    pub fn client(&self) -> Client {
        Client::open(&SessionOptions::connect_to(&self.endpoint), &self.namespace)
            .expect("client session")
    }

    /// The child's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Kills the server now.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Sends SIGTERM and waits for the exit status.
    pub fn terminate(&mut self) -> std::process::ExitStatus {
        let _ = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
        self.child.wait().expect("wait for fowm-server")
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A router (`fowm-server --mode router`, which hosts envs too) and servers named `names`
/// connected to it as clients, in a fresh namespace; returns once a client through the router sees
/// all of them: (router endpoint, namespace, router, servers).
pub fn router_and_servers(names: &[&str]) -> (String, String, ServerProcess, Vec<ServerProcess>) {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let namespace = unique_namespace();
    let router = ServerProcess::spawn(
        &endpoint,
        &namespace,
        "router",
        &["--mode", "router", "--listen", &endpoint],
    );
    let servers: Vec<_> = names
        .iter()
        .map(|name| {
            ServerProcess::spawn(
                &endpoint,
                &namespace,
                name,
                &["--mode", "client", "--connect", &endpoint],
            )
        })
        .collect();
    let client =
        Client::open(&SessionOptions::connect_to(&endpoint), &namespace).expect("a client");
    let all = names.len() + 1;
    assert!(
        eventually(Duration::from_secs(10), || client.servers().is_ok_and(|s| s.len() == all)),
        "the router and {names:?} meet"
    );
    (endpoint, namespace, router, servers)
}

/// Runs `fowm-agent` with `args` and waits for it.
pub fn agent(args: &[&str]) -> std::process::Output {
    std::process::Command::new(workspace_binary("fowm-agent"))
        .args(args)
        .output()
        .expect("run fowm-agent")
}

/// A process's stdout and stderr, for assertion messages.
pub fn text(out: &std::process::Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

/// Collects 6 episodes of xarm/reach from the noisy scripted expert (mixed noise) into
/// `dir`/data, in-process, with `extra` collect arguments; returns the dataset folder.
pub fn collect_reach(dir: &std::path::Path, extra: &[&str]) -> PathBuf {
    let data = dir.join("data");
    let args = [
        "collect",
        "--task",
        "xarm/reach",
        "--policy",
        "scripted:noise=mixed",
        "--episodes",
        "6",
        "--out",
        data.to_str().unwrap(),
    ];
    let out = agent(&[&args[..], extra].concat());
    assert!(out.status.success(), "{}", text(&out));
    data
}
