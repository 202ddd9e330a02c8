"""Builds the parity fixture: what the authors' own FOWM / TD-MPC code computes, for the Rust tests.

    .venv/bin/python scripts/parity/make_fixture.py --reference ../shared/reference/fowm \
        [--fowm-data target/release/fowm-data] [--out tests/fixtures/parity.safetensors]

The reference tree (https://github.com/fyhMer/fowm, MIT) is not part of this project and is not
copied into it: scripts/reference_code.py copies the reference's `src/` to a temporary directory,
rewrites its hard-coded CUDA device to the CPU there and imports `algorithm.tdmpc` /
`algorithm.helper` from that copy; this script records the numbers it produces. Everything runs in
fp32 on one CPU thread with fixed seeds, so two runs write byte-identical files.

For each case ("all": rgb + state observations, "state": state only) it writes the TOLD model's
initial weights, a fixed batch, three `TDMPC.update` calls on that batch (metrics, PER priorities,
the Q-head pairs drawn, the weights after updates 1 and 3), value estimates of fixed action
sequences, one planner (CEM) iteration with fixed noise and three whole plan() calls; then the
reference's replay buffer and shift augmentation, and a trained case ("trained": pretrained on a
dataset fowm-data collects, then balanced online updates from two buffers, see make_trained).
`parity.json` next to the fixture holds
the configuration and the notes the Rust side needs; scripts/parity/README.md describes the names.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import os
import shlex
import sys
import tempfile
import types
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from reference_code import load_reference  # noqa: E402  (scripts/reference_code.py)

# --------------------------------------------------------------------------------------------------
# Configuration

SEED = 1
BATCH, HORIZON, STATE_DIM, ACTION_DIM, IMG_SIZE = 4, 5, 6, 3, 64
NUM_UPDATES = 3
SNAPSHOT_AFTER = (1, 3)  # updates after which model and target weights are stored
DONE_SAMPLE, DONE_STEP = 2, 1  # done[DONE_STEP, DONE_SAMPLE] = 1: the loss mask cuts steps > 1
TERMINAL_SAMPLE, TERMINAL_STEP = 1, 3  # mask[TERMINAL_STEP, TERMINAL_SAMPLE] = 0 (no done flag)

# Every field that tdmpc.py and helper.py read for these cases (modality / obs_shape are per case).
BASE_CONFIG = dict(
    latent_dim=16, mlp_dim=32, enc_dim=32, num_channels=8, img_size=IMG_SIZE, frame_stack=1,
    action_dim=ACTION_DIM, num_q=5, horizon=HORIZON, batch_size=BATCH, rho=0.5, discount=0.9,
    consistency_coef=20, reward_coef=0.5, value_coef=0.1, lr=3e-4, grad_clip_norm=10, tau=0.01,
    update_freq=2, expectile=0.9, A_scaling=3.0, per=True, per_alpha=0.6, per_beta=0.4,
    uncertainty_cost=1, min_std=0.05, max_std=2.0, std_schedule="0.05", horizon_schedule="5",
    temperature=0.5, momentum=0.1, num_samples=16, num_elites=4, mixture_coef=0.0, iterations=1,
    seed_steps=0, mpc=True, utd=1, demo_schedule=0.5,
)

CASES = {
    "all": dict(modality="all", obs_shape={"rgb": (3, IMG_SIZE, IMG_SIZE), "state": (STATE_DIM,)}),
    "state": dict(modality="state", obs_shape=(STATE_DIM,)),
}

# The whole plan() runs (make_plans): 6 iterations, π's share of the population (int(0.1 · 32) = 3
# trajectories), on the latent of the batch's first sample; three calls in a row: an episode's first
# step, a later one (momentum and the warm start from the previous mean, exploration noise), and an
# evaluation step (no noise).
PLAN_CONFIG = dict(iterations=6, mixture_coef=0.1, num_samples=32, num_elites=4)
PLANS = (("plan1", dict(step=0, t0=True, eval_mode=False)),
         ("plan2", dict(step=1, t0=False, eval_mode=False)),
         ("plan3", dict(step=2, t0=False, eval_mode=True)))

# Which weights the value-estimate and planner parts use (see make_value / make_plan): at
# initialisation the reward head and every Q head end in a zeroed layer, so rewards, Q values and
# the ensemble std are all exactly 0 and every trajectory would have value 0 (top-k of ties).
VALUE_WEIGHTS = "after3/model"


def make_config(case: str) -> types.SimpleNamespace:
    """The plain attribute config the reference reads (it normally gets an OmegaConf object)."""
    return types.SimpleNamespace(**BASE_CONFIG, **CASES[case])


# --------------------------------------------------------------------------------------------------
# Loading the reference on the CPU (scripts/reference_code.py) and recording its draws

def cpu_model() -> str:
    """The CPU's model name (torch's kernels may round differently on another)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return "unknown"
    return next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), "unknown")


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


class PairRecorder:
    """Stands in for `numpy` inside the tdmpc module so that `np.random.choice` draws are recorded.

    `TOLD.Q(z, a, 'min' | 'avg')` picks its two heads with `np.random.choice(num_q, 2,
    replace=False)`; this proxy draws them from its own seeded RandomState and keeps every draw in
    call order. Everything else is forwarded to numpy."""

    def __init__(self, seed: int):
        self._rng = np.random.RandomState(seed)
        self.draws: list[list[int]] = []
        self.choices: list[int] = []  # plan()'s final elite: np.random.choice(k, p=score)
        recorder = self

        class _Random:
            def __getattr__(self, name):
                return getattr(np.random, name)

            @staticmethod
            def choice(*args, **kwargs):
                out = recorder._rng.choice(*args, **kwargs)
                if kwargs.get("p") is not None:
                    recorder.choices.append(int(out))
                else:
                    recorder.draws.append([int(i) for i in np.atleast_1d(out)])
                return out

        self.random = _Random()

    def __getattr__(self, name):
        return getattr(np, name)

    def take(self) -> torch.Tensor:
        """The draws since the last take(), as an int64 [k, 2] tensor."""
        draws, self.draws = self.draws, []
        return torch.tensor(draws, dtype=torch.int64).reshape(-1, 2)


class NormalRecorder:
    """Records every standard normal draw plan() makes, in call order: `torch.randn` (the CEM's
    samples, the exploration noise) and helper's `_standard_normal` (`TruncatedNormal.sample`, π's
    noise). The draws themselves come from torch's seeded generator as usual."""

    def __init__(self, helper):
        self.helper, self.draws = helper, []

    def __enter__(self):
        self._randn, self._standard_normal = torch.randn, self.helper._standard_normal

        def randn(*args, **kwargs):
            out = self._randn(*args, **kwargs)
            self.draws.append(out.detach().clone())
            return out

        def standard_normal(*args, **kwargs):
            out = self._standard_normal(*args, **kwargs)
            self.draws.append(out.detach().clone())
            return out

        torch.randn, self.helper._standard_normal = randn, standard_normal
        return self

    def __exit__(self, *exc):
        torch.randn, self.helper._standard_normal = self._randn, self._standard_normal


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)


# --------------------------------------------------------------------------------------------------
# Fixed batch and fake replay buffer

def make_batch(case: str, seed: int) -> dict[str, torch.Tensor]:
    """A fixed PER batch (B=4, H=5) from a seeded generator, in the replay buffer's layout."""
    g = torch.Generator().manual_seed(seed)
    B, H = BATCH, HORIZON
    batch = {
        "obs/state": torch.randn(B, STATE_DIM, generator=g),
        "next_obs/state": torch.randn(H, B, STATE_DIM, generator=g),
        "obs/rgb": torch.randint(0, 256, (B, 3, IMG_SIZE, IMG_SIZE), generator=g, dtype=torch.uint8),
        "next_obs/rgb": torch.randint(0, 256, (H, B, 3, IMG_SIZE, IMG_SIZE), generator=g, dtype=torch.uint8),
        "action": torch.rand(H, B, ACTION_DIM, generator=g) * 1.98 - 0.99,
        "reward": torch.randn(H, B, 1, generator=g),
        "weights": torch.rand(B, generator=g) * 0.5 + 0.5,
    }
    batch["weights"] /= batch["weights"].max()  # PER normalises by the largest weight
    mask = torch.ones(H, B, 1)
    mask[TERMINAL_STEP, TERMINAL_SAMPLE] = 0.0
    done = torch.zeros(H, B, 1)
    done[DONE_STEP, DONE_SAMPLE] = 1.0
    batch["mask"], batch["done"] = mask, done
    if CASES[case]["modality"] == "state":
        del batch["obs/rgb"], batch["next_obs/rgb"]
    return batch


def model_obs(batch: dict[str, torch.Tensor], key: str, case: str):
    """Observations as the reference's ReplayBuffer hands them over: float tensors, a dict for 'all'."""
    if CASES[case]["modality"] == "state":
        return batch[f"{key}/state"].clone()
    return {k: batch[f"{key}/{k}"].float() for k in CASES[case]["obs_shape"]}


class FakeReplayBuffer:
    """Returns the fixed batch from sample() and records what update_priorities() receives."""

    def __init__(self, cfg, batch: dict[str, torch.Tensor], case: str):
        self.cfg = types.SimpleNamespace(batch_size=cfg.batch_size)  # update() slices by it
        self.batch, self.case = batch, case
        self.priorities: list[torch.Tensor] = []

    def sample(self):
        b = self.batch
        return (model_obs(b, "obs", self.case), model_obs(b, "next_obs", self.case), b["action"].clone(),
                b["reward"].clone(), b["mask"].clone(), b["done"].bool(), torch.arange(BATCH),
                b["weights"].clone())

    def update_priorities(self, idxs, priorities):
        assert torch.equal(idxs, torch.arange(BATCH))
        self.priorities.append(priorities.detach().clone().squeeze(1))


# --------------------------------------------------------------------------------------------------
# Parts of the fixture

def state_tensors(prefix: str, module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {f"{prefix}/{k}": v.detach().clone().contiguous() for k, v in module.state_dict().items()}


def run_updates(agent, buffer: FakeReplayBuffer, recorder: PairRecorder, c: str, out: dict) -> dict:
    """Three agent.update() calls (steps 0, 1, 2) on the fixed batch; returns update 1's metrics."""
    recorder.take()
    first = None
    for u in range(1, NUM_UPDATES + 1):
        metrics = agent.update(buffer, step=u - 1)
        out[f"{c}/update{u}/q_pairs"] = recorder.take()
        for key, value in sorted(metrics.items()):
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                out[f"{c}/update{u}/metrics/{key}"] = torch.tensor(value, dtype=torch.float32)
        out[f"{c}/update{u}/adv"] = metrics["adv"].detach().clone()  # update_pi's adv[0], [B, 1]
        out[f"{c}/update{u}/priorities"] = buffer.priorities[-1]
        if u in SNAPSHOT_AFTER:
            out.update(state_tensors(f"{c}/after{u}/model", agent.model))
            out.update(state_tensors(f"{c}/after{u}/target", agent.model_target))
        if u == 1:
            first = {k: v for k, v in metrics.items() if isinstance(v, (int, float))}
    return first


@torch.no_grad()
def make_value(agent, batch, recorder: PairRecorder, c: str, out: dict, seed: int) -> torch.Tensor:
    """estimate_value of fixed action sequences from the batch's latents, for λ = 0 and 1.

    cfg.min_std = 0 so that the terminal action π(z_H) is the deterministic tanh mean."""
    cfg = agent.cfg
    g = torch.Generator().manual_seed(seed)
    z = agent.model.encode(model_obs(batch, "obs", c))
    actions = torch.rand(HORIZON, BATCH, ACTION_DIM, generator=g) * 2 - 1
    out[f"{c}/value/z"], out[f"{c}/value/actions"] = z.clone(), actions
    saved = cfg.uncertainty_cost, cfg.min_std
    cfg.min_std = 0.0
    recorder.take()
    for lam in (0, 1):
        cfg.uncertainty_cost = lam
        out[f"{c}/value/lambda{lam}"] = agent.estimate_value(z, actions, HORIZON).clone()
        out[f"{c}/value/lambda{lam}/q_pairs"] = recorder.take()
    cfg.uncertainty_cost, cfg.min_std = saved

    # Per-step ensemble std (torch's default unbiased std over the 5 heads) along the same rollout.
    stds, zt = [], z
    for t in range(HORIZON):
        stds.append(agent.model.Q(zt, actions[t], return_type="all").std(dim=0))
        zt, _ = agent.model.next(zt, actions[t])
    stds.append(agent.model.Q(zt, agent.model.pi(zt, 0), return_type="all").std(dim=0))
    out[f"{c}/value/uncertainty"] = torch.stack(stds)
    return z


@torch.no_grad()
def make_plan(agent, helper, z: torch.Tensor, recorder: PairRecorder, c: str, out: dict, seed: int) -> float:
    """One CEM iteration with fixed noise, from the first sample's latent.

    plan() draws its own noise, so the iteration is spelled out here: the trajectory values come
    from the reference's estimate_value (λ = 1, deterministic terminal π as in make_value); the
    elite / score / mean / std / momentum lines below replicate plan()'s arithmetic, in its order.
    Returns the value gap between the last elite and the best non-elite (how robust top-k is)."""
    cfg = agent.cfg
    g = torch.Generator().manual_seed(seed)
    n, H = cfg.num_samples, HORIZON
    z = z[:1].clone()
    mean = torch.zeros(H, ACTION_DIM)
    std = cfg.max_std * torch.ones(H, ACTION_DIM)
    noise = torch.randn(H, n, ACTION_DIM, generator=g)
    actions = torch.clamp(mean.unsqueeze(1) + std.unsqueeze(1) * noise, -1, 1)
    out.update({f"{c}/plan/z": z, f"{c}/plan/mean_in": mean.clone(), f"{c}/plan/std_in": std.clone(),
                f"{c}/plan/noise": noise, f"{c}/plan/actions": actions})

    saved = cfg.uncertainty_cost, cfg.min_std
    cfg.uncertainty_cost, cfg.min_std = 1, 0.0
    recorder.take()
    value = agent.estimate_value(z.repeat(n, 1), actions, H).nan_to_num_(0)
    out[f"{c}/plan/q_pairs"] = recorder.take()
    cfg.uncertainty_cost, cfg.min_std = saved

    # --- replica of TDMPC.plan()'s update lines (num_pi_trajs = 0, iterations = 1) ---
    elite_idxs = torch.topk(value.squeeze(1), cfg.num_elites, dim=0).indices
    elite_value, elite_actions = value[elite_idxs], actions[:, elite_idxs]
    max_value = elite_value.max(0)[0]
    score = torch.exp(cfg.temperature * (elite_value - max_value))
    score /= score.sum(0)
    _mean = torch.sum(score.unsqueeze(0) * elite_actions, dim=1) / (score.sum(0) + 1e-9)
    _std = torch.sqrt(torch.sum(score.unsqueeze(0) * (elite_actions - _mean.unsqueeze(1)) ** 2, dim=1)
                      / (score.sum(0) + 1e-9))
    _std = _std.clamp_(helper.linear_schedule(cfg.std_schedule, 0), cfg.max_std)  # plan() uses self.std
    mean, std = cfg.momentum * mean + (1 - cfg.momentum) * _mean, _std
    # --- end of replica ---

    sorted_values = value.squeeze(1).sort(descending=True).values
    out.update({f"{c}/plan/value": value, f"{c}/plan/elite_idxs": elite_idxs.to(torch.int64),
                f"{c}/plan/score": score, f"{c}/plan/mean": mean, f"{c}/plan/std": std})
    return float(sorted_values[cfg.num_elites - 1] - sorted_values[cfg.num_elites])


@torch.no_grad()
def make_plans(tdmpc, helper, batch, weights: dict, recorder: PairRecorder, c: str, out: dict, seed: int) -> None:
    """Three calls of the reference's own plan() (PLANS) with its draws recorded: for each, the normal
    draws in order (plan{k}/normal{i}), the Q-head pairs, the final elite's index, the action returned
    and the mean kept for the next call."""
    cfg = make_config(c)
    for key, value in PLAN_CONFIG.items():
        setattr(cfg, key, value)
    agent = tdmpc.TDMPC(cfg)
    agent.model.load_state_dict(weights)
    torch.manual_seed(seed)
    obs = model_obs(batch, "obs", c)
    z = agent.model.encode({k: v[:1] for k, v in obs.items()} if isinstance(obs, dict) else obs[:1])
    out[f"{c}/plans/z"] = z.clone()
    recorder.take()
    recorder.choices.clear()
    # The recorder's stream is put back afterwards: the other parts' draws stay as they were.
    saved = recorder._rng.get_state()
    for name, call in PLANS:
        with NormalRecorder(helper) as normals:
            action = agent.plan(z, **call)
        for i, draw in enumerate(normals.draws):
            out[f"{c}/plans/{name}/normal{i:03d}"] = draw
        out[f"{c}/plans/{name}/q_pairs"] = recorder.take()
        out[f"{c}/plans/{name}/choice"] = torch.tensor(recorder.choices, dtype=torch.int64)
        recorder.choices.clear()
        out[f"{c}/plans/{name}/action"] = action.clone()
        out[f"{c}/plans/{name}/mean"] = agent._prev_mean.clone()
    recorder._rng.set_state(saved)


def make_case(tdmpc, helper, recorder: PairRecorder, c: str, out: dict) -> dict:
    """All parts for one case; returns a summary for parity.json and the console."""
    seed_everything(SEED)
    cfg = make_config(c)
    agent = tdmpc.TDMPC(cfg)
    out.update(state_tensors(f"{c}/init/model", agent.model))
    for name, p in agent.model_target.state_dict().items():  # the target starts as a deepcopy
        assert torch.equal(p, agent.model.state_dict()[name])

    batch = make_batch(c, SEED + 1)
    out.update({f"{c}/batch/{k}": v for k, v in batch.items()})
    buffer = FakeReplayBuffer(cfg, batch, c)
    metrics = run_updates(agent, buffer, recorder, c, out)

    # Value estimates and planning use the weights after update 3 (see VALUE_WEIGHTS).
    value_agent = tdmpc.TDMPC(make_config(c))
    value_agent.model.load_state_dict({k[len(f"{c}/{VALUE_WEIGHTS}/"):]: v for k, v in out.items()
                                       if k.startswith(f"{c}/{VALUE_WEIGHTS}/")})
    z = make_value(value_agent, batch, recorder, c, out, SEED + 2)
    gap = make_plan(value_agent, helper, z, recorder, c, out, SEED + 3)
    weights = {k[len(f"{c}/{VALUE_WEIGHTS}/"):]: v for k, v in out.items() if k.startswith(f"{c}/{VALUE_WEIGHTS}/")}
    make_plans(tdmpc, helper, batch, weights, recorder, c, out, SEED + 4)
    return {"update1_metrics": metrics, "plan_elite_gap": gap}


# --------------------------------------------------------------------------------------------------
# Replay and augmentation (helper.py's ReplayBuffer and RandomShiftsAug), case-independent

REPLAY = dict(episode_length=6, horizon=3, capacity=18, state_dim=2, action_dim=1, batch=8)


def make_replay(helper, out: dict) -> None:
    """The reference's ReplayBuffer (state, ring of 18 steps = 3 episodes of 6, horizon 3): two episodes,
    priorities set for four windows, a third episode (entering at the max priority, filling the ring),
    then one sample() (without replacement once full) with its np.random.choice probabilities recorded;
    and RandomShiftsAug on a uint8-valued batch with its torch.randint shifts recorded."""
    r = REPLAY
    cfg = types.SimpleNamespace(buffer_device="cpu", modality="state", obs_shape=(r["state_dim"],),
                                action_dim=r["action_dim"], horizon=r["horizon"], batch_size=r["batch"],
                                episode_length=r["episode_length"], train_steps=r["capacity"],
                                max_buffer_size=r["capacity"], per_alpha=0.6, per_beta=0.4,
                                frame_stack=1, img_size=IMG_SIZE)
    g = torch.Generator().manual_seed(SEED + 5)
    buffer = helper.ReplayBuffer(cfg)
    T = r["episode_length"]

    def episode(k: int):
        obs = torch.randn(T + 1, r["state_dim"], generator=g).numpy()
        actions = (torch.rand(T, r["action_dim"], generator=g) * 2 - 1).numpy()
        rewards = torch.randn(T, generator=g).numpy()
        out[f"replay/episode{k}/obs"], out[f"replay/episode{k}/action"] = torch.from_numpy(obs), torch.from_numpy(actions)
        out[f"replay/episode{k}/reward"] = torch.from_numpy(rewards)
        return helper.Episode.from_trajectory(cfg, obs, actions, rewards)

    buffer += episode(0)
    buffer += episode(1)
    idxs = torch.tensor([1, 4, 7, 11])
    priorities = torch.tensor([[0.5], [3.0], [1.5], [0.25]])
    buffer.update_priorities(idxs, priorities)
    out["replay/update/idxs"], out["replay/update/priorities"] = idxs, priorities.squeeze(1)
    buffer += episode(2)
    out["replay/priorities"] = buffer._priorities[:buffer.capacity].clone()
    out["replay/full"] = torch.tensor(int(buffer._full))

    seen = {}
    choice = np.random.choice

    def recording_choice(a, size=None, replace=True, p=None):
        seen["p"], seen["replace"] = torch.tensor(p), replace
        return choice(a, size, replace=replace, p=p)

    np.random.seed(SEED + 6)
    helper.np.random.choice = recording_choice
    try:
        obs, next_obs, action, reward, mask, done, sampled, weights = buffer.sample()
    finally:
        helper.np.random.choice = choice
    out.update({"replay/sample/p": seen["p"].float(), "replay/sample/replace": torch.tensor(int(seen["replace"])),
                "replay/sample/idxs": sampled.to(torch.int64), "replay/sample/weights": weights,
                "replay/sample/obs": obs, "replay/sample/next_obs": next_obs, "replay/sample/action": action,
                "replay/sample/reward": reward.squeeze(2), "replay/sample/done": done.squeeze(2).float()})

    aug_cfg = types.SimpleNamespace(modality="all", img_size=IMG_SIZE)
    aug = helper.RandomShiftsAug(aug_cfg)
    images = torch.randint(0, 256, (4, 3, IMG_SIZE, IMG_SIZE), generator=g).float()
    shifts = []
    randint = torch.randint

    def recording_randint(*args, **kwargs):
        shift = randint(*args, **kwargs)
        shifts.append(shift.clone())
        return shift

    torch.manual_seed(SEED + 7)
    torch.randint = recording_randint
    try:
        shifted = aug(images)
    finally:
        torch.randint = randint
    out.update({"aug/images": images.to(torch.uint8), "aug/pad": torch.tensor(aug.pad),
                "aug/shift": shifts[0].reshape(-1, 2).to(torch.int64), "aug/shifted": shifted})


# --------------------------------------------------------------------------------------------------
# A trained model on a real dataset (the "trained" case), balanced batches from two buffers

# fowm-data collects both datasets (scripted push expert, mixed noise; deterministic by seed). The
# reference pretrains on the offline one alone (its train_off2on.py's offline phase, TRAIN_UPDATES
# updates), then the recorded updates take balanced batches (demo_schedule 0.5: half from each) of
# the offline buffer and an online buffer holding the second dataset's episodes, as its online phase.
TRAINED = dict(
    task="xarm/push", offline_episodes=16, online_episodes=4, offline_seed=1, online_seed=2,
    offline_policy="scripted:noise=mixed", online_policy="random", train_updates=1000, recorded_updates=3,
)
# After pretraining at the authors' values, this model's gradient norms stay below 1 and exp(3 · adv)
# below 2: neither the gradient clip (10) nor the AWR clamp (100) would fire. The recorded updates
# therefore clip at 0.5 and scale advantages by 30, so that each branch fires on some updates or
# samples and not on others (trained["grad_norms"], ["awr_clamped_at_step0"] in parity.json).
RECORDED_CONFIG = dict(grad_clip_norm=0.5, A_scaling=30.0)
TRAINED_CONFIG = dict(latent_dim=32, mlp_dim=64, enc_dim=64, batch_size=32, lr=1e-3, max_buffer_size=400,
                      train_steps=1000, buffer_device="cpu", data_first_percent=1.0)


def collect(fowm_data: Path, out: Path, policy: str, episodes: int, seed: int) -> list[dict]:
    """A state-only dataset from fowm-data collect; returns its episodes as numpy arrays."""
    import subprocess
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "clients" / "python"))
    from fowm import dataset  # noqa: E402  (clients/python, no torch)

    subprocess.run([str(fowm_data), "collect", "--task", TRAINED["task"], "--policy", policy,
                    "--episodes", str(episodes), "--obs", "state", "--envs", "1", "--seed", str(seed),
                    "--out", str(out)], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return [{"obs": e["obs"]["state"].copy(), "action": e["action"].copy(), "reward": e["reward"].copy(),
             "terminated": e["terminated"].copy()} for e in dataset.load(out).episodes()]


def dataset_dict(episodes: list[dict]) -> dict:
    """The layout the reference's ReplayBuffer(cfg, dataset) takes (its get_dataset_dict's)."""
    cat = np.concatenate
    dones = []
    for e in episodes:
        d = e["terminated"].astype(bool)
        d[-1] = True
        dones.append(d)
    return {"observations": cat([e["obs"][:-1] for e in episodes]),
            "next_observations": cat([e["obs"][1:] for e in episodes]),
            "actions": cat([e["action"] for e in episodes]), "rewards": cat([e["reward"] for e in episodes]),
            "masks": cat([1.0 - e["terminated"].astype(np.float32) for e in episodes]).astype(np.float32),
            "dones": cat(dones)}


def store_episodes(prefix: str, episodes: list[dict], out: dict) -> None:
    """Every episode's rows, concatenated: obs [steps + episodes, S], the rest [steps, ·]."""
    for key in ("obs", "action", "reward", "terminated"):
        out[f"{prefix}/{key}"] = torch.from_numpy(np.concatenate([e[key] for e in episodes])).float()
    out[f"{prefix}/lengths"] = torch.tensor([len(e["action"]) for e in episodes], dtype=torch.int64)


class ClipRecorder:
    """Records the norm every clip_grad_norm_ call returns (the world model's, then π's)."""

    def __enter__(self):
        self.norms, self._clip = [], torch.nn.utils.clip_grad_norm_

        def clip(*args, **kwargs):
            norm = self._clip(*args, **kwargs)
            self.norms.append(float(norm))
            return norm

        torch.nn.utils.clip_grad_norm_ = clip
        return self

    def __exit__(self, *exc):
        torch.nn.utils.clip_grad_norm_ = self._clip


class RecordingBuffer:
    """Wraps a reference ReplayBuffer: records the indices and weights each sample() returned."""

    def __init__(self, buffer):
        self.buffer, self.sampled, self.weights = buffer, [], []

    def __getattr__(self, name):
        return getattr(self.buffer, name)

    def sample(self):
        out = self.buffer.sample()
        self.sampled.append(out[6].clone())
        self.weights.append(out[7].clone())
        return out


def adam_moments(optim, named: list[tuple[str, torch.nn.Parameter]]) -> dict[str, tuple]:
    """{state_dict name: (exp_avg, exp_avg_sq, step)} of the parameters the optimiser has state for."""
    state = optim.state
    return {name: (state[p]["exp_avg"], state[p]["exp_avg_sq"], int(state[p]["step"]))
            for name, p in named if p in state}


def make_trained(tdmpc, helper, recorder: PairRecorder, fowm_data: Path, workdir: Path, out: dict) -> dict:
    """The reference pretrained on a real dataset, then recorded_updates balanced updates."""
    t = TRAINED
    offline = collect(fowm_data, workdir / "offline", t["offline_policy"], t["offline_episodes"], t["offline_seed"])
    online = collect(fowm_data, workdir / "online", t["online_policy"], t["online_episodes"], t["online_seed"])
    store_episodes("trained/offline", offline, out)
    store_episodes("trained/online", online, out)
    state_dim, action_dim = offline[0]["obs"].shape[1], offline[0]["action"].shape[1]
    episode_length = len(offline[0]["action"])
    assert all(len(e["action"]) == episode_length for e in offline + online)

    seed_everything(SEED)
    cfg = types.SimpleNamespace(**{**BASE_CONFIG, **TRAINED_CONFIG}, modality="state", obs_shape=(state_dim,),
                                episode_length=episode_length)
    cfg.action_dim = action_dim
    agent = tdmpc.TDMPC(cfg)
    offline_buffer = helper.ReplayBuffer(cfg, dataset=dataset_dict(offline))  # shares cfg, as train_off2on
    assert offline_buffer._full
    for step in range(t["train_updates"]):
        agent.update(offline_buffer, step)
    recorder.take()

    named = list(agent.model.named_parameters())
    pi_named = [(f"_pi.{n}", p) for n, p in agent.model._pi.named_parameters()]
    moments = {**adam_moments(agent.optim, named), **adam_moments(agent.pi_optim, pi_named)}
    assert sorted(moments) == sorted(n for n, _ in named), "every parameter has Adam state"
    out.update(state_tensors("trained/start/model", agent.model))
    out.update(state_tensors("trained/start/target", agent.model_target))
    for name, (m, v, _) in moments.items():
        out[f"trained/start/adam/m/{name}"], out[f"trained/start/adam/v/{name}"] = m.clone(), v.clone()
    steps = {step for _, _, step in moments.values()}
    assert steps == {t["train_updates"]}, steps
    out["trained/start/offline_priorities"] = offline_buffer._priorities[:offline_buffer.capacity].clone()

    for key, value in RECORDED_CONFIG.items():
        setattr(cfg, key, value)
    online_buffer = helper.ReplayBuffer(copy.deepcopy(cfg))
    for e in online:
        online_buffer += helper.Episode.from_trajectory(cfg, e["obs"], e["action"], e["reward"])
    assert not online_buffer._full
    demo, replay = RecordingBuffer(offline_buffer), RecordingBuffer(online_buffer)
    norms, clamped = [], []
    for u in range(1, t["recorded_updates"] + 1):
        step = t["train_updates"] + u - 1
        with ClipRecorder() as clip:
            metrics = agent.update(replay, step, demo_buffer=demo)
        at = f"trained/update{u}"
        out[f"{at}/q_pairs"] = recorder.take()
        out[f"{at}/online_idxs"] = replay.sampled[-1].to(torch.int64)
        out[f"{at}/offline_idxs"] = demo.sampled[-1].to(torch.int64)
        out[f"{at}/online_weights"], out[f"{at}/offline_weights"] = replay.weights[-1], demo.weights[-1]
        for key, value in sorted(metrics.items()):
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                out[f"{at}/metrics/{key}"] = torch.tensor(value, dtype=torch.float32)
        out[f"{at}/adv"] = metrics["adv"].detach().clone()
        out[f"{at}/pi_grad_norm"] = torch.tensor(clip.norms[1], dtype=torch.float32)
        out[f"{at}/online_priorities"] = online_buffer._priorities[:online_buffer.idx].clone()
        out[f"{at}/offline_priorities"] = offline_buffer._priorities[:offline_buffer.capacity].clone()
        norms.append(clip.norms)
        clamped.append(int((torch.exp(metrics["adv"] * cfg.A_scaling) > 100).sum()))
        if u in SNAPSHOT_AFTER:
            out.update(state_tensors(f"{at.replace('update', 'after')}/model", agent.model))
            out.update(state_tensors(f"{at.replace('update', 'after')}/target", agent.model_target))
    config = {k: v for k, v in vars(cfg).items() if isinstance(v, (int, float, str))}  # as recorded
    config["state_dim"] = state_dim
    return {"config": config, "episode_length": episode_length,
            "grad_norms": [n[0] for n in norms], "pi_grad_norms": [n[1] for n in norms],
            "awr_clamped_at_step0": clamped}


NOTES = {
    "q_pairs": (
        "TOLD.Q(z, a, 'min') draws np.random.choice(num_q, 2, replace=False); each row is one draw "
        "(head i, head j) in call order, and Q_min = min(Q_i, Q_j). The draws come from the "
        "script's own seeded RandomState: the Rust test must use these rows, not its own RNG."),
    "update_q_pairs": [
        "row 0: update(): v_target = model_target.Q(zs[:-1].detach(), action, 'min') (expectile target of V)",
        "row 1: update_pi(): qs = model_target.Q(zs[:-1].detach(), action, 'min') (advantage qs - model.V(zs))",
    ],
    "value_q_pairs": "one row: estimate_value's model.Q(z_H, pi(z_H), 'min') (the 'all' calls draw nothing)",
    "plan_q_pairs": "one row, as value_q_pairs, for the 16 planner trajectories",
    "updates": ("agent.update(buffer, step) with step = 0, 1, 2 on the same batch; no augmentation "
                "(the fake buffer returns the batch as is); EMA of the target runs at steps 0 and 2 "
                "(step % update_freq == 0)"),
    "value": ("estimate_value with cfg.min_std = 0 (terminal pi action deterministic: tanh of the "
              "mean), cfg.uncertainty_cost = lambda in {0, 1}; uncertainty[t] = model.Q(z_t, a_t, "
              "'all').std(0) (unbiased) for t < H and at (z_H, pi(z_H)) for t = H"),
    "plan": ("one CEM iteration without plan(): actions = clamp(mean_in + std_in * noise, -1, 1); "
             "value = estimate_value(z.repeat(16, 1), actions, H).nan_to_num(0) with lambda = 1 and "
             "min_std = 0; then plan()'s elite/score/mean/std/momentum lines; std clamped to "
             "[linear_schedule(std_schedule) = 0.05, max_std]; mean = momentum * mean_in + "
             "(1 - momentum) * elite mean"),
    "value_weights": (
        f"value/* and plan/* use the weights stored as {{case}}/{VALUE_WEIGHTS}/*, not the initial "
        "ones: at initialisation the reward head's and every Q head's last Linear are zero, so all "
        "rewards, Q values and ensemble stds are exactly 0 and every trajectory's value is 0"),
    "batch": (
        "obs/rgb and next_obs/rgb are uint8 and reach the model as .float() (0..255; the encoder "
        "divides by 255); done is stored as float 0/1 and passed as bool; "
        f"done[{DONE_STEP}, {DONE_SAMPLE}] = 1 (loss mask 0 for that sample at t > {DONE_STEP}); "
        f"mask[{TERMINAL_STEP}, {TERMINAL_SAMPLE}] = 0 (terminal: no bootstrap in its TD target); "
        "idxs = arange(B); weights are the PER importance weights"),
    "metrics": ("0-dim float32 tensors of every numeric metric update() returns (demo_batch_size "
                "and expectile included); update{u}/adv is update_pi's info['adv'] = adv[0], [B, 1]"),
    "priorities": "what update() passes to update_priorities: priority_loss.clamp(max=1e4), squeezed to [B]",
    "replay": (f"helper.ReplayBuffer ({REPLAY}): episodes 0 and 1 added (from_trajectory: no done but the "
               "last step's), update_priorities(update/idxs, update/priorities), episode 2 added at the max "
               "priority (the ring is then full); priorities = _priorities[:capacity]; sample/p the "
               "probabilities sample() passed to np.random.choice (replace = not full), sample/idxs and "
               "weights what it returned, with the windows' obs, next_obs [H, B, S], action, reward, done"),
    "aug": ("helper.RandomShiftsAug(img_size 64: pad int(64/21) = 3) on aug/images (uint8 values as float); "
            "aug/shift its torch.randint draw [N, 2] = (x, y) offsets in 0..=2 pad; aug/shifted its output"),
    "plans": ("the reference's own TDMPC.plan(z, step, t0, eval_mode), three calls in a row on one agent "
              f"(PLANS: {[name for name, _ in PLANS]}, config {PLAN_CONFIG} over config), from z = the "
              "batch's first observation encoded, with the value weights; normal{i} are its standard "
              "normal draws in call order (torch.randn: CEM samples [H, N, A] and the exploration noise "
              "[A]; helper._standard_normal: pi's TruncatedNormal noise [rows, A]); q_pairs its "
              "Q(..., 'min') head pairs; choice the final elite index (np.random.choice(k, p=score)); "
              "action what plan() returned; mean its _prev_mean afterwards"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference", required=True, type=Path, help="the fowm tree (holds src/algorithm)")
    parser.add_argument("--fowm-data", type=Path, default=Path("target/release/fowm-data"),
                        help="the fowm-data binary that collects the trained case's datasets")
    parser.add_argument("--out", type=Path, default=Path("tests/fixtures/parity.safetensors"),
                        help="fixture path; parity.json is written next to it")
    args = parser.parse_args()

    torch.set_default_dtype(torch.float32)
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)

    out: dict[str, torch.Tensor] = {}
    summary = {}
    with tempfile.TemporaryDirectory(prefix="fowm-ref-") as tmp:
        tdmpc, helper, rewrites = load_reference(args.reference, Path(tmp))
        recorder = PairRecorder(SEED)
        tdmpc.np = recorder  # only the tdmpc module sees the recorder
        for c in CASES:
            summary[c] = make_case(tdmpc, helper, recorder, c, out)
        make_replay(helper, out)
        trained = make_trained(tdmpc, helper, recorder, args.fowm_data.resolve(), Path(tmp), out)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in sorted(out.items())}, str(args.out))
    args.out.chmod(0o644)

    ref_src = args.reference / "src" / "algorithm"
    meta = {
        "config": BASE_CONFIG,
        "cases": {c: {"modality": v["modality"], "obs_shape": v["obs_shape"]} for c, v in CASES.items()},
        "seed": SEED,
        "num_updates": NUM_UPDATES,
        "update_steps": list(range(NUM_UPDATES)),
        "snapshots_after": list(SNAPSHOT_AFTER),
        "value_weights": VALUE_WEIGHTS,
        "plan_config": PLAN_CONFIG,
        "replay": REPLAY,
        "trained": {**TRAINED, "recorded_config": RECORDED_CONFIG, **trained},
        "plans": {name: call for name, call in PLANS},
        "notes": NOTES,
        "reference": {
            "sha256": {"src/algorithm/tdmpc.py": sha256(ref_src / "tdmpc.py"),
                       "src/algorithm/helper.py": sha256(ref_src / "helper.py")},
            "cpu_rewrites": rewrites,
        },
        "versions": {"torch": torch.__version__, "numpy": np.__version__,
                     "python": ".".join(map(str, sys.version_info[:3])), "cpu": cpu_model()},
        "command": shlex.join([".venv/bin/python", "scripts/parity/make_fixture.py",
                               "--reference", str(args.reference), "--fowm-data", str(args.fowm_data),
                               "--out", str(args.out)]),
        "summary": summary,
        "tensor_count": len(out),
    }
    args.out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")

    print(f"wrote {args.out} ({os.path.getsize(args.out)} bytes, {len(out)} tensors) and "
          f"{args.out.with_suffix('.json')}")
    for c, s in summary.items():
        print(f"[{c}] update 1: " + ", ".join(f"{k}={v:.7g}" for k, v in s["update1_metrics"].items()))
        print(f"[{c}] planner: value gap between elite {BASE_CONFIG['num_elites']} and the next: "
              f"{s['plan_elite_gap']:.3g}")
    print(f"[trained] grad norms {trained['grad_norms']} (clip {RECORDED_CONFIG['grad_clip_norm']}), pi's "
          f"{trained['pi_grad_norms']}; exp({RECORDED_CONFIG['A_scaling']}·adv) > 100 at t = 0: {trained['awr_clamped_at_step0']} of "
          f"{TRAINED_CONFIG['batch_size']}")


if __name__ == "__main__":
    main()
