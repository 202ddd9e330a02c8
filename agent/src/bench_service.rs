//! `fowm-agent bench-service`: what the agent service and distributed rollouts cost. One planned
//! action of a full-size FOWM agent in-process against the same agent asked over zenoh
//! (`fowm-agent serve` as a process of its own, a client on loopback), and scripted-policy
//! collection throughput with 1, 4 and 8 envs over one and two `fowm-server` processes.
//! `FOWM_BENCH_SERVICE_LOG=1 FOWM_LOG=fowm_agent=debug` shows the service's own time per act.

use crate::actor::Actor;
use crate::learner::Method;
use crate::train::{train, TrainOptions};
use fowm_client::{AgentClient, Client, SessionOptions};
use fowm_data::collect::{collect, CollectPlan, Target};
use fowm_data::source::EnvSource;
use fowm_envs::EnvOptions;
use fowm_lab::config::Config;
use rand::SeedableRng;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Instant;

/// How much to measure.
pub struct ServiceBench {
    /// Timed actions per side.
    pub acts: usize,
    /// Episodes per collection run.
    pub episodes: usize,
}

/// Runs every measurement and returns the report.
pub fn run(plan: &ServiceBench) -> anyhow::Result<String> {
    let dir = tempfile_dir()?;
    let checkpoint = full_size_agent(&dir)?;
    let mut report = String::from("agent service and distributed rollouts (xarm/reach, state)\n");
    let (local, remote) = act_latency(&checkpoint, plan.acts)?;
    report += &format!(
        "act, one planned action (512+51 samples, 6 iterations, horizon 5): in-process p50 {:.1} ms, \
         over zenoh p50 {:.1} ms ({:.2}x, +{:.1} ms)\n",
        local * 1e3,
        remote * 1e3,
        remote / local,
        (remote - local) * 1e3
    );
    report += "collection, scripted policy: steps/s (envs × servers)\n";
    let mut one = Vec::new();
    for servers in [1usize, 2] {
        let network = Network::start(servers)?;
        let mut line = format!("  {servers} server{}:", if servers == 1 { " " } else { "s" });
        for envs in [1usize, 4, 8] {
            let rate = collection_rate(&network, envs, plan.episodes, &dir)?;
            if servers == 1 {
                one.push(rate);
            }
            line += &format!("  {envs} envs {rate:>7.0}");
            if servers == 2 {
                line += &format!(
                    " ({:.2}x of 1 server)",
                    rate / one[[1, 4, 8].iter().position(|&e| e == envs).unwrap()]
                );
            }
        }
        report += &line;
        report.push('\n');
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(report.trim_end().to_owned())
}

fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("fowm-bench-service-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

/// A full-size FOWM agent for xarm/reach after one offline update (weights do not change the
/// cost of planning).
fn full_size_agent(dir: &Path) -> anyhow::Result<PathBuf> {
    let data = dir.join("data");
    let plan = CollectPlan {
        task: "xarm/reach".into(),
        options: EnvOptions { action_repeat: 2, ..EnvOptions::default() },
        policy: "scripted:noise=0.2".into(),
        seed: 0,
        target: Target::Episodes(2),
        envs: 1,
        source: EnvSource::InProcess,
        command: "fowm-agent bench-service".into(),
    };
    collect(&plan, &data, false, None, |_| {})?;
    let sets =
        ["offline_steps=1", "train_steps=0", "eval_episodes=1", "eval_freq=1000"].map(String::from);
    let run = dir.join("run");
    train(&TrainOptions::new(
        "xarm/reach",
        Method::Fowm,
        Some(data),
        run.clone(),
        Config::resolve("xarm/reach", Method::Fowm, None, &sets)?,
    ))?;
    Ok(run.join(crate::checkpoint::CHECKPOINT))
}

fn p50(mut seconds: Vec<f64>) -> f64 {
    seconds.sort_by(f64::total_cmp);
    seconds[seconds.len() / 2]
}

/// The median seconds of one act, in-process and through the service.
fn act_latency(checkpoint: &Path, acts: usize) -> anyhow::Result<(f64, f64)> {
    let mut env = fowm_envs::make("xarm/reach")?;
    let obs = env.reset(Some(0))?.obs;
    let (info, config, learner) = crate::load_agent(checkpoint, tch::Device::Cpu)?;
    let mut actor = Actor::new(info.method, &config);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    actor.act(&learner, &obs, true, &mut rng)?; // warm-up
    let local = (0..acts)
        .map(|_| {
            let started = Instant::now();
            actor.act(&learner, &obs, true, &mut rng).map(|_| started.elapsed().as_secs_f64())
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    drop(learner);
    // The service in a process of its own, as it runs for a user.
    let namespace = format!("bench/{}", std::process::id());
    let (endpoint, mut service) = on_a_free_port(|endpoint| {
        let mut command = Command::new(std::env::current_exe()?);
        command
            .args(["serve", "--task", "xarm/reach", "--name", "bench", "--namespace", &namespace])
            .args(["--listen", endpoint, "--checkpoint"])
            .arg(checkpoint)
            .stderr(if std::env::var_os("FOWM_BENCH_SERVICE_LOG").is_some() {
                Stdio::inherit()
            } else {
                Stdio::null()
            });
        spawn_ready(&mut command)
    })?;
    let client = Client::open(&SessionOptions::connect_to(&endpoint), &namespace)?;
    let agent = AgentClient::new(client, "bench");
    agent.act(&obs, true, false)?; // warm-up, and the agent's session resolved
    let remote = (0..acts)
        .map(|_| {
            let started = Instant::now();
            agent.act(&obs, false, false).map(|_| started.elapsed().as_secs_f64())
        })
        .collect::<Result<Vec<_>, _>>();
    let _ = service.kill();
    let _ = service.wait();
    let remote = remote?;
    Ok((p50(local), p50(remote)))
}

/// Runs `start` on `tcp/127.0.0.1:PORT` for a port that was free a moment ago, and on another if
/// it fails (another process may have taken the port first); returns the endpoint and what started.
fn on_a_free_port<T>(
    mut start: impl FnMut(&str) -> anyhow::Result<T>,
) -> anyhow::Result<(String, T)> {
    const TRIES: usize = 5;
    let mut failed = Vec::new();
    for _ in 0..TRIES {
        let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        match start(&endpoint) {
            Ok(started) => return Ok((endpoint, started)),
            Err(e) => failed.push(format!("{endpoint}: {e:#}")),
        }
    }
    anyhow::bail!("{TRIES} tries failed:\n{}", failed.join("\n"))
}

/// Spawns `command` with its stdout piped here and waits for its ready line (` ready `).
fn spawn_ready(command: &mut Command) -> anyhow::Result<Child> {
    let mut child = command.stdout(Stdio::piped()).spawn()?;
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("piped")).read_line(&mut line)?;
    if !line.contains(" ready ") {
        let _ = child.kill();
        let _ = child.wait();
        anyhow::bail!("{command:?} exited before its ready line");
    }
    Ok(child)
}

/// `fowm-server` processes: the first a router (it hosts envs too), the others connected to it.
struct Network {
    endpoint: String,
    namespace: String,
    children: Vec<Child>,
}

impl Network {
    fn start(servers: usize) -> anyhow::Result<Self> {
        let binary = std::env::current_exe()?.with_file_name("fowm-server");
        anyhow::ensure!(binary.exists(), "{} is missing: build the workspace", binary.display());
        let namespace = format!("bench/{}-{servers}", std::process::id());
        let server = |i: usize, mode: &str, endpoint: &str| {
            let mut command = Command::new(&binary);
            command.args(["--namespace", &namespace, "--name", &format!("bench{i}")]);
            let endpoint_flag = if mode == "router" { "--listen" } else { "--connect" };
            command.args(["--mode", mode, endpoint_flag, endpoint]).stderr(Stdio::null());
            spawn_ready(&mut command)
        };
        let (endpoint, router) = on_a_free_port(|endpoint| server(0, "router", endpoint))?;
        let mut children = vec![router];
        for i in 1..servers {
            children.push(server(i, "client", &endpoint)?);
        }
        let network = Self { endpoint, namespace, children };
        let client =
            Client::open(&SessionOptions::connect_to(&network.endpoint), &network.namespace)?;
        let started = Instant::now();
        while client.servers()?.len() < servers {
            anyhow::ensure!(started.elapsed().as_secs() < 20, "the servers did not meet");
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        Ok(network)
    }
}

impl Drop for Network {
    fn drop(&mut self) {
        for child in &mut self.children {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Env steps per second of a scripted collection with `envs` envs spread over the network.
fn collection_rate(
    network: &Network,
    envs: usize,
    episodes: usize,
    dir: &Path,
) -> anyhow::Result<f64> {
    let out = dir.join(format!("collect-{}-{envs}", network.children.len()));
    let plan = CollectPlan {
        task: "xarm/reach".into(),
        options: EnvOptions::default(),
        policy: "scripted:noise=0.2".into(),
        seed: 0,
        target: Target::Episodes(episodes),
        envs,
        source: EnvSource::Remote {
            endpoint: network.endpoint.clone(),
            namespace: network.namespace.clone(),
            zenoh_config: None,
            servers: Vec::new(),
        },
        command: "fowm-agent bench-service".into(),
    };
    let started = Instant::now();
    let manifest = collect(&plan, &out, false, None, |_| {})?;
    Ok(manifest.steps as f64 / started.elapsed().as_secs_f64())
}
