"""LeRobot datasets (Hugging Face's `LeRobotDataset` folder format) to and from the fowm format
(docs/datasets.md, "LeRobot").

    from fowm.lerobot_format import import_lerobot, export_lerobot
    import_lerobot("xarm_lift_medium", "data/lift", task="xarm/lift", action_repeat=2)
    export_lerobot("data/reach", "lerobot/reach")       # a v3.0 folder, read by lerobot's LeRobotDataset

Reads format v2.0/v2.1 (one parquet file and one mp4 per episode, meta/episodes.jsonl) and v3.0 (many
episodes per parquet/mp4 file, meta/episodes/*/*.parquet); writes v3.0 with images as `image` features
(PNG in the parquet), or with `video=True` as `video` features (H.264 mp4 beside each parquet file, as
LeRobot's own xArm datasets hold theirs). Needs the `lerobot` extra (pyarrow, av, pillow), imported only
when called.
"""

from __future__ import annotations

import io
import json
import os
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from fowm.dataset import (
    DatasetError,
    _read_manifest,
    lazy,
    new_manifest,
    write_dataset_folder,
    write_episodes,
)

INFO = "meta/info.json"
IMAGE_KEY = "observation.image"
STATE_KEY = "observation.state"
READ_VERSIONS = ("v2.0", "v2.1", "v3.0")
WRITE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
# H.264 in yuv420p: what every LeRobot video backend decodes (lossy: frames come back within a few levels).
VIDEO_CODEC, VIDEO_PIX_FMT = "libx264", "yuv420p"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
# Our xArm tasks' action sizes (docs/tasks.md): lift/pick xyzw, the others xyz.
XARM_ACTION_DIMS = {"xarm/lift": 4, "xarm/pick": 4}


def task_action_dim(task: str) -> int | None:
    """The action size of one of our tasks, or None for a task this module does not know."""
    if task in XARM_ACTION_DIMS:
        return XARM_ACTION_DIMS[task]
    return 3 if task.startswith("xarm/") else None


# ---------------------------------------------------------------------------------------------------
# Import


def import_lerobot(source: str | os.PathLike, out: str | os.PathLike, *, task: str, image_size: int | None = None,
                   final_obs: str = "drop", action_repeat: int = 1, command: str | None = None) -> dict:
    """Converts the local LeRobot dataset folder `source` into a fowm dataset folder `out`; returns its manifest.

    `observation.image` (or a dataset's only `observation.images.*` camera) becomes obs `rgb` (uint8,
    3 x S x S, resized to `image_size` when given), `observation.state` obs `state` (float32), `action`
    the actions, `next.reward` the rewards, `next.success` (when present) success. LeRobot keeps no
    observation after an episode's last frame, so with `final_obs="drop"` (the default) the last frame's
    observation becomes the episode's final observation and its step is dropped (every kept transition
    is as recorded; the episode ends truncated); with `"repeat"` every step is kept, the last frame's
    observation is repeated as the final one, and `next.done` on the last frame means terminated
    (truncated without it).
    """
    import pyarrow.parquet as pq

    if final_obs not in ("drop", "repeat"):
        raise DatasetError(f"final_obs must be 'drop' or 'repeat', got {final_obs!r}")
    source, out = Path(source), Path(out)
    info_file = source / INFO
    info = _read_json(info_file)
    version = info.get("codebase_version")
    if version not in READ_VERSIONS:
        raise DatasetError(f"{info_file}: codebase_version {version!r} is not supported (reads {', '.join(READ_VERSIONS)})")
    features = info.get("features")
    if not isinstance(features, dict):
        raise DatasetError(f"{info_file}: no features")
    fps = info.get("fps")
    if not isinstance(fps, (int, float)) or fps <= 0:
        raise DatasetError(f"{info_file}: fps {fps!r} is not a positive number")
    for key in ("action", "next.reward"):
        if key not in features:
            raise DatasetError(f"{info_file}: missing feature {key!r} (features: {', '.join(features)})")
    image_key = IMAGE_KEY if IMAGE_KEY in features else None
    if image_key is None:
        cameras = [key for key, spec in features.items() if key.startswith("observation.images.")
                   and spec.get("dtype") in ("image", "video")]
        if len(cameras) > 1:
            raise DatasetError(f"{info_file}: several cameras ({', '.join(cameras)}); fowm datasets hold one image")
        image_key = cameras[0] if cameras else None
    has_state = STATE_KEY in features
    if image_key is None and not has_state:
        raise DatasetError(f"{info_file}: missing feature {STATE_KEY!r} or {IMAGE_KEY!r}: no observations")
    has_success = "next.success" in features
    has_done = "next.done" in features
    action_shape = list(features["action"].get("shape", []))
    if len(action_shape) != 1:
        raise DatasetError(f"{info_file}: feature 'action' has shape {action_shape}, expected one dimension")
    source_dim, task_dim = action_shape[0], task_action_dim(task)
    if task_dim is not None and source_dim != task_dim and not (source_dim == 4 and task_dim == 3):
        raise DatasetError(f"{info_file}: feature 'action' has {source_dim} elements, task {task} takes {task_dim}")
    action_dim = task_dim if task_dim is not None else source_dim
    video = image_key is not None and features[image_key].get("dtype") == "video"
    if image_key is not None and features[image_key].get("dtype") not in ("image", "video"):
        raise DatasetError(f"{info_file}: feature {image_key!r} has dtype {features[image_key].get('dtype')!r}, "
                           "expected image or video")

    episodes_meta = _read_episodes_meta(source, info, version)
    for key in ("episode_index", "frame_index"):
        if key not in features:
            raise DatasetError(f"{info_file}: missing feature {key!r}")
    columns = [key for key in (STATE_KEY, "action", "next.reward", "next.done", "next.success", "episode_index",
                               "frame_index", "timestamp") if key in features]
    if image_key is not None and not video:
        columns.append(image_key)

    cache: dict[Path, tuple] = {}  # the last data file read (v3.0 files hold many episodes)

    def read_episode(meta: dict) -> dict:
        """One LeRobot episode's frames: numpy arrays by feature name, images HWC uint8."""
        data_file = source / meta["data_file"]
        if data_file not in cache:
            cache.clear()
            try:
                table = pq.read_table(data_file, columns=columns)
            except FileNotFoundError as error:
                raise DatasetError(f"{data_file}: missing (episode {meta['episode_index']})") from error
            except Exception as error:  # pyarrow raises its own error types
                raise DatasetError(f"{data_file}: cannot read as parquet: {error}") from error
            cache[data_file] = (table, _column(table, "episode_index", data_file))
        table, index = cache[data_file]
        if version == "v3.0":
            table = table.filter(index == meta["episode_index"])
        frames = {name: _column(table, name, data_file) for name in table.column_names if name != image_key}
        order = np.argsort(frames["frame_index"], kind="stable")
        frames = {name: array[order] for name, array in frames.items()}
        length = meta["length"]
        if len(order) != length:
            raise DatasetError(f"{data_file}: episode {meta['episode_index']} has {len(order)} frames, "
                               f"{meta['meta_file']} says length {length}")
        if image_key is not None:
            if video:
                if "timestamp" not in frames:
                    raise DatasetError(f"{info_file}: missing feature 'timestamp' (needed to find video frames)")
                video_file = source / meta["video_files"][image_key]
                times = meta["from_timestamps"].get(image_key, 0.0) + frames["timestamp"].astype(np.float64)
                frames["image"] = _video_frames(video_file, times, fps)
            else:
                images = table.column(image_key).to_pylist()
                frames["image"] = np.stack([_decode_image(images[i], source, data_file) for i in order])
        return frames

    def episodes():
        for meta in episodes_meta:
            frames = read_episode(meta)
            name = f"{meta['data_file']} episode {meta['episode_index']}"
            length = meta["length"]
            action = frames["action"].astype(np.float32).reshape(length, -1)
            if action.shape[1] != source_dim:
                raise DatasetError(f"{name}: action has {action.shape[1]} elements, info.json says {source_dim}")
            action = action[:, :action_dim]
            reward = frames["next.reward"].astype(np.float32).reshape(length)
            done = frames["next.done"].astype(bool).reshape(length) if has_done else np.zeros(length, bool)
            success = frames["next.success"].astype(bool).reshape(length) if has_success else None
            if done[:-1].any():
                raise DatasetError(f"{name}: next.done is set at frame {int(np.flatnonzero(done)[0])}, before the last frame")
            obs = {}
            if image_key is not None:
                obs["rgb"] = _to_chw(frames["image"], image_size, name)
            if has_state:
                obs["state"] = frames[STATE_KEY].astype(np.float32).reshape(length, -1)
            for key, array in (("action", action), ("next.reward", reward), *((f"obs {k}", v) for k, v in obs.items())):
                if array.dtype.kind == "f" and not np.isfinite(array).all():
                    raise DatasetError(f"{name}: {key} at frame {int(np.argwhere(~np.isfinite(array))[0][0])} is not finite")
            if final_obs == "drop":
                if length < 2:
                    raise DatasetError(f"{name}: has {length} frame; dropping the last step needs 2 (use final_obs='repeat')")
                steps = length - 1
                terminated = np.zeros(steps, bool)
                truncated = np.zeros(steps, bool)
                truncated[-1] = True
            else:
                steps = length
                obs = {key: np.concatenate([rows, rows[-1:]]) for key, rows in obs.items()}
                terminated = np.zeros(steps, bool)
                terminated[-1] = done[-1]
                truncated = np.zeros(steps, bool)
                truncated[-1] = not done[-1]
            yield {"obs": obs, "action": action[:steps], "reward": reward[:steps], "terminated": terminated,
                   "truncated": truncated, "success": None if success is None else success[:steps]}

    # The observation layout comes from the first episode (shapes may differ from info.json after resizing).
    stream = episodes()
    try:
        first = next(stream)
    except StopIteration:
        raise DatasetError(f"{source}: holds no episodes") from None
    observations = {key: {"dtype": str(rows.dtype), "shape": list(rows.shape[1:])} for key, rows in first["obs"].items()}
    image_side = first["obs"]["rgb"].shape[-1] if "rgb" in first["obs"] else 84
    low, high = [-1.0] * action_dim, [1.0] * action_dim  # widened to the actions' range as they are written
    manifest = new_manifest(
        task=task, observations=observations, action_low=low, action_high=high,
        source_policy=f"lerobot:{source.name}", image_size=image_side, action_repeat=action_repeat,
        has_success=has_success,
        command=command or f"fowm.lerobot_format.import_lerobot({str(source)!r}, {str(out)!r}, task={task!r})",
    )

    def all_episodes():
        yield first
        yield from stream

    try:
        return write_episodes(out, manifest, all_episodes(), widen_action_bounds=True)
    except DatasetError as error:
        if str(error).startswith("episode "):
            raise DatasetError(f"{source}: {error}") from error
        raise


def _read_json(file: Path) -> dict:
    try:
        value = json.loads(file.read_text())
    except FileNotFoundError as error:
        raise DatasetError(f"{file}: missing (not a LeRobot dataset folder?)") from error
    except (OSError, ValueError) as error:
        raise DatasetError(f"{file}: cannot read as JSON: {error}") from error
    if not isinstance(value, dict):
        raise DatasetError(f"{file}: not a JSON object")
    return value


def _read_episodes_meta(source: Path, info: dict, version: str) -> list[dict]:
    """Per episode: episode_index, length, data_file, video_files and from_timestamps (per video key),
    meta_file (where its length was read), in episode order."""
    video_keys = [key for key, spec in info["features"].items() if spec.get("dtype") == "video"]
    result: list[dict[str, Any]] = []
    if version == "v3.0":
        import pyarrow.parquet as pq

        files = sorted((source / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise DatasetError(f"{source / 'meta' / 'episodes'}: no episode metadata (chunk-*/file-*.parquet)")
        data_path = info.get("data_path") or DATA_PATH
        video_path = info.get("video_path")
        if video_keys and not isinstance(video_path, str):
            raise DatasetError(f"{source / INFO}: data_path or video_path missing or malformed: video_path {video_path!r}")
        video_template = video_path if isinstance(video_path, str) else ""
        for file in files:
            try:
                rows = pq.read_table(file).to_pylist()
            except Exception as error:  # pyarrow raises its own error types
                raise DatasetError(f"{file}: cannot read as parquet: {error}") from error
            for row in rows:
                needed = ["episode_index", "length", "data/chunk_index", "data/file_index"]
                needed += [f"videos/{key}/{name}" for key in video_keys
                           for name in ("chunk_index", "file_index", "from_timestamp")]
                missing = [name for name in needed if row.get(name) is None]
                if missing:
                    raise DatasetError(f"{file}: episode row {row.get('episode_index')} lacks {', '.join(missing)}")
                result.append({
                    "episode_index": int(row["episode_index"]), "length": int(row["length"]),
                    "meta_file": file.relative_to(source),
                    "data_file": data_path.format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]),
                    "video_files": {key: video_template.format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                                              file_index=row[f"videos/{key}/file_index"]) for key in video_keys},
                    "from_timestamps": {key: float(row[f"videos/{key}/from_timestamp"]) for key in video_keys},
                })
    else:
        file = source / "meta" / "episodes.jsonl"
        try:
            lines = [line for line in file.read_text().splitlines() if line.strip()]
        except FileNotFoundError as error:
            raise DatasetError(f"{file}: missing") from error
        chunks_size = int(info.get("chunks_size") or CHUNKS_SIZE)
        for number, line in enumerate(lines):
            try:
                row = json.loads(line)
                index, length = int(row["episode_index"]), int(row["length"])
            except (ValueError, KeyError, TypeError) as error:
                raise DatasetError(f"{file}: line {number + 1}: not an episode (episode_index, length): {error}") from error
            chunk = index // chunks_size
            try:
                result.append({
                    "episode_index": index, "length": length, "meta_file": file.relative_to(source),
                    "data_file": info["data_path"].format(episode_chunk=chunk, episode_index=index),
                    "video_files": {key: info["video_path"].format(episode_chunk=chunk, video_key=key, episode_index=index)
                                    for key in video_keys},
                    "from_timestamps": {},
                })
            except (KeyError, AttributeError) as error:
                raise DatasetError(f"{source / INFO}: data_path or video_path missing or malformed: {error}") from error
    result.sort(key=lambda meta: meta["episode_index"])
    total = info.get("total_episodes")
    if total is not None and total != len(result):
        raise DatasetError(f"{source / INFO}: total_episodes is {total}, the episode metadata lists {len(result)}")
    return result


def _column(table, name: str, file: Path) -> np.ndarray:
    """A parquet column as a numpy array: scalars as (N,), fixed-length lists as (N, D)."""
    import pyarrow as pa

    column = table.column(name).combine_chunks()
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type):
        if pa.types.is_fixed_size_list(column.type):
            lengths = {column.type.list_size}
        else:
            lengths = set(column.value_lengths().to_pylist())
        if len(lengths) > 1 or column.null_count:
            raise DatasetError(f"{file}: column {name!r} has rows of different lengths or missing rows")
        values = column.flatten().to_numpy(zero_copy_only=False)
        return values.reshape(len(column), -1)
    if column.null_count:
        raise DatasetError(f"{file}: column {name!r} has missing values")
    return column.to_numpy(zero_copy_only=False)


def _decode_image(value, source: Path, file: Path) -> np.ndarray:
    """A datasets `Image` cell ({bytes, path}) as an HWC uint8 RGB array."""
    from PIL import Image

    if not isinstance(value, dict) or (value.get("bytes") is None and value.get("path") is None):
        raise DatasetError(f"{file}: an image cell is empty")
    try:
        data = value.get("bytes")
        image = Image.open(io.BytesIO(data)) if data is not None else Image.open(source / value["path"])
        return np.asarray(image.convert("RGB"))
    except OSError as error:
        raise DatasetError(f"{file}: cannot decode an image: {error}") from error


def _video_frames(file: Path, times: np.ndarray, fps: float) -> np.ndarray:
    """The frames of mp4 `file` shown at `times` (seconds), HWC uint8, each within a quarter frame."""
    import av

    try:
        container = av.open(str(file))
    except FileNotFoundError as error:
        raise DatasetError(f"{file}: missing") from error
    except av.FFmpegError as error:
        raise DatasetError(f"{file}: cannot open as video: {error}") from error
    tolerance = 0.25 / fps
    wanted = np.sort(times)
    found: dict[float, np.ndarray] = {}
    with container:
        stream = container.streams.video[0]
        try:
            container.seek(max(0, int((wanted[0] - 1.0) / stream.time_base)), stream=stream, backward=True)
        except av.FFmpegError:
            pass
        next_wanted = 0
        try:
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                time = float(frame.pts * stream.time_base)
                while next_wanted < len(wanted) and wanted[next_wanted] < time - tolerance:
                    next_wanted += 1  # passed without a frame: reported below
                while next_wanted < len(wanted) and abs(wanted[next_wanted] - time) <= tolerance:
                    found[float(wanted[next_wanted])] = frame.to_ndarray(format="rgb24")
                    next_wanted += 1
                if next_wanted >= len(wanted) or time > wanted[-1] + tolerance:
                    break
        except av.FFmpegError as error:
            raise DatasetError(f"{file}: cannot decode: {error}") from error
    missing = [t for t in times if float(t) not in found]
    if missing:
        raise DatasetError(f"{file}: no frame at {missing[0]:.4f} s ({len(missing)} of {len(times)} timestamps missing)")
    return np.stack([found[float(t)] for t in times])


def _to_chw(images: np.ndarray, size: int | None, name: str) -> np.ndarray:
    """HWC uint8 frames as CHW, resized to size x size when asked (or needed: our images are square)."""
    height, width = images.shape[1:3]
    if size is None and height != width:
        raise DatasetError(f"{name}: images are {height}x{width}; fowm images are square: pass image_size")
    if size is not None and (height, width) != (size, size):
        from PIL import Image

        images = np.stack([np.asarray(Image.fromarray(image).resize((size, size), Image.BILINEAR)) for image in images])
    return np.ascontiguousarray(images.transpose(0, 3, 1, 2)).astype(np.uint8)


# ---------------------------------------------------------------------------------------------------
# Export


def export_lerobot(source: str | os.PathLike, out: str | os.PathLike, *, fps: int = 15, video: bool = False) -> dict:
    """Writes the fowm dataset `source` as a LeRobot v3.0 dataset in the new folder `out`; returns its info.json.

    Each step becomes a frame: its observation (`observation.image` as a PNG `image` feature, HWC, or with
    `video` a `video` feature: the episodes' frames one after another in an H.264 mp4 beside each parquet
    file; `observation.state`), `action`, `next.reward`, `next.done` (terminated or truncated),
    `next.success` (when the dataset has success). LeRobot has no next observation, so each episode's
    final observation is not written. All frames have the task `fowm <task>`.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    source, out = Path(source), Path(out)
    manifest = _read_manifest(source)
    data = lazy(source)
    obs_specs = manifest["observations"]
    has_success = bool(manifest["has_success"])
    action_dim = len(manifest["action_low"])
    features: dict[str, dict] = {}
    if "rgb" in obs_specs:
        channels, height, width = obs_specs["rgb"]["shape"]
        features[IMAGE_KEY] = {"dtype": "video" if video else "image", "shape": [height, width, channels],
                               "names": ["height", "width", "channels"]}
        if video:
            if height % 2 or width % 2:
                raise DatasetError(f"{source}: {width}×{height} images cannot be {VIDEO_PIX_FMT} video (even sides only)")
            features[IMAGE_KEY]["info"] = {
                "video.height": height, "video.width": width, "video.codec": "h264", "video.pix_fmt": VIDEO_PIX_FMT,
                "video.is_depth_map": False, "video.fps": fps, "video.channels": channels, "has_audio": False}
    video = video and IMAGE_KEY in features
    if "state" in obs_specs:
        features[STATE_KEY] = {"dtype": "float32", "shape": list(obs_specs["state"]["shape"]), "names": None}
    features["action"] = {"dtype": "float32", "shape": [action_dim], "names": None}
    features["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
    features["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
    if has_success:
        features["next.success"] = {"dtype": "bool", "shape": [1], "names": None}
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        features[name] = {"dtype": "float32" if name == "timestamp" else "int64", "shape": [1], "names": None}
    for spec in features.values():
        spec["fps"] = fps
    task = f"fowm {manifest['task']}"
    info: dict[str, Any] = {
        "codebase_version": WRITE_VERSION, "robot_type": "xarm" if manifest["task"].startswith("xarm/") else None,
        "total_episodes": 0, "total_frames": 0, "total_tasks": 1, "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": 200, "fps": fps, "splits": {},
        "data_path": DATA_PATH, "video_path": VIDEO_PATH if video else None, "features": features,
    }

    def write(folder: Path) -> None:
        from PIL import Image

        sums = _Stats()
        episode_rows = []
        pending: dict[str, list] = {}
        file_number, pending_bytes = 0, 0
        videos: _VideoFiles | None = _VideoFiles(folder, fps) if video else None

        def flush() -> None:
            nonlocal file_number, pending_bytes
            chunk, file = divmod(file_number, CHUNKS_SIZE)
            path = folder / DATA_PATH.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(_data_table(pending, features), path)
            if videos is not None:
                videos.close()
            pending.clear()
            file_number += 1
            pending_bytes = 0

        frame_total = 0
        for episode_index, episode in enumerate(data.episodes()):
            steps = len(episode["action"])
            if pending and pending_bytes >= DATA_FILE_MB << 20:
                flush()
            chunk, file = divmod(file_number, CHUNKS_SIZE)
            columns: dict[str, Any] = {}
            episode_videos: dict[str, Any] = {}
            if "rgb" in obs_specs:
                images = episode["obs"]["rgb"][:steps]
                if videos is not None:
                    start, end, written = videos.append(chunk, file, images.transpose(0, 2, 3, 1))
                    episode_videos = {f"videos/{IMAGE_KEY}/chunk_index": chunk, f"videos/{IMAGE_KEY}/file_index": file,
                                      f"videos/{IMAGE_KEY}/from_timestamp": start, f"videos/{IMAGE_KEY}/to_timestamp": end}
                    pending_bytes += written
                else:
                    columns[IMAGE_KEY] = [{"bytes": _png(Image, image.transpose(1, 2, 0)), "path": None} for image in images]
                    pending_bytes += sum(len(cell["bytes"]) for cell in columns[IMAGE_KEY])
                sums.add(IMAGE_KEY, images.astype(np.float64).transpose(0, 2, 3, 1).reshape(-1, images.shape[1]) / 255.0,
                         image=True)
            if "state" in obs_specs:
                state = np.asarray(episode["obs"]["state"][:steps], dtype=np.float32)
                columns[STATE_KEY] = state
                sums.add(STATE_KEY, state)
            action = np.asarray(episode["action"], dtype=np.float32)
            reward = np.asarray(episode["reward"], dtype=np.float32)
            done = (np.asarray(episode["terminated"]) | np.asarray(episode["truncated"])).astype(bool)
            columns["action"] = action
            columns["next.reward"] = reward
            columns["next.done"] = done
            sums.add("action", action)
            sums.add("next.reward", reward[:, None])
            if has_success:
                columns["next.success"] = np.asarray(episode["success"]).astype(bool)
            frame_index = np.arange(steps, dtype=np.int64)
            columns["timestamp"] = (frame_index / fps).astype(np.float32)
            columns["frame_index"] = frame_index
            columns["episode_index"] = np.full(steps, episode_index, dtype=np.int64)
            columns["index"] = frame_total + frame_index
            columns["task_index"] = np.zeros(steps, dtype=np.int64)
            pending_bytes += steps * (4 * (action_dim + 2) + 4 * int(np.prod(obs_specs.get("state", {}).get("shape", [0]))) + 40)
            for name, values in columns.items():
                pending.setdefault(name, []).extend(values if isinstance(values, list) else list(values))
            episode_rows.append({
                "episode_index": episode_index, "tasks": [task], "length": steps,
                "data/chunk_index": chunk, "data/file_index": file,
                "dataset_from_index": frame_total, "dataset_to_index": frame_total + steps,
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, **episode_videos,
            })
            frame_total += steps
        if pending:
            flush()
        if not episode_rows:
            raise DatasetError(f"{source}: holds no episodes")
        info["total_episodes"] = len(episode_rows)
        info["total_frames"] = frame_total
        info["splits"] = {"train": f"0:{len(episode_rows)}"}
        episodes_file = folder / EPISODES_PATH.format(chunk_index=0, file_index=0)
        episodes_file.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(episode_rows), episodes_file)
        pq.write_table(_tasks_table([task]), folder / "meta" / "tasks.parquet")
        (folder / "meta" / "stats.json").write_text(json.dumps(sums.result(), indent=2))
        (folder / INFO).write_text(json.dumps(info, indent=4))

    write_dataset_folder(out, write)
    return info


class _VideoFiles:
    """The export's mp4 files: one beside each parquet file, its episodes' frames one after another."""

    def __init__(self, folder: Path, fps: int):
        self.folder, self.fps = folder, fps
        self.container: Any = None
        self.stream: Any = None
        self.frames = 0  # in the open file

    def append(self, chunk: int, file: int, frames: np.ndarray) -> tuple[float, float, int]:
        """Encodes HWC `frames` into file (`chunk`, `file`), opened on its first episode; returns the
        episode's first and end timestamps in it and the bytes of the packets it encoded."""
        import av

        if self.container is None:
            path = self.folder / VIDEO_PATH.format(video_key=IMAGE_KEY, chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.container = av.open(str(path), mode="w")
            self.stream = self.container.add_stream(VIDEO_CODEC, rate=self.fps)
            self.stream.time_base = Fraction(1, self.fps)
            self.stream.height, self.stream.width = frames.shape[1:3]
            self.stream.pix_fmt = VIDEO_PIX_FMT
            self.stream.options = {"crf": "18", "g": "2"}  # near-lossless, a key frame every 2 for seeking
            self.frames = 0
        start, written = self.frames / self.fps, 0
        for image in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts, frame.time_base = self.frames, Fraction(1, self.fps)
            for packet in self.stream.encode(frame):
                written += packet.size
                self.container.mux(packet)
            self.frames += 1
        return start, self.frames / self.fps, written

    def close(self) -> None:
        """Finishes the open file, if any."""
        if self.container is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
            self.container.close()
            self.container = None


def _png(image_module, hwc: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    image_module.fromarray(np.ascontiguousarray(hwc)).save(buffer, format="PNG")
    return buffer.getvalue()


def _data_table(columns: dict[str, list], features: dict):
    """The frames gathered in `columns` as a pyarrow table typed as LeRobot's features say."""
    import pyarrow as pa

    arrays, names = [], []
    for name, values in columns.items():
        spec = features[name]
        if spec["dtype"] == "image":
            array = pa.array(values, type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
        elif list(spec["shape"]) == [1]:
            array = pa.array(np.asarray(values), type=pa.from_numpy_dtype(np.dtype(spec["dtype"])))
        else:
            flat = np.asarray(values, dtype=spec["dtype"])
            array = pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), int(np.prod(spec["shape"])))
            array = array.cast(pa.list_(pa.from_numpy_dtype(np.dtype(spec["dtype"]))))
        arrays.append(array)
        names.append(name)
    return pa.Table.from_arrays(arrays, names=names)


def _tasks_table(tasks: list[str]):
    """meta/tasks.parquet: column task_index, indexed by the task string (pandas index metadata, as
    pandas.DataFrame.to_parquet writes it, so that pandas reads the task strings back as the index)."""
    import pyarrow as pa

    pandas_metadata = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "fowm"}, "pandas_version": "2.2.0",
    }
    table = pa.table({"task_index": pa.array(range(len(tasks)), type=pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_metadata).encode()})


class _Stats:
    """Running min, max, mean and std per feature, as meta/stats.json holds them (images per channel, in [0, 1])."""

    def __init__(self):
        self.parts: dict[str, dict] = {}

    def add(self, name: str, rows: np.ndarray, image: bool = False) -> None:
        rows = np.asarray(rows, dtype=np.float64)
        part = self.parts.setdefault(name, {"n": 0, "sum": 0.0, "sq": 0.0, "min": np.inf, "max": -np.inf, "image": image})
        part["n"] += len(rows)
        part["sum"] = part["sum"] + rows.sum(axis=0)
        part["sq"] = part["sq"] + (rows ** 2).sum(axis=0)
        part["min"] = np.minimum(part["min"], rows.min(axis=0))
        part["max"] = np.maximum(part["max"], rows.max(axis=0))

    def result(self) -> dict:
        stats = {}
        for name, part in self.parts.items():
            mean = part["sum"] / part["n"]
            std = np.sqrt(np.maximum(part["sq"] / part["n"] - mean ** 2, 0.0))
            shape = (-1, 1, 1) if part["image"] else (-1,)
            stats[name] = {key: np.asarray(value).reshape(shape).tolist()
                           for key, value in (("min", part["min"]), ("max", part["max"]), ("mean", mean), ("std", std))}
            stats[name]["count"] = [int(part["n"])]
        return stats
