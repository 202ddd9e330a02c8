"""The reference for `fowm-agent bench`: the same update and planned action in PyTorch, written the
way the original TD-MPC / FOWM code is (nn.Sequential networks, the Q ensemble as five separate
networks called in a loop, the Q estimate computing only its two random heads, the update's
networks applied to all horizon steps at once, nn.Mish and nn.LayerNorm, grid-sample random
shifts, torch.optim.Adam),
at the paper's sizes, fp32, on the CPU with libtorch's default threads.

`fowm-agent bench` runs it case by case, each just before its own timing of the same case, and
prints both; alone: `.venv/bin/python scripts/bench_reference.py [--runs N] [--case C]... [--json]`.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

LATENT, HIDDEN, ENC, CHANNELS, ACTION, NUM_Q = 50, 512, 256, 32, 4, 5
BATCH, HORIZON, SAMPLES, POLICY_SAMPLES, ITERATIONS, ELITES = 256, 5, 512, 51, 6, 50
DISCOUNT, RHO, LAMBDA, EXPECTILE, BETA, MIN_STD, TEMPERATURE, MOMENTUM = 0.9, 0.5, 1.0, 0.9, 3.0, 0.05, 0.5, 0.1


def mlp(inp: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inp, HIDDEN), nn.LayerNorm(HIDDEN), nn.Mish(), nn.Linear(HIDDEN, HIDDEN), nn.LayerNorm(HIDDEN),
                         nn.Mish(), nn.Linear(HIDDEN, out))


class Told(nn.Module):
    def __init__(self, state_dim: int, rgb: bool):
        super().__init__()
        self.state_enc = nn.Sequential(nn.Linear(state_dim, ENC), nn.LayerNorm(ENC), nn.Mish(), nn.Linear(ENC, LATENT))
        self.rgb_enc = nn.Sequential(
            nn.Conv2d(3, CHANNELS, 7, 2), nn.ReLU(), nn.Conv2d(CHANNELS, CHANNELS, 5, 2), nn.ReLU(),
            nn.Conv2d(CHANNELS, CHANNELS, 3, 2), nn.ReLU(), nn.Conv2d(CHANNELS, CHANNELS, 3, 2), nn.ReLU(),
            nn.Flatten(), nn.Linear(CHANNELS * 3 * 3, LATENT)) if rgb else None
        self.dynamics, self.reward = mlp(LATENT + ACTION, LATENT), mlp(LATENT + ACTION, 1)
        self.pi, self.v = mlp(LATENT, ACTION), mlp(LATENT, 1)
        self.qs = nn.ModuleList([mlp(LATENT + ACTION, 1) for _ in range(NUM_Q)])

    def h(self, state, rgb):
        z = self.state_enc(state)
        return z + self.rgb_enc(rgb.float() / 255.0 - 0.5) if self.rgb_enc is not None else z

    def next(self, z, a):
        za = torch.cat([z, a], -1)
        return self.dynamics(za), self.reward(za)

    def q_all(self, z, a):
        za = torch.cat([z, a], -1)
        return torch.stack([q(za) for q in self.qs])

    def policy(self, z, std=0.0):
        a = torch.tanh(self.pi(z))
        return (a + torch.randn_like(a) * std).clamp(-1, 1) if std > 0 else a


def random_shift(x, pad=4):
    """TD-MPC's RandomShiftsAug: replicate padding, then a grid-sampled shift per image."""
    n, _, h, w = x.shape
    x = F.pad(x, (pad,) * 4, mode="replicate")
    eps = 1.0 / (h + 2 * pad)
    arange = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * pad)[:h]
    arange = arange.unsqueeze(0).repeat(h, 1).unsqueeze(2)
    base = torch.cat([arange, arange.transpose(1, 0)], dim=2).unsqueeze(0).repeat(n, 1, 1, 1)
    shift = torch.randint(0, 2 * pad + 1, size=(n, 1, 1, 2)).float() * 2.0 / (h + 2 * pad)
    return F.grid_sample(x, base + shift, padding_mode="zeros", align_corners=False)


def min_of_two(qs):
    i, j = torch.randperm(NUM_Q)[:2]
    return torch.min(qs[i], qs[j])


def q_min(model, z, a):
    """The original's Q(z, a, 'min'): two random heads, only those computed."""
    i, j = torch.randperm(NUM_Q)[:2]
    za = torch.cat([z, a], -1)
    return torch.min(model.qs[i](za), model.qs[j](za))


def update(model, target, model_optim, pi_optim, batch):
    """As the original: targets of all steps in one pass, then the rollout of d and R step by step,
    then Q, V and the target's Q estimate of all steps at once ([H, B, ·])."""
    states, rgbs, actions, rewards = batch
    obs = [(states[t], random_shift(rgbs[t].float()) if rgbs is not None else None) for t in range(HORIZON + 1)]
    next_states = states[1:].flatten(0, 1)
    next_rgbs = torch.cat([o[1] for o in obs[1:]]) if rgbs is not None else None
    with torch.no_grad():
        next_z = target.h(next_states, next_rgbs).view(HORIZON, BATCH, -1)
        td = rewards + DISCOUNT * model.v(model.h(next_states, next_rgbs)).view(HORIZON, BATCH, 1)
    z = model.h(*obs[0])
    zs, reward_preds = [z], []
    for t in range(HORIZON):
        z, r = model.next(z, actions[t])
        zs.append(z)
        reward_preds.append(r)
    zs = torch.stack(zs)
    rho = (RHO ** torch.arange(HORIZON, dtype=torch.float32)).view(-1, 1, 1)
    with torch.no_grad():
        q_target = q_min(target, zs[:-1].detach(), actions)
    qs = model.q_all(zs[:-1], actions)
    v = model.v(zs[:-1].detach())
    consistency = (rho * F.mse_loss(zs[1:], next_z, reduction="none").mean(2, keepdim=True)).sum(0)
    reward_loss = (rho * F.mse_loss(torch.stack(reward_preds), rewards, reduction="none")).sum(0)
    value_loss = sum((rho * (qs[q] - td) ** 2).sum(0) for q in range(NUM_Q))
    diff = q_target - v
    v_loss = (rho * torch.abs(EXPECTILE - (diff < 0).float()) * diff ** 2).sum(0)
    loss = (20 * consistency + 0.5 * reward_loss + 0.1 * (value_loss + v_loss)).clamp(max=1e4).mean()
    model_optim.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(model.parameters(), 10.0)
    model_optim.step()
    z_detached = zs[:-1].detach()
    weights = torch.exp(BETA * (q_target - v.detach())).clamp(max=100.0)
    pi_loss = (rho.view(-1) * (weights * ((model.policy(z_detached) - actions) ** 2).sum(-1, keepdim=True)).mean((1, 2))).sum()
    pi_optim.zero_grad(set_to_none=True)
    pi_loss.backward()
    nn.utils.clip_grad_norm_(model.pi.parameters(), 10.0)
    pi_optim.step()
    with torch.no_grad():
        for p, tp in zip(model.parameters(), target.parameters()):
            tp.data.lerp_(p.data, 0.01)


@torch.no_grad()
def estimate_value(model, z, actions):
    g, value = 1.0, 0
    for t in range(HORIZON):
        qs = model.q_all(z, actions[t])
        z, r = model.next(z, actions[t])
        value = value + g * (r - LAMBDA * qs.std(0))
        g *= DISCOUNT
    qs = model.q_all(z, model.policy(z, MIN_STD))
    return value + g * (min_of_two(qs) - LAMBDA * qs.std(0))


@torch.no_grad()
def plan(model, state, rgb):
    z0 = model.h(state, rgb)
    pi_actions = torch.empty(HORIZON, POLICY_SAMPLES, ACTION)
    z = z0.repeat(POLICY_SAMPLES, 1)
    for t in range(HORIZON):
        pi_actions[t] = model.policy(z, MIN_STD)
        z, _ = model.next(z, pi_actions[t])
    z = z0.repeat(SAMPLES + POLICY_SAMPLES, 1)
    mean, std = torch.zeros(HORIZON, ACTION), 2 * torch.ones(HORIZON, ACTION)
    for _ in range(ITERATIONS):
        actions = torch.clamp(mean.unsqueeze(1) + std.unsqueeze(1) * torch.randn(HORIZON, SAMPLES, ACTION), -1, 1)
        actions = torch.cat([actions, pi_actions], dim=1)
        value = estimate_value(model, z, actions).nan_to_num_(0)
        elite_idxs = torch.topk(value.squeeze(1), ELITES, dim=0).indices
        elite_value, elite_actions = value[elite_idxs], actions[:, elite_idxs]
        score = torch.exp(TEMPERATURE * (elite_value - elite_value.max()))
        score /= score.sum(0)
        new_mean = torch.sum(score.unsqueeze(0) * elite_actions, dim=1) / (score.sum(0) + 1e-9)
        new_std = torch.sqrt(torch.sum(score.unsqueeze(0) * (elite_actions - new_mean.unsqueeze(1)) ** 2, dim=1) / (score.sum(0) + 1e-9))
        mean, std = MOMENTUM * mean + (1 - MOMENTUM) * new_mean, new_std.clamp(MIN_STD, 2)
    score = score.squeeze(1).numpy()
    return elite_actions[:, torch.multinomial(torch.tensor(score), 1)][0]


def time_ms(runs, f):
    f()
    started = time.perf_counter()
    for _ in range(runs):
        f()
    return (time.perf_counter() - started) * 1e3 / runs


CASES = ("update_rgb", "update_state", "plan")


def measure(case: str, runs: int) -> float:
    """Mean ms of one `case` over `runs` runs (after one warm-up)."""
    torch.manual_seed(0)
    if case == "plan":
        model = Told(4, True)
        state, rgb = torch.zeros(1, 4), torch.zeros(1, 3, 84, 84, dtype=torch.uint8)
        return time_ms(runs, lambda: plan(model, state, rgb))
    state_dim, rgb = (4, True) if case == "update_rgb" else (35, False)
    model, target = Told(state_dim, rgb), Told(state_dim, rgb)
    target.load_state_dict(model.state_dict())
    model_params = [p for n, p in model.named_parameters() if not n.startswith("pi.")]
    model_optim, pi_optim = torch.optim.Adam(model_params, lr=3e-4), torch.optim.Adam(model.pi.parameters(), lr=3e-4)
    batch = (torch.rand(HORIZON + 1, BATCH, state_dim) * 2 - 1,
             torch.randint(0, 256, (HORIZON + 1, BATCH, 3, 84, 84), dtype=torch.uint8) if rgb else None,
             torch.rand(HORIZON, BATCH, ACTION) * 2 - 1, -torch.rand(HORIZON, BATCH, 1))
    return time_ms(runs, lambda: update(model, target, model_optim, pi_optim, batch))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--case", choices=CASES, action="append", help="what to time (repeatable; default: all)")
    parser.add_argument("--json", action="store_true", help="print one JSON object (for fowm-agent bench)")
    args = parser.parse_args()
    figures = {f"{case}_ms": measure(case, args.runs) for case in args.case or CASES}
    figures["torch"] = torch.__version__
    figures["threads"] = torch.get_num_threads()
    print(json.dumps(figures) if args.json else "\n".join(f"{k}: {v}" for k, v in figures.items()))


if __name__ == "__main__":
    main()
