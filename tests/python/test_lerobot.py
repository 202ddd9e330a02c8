"""LeRobot datasets: ours exported as LeRobot v3.0 and read back by the official `lerobot` package's
LeRobotDataset; LeRobot v2.1 and v3.0 folders (written here as the lerobot source lays them out, with
mp4 video as the paper's lerobot/xarm_* datasets have) imported into ours; bad input named.

The official package and the few dependencies these tests import are installed (without their own
dependencies) into a cached test-only folder, `.cache/test-packages/lerobot-0.4.4/`, never into the
project's environment; torch is the project's own. lerobot 0.4.4 is the last release for Python 3.11.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from fowm import dataset
from fowm.dataset import cli as dataset_cli
from fowm.servers.local_server import find_binary
from packages import install

PACKAGES = [
    "lerobot==0.4.4", "datasets==4.8.5", "huggingface-hub==0.35.3", "accelerate==1.10.1", "psutil==7.1.0",
    "pyarrow==21.0.0", "pandas==2.3.3", "python-dateutil==2.9.0.post0", "pytz==2025.2", "tzdata==2025.2", "six==1.17.0",
    "pillow==11.3.0", "av==15.1.0", "torchvision==0.29.2", "dill==0.4.0", "multiprocess==0.70.18", "xxhash==3.5.0",
    "requests==2.32.5", "urllib3==2.5.0", "idna==3.10", "certifi==2025.8.3", "charset-normalizer==3.4.3", "tqdm==4.67.1",
    "pyyaml==6.0.2", "httpx==0.28.1", "httpcore==1.0.9", "h11==0.16.0", "anyio==4.10.0", "sniffio==1.3.1",
]
CACHE: Path  # the packages' folder, set by the `packages` fixture
@pytest.fixture(scope="module")
def packages(tmp_path_factory):
    global CACHE
    CACHE = install("lerobot-0.4.4", PACKAGES)
    # lerobot and datasets read their cache folders from the environment when first imported.
    home = tmp_path_factory.mktemp("hf-home")
    os.environ["HF_HOME"] = str(home)
    os.environ["HF_LEROBOT_HOME"] = str(home / "lerobot")
    os.environ["HF_HUB_OFFLINE"] = "1"
    yield


def test_ours_exported_are_read_back_by_lerobots_lerobotdataset(packages, reach, tmp_path):
    from fowm.dataset.lerobot import export_lerobot

    out = tmp_path / "lerobot-reach"
    result = subprocess.run([sys.executable, "-m", "fowm.dataset", "export-lerobot", str(reach), "--out", str(out)],
                            capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(CACHE)})
    assert result.returncode == 0, result.stderr
    assert "3 episodes, 75 frames" in result.stdout
    with pytest.raises(dataset.DatasetError, match="already exists"):
        export_lerobot(reach, out)

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    lerobot = LeRobotDataset("fowm/reach", root=out)
    ours = list(dataset.load(reach).episodes())
    assert lerobot.num_episodes == 3 and len(lerobot) == 75 and lerobot.fps == 15
    assert lerobot.meta.features["observation.image"]["dtype"] == "image"
    for index in (0, 24, 25, 74):  # first and last frames of episodes 0 and 2
        item = lerobot[index]
        episode, t = ours[index // 25], index % 25
        assert item["episode_index"].item() == index // 25 and item["frame_index"].item() == t
        assert item["observation.image"].shape == (3, 32, 32)
        image = (item["observation.image"].numpy() * 255).round().astype(np.uint8)
        np.testing.assert_array_equal(image, episode["obs"]["rgb"][t])
        np.testing.assert_array_equal(item["observation.state"].numpy(), episode["obs"]["state"][t])
        np.testing.assert_array_equal(item["action"].numpy(), episode["action"][t])
        assert item["next.reward"].item() == pytest.approx(float(episode["reward"][t]))
        assert bool(item["next.done"]) == (t == 24) and bool(item["next.success"]) == bool(episode["success"][t])
        assert item["task"] == "fowm xarm/reach"
    stats = lerobot.meta.stats
    assert stats["action"]["min"].shape == (3,) and stats["observation.image"]["mean"].shape == (3, 1, 1)

    # Back into ours: each episode keeps its recorded transitions less the last (whose next observation
    # LeRobot does not hold).
    back = tmp_path / "back"
    dataset_cli.main(["import-lerobot", str(out), "--task", "xarm/reach", "--out", str(back), "--action-repeat", "2"])
    again = list(dataset.load(back).episodes())
    assert [len(e["action"]) for e in again] == [24, 24, 24]
    np.testing.assert_array_equal(again[1]["obs"]["rgb"], ours[1]["obs"]["rgb"][:25])
    np.testing.assert_array_equal(again[1]["action"], ours[1]["action"][:24])
    assert again[1]["truncated"][-1] == 1 and not again[1]["terminated"].any()
    check = subprocess.run([str(find_binary("fowm-agent")), "dataset", "check", str(back)], capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr


# ---------------------------------------------------------------------------------------------------
# LeRobot folders written here, laid out as the lerobot source (v2.1 conversion script, v3.0
# LeRobotDatasetMetadata) and the paper's lerobot/xarm_* datasets have them: 84x84 mp4 video,
# 4-dim state, next.reward and next.done, fps 15.

FPS = 15


def make_episodes(lengths=(6, 5), action_dim=4, size=84, seed=0):
    rng = np.random.default_rng(seed)
    episodes = []
    for length in lengths:
        # Smooth images, so that lossy video keeps them close.
        base = rng.integers(40, 200, size=3)
        ramp = np.linspace(0, 40, size)
        frames = np.stack([np.clip(base[None, None, :] + ramp[:, None, None] + 3 * t, 0, 255).astype(np.uint8)
                           * np.ones((size, size, 3), np.uint8) for t in range(length)])
        done = np.zeros(length, bool)
        done[-1] = True
        episodes.append({
            "image": frames, "state": rng.normal(size=(length, 4)).astype(np.float32),
            "action": rng.uniform(-1, 1, size=(length, action_dim)).astype(np.float32),
            "reward": rng.normal(size=length).astype(np.float32), "done": done,
        })
    return episodes


def encode_video(path: Path, frames: np.ndarray) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=FPS)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = "yuv444p"
        stream.options = {"crf": "10", "g": "2"}
        stream.time_base = Fraction(1, FPS)
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def features(action_dim: int, video: bool = True) -> dict:
    image = {"dtype": "video" if video else "image", "shape": [84, 84, 3], "names": ["height", "width", "channel"]}
    return {
        "observation.image": image,
        "observation.state": {"dtype": "float32", "shape": [4], "names": {"motors": ["x", "y", "z", "gripper"]}},
        "action": {"dtype": "float32", "shape": [action_dim], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "next.reward": {"dtype": "float32", "shape": [1], "names": None},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }


def frame_table(episode: dict, episode_index: int, first_index: int):
    import pyarrow as pa

    length = len(episode["action"])
    return pa.table({
        "observation.state": pa.array(episode["state"].tolist(), pa.list_(pa.float32())),
        "action": pa.array(episode["action"].tolist(), pa.list_(pa.float32())),
        "episode_index": pa.array([episode_index] * length, pa.int64()),
        "frame_index": pa.array(range(length), pa.int64()),
        "timestamp": pa.array(np.arange(length, dtype=np.float32) / FPS, pa.float32()),
        "next.reward": pa.array(episode["reward"], pa.float32()),
        "next.done": pa.array(episode["done"], pa.bool_()),
        "index": pa.array(range(first_index, first_index + length), pa.int64()),
        "task_index": pa.array([0] * length, pa.int64()),
    })


def write_v21(root: Path, episodes: list[dict], action_dim: int = 4) -> None:
    import pyarrow.parquet as pq

    (root / "meta").mkdir(parents=True)
    info = {
        "codebase_version": "v2.1", "robot_type": None, "total_episodes": len(episodes),
        "total_frames": sum(len(e["action"]) for e in episodes), "total_tasks": 1, "total_videos": len(episodes),
        "total_chunks": 1, "chunks_size": 1000, "fps": FPS, "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": features(action_dim),
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "xarm"}) + "\n")
    lines, first = [], 0
    for index, episode in enumerate(episodes):
        lines.append(json.dumps({"episode_index": index, "tasks": ["xarm"], "length": len(episode["action"])}))
        path = root / f"data/chunk-000/episode_{index:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(frame_table(episode, index, first), path)
        encode_video(root / f"videos/chunk-000/observation.image/episode_{index:06d}.mp4", episode["image"])
        first += len(episode["action"])
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")


def write_v30(root: Path, episodes: list[dict], action_dim: int = 4) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    info = {
        "codebase_version": "v3.0", "robot_type": None, "total_episodes": len(episodes),
        "total_frames": sum(len(e["action"]) for e in episodes), "total_tasks": 1, "chunks_size": 1000,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": FPS, "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features(action_dim),
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    rows, tables, first = [], [], 0
    for index, episode in enumerate(episodes):
        length = len(episode["action"])
        tables.append(frame_table(episode, index, first))
        rows.append({
            "episode_index": index, "tasks": ["xarm"], "length": length, "data/chunk_index": 0, "data/file_index": 0,
            "dataset_from_index": first, "dataset_to_index": first + length,
            "videos/observation.image/chunk_index": 0, "videos/observation.image/file_index": 0,
            "videos/observation.image/from_timestamp": first / FPS,
            "videos/observation.image/to_timestamp": (first + length) / FPS,
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
        })
        first += length
    (root / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.concat_tables(tables), root / "data/chunk-000/file-000.parquet")
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    encode_video(root / "videos/observation.image/chunk-000/file-000.mp4", np.concatenate([e["image"] for e in episodes]))


def assert_imported(out: Path, episodes: list[dict], final_obs: str = "drop") -> None:
    data = dataset.load(out)
    assert data.manifest["obs_mode"] == "all" and data.manifest["image_size"] == 84
    assert data.manifest["observations"]["state"]["shape"] == [4] and data.manifest["has_success"] is False
    for ours, theirs in zip(data.episodes(), episodes):
        length = len(theirs["action"])
        steps = length - 1 if final_obs == "drop" else length
        assert len(ours["action"]) == steps and ours["obs"]["rgb"].shape == (steps + 1, 3, 84, 84)
        np.testing.assert_array_equal(ours["obs"]["state"][:length], theirs["state"][:steps + 1])
        np.testing.assert_array_equal(ours["action"], theirs["action"][:steps])
        np.testing.assert_array_equal(ours["reward"], theirs["reward"][:steps])
        # Video is lossy: frames close to the originals (and each the right one: they differ by 3 per frame).
        expected = theirs["image"][:steps + 1].transpose(0, 3, 1, 2)
        error = np.abs(ours["obs"]["rgb"][:length].astype(int) - expected).mean(axis=(1, 2, 3))
        assert (error < 1.5).all(), error
        if final_obs == "drop":
            assert ours["truncated"].tolist() == [0] * (steps - 1) + [1] and not ours["terminated"].any()
        else:
            assert ours["terminated"].tolist() == [0] * (steps - 1) + [1] and not ours["truncated"].any()
            np.testing.assert_array_equal(ours["obs"]["state"][-1], theirs["state"][-1])
    check = subprocess.run([str(find_binary("fowm-agent")), "dataset", "check", str(out)], capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr


def test_v21_folders_import_like_the_papers_xarm_datasets(packages, tmp_path):
    from fowm.dataset.lerobot import import_lerobot

    episodes = make_episodes()
    write_v21(tmp_path / "v21", episodes)
    result = subprocess.run([sys.executable, "-m", "fowm.dataset", "import-lerobot", str(tmp_path / "v21"), "--task", "xarm/lift",
                             "--out", str(tmp_path / "ours"), "--action-repeat", "2"],
                            capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(CACHE)})
    assert result.returncode == 0, result.stderr
    assert "2 episodes, 9 steps" in result.stdout
    assert_imported(tmp_path / "ours", episodes)
    manifest = dataset.load(tmp_path / "ours").manifest
    assert manifest["source_policy"] == "lerobot:v21" and manifest["action_repeat"] == 2 and manifest["task"] == "xarm/lift"
    import_lerobot(tmp_path / "v21", tmp_path / "repeat", task="xarm/lift", final_obs="repeat")
    assert_imported(tmp_path / "repeat", episodes, final_obs="repeat")


def test_v30_folders_with_many_episodes_per_file_import(packages, tmp_path):
    from fowm.dataset.lerobot import import_lerobot

    episodes = make_episodes(lengths=(4, 7, 5), action_dim=3, seed=1)
    write_v30(tmp_path / "v30", episodes, action_dim=3)
    import_lerobot(tmp_path / "v30", tmp_path / "ours", task="xarm/push")
    assert_imported(tmp_path / "ours", episodes)
    # Resized on import, and a 4-dim (xyzw) action for a 3-dim (xyz) task loses its gripper element.
    episodes4 = make_episodes(lengths=(4, 3), action_dim=4, seed=2)
    write_v30(tmp_path / "v30-4", episodes4, action_dim=4)
    import_lerobot(tmp_path / "v30-4", tmp_path / "small", task="xarm/reach", image_size=32)
    small = dataset.load(tmp_path / "small")
    assert small.obs["rgb"].shape == (7, 3, 32, 32) and small.action.shape == (5, 3)
    np.testing.assert_array_equal(small.action[:3], episodes4[0]["action"][:3, :3])


def test_bad_lerobot_folders_are_named_and_leave_nothing(packages, tmp_path):
    from fowm.dataset.lerobot import import_lerobot

    def fails(root: Path, match: str, **options) -> None:
        out = tmp_path / "out"
        with pytest.raises(dataset.DatasetError, match=match):
            import_lerobot(root, out, task=options.pop("task", "xarm/lift"), **options)
        assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")], "partial output left"

    fails(tmp_path / "nothing", r"nothing/meta/info\.json: missing")
    episodes = make_episodes(lengths=(3, 3))
    root = tmp_path / "v21"
    write_v21(root, episodes)
    info_file = root / "meta" / "info.json"
    info = json.loads(info_file.read_text())

    info_file.write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    fails(root, r"info\.json: codebase_version 'v1\.6' is not supported")
    info_file.write_text(json.dumps({**info, "features": {k: v for k, v in info["features"].items() if k != "next.reward"}}))
    fails(root, r"info\.json: missing feature 'next\.reward'")
    three = {**info["features"], "action": {"dtype": "float32", "shape": [3], "names": None}}
    info_file.write_text(json.dumps({**info, "features": three}))
    fails(root, r"info\.json: feature 'action' has 3 elements, task xarm/lift takes 4")
    info_file.write_text(json.dumps(info))

    # Mismatched lengths: episodes.jsonl says 4 frames, the parquet holds 3.
    lines = (root / "meta" / "episodes.jsonl").read_text().splitlines()
    (root / "meta" / "episodes.jsonl").write_text("\n".join([lines[0], lines[1].replace('"length": 3', '"length": 4')]) + "\n")
    fails(root, r"episode_000001\.parquet: episode 1 has 3 frames, meta/episodes\.jsonl says length 4")
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")

    # Non-finite values in the second episode: the first was already converted, and is not left behind.
    import pyarrow.parquet as pq

    bad = dict(episodes[1])
    bad["reward"] = bad["reward"].copy()
    bad["reward"][1] = np.nan
    pq.write_table(frame_table(bad, 1, 3), root / "data/chunk-000/episode_000001.parquet")
    fails(root, r"episode_000001\.parquet episode 1: next\.reward at frame 1 is not finite")

    # A missing video file.
    (root / "videos/chunk-000/observation.image/episode_000000.mp4").unlink()
    fails(root, r"episode_000000\.mp4: missing")


def test_ours_exported_with_video_features_hold_mp4s_lerobot_indexes(packages, reach, tmp_path):
    """`--video`: images as a `video` feature, the episodes' frames one after another in an mp4 beside the
    parquet file, as LeRobot's own xArm datasets hold them. LeRobot's metadata reads the folder; its frame
    decoders cannot run here (torchvision 0.29 dropped VideoReader, torchcodec needs a system FFmpeg), so
    the frames are read back by our importer, at LeRobot's timestamps (from_timestamp + timestamp)."""
    out = tmp_path / "lerobot-video"
    result = subprocess.run([sys.executable, "-m", "fowm.dataset", "export-lerobot", str(reach), "--out", str(out),
                             "--video"], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(CACHE)})
    assert result.returncode == 0, result.stderr
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("fowm/reach", root=out)
    assert meta.video_keys == ["observation.image"] and meta.total_episodes == 3
    assert meta.features["observation.image"]["info"]["video.codec"] == "h264"
    starts = [meta.episodes[i]["videos/observation.image/from_timestamp"] for i in range(3)]
    assert starts == pytest.approx([0.0, 25 / 15, 50 / 15])
    video = out / meta.get_video_file_path(0, "observation.image")
    assert video.is_file() and video.suffix == ".mp4"
    import pyarrow.parquet as pq

    assert "observation.image" not in pq.read_table(out / "data" / "chunk-000" / "file-000.parquet").column_names

    from fowm.dataset.lerobot import export_lerobot, import_lerobot

    back = tmp_path / "back"
    import_lerobot(out, back, task="xarm/reach")
    for ours, theirs in zip(dataset.load(reach).episodes(), dataset.load(back).episodes()):
        steps = len(theirs["action"])
        error = np.abs(ours["obs"]["rgb"][:steps].astype(np.int16) - theirs["obs"]["rgb"].astype(np.int16)[:steps])
        assert error.mean() < 4, "H.264 at crf 18 keeps frames within a few levels"
        np.testing.assert_array_equal(ours["obs"]["state"][:steps], theirs["obs"]["state"][:steps])

    # Odd image sides cannot be yuv420p video: refused by name, and nothing is written.
    odd = tmp_path / "odd"
    made = subprocess.run([str(find_binary("fowm-agent")), "collect", "--task", "xarm/reach", "--policy",
                           "scripted:noise=0.3", "--episodes", "1", "--obs", "all", "--image-size", "33", "--out",
                           str(odd)], capture_output=True, text=True, timeout=300, check=False)
    assert made.returncode == 0, made.stderr
    with pytest.raises(dataset.DatasetError, match="33×33 images cannot be yuv420p video"):
        export_lerobot(odd, tmp_path / "odd-lerobot", video=True)
    assert not (tmp_path / "odd-lerobot").exists()


def test_the_collect_to_lerobot_example_writes_a_dataset_lerobot_reads(packages, tmp_path):
    example = Path(__file__).resolve().parents[2] / "docs" / "examples" / "collect_to_lerobot.py"
    out = tmp_path / "lerobot-push"
    result = subprocess.run([sys.executable, str(example), "--task", "xarm/push", "--episodes", "2", "--image-size", "32",
                             "--out", str(out)], capture_output=True, text=True,
                            env={**os.environ, "PYTHONPATH": str(CACHE)}, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 episodes, 50 frames" in result.stdout, result.stdout
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    lerobot = LeRobotDataset("fowm/push", root=out)
    assert lerobot.num_episodes == 2 and lerobot[0]["observation.image"].shape == (3, 32, 32)


def test_importing_fowm_dataset_does_not_import_the_extras():
    code = ("import fowm, fowm.dataset, sys; "
            "print(sorted(m for m in ('pyarrow', 'av', 'PIL', 'minari', 'h5py') if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"
