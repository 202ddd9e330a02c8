"""`python -m fowm.dataset`: convert datasets (D4RL, LeRobot, Minari) to and from fowm datasets."""

from __future__ import annotations

import argparse
import sys

from fowm.dataset import DatasetError, import_d4rl


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fowm.dataset", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    d4rl = commands.add_parser("import-d4rl", help="convert a D4RL HDF5 file into a fowm dataset")
    d4rl.add_argument("source", help="the .hdf5 file")
    d4rl.add_argument("--task", required=True, help="task id to record, e.g. xarm/reach")
    d4rl.add_argument("--out", required=True, help="dataset folder to write")
    lerobot_in = commands.add_parser("import-lerobot", help="convert a local LeRobot dataset (v2.1 or v3.0) into a fowm dataset")
    lerobot_in.add_argument("source", help="the LeRobot dataset folder (with meta/info.json)")
    lerobot_in.add_argument("--task", required=True, help="task id to record, e.g. xarm/lift")
    lerobot_in.add_argument("--out", required=True, help="dataset folder to write")
    lerobot_in.add_argument("--image-size", type=int, help="resize images to this side (default: keep the source's)")
    lerobot_in.add_argument("--final-obs", choices=("drop", "repeat"), default="drop",
                            help="drop: each episode's last frame becomes its final observation (default); "
                                 "repeat: keep every step and repeat the last frame as the final observation")
    lerobot_in.add_argument("--action-repeat", type=int, default=1, help="env steps per recorded step to record (default 1)")
    lerobot_out = commands.add_parser("export-lerobot", help="write a fowm dataset as a LeRobot v3.0 dataset")
    lerobot_out.add_argument("source", help="the fowm dataset folder")
    lerobot_out.add_argument("--out", required=True, help="LeRobot dataset folder to write")
    lerobot_out.add_argument("--fps", type=int, default=15, help="frames per second to record (default 15)")
    lerobot_out.add_argument("--video", action="store_true",
                             help="write images as a video feature (H.264 mp4 files) instead of PNGs in the parquet")
    minari_in = commands.add_parser("import-minari", help="convert a Minari dataset (folder or id) into a fowm dataset")
    minari_in.add_argument("source", help="a Minari dataset folder, or a dataset id under MINARI_DATASETS_PATH")
    minari_in.add_argument("--task", required=True, help="task id to record, e.g. xarm/reach")
    minari_in.add_argument("--out", required=True, help="dataset folder to write")
    minari_in.add_argument("--state-keys", help="comma-separated Dict observation keys that make the state, in order "
                                                "(default: every non-image key, in the space's order)")
    minari_out = commands.add_parser("export-minari", help="write a fowm dataset as a Minari dataset")
    minari_out.add_argument("source", help="the fowm dataset folder")
    minari_out.add_argument("--dataset-id", required=True, help="Minari id, e.g. fowm/reach/scripted-v0")
    minari_out.add_argument("--out", help="folder to write (default: the id's folder under MINARI_DATASETS_PATH)")
    args = parser.parse_args(argv)
    command = " ".join(["python -m fowm.dataset", *(sys.argv[1:] if argv is None else argv)])
    try:
        if args.command == "import-d4rl":
            manifest = import_d4rl(args.source, args.out, task=args.task, command=command)
        elif args.command == "import-lerobot":
            from fowm.dataset.lerobot import import_lerobot

            manifest = import_lerobot(args.source, args.out, task=args.task, image_size=args.image_size,
                                      final_obs=args.final_obs, action_repeat=args.action_repeat, command=command)
        elif args.command == "import-minari":
            from fowm.dataset.minari import import_minari

            keys = args.state_keys.split(",") if args.state_keys else None
            manifest = import_minari(args.source, args.out, task=args.task, command=command, state_keys=keys)
        elif args.command == "export-lerobot":
            from fowm.dataset.lerobot import export_lerobot

            info = export_lerobot(args.source, args.out, fps=args.fps, video=args.video)
            print(f"wrote {args.out}: {info['total_episodes']} episodes, {info['total_frames']} frames (LeRobot v3.0)")
            return 0
        else:
            from fowm.dataset.minari import export_minari

            out = export_minari(args.source, args.dataset_id, out=args.out)
            print(f"wrote {out}: Minari dataset {args.dataset_id}")
            return 0
    except DatasetError as error:
        print(f"fowm.dataset: error: {error}", file=sys.stderr)
        return 1
    except ImportError as error:
        print(f"fowm.dataset: error: {error} (install the extra: pip install 'fowm[lerobot]' or 'fowm[minari]')", file=sys.stderr)
        return 1
    print(f"wrote {args.out}: {manifest['episodes']} episodes, {manifest['steps']} steps")
    return 0
