"""A Python loop drives an env and the agent service (`fowm-agent serve --learn`) through whole
online episodes: the agent acts, learns from what it is told, and answers bad requests with errors."""

from __future__ import annotations

import os
import subprocess
import uuid

import numpy as np
import pytest

import fowm
from fowm.servers.local_server import find_binary, on_a_free_port, spawn_ready

TINY = ["--set", "mlp_dim=32", "--set", "batch_size=16", "--set", "num_samples=16", "--set", "num_elites=4",
        "--set", "iterations=1", "--set", "eval_episodes=1", "--set", "offline_steps=20", "--set", "eval_freq=20",
        "--set", "train_steps=0"]


def agent_cli(*args: str) -> str:
    out = subprocess.run([str(find_binary("fowm-agent")), *args], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    """A reach agent pretrained offline for a few updates on scripted data."""
    root = tmp_path_factory.mktemp("agent")
    agent_cli("collect", "--task", "xarm/reach", "--policy", "scripted:noise=mixed", "--episodes", "4",
              "--out", str(root / "data"))
    agent_cli("train", "--task", "xarm/reach", "--dataset", str(root / "data"), "--out", str(root / "run"), *TINY)
    return root / "run" / "checkpoint.safetensors"


@pytest.fixture
def service(pretrained, tmp_path):
    namespace, name = f"agenttest/{uuid.uuid4().hex[:8]}", "lab-agent"
    # The learner signs: the agent holds its public key, nothing of it crosses the wire.
    subprocess.run([str(find_binary("fowm-server")), "keygen", "--out", str(tmp_path / "learner.key")], check=True,
                   capture_output=True)
    command = [str(find_binary("fowm-agent")), "serve", "--task", "xarm/reach", "--checkpoint", str(pretrained),
               "--learn", "--namespace", namespace, "--name", name,
               "--learner-key-file", str(tmp_path / "learner.key.pub")]
    endpoint, proc = on_a_free_port(lambda endpoint: spawn_ready(command, endpoint, rest_of_stdout=True))
    seed = fowm.client.read_signing_key(str(tmp_path / "learner.key"))
    client = fowm.AgentClient(endpoint, name=name, namespace=namespace, signing_key=seed)
    yield proc, client
    client.close()
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def test_the_agent_states_its_contract_and_makes_the_env_it_was_trained_in(service):
    _, agent = service
    status = agent.status()
    assert status["env"]["action_repeat"] == 2 and status["env"]["obs"] == "state"
    assert status["observations"] == {"state": {"dtype": "float32", "shape": [14]}}
    assert status["max_episode_steps"] == 25
    env = agent.make_env()
    try:
        assert env.unwrapped.make_options["action_repeat"] == 2
        agent.check_env(env)
    finally:
        env.close()
    # fowm.make's default action repeat (1) is not the agent's (2): the loop would run at another rate.
    plain = fowm.make("xarm/reach")
    try:
        with pytest.raises(ValueError, match="'action_repeat': 1"):
            agent.check_env(plain)
    finally:
        plain.close()
    with pytest.raises(ValueError, match="another setting"):
        agent.make_env(action_repeat=1)


def test_python_drives_an_online_episode_loop_and_the_agent_learns_from_it(service, pretrained):
    proc, agent = service
    pretrained_bytes = pretrained.read_bytes()
    env = agent.make_env()
    try:
        before = agent.status()
        assert before["task"] == "xarm/reach" and before["learning"] and before["steps"] == 0
        probe, _ = env.reset(seed=7)
        first_action = agent.act(probe, eval=True)
        for episode in range(2):
            obs, _ = env.reset(seed=episode)
            t0 = True
            while True:
                action = agent.act(obs, t0=t0)
                t0 = False
                assert action.shape == (3,) and np.all(np.abs(action) <= 1.0)
                next_obs, reward, terminated, truncated, info = env.step(action)
                agent.observe(obs=obs, action=action, reward=reward, next_obs=next_obs, terminated=terminated,
                              truncated=truncated, success=info["is_success"])
                obs = next_obs
                if terminated or truncated:
                    break
        status = agent.status()
        assert status["steps"] == 2 * env.unwrapped.max_episode_steps and status["episodes"] == 2
        # Learning runs beside acting: wait until it has caught up with the data.
        import time
        deadline = time.monotonic() + 120
        while agent.status()["pending_updates"] > 0 and time.monotonic() < deadline:
            time.sleep(0.2)
        status = agent.status()
        assert status["pending_updates"] == 0
        assert status["updates"] >= before["updates"] + status["steps"], status
        assert set(status["losses"]) >= {"consistency_loss", "value_loss", "pi_loss"}
        assert status["success_rate"] is not None
        assert not np.allclose(agent.act(probe, eval=True), first_action), "the model changed"
        path = agent.save()
        # A new checkpoint beside the pretrained one, which is kept as it was.
        assert os.path.dirname(path) == str(pretrained.parent) and os.path.basename(path).startswith("served-")
        assert os.path.isfile(path) and pretrained.read_bytes() == pretrained_bytes
    finally:
        env.close()
    proc.terminate()
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0 and "saved" in out
    assert pretrained.read_bytes() == pretrained_bytes, "the save at SIGTERM keeps the pretrained checkpoint"


def test_bad_requests_get_error_replies_and_the_agent_keeps_serving(service):
    _, agent = service
    with pytest.raises(fowm.BadRequest, match="observes"):
        agent.act(np.zeros(5, np.float32))
    good = np.zeros(14, np.float32)
    with pytest.raises(fowm.InvalidAction, match="3 finite numbers"):
        agent.observe(obs=good, action=[0.0, np.nan, 0.0], reward=0.0, next_obs=good, terminated=False, truncated=False)
    with pytest.raises(fowm.BadRequest, match="is not within the task's range"):
        agent.observe(obs=good, action=[0.0, 0.0, 0.0], reward=1e38, next_obs=good, terminated=False, truncated=False)
    poisoned = good.copy()
    poisoned[3] = np.nan
    with pytest.raises(fowm.BadRequest, match="must be finite"):
        agent.observe(obs=good, action=[0.0, 0.0, 0.0], reward=0.0, next_obs=poisoned, terminated=False, truncated=False)
    stranger = fowm.AgentClient(agent._client.endpoint, name=agent.name, namespace=agent._client.keys.namespace)
    try:
        assert stranger.act(good).shape == (3,), "acting needs no key"
        with pytest.raises(fowm.BadRequest, match="learner's key"):
            stranger.observe(obs=good, action=[0.0, 0.0, 0.0], reward=0.0, next_obs=good, terminated=False,
                             truncated=False)
        with pytest.raises(fowm.BadRequest, match="learner's key"):
            stranger.save()
    finally:
        stranger.close()
    with pytest.raises(fowm.BadRequest, match="unknown agent operation"):
        agent._request("fly", {})
    with pytest.raises(fowm.BadRequest, match="act request"):
        agent._request("act", {"obs": {}, "speed": 3})
    assert agent.act(good).shape == (3,)
    assert agent.status()["steps"] == 0
