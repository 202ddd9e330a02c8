"""docs/examples/: each script runs as a user would run it (its own process, its own arguments), at a
tiny size. The LeRobot one runs in test_lerobot.py, beside the packages it needs."""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from pathlib import Path

from fowm.servers.local_server import find_binary, on_a_free_port, spawn_ready
from packages import install

EXAMPLES = Path(__file__).resolve().parents[2] / "docs" / "examples"

TINY = ["mlp_dim=32", "batch_size=16", "num_samples=16", "num_elites=4", "iterations=1", "eval_episodes=1"]


def run_example(name: str, *args: str, pythonpath: Path | None = None, timeout: float = 600) -> str:
    environment = None if pythonpath is None else {**os.environ, "PYTHONPATH": str(pythonpath)}
    out = subprocess.run([sys.executable, str(EXAMPLES / name), *args], capture_output=True, text=True, check=False,
                         env=environment, timeout=timeout)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def agent_cli(*args: str) -> None:
    out = subprocess.run([str(find_binary("fowm-agent")), *args], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stdout + out.stderr


def test_every_example_has_a_test():
    tested = {"sb3_remote_env.py", "agent_service_loop.py", "finetune_on_twin.py", "collect_to_lerobot.py"}
    assert {path.name for path in EXAMPLES.glob("*.py")} == tested


def test_sb3_on_a_remote_env(server):
    cache = install("stable-baselines3-2.9.2", ["stable-baselines3==2.9.2"])
    out = run_example("sb3_remote_env.py", "--connect", server.endpoint, "--namespace", server.namespace,
                      "--envs", "2", "--steps", "100", pythonpath=cache)
    assert "SAC on xarm/reach after 100 steps: return" in out and "over 2 episodes" in out


def test_a_python_loop_finetunes_through_the_agent_service(tmp_path):
    agent_cli("collect", "--task", "xarm/reach", "--policy", "scripted:noise=mixed", "--episodes", "2",
              "--out", str(tmp_path / "data"))
    agent_cli("train", "--task", "xarm/reach", "--dataset", str(tmp_path / "data"), "--out", str(tmp_path / "run"),
              *[arg for key in [*TINY, "offline_steps=10", "train_steps=0"] for arg in ("--set", key)])
    subprocess.run([str(find_binary("fowm-server")), "keygen", "--out", str(tmp_path / "learner.key")], check=True,
                   capture_output=True)
    namespace = f"examples/{uuid.uuid4().hex[:8]}"
    command = [str(find_binary("fowm-agent")), "serve", "--task", "xarm/reach", "--checkpoint", str(tmp_path / "run"),
               "--learn", "--namespace", namespace, "--name", "lab-agent",
               "--learner-key-file", str(tmp_path / "learner.key.pub")]
    endpoint, proc = on_a_free_port(lambda endpoint: spawn_ready(command, endpoint))
    try:
        out = run_example("agent_service_loop.py", "--agent", endpoint, "--namespace", namespace, "--key",
                          str(tmp_path / "learner.key"), "--episodes", "2")
    finally:
        proc.kill()
        proc.wait()
    assert "episode 1: success" in out, out
    saved = out.strip().splitlines()[-1].removeprefix("saved ")
    assert Path(saved).parent == tmp_path / "run" and Path(saved).name.startswith("served-"), out


def test_finetuning_on_the_robot_twin(tmp_path):
    out = run_example("finetune_on_twin.py", "--episodes", "2", "--offline-steps", "10", "--train-steps", "10",
                      "--out", str(tmp_path / "twin"), *[arg for key in [*TINY, "eval_freq=10"] for arg in ("--set", key)])
    run = tmp_path / "twin" / "run"
    assert (run / "eval.csv").is_file() and (run / "checkpoint.safetensors").is_file(), out
    assert "online" in (run / "eval.csv").read_text()
