"""Train stable-baselines3's SAC on fowm envs hosted by a fowm-server (here or on another machine).

    fowm-server --listen tcp/127.0.0.1:7447 &          # or any server your network reaches
    pip install stable-baselines3
    python sb3_remote_env.py --connect tcp/127.0.0.1:7447 --steps 20000

The envs live on the server; each SB3 step is one batched round trip for all of them.
"""

from __future__ import annotations

import argparse

import numpy as np
from fowm.sb3 import make_sb3_vec
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import VecMonitor


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the server's (or a router's) endpoint")
    parser.add_argument("--namespace", default="fowm", help="the server's key namespace")
    parser.add_argument("--task", default="xarm/reach")
    parser.add_argument("--envs", type=int, default=4, help="env instances stepped side by side")
    parser.add_argument("--steps", type=int, default=20_000, help="env steps to train for (all envs together)")
    parser.add_argument("--action-repeat", type=int, default=2, help="env steps per agent step")
    args = parser.parse_args()

    envs = VecMonitor(make_sb3_vec(args.task, args.envs, action_repeat=args.action_repeat, connect=args.connect,
                                   namespace=args.namespace))
    try:
        model = SAC("MlpPolicy", envs, learning_starts=min(1000, args.steps // 2), verbose=0)
        model.learn(args.steps)
        # Evaluate without exploration: one episode per env.
        obs = envs.reset()
        returns, successes = np.zeros(args.envs), np.zeros(args.envs, bool)
        done = np.zeros(args.envs, bool)
        while not done.all():
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, ended, infos = envs.step(action)
            returns += np.where(done, 0.0, reward)
            successes |= ~done & np.array([bool(info.get("is_success", False)) for info in infos])
            done |= ended
        print(f"SAC on {args.task} after {args.steps} steps: return {returns.mean():.2f}, "
              f"success {100 * successes.mean():.0f} % over {args.envs} episodes")
    finally:
        envs.close()


if __name__ == "__main__":
    main()
