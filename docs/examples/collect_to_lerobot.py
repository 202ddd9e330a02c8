"""Collect episodes of the scripted expert on a fowm env and export them as a LeRobot dataset
(images and state), ready for `lerobot.datasets.lerobot_dataset.LeRobotDataset("fowm/push", root=OUT)`.

    pip install "fowm[lerobot] @ file:clients/python"     # pyarrow, av, pillow
    python collect_to_lerobot.py --task xarm/push --episodes 50 --out lerobot/push

`fowm-data collect` writes the episodes into a fowm dataset (each finished episode atomically: a
crash keeps every one before it); `fowm.dataset.export_lerobot` converts it.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
from pathlib import Path

from fowm import dataset
from fowm.dataset.lerobot import export_lerobot
from fowm.servers.local_server import find_binary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="xarm/push")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--noise", default="0.1", help="the scripted expert's action noise (σ, or 'mixed')")
    parser.add_argument("--image-size", type=int, default=84, help="image side in pixels")
    parser.add_argument("--fps", type=int, default=15, help="the LeRobot dataset's frame rate")
    parser.add_argument("--out", type=Path, required=True, help="a new folder for the LeRobot dataset")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as scratch:
        data = Path(scratch) / "data"
        subprocess.run([str(find_binary("fowm-data")), "collect", "--task", args.task, "--obs", "all",
                        "--image-size", str(args.image_size), "--policy", f"scripted:noise={args.noise}",
                        "--episodes", str(args.episodes), "--out", str(data)], check=True)
        episodes = list(dataset.load(data).episodes())
        successes = sum(bool(episode["success"].any()) for episode in episodes)
        info = export_lerobot(data, args.out, fps=args.fps)
    print(f"{args.out}: {info['total_episodes']} episodes, {info['total_frames']} frames "
          f"({successes} of {len(episodes)} episodes succeed)")


if __name__ == "__main__":
    main()
