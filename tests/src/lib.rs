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

/// Starts what `start` starts on `PREFIX:PORT` for a port of 127.0.0.1 that was free a moment
/// ago; if another process took that port before it could bind it (`start` then fails with a
/// log saying the address is in use), tries another. Returns the endpoint and what started.
pub fn on_a_free_port<T>(
    prefix: &str,
    mut start: impl FnMut(&str) -> Result<T, String>,
) -> (String, T) {
    const TRIES: usize = 5;
    for _ in 0..TRIES {
        let endpoint = format!("{prefix}:{}", free_port());
        match start(&endpoint) {
            Ok(started) => return (endpoint, started),
            Err(log) if log.contains("Address already in use") => continue,
            Err(log) => panic!("{endpoint}: it exited before it was ready:\n{log}"),
        }
    }
    panic!("{TRIES} free ports in a row were taken before the process bound them")
}

/// A TCP port on 127.0.0.1 that was free a moment ago (another process may take it before the
/// caller binds it: listeners go through [`on_a_free_port`]).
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

/// A process's peak resident memory (VmHWM) in MiB.
pub fn peak_rss_mib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status.lines().find(|l| l.starts_with("VmHWM:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() / 1024
}

/// A namespace no other test of this run uses.
pub fn unique_namespace() -> String {
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    format!("fowmtest/{}-{}", std::process::id(), COUNTER.fetch_add(1, Ordering::Relaxed))
}

/// A child process past its ready line, killed on drop; its stderr is collected (and passed on
/// to the test's stderr).
pub struct ReadyProcess {
    child: Child,
    /// The line that said it was ready.
    ready_line: String,
    log: Arc<Mutex<String>>,
    stderr_reader: Option<std::thread::JoinHandle<()>>,
}

impl ReadyProcess {
    /// Spawns `command` with stdout and stderr piped here and waits up to 60 s for a stdout line
    /// that contains `ready`; if the process exits first, returns what it wrote on stderr.
    pub fn spawn(command: &mut Command, ready: &str) -> Result<Self, String> {
        let mut child = command
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("spawn {command:?}: {e}"));
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        let ready = ready.to_owned();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if line.contains(&ready) {
                    let _ = tx.send(line);
                }
            }
        });
        let log = Arc::new(Mutex::new(String::new()));
        let stderr = child.stderr.take().unwrap();
        let sink = log.clone();
        let stderr_reader = std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                eprintln!("{line}");
                let mut log = sink.lock().unwrap();
                log.push_str(&line);
                log.push('\n');
            }
        });
        let mut process =
            Self { child, ready_line: String::new(), log, stderr_reader: Some(stderr_reader) };
        match rx.recv_timeout(Duration::from_secs(60)) {
            Ok(line) => {
                process.ready_line = line;
                Ok(process)
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                // Its stdout closed without the ready line: it exited; its stderr says why.
                process.wait();
                Err(process.log())
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {
                process.kill();
                panic!("{command:?} printed no ready line within 60 s")
            }
        }
    }

    /// The line that said it was ready.
    pub fn ready_line(&self) -> &str {
        &self.ready_line
    }

    /// What it wrote on stderr so far (all of it once it has exited).
    pub fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    /// The child's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Kills it now.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        self.wait();
    }

    /// Sends SIGTERM and waits for the exit status.
    pub fn terminate(&mut self) -> std::process::ExitStatus {
        let _ = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
        self.wait().expect("wait for the child")
    }

    /// Waits for the exit, then for the end of its stderr.
    fn wait(&mut self) -> Option<std::process::ExitStatus> {
        let status = self.child.wait().ok();
        if let Some(reader) = self.stderr_reader.take() {
            let _ = reader.join();
        }
        status
    }
}

impl Drop for ReadyProcess {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A `fowm-server` child process, killed on drop.
pub struct ServerProcess {
    process: ReadyProcess,
    pub endpoint: String,
    pub namespace: String,
    pub name: String,
}

impl ServerProcess {
    /// Starts a server listening on a fresh loopback port and waits for its ready line.
    pub fn start() -> Self {
        Self::start_with(&[])
    }

    /// Starts a server with extra command-line arguments.
    pub fn start_with(extra: &[&str]) -> Self {
        let (namespace, name) = (unique_namespace(), format!("srv{}", free_port()));
        let (_, server) = on_a_free_port("tcp/127.0.0.1", |endpoint| {
            let mut args = vec!["--listen", endpoint];
            args.extend(extra);
            Self::try_spawn_with_env(endpoint, &namespace, &name, &args, &[])
        });
        server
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
        Self::try_spawn_with_env(endpoint, namespace, name, args, vars)
            .unwrap_or_else(|log| panic!("fowm-server exited before its ready line:\n{log}"))
    }

    /// [`ServerProcess::spawn_with_env`], or what the server wrote on stderr if it exited before
    /// its ready line.
    pub fn try_spawn_with_env(
        endpoint: &str,
        namespace: &str,
        name: &str,
        args: &[&str],
        vars: &[(&str, &str)],
    ) -> Result<Self, String> {
        let mut command = Command::new(workspace_binary("fowm-server"));
        command
            .args(["--namespace", namespace, "--name", name])
            .args(args)
            .envs(vars.iter().copied());
        let process = ReadyProcess::spawn(&mut command, " ready ")?;
        let (endpoint, namespace, name) = (endpoint.into(), namespace.into(), name.into());
        Ok(Self { process, endpoint, namespace, name })
    }

    /// What the server wrote on stderr so far.
    pub fn log(&self) -> String {
        self.process.log()
    }

    /// The public key that seals the server's replies, from its ready line.
    pub fn identity(&self) -> fowm_proto::PublicKey {
        let line = self.process.ready_line();
        let hex = line.rsplit_once("identity ").map(|(_, rest)| rest.trim_end_matches(')'));
        hex.and_then(|h| h.parse().ok())
            .unwrap_or_else(|| panic!("no identity in the ready line {line:?}"))
    }

    /// A client connected to this server.
    pub fn client(&self) -> Client {
        Client::open(&SessionOptions::connect_to(&self.endpoint), &self.namespace)
            .expect("client session")
    }

    /// The child's process id.
    pub fn pid(&self) -> u32 {
        self.process.pid()
    }

    /// Kills the server now.
    pub fn kill(&mut self) {
        self.process.kill();
    }

    /// Sends SIGTERM and waits for the exit status.
    pub fn terminate(&mut self) -> std::process::ExitStatus {
        self.process.terminate()
    }
}

/// A router (`fowm-server --mode router`, which hosts envs too) and servers named `names`
/// connected to it as clients, in a fresh namespace; returns once a client through the router sees
/// all of them: (router endpoint, namespace, router, servers).
pub fn router_and_servers(names: &[&str]) -> (String, String, ServerProcess, Vec<ServerProcess>) {
    let namespace = unique_namespace();
    let (endpoint, router) = on_a_free_port("tcp/127.0.0.1", |endpoint| {
        let args = ["--mode", "router", "--listen", endpoint];
        ServerProcess::try_spawn_with_env(endpoint, &namespace, "router", &args, &[])
    });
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_server_on_a_taken_port_says_so_and_another_port_is_tried() {
        // The message the retry looks for is the server's own.
        let taken = TcpListener::bind("127.0.0.1:0").unwrap();
        let endpoint = format!("tcp/{}", taken.local_addr().unwrap());
        let args = ["--listen", endpoint.as_str()];
        let log =
            ServerProcess::try_spawn_with_env(&endpoint, &unique_namespace(), "x", &args, &[])
                .err()
                .expect("a server cannot listen on a taken port");
        assert!(log.contains("Address already in use"), "{log}");
        // A start that finds its first port taken gets another.
        let mut tried = Vec::new();
        let (endpoint, ()) = on_a_free_port("tcp/127.0.0.1", |endpoint| {
            tried.push(endpoint.to_owned());
            match tried.len() {
                1 => Err("... Address already in use (os error 98) ...".to_owned()),
                _ => Ok(()),
            }
        });
        assert_eq!(tried.len(), 2);
        assert_eq!(endpoint, tried[1]);
    }
}
