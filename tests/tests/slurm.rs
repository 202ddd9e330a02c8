//! `fowm-agent sweep --executor slurm` on a real Slurm: a single-node cluster (munged, slurmctld
//! and slurmd from Debian's munge and slurm-wlm, which `scripts/setup --slurm` installs) started
//! on loopback in a temporary folder. A tiny sweep is submitted, followed with `--status` to its
//! end, reported, and compared with the same sweep run by the local executor; then a task killed
//! mid-run is resumed by the next submission.

use fowm_tests::{eventually, free_port, text, workspace_binary};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;

/// A single-node Slurm cluster of this machine's cores, its files in a temporary folder.
struct Cluster {
    dir: tempfile::TempDir,
    daemons: Vec<Child>,
}

impl Cluster {
    /// Starts munged, slurmctld and slurmd; panics with the reason (and the daemons' logs) when
    /// the cluster does not come up.
    fn start() -> Self {
        for program in ["munged", "slurmctld", "slurmd", "sbatch", "squeue", "scancel", "sinfo"] {
            let found = Command::new("sh")
                .args(["-c", &format!("command -v {program} || test -x /usr/sbin/{program}")])
                .output()
                .is_ok_and(|o| o.status.success());
            assert!(
                found,
                "{program} is missing: run scripts/setup --slurm (Debian's slurm-wlm and munge)"
            );
        }
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_owned();
        let path = |name: &str| root.join(name).to_str().unwrap().to_owned();
        for sub in ["state", "spool", "log"] {
            std::fs::create_dir_all(root.join(sub)).unwrap();
        }
        let key: Vec<u8> = (0..1024u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect();
        std::fs::write(path("munge.key"), key).unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path("munge.key"), std::fs::Permissions::from_mode(0o400))
            .unwrap();
        let output_of = |program: &str, arg: &str| {
            let out = Command::new(program).arg(arg).output().unwrap().stdout;
            String::from_utf8(out).unwrap().trim().to_owned()
        };
        let (host, user) = (output_of("hostname", "-s"), output_of("id", "-un"));
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        let conf = format!(
            "ClusterName=fowmtest\n\
             SlurmctldHost={host}(127.0.0.1)\n\
             SlurmctldPort={}\n\
             SlurmdPort={}\n\
             SlurmUser={user}\n\
             SlurmdUser={user}\n\
             AuthType=auth/munge\n\
             AuthInfo=socket={}\n\
             CredType=cred/munge\n\
             StateSaveLocation={}\n\
             SlurmdSpoolDir={}\n\
             SlurmctldPidFile={}\n\
             SlurmdPidFile={}\n\
             SlurmctldLogFile={}\n\
             SlurmdLogFile={}\n\
             ProctrackType=proctrack/linuxproc\n\
             TaskPlugin=task/none\n\
             JobAcctGatherType=jobacct_gather/none\n\
             AccountingStorageType=accounting_storage/none\n\
             JobCompType=jobcomp/none\n\
             SelectType=select/cons_tres\n\
             SelectTypeParameters=CR_Core\n\
             MpiDefault=none\n\
             ReturnToService=2\n\
             MinJobAge=3600\n\
             NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} State=UNKNOWN\n\
             PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP\n",
            free_port(),
            free_port(),
            path("munge.sock"),
            path("state"),
            path("spool"),
            path("slurmctld.pid"),
            path("slurmd.pid"),
            path("log/slurmctld.log"),
            path("log/slurmd.log"),
        );
        std::fs::write(path("slurm.conf"), conf).unwrap();
        let spawn = |program: &str, args: &[String]| {
            Command::new(program)
                .args(args)
                .env("SLURM_CONF", path("slurm.conf"))
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(std::fs::File::create(path(&format!("log/{program}.stderr"))).unwrap())
                .spawn()
                .unwrap_or_else(|e| panic!("cannot start {program}: {e}"))
        };
        let munged: Vec<String> = [
            "-F".into(),
            "--force".into(),
            format!("--socket={}", path("munge.sock")),
            format!("--key-file={}", path("munge.key")),
            format!("--pid-file={}", path("munged.pid")),
            format!("--log-file={}", path("log/munged.log")),
            format!("--seed-file={}", path("munge.seed")),
        ]
        .into();
        let mut cluster = Cluster { dir, daemons: vec![spawn("munged", &munged)] };
        let socket = PathBuf::from(path("munge.sock"));
        cluster.wait_for("munged's socket", || socket.exists());
        cluster.daemons.push(spawn("slurmctld", &["-D".into()]));
        cluster.daemons.push(spawn("slurmd", &["-D".into(), "-N".into(), host]));
        cluster.wait_for("the node to be idle", || {
            let out = cluster.command("sinfo").args(["--noheader", "--format=%T"]).output();
            out.is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "idle")
        });
        cluster
    }

    fn wait_for(&self, what: &str, done: impl FnMut() -> bool) {
        if !eventually(Duration::from_secs(60), done) {
            panic!(
                "the test's Slurm cluster did not come up (waiting for {what}):\n{}",
                self.logs()
            );
        }
    }

    /// Every daemon's log, for failure messages.
    fn logs(&self) -> String {
        let mut all = String::new();
        for entry in std::fs::read_dir(self.dir.path().join("log")).unwrap() {
            let path = entry.unwrap().path();
            let text = std::fs::read_to_string(&path).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(15).collect();
            let tail: Vec<&str> = tail.into_iter().rev().collect();
            all += &format!("== {}\n{}\n", path.display(), tail.join("\n"));
        }
        all
    }

    /// `program` (a Slurm command, or fowm-agent) talking to this cluster.
    fn command(&self, program: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut command = Command::new(program);
        command.env("SLURM_CONF", self.dir.path().join("slurm.conf"));
        command
    }

    fn agent(&self, args: &[&str]) -> Output {
        self.command(workspace_binary("fowm-agent")).args(args).output().unwrap()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        for daemon in self.daemons.iter_mut().rev() {
            let _ = daemon.kill();
            let _ = daemon.wait();
        }
    }
}

/// A tiny experiment on xarm/reach whose dataset the sweep collects; `extra` goes into the
/// budget's overrides.
fn experiment(methods: &[&str], seeds: &[u64], extra: &str) -> String {
    let methods: String =
        methods.iter().map(|m| format!("[[methods]]\nmethod = \"{m}\"\n\n")).collect();
    format!(
        r#"
seeds = {seeds:?}

[tasks."xarm/reach"]
dataset = "reach"

[datasets.reach]
task = "xarm/reach"
collect = ["--policy", "scripted:noise=mixed", "--episodes", "6"]

{methods}
[budgets.tiny]
obs = "state"
set = [
    "mlp_dim=32", "batch_size=16", "num_samples=16", "num_elites=4", "iterations=1",
    "eval_episodes=2", "offline_steps=20", "eval_freq=20", {extra}
]
"#
    )
}

/// `sweep FILE --budget tiny --out OUT` with `extra`.
fn sweep(cluster: &Cluster, file: &Path, out: &Path, extra: &[&str]) -> Output {
    let args = [
        &["sweep", file.to_str().unwrap(), "--budget", "tiny", "--out", out.to_str().unwrap()][..],
        extra,
    ]
    .concat();
    cluster.agent(&args)
}

/// Polls `sweep --status` every second until no run is pending or running; returns the last
/// status.
fn wait_for_the_sweep(cluster: &Cluster, file: &Path, out: &Path) -> String {
    let deadline = std::time::Instant::now() + Duration::from_secs(600);
    loop {
        let status = sweep(cluster, file, out, &["--status"]);
        assert!(status.status.success(), "{}", text(&status));
        let last = String::from_utf8_lossy(&status.stdout).into_owned();
        if !last.lines().any(|l| l.starts_with("pending") || l.starts_with("running")) {
            return last;
        }
        let late = std::time::Instant::now() > deadline;
        assert!(!late, "the sweep did not end in 10 minutes:\n{last}\n{}", cluster.logs());
        std::thread::sleep(Duration::from_secs(1));
    }
}

fn eval_rows(run: &Path) -> String {
    std::fs::read_to_string(run.join("eval.csv")).unwrap()
}

#[test]
fn a_sweep_runs_on_slurm_as_it_runs_here_and_a_killed_task_resumes() {
    let cluster = Cluster::start();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("tiny.toml");
    std::fs::write(&file, experiment(&["fowm", "iql"], &[1, 2], r#""train_steps=25""#)).unwrap();

    // The same sweep here and on Slurm.
    let (local, cluster_out) = (dir.path().join("local"), dir.path().join("slurm"));
    let here = sweep(&cluster, &file, &local, &["--parallel", "2"]);
    assert!(here.status.success(), "{}", text(&here));
    let submitted = sweep(&cluster, &file, &cluster_out, &["--executor", "slurm"]);
    assert!(submitted.status.success(), "{}", text(&submitted));
    let said = text(&submitted);
    assert!(said.contains("4 runs, 0 finished, 4 to run on Slurm"), "{said}");
    assert!(said.contains("submitted the datasets' collection as Slurm job "), "{said}");
    assert!(said.contains("submitted 4 runs as Slurm array job "), "{said}");
    let summary = std::fs::read_to_string(cluster_out.join("sweep.toml")).unwrap();
    assert!(summary.contains("[[slurm_jobs]]") && summary.contains("data_job = "), "{summary}");
    let status = wait_for_the_sweep(&cluster, &file, &cluster_out);
    assert!(status.contains("4 runs: 4 finished"), "{status}\n{}", cluster.logs());
    let chunk = |out: &Path| std::fs::read(out.join("data/reach/chunk-00000.safetensors")).unwrap();
    assert!(chunk(&local) == chunk(&cluster_out), "both collected the same dataset");
    for method in ["fowm", "iql"] {
        for seed in [1, 2] {
            let run = format!("xarm/reach/{method}/seed-{seed}");
            let (a, b) = (eval_rows(&local.join(&run)), eval_rows(&cluster_out.join(&run)));
            assert!(a.lines().count() >= 3, "{a}");
            assert_eq!(a, b, "{run}: the same evaluations under both executors");
        }
    }
    let again = sweep(&cluster, &file, &cluster_out, &["--executor", "slurm"]);
    assert!(text(&again).contains("4 runs, 4 finished, 0 to run"), "{}", text(&again));
    assert!(text(&again).contains("nothing to submit"), "{}", text(&again));
    let report_dir = dir.path().join("report");
    let report = cluster.agent(&[
        "report",
        cluster_out.to_str().unwrap(),
        "--out",
        report_dir.to_str().unwrap(),
    ]);
    assert!(report.status.success(), "{}", text(&report));
    let md = std::fs::read_to_string(report_dir.join("report.md")).unwrap();
    assert!(md.contains("| fowm | 2 |") && md.contains("| iql | 2 |"), "{md}");

    // A run killed mid-way is failed in --status and resumed by the next submission; a live
    // task is not submitted twice.
    let long = dir.path().join("long.toml");
    let budget = r#""train_steps=400", "save_freq=50""#;
    std::fs::write(&long, experiment(&["fowm"], &[1], budget)).unwrap();
    let out = dir.path().join("kill");
    let first = sweep(&cluster, &long, &out, &["--executor", "slurm", "--cpus-per-run", "1"]);
    assert!(first.status.success(), "{}", text(&first));
    let run = out.join("xarm/reach/fowm/seed-1");
    // Killed in its online phase, after an evaluation there (each leaves a checkpoint).
    let online =
        || std::fs::read_to_string(run.join("eval.csv")).is_ok_and(|t| t.contains(",online,"));
    let started = eventually(Duration::from_secs(300), online);
    assert!(started, "no online evaluation in {}:\n{}", run.display(), cluster.logs());
    let twice = sweep(&cluster, &long, &out, &["--executor", "slurm"]);
    assert!(text(&twice).contains("nothing to submit"), "{}", text(&twice));
    assert!(text(&twice).contains("(1 more queued or running there)"), "{}", text(&twice));
    let summary = std::fs::read_to_string(out.join("sweep.toml")).unwrap();
    let job = summary.lines().find_map(|l| l.strip_prefix("job = \"")).unwrap();
    let job = job.trim_end_matches('"');
    let cancel = cluster.command("scancel").arg(format!("{job}_0")).output().unwrap();
    assert!(cancel.status.success(), "{}", text(&cancel));
    let status = wait_for_the_sweep(&cluster, &long, &out);
    assert!(status.starts_with("failed") && status.contains("CANCELLED"), "{status}");
    assert!(!run.join("curve.png").exists(), "killed before its end");
    let resumed = sweep(&cluster, &long, &out, &["--executor", "slurm"]);
    assert!(text(&resumed).contains("submitted 1 runs as Slurm array job "), "{}", text(&resumed));
    let status = wait_for_the_sweep(&cluster, &long, &out);
    assert!(status.contains("1 runs: 1 finished"), "{status}");
    let log = std::fs::read_to_string(run.join("train.log")).unwrap();
    let headers: Vec<&str> = log.lines().filter(|l| l.starts_with("== ")).collect();
    assert_eq!(headers.len(), 2, "{log}");
    assert!(headers[1].ends_with("--resume"), "{headers:?}");
    let steps: Vec<String> = eval_rows(&run)
        .lines()
        .skip(1)
        .map(|l| l.split(',').take(3).collect::<Vec<_>>().join(","))
        .collect();
    let unique: std::collections::BTreeSet<&String> = steps.iter().collect();
    assert_eq!(unique.len(), steps.len(), "no evaluation twice after the resume: {steps:?}\n{log}");
}
