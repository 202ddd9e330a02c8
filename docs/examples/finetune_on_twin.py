"""Pretrain and finetune an agent on the xArm controller twin: the real-robot task (`real/xarm7-reach`,
camera images and the arm's state) served by a fowm-server that drives a simulated controller over
the xArm's own TCP protocol, as it would drive the arm (docs/real-robot.md).

    python finetune_on_twin.py --episodes 20 --offline-steps 2000 --train-steps 1000 --out runs/twin

On the robot, the same two commands run against the robot PC's server (`--connect tls/ROBOT-PC:7447`)
with the robot config of the arm instead of the twin's.
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

from fowm.servers.local_server import LocalServer, LocalTwin, find_binary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=20, help="offline episodes of the noisy scripted expert")
    parser.add_argument("--offline-steps", type=int, default=2000, help="offline updates")
    parser.add_argument("--train-steps", type=int, default=1000, help="online agent steps")
    parser.add_argument("--image-size", type=int, default=64, help="camera image side (the paper's: 224)")
    parser.add_argument("--out", type=Path, required=True, help="a new folder for the dataset and the run")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="more agent config keys (repeatable), e.g. --set mlp_dim=128")
    args = parser.parse_args()

    agent = str(find_binary("fowm-agent"))
    twin = LocalTwin(scene="reach")
    try:
        with LocalServer(args=["--robot-config", twin.robot_config]) as server:
            remote = ["--connect", server.endpoint, "--namespace", server.namespace,
                      "--robot", f"controller={twin.controller}"]
            data, run = args.out / "data", args.out / "run"
            subprocess.run([agent, "collect", "--task", "real/xarm7-reach", "--obs", "all", "--policy",
                            "scripted:noise=0.3", "--episodes", str(args.episodes), "--image-size",
                            str(args.image_size), "--out", str(data), *remote,
                            "--action-repeat", "1"], check=True)  # the real tasks' (agent/configs/real.toml)
            sets = [f"img_size={args.image_size}", f"offline_steps={args.offline_steps}",
                    f"train_steps={args.train_steps}", *args.set]
            subprocess.run([agent, "train", "--task", "real/xarm7-reach", "--dataset", str(data), "--out", str(run),
                            *remote, *[arg for key in sets for arg in ("--set", key)]], check=True)
    finally:
        twin.stop()
    print(f"the run is in {run}: eval.csv, curve.png, checkpoint.safetensors")


if __name__ == "__main__":
    main()
