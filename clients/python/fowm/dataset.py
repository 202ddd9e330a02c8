"""Offline datasets in the fowm format (docs/datasets.md): load them with numpy, and import D4RL
HDF5 files into the format.

    from fowm import dataset
    data = dataset.load("data/reach")
    for episode in data.episodes():
        episode["obs"]["state"]   # (T + 1, 14) float32
        episode["action"]         # (T, 3) float32

    data = dataset.lazy("data/reach")      # nothing read yet: chunks are opened (safe_open) on use
    data.episode(7)["action"]              # reads just those rows
    windows = dataset.Windows("data/reach", horizon=5)   # a torch Dataset of training windows

    python -m fowm.dataset import-d4rl FILE.hdf5 --task xarm/reach --out data/reach-d4rl

Needs the `datasets` extra (`pip install fowm[datasets]`: safetensors, h5py).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

FORMAT = "fowm-dataset"
VERSION = 1
MANIFEST = "manifest.json"
OBS_PREFIX = "obs."
# A chunk closes at this many episodes or bytes, as the Rust writer's do.
CHUNK_EPISODES = 100
CHUNK_BYTES = 4 << 20


class DatasetError(ValueError):
    """A dataset or an import source that is not what it should be; the message names the file."""


class Dataset:
    """A dataset loaded into numpy arrays (chunks concatenated).

    `obs[key]` has one row per observation (steps + episodes rows: each episode has its final
    observation too); `action`, `reward`, `terminated`, `truncated` and `success` one row per step;
    `episode_length` one entry per episode.
    """

    def __init__(self, manifest: dict, tensors: dict[str, np.ndarray]):
        self.manifest = manifest
        self.obs = {name[len(OBS_PREFIX):]: array for name, array in tensors.items() if name.startswith(OBS_PREFIX)}
        self.action = tensors["action"]
        self.reward = tensors["reward"]
        self.terminated = tensors["terminated"]
        self.truncated = tensors["truncated"]
        self.success = tensors.get("success")
        self.episode_length = tensors["episode_length"]

    def __len__(self) -> int:
        return len(self.episode_length)

    def episodes(self):
        """Yields each episode as a dict of arrays (views, not copies)."""
        step = 0
        for index, length in enumerate(self.episode_length.tolist()):
            steps = slice(step, step + length)
            rows = slice(step + index, step + index + length + 1)
            yield {
                "obs": {key: array[rows] for key, array in self.obs.items()},
                "action": self.action[steps],
                "reward": self.reward[steps],
                "terminated": self.terminated[steps],
                "truncated": self.truncated[steps],
                "success": None if self.success is None else self.success[steps],
            }
            step += length


def load(path: str | os.PathLike) -> Dataset:
    """Loads the dataset in folder `path` with `safetensors.numpy`."""
    from safetensors.numpy import load_file

    path = Path(path)
    manifest = _read_manifest(path)
    parts: dict[str, list[np.ndarray]] = {}
    for chunk in manifest["chunks"]:
        try:
            tensors = load_file(path / chunk["file"])
        except Exception as error:  # safetensors raises its own error types
            raise DatasetError(f"{path / chunk['file']}: cannot load: {error}") from error
        for name, array in tensors.items():
            parts.setdefault(name, []).append(array)
    tensors = {name: np.concatenate(arrays) for name, arrays in parts.items()}
    if not tensors:
        tensors = _empty_tensors(manifest)
    return Dataset(manifest, tensors)


class LazyDataset:
    """A dataset read on demand: each chunk is opened with safetensors' `safe_open` (which maps the
    file) and only the rows an episode needs are read, so memory stays at what is asked for.
    `episodes()` streams them in order; `episode(i)` reads one."""

    def __init__(self, path: Path, manifest: dict):
        self.path = path
        self.manifest = manifest
        # (chunk index, episode index within it, first step, steps) per episode; filled per chunk.
        self._index: list[tuple[int, int, int, int]] = []
        for number, chunk in enumerate(manifest["chunks"]):
            lengths = self._tensor(number, "episode_length")
            step = 0
            for within, length in enumerate(int(n) for n in lengths):
                self._index.append((number, within, step, length))
                step += length

    def __len__(self) -> int:
        return len(self._index)

    def _open(self, number: int):
        from safetensors import safe_open

        file = self.path / self.manifest["chunks"][number]["file"]
        try:
            return safe_open(str(file), framework="numpy")
        except Exception as error:  # safetensors raises its own error types
            raise DatasetError(f"{file}: cannot open: {error}") from error

    def _tensor(self, number: int, name: str, rows: slice | None = None) -> np.ndarray:
        with self._open(number) as chunk:
            if rows is None:
                return chunk.get_tensor(name)
            return chunk.get_slice(name)[rows]

    def episode(self, index: int) -> dict:
        """Episode `index` as a dict of arrays, as `Dataset.episodes` yields them."""
        number, within, step, length = self._index[index]
        obs_rows = slice(step + within, step + within + length + 1)
        steps = slice(step, step + length)
        with self._open(number) as chunk:
            names = set(chunk.keys())
            read = lambda name, rows: chunk.get_slice(name)[rows]  # noqa: E731
            return {
                "obs": {name[len(OBS_PREFIX):]: read(name, obs_rows) for name in sorted(names) if name.startswith(OBS_PREFIX)},
                "action": read("action", steps),
                "reward": read("reward", steps),
                "terminated": read("terminated", steps),
                "truncated": read("truncated", steps),
                "success": read("success", steps) if "success" in names else None,
            }

    def episodes(self):
        for index in range(len(self)):
            yield self.episode(index)


def lazy(path: str | os.PathLike) -> LazyDataset:
    """The dataset in folder `path`, opened without reading it (see `LazyDataset`)."""
    path = Path(path)
    return LazyDataset(path, _read_manifest(path))


class Windows:
    """A `torch.utils.data.Dataset` of the training windows of a dataset: item `i` is `horizon`
    consecutive steps of one episode, a dict of tensors `obs` (each key: horizon + 1 rows, the
    window's observations and the one after), `action`, `reward` (horizon rows). Items are read
    on demand (see `LazyDataset`), so a DataLoader with workers streams a dataset of any size."""

    def __init__(self, path: str | os.PathLike, horizon: int = 5):
        if int(horizon) < 1:
            raise ValueError(f"horizon must be at least 1, got {horizon!r}")
        self.horizon = int(horizon)
        self.data = lazy(path)
        self._starts = [(e, t) for e, (_, _, _, length) in enumerate(self.data._index)
                        for t in range(length - self.horizon + 1)]

    def __len__(self) -> int:
        return len(self._starts)

    def __getitem__(self, index: int) -> dict:
        import torch

        episode_index, t = self._starts[index]
        number, within, step, _ = self.data._index[episode_index]
        h = self.horizon
        obs_rows = slice(step + within + t, step + within + t + h + 1)
        steps = slice(step + t, step + t + h)
        with self.data._open(number) as chunk:
            obs = {name[len(OBS_PREFIX):]: torch.from_numpy(np.array(chunk.get_slice(name)[obs_rows]))
                   for name in chunk.keys() if name.startswith(OBS_PREFIX)}
            return {
                "obs": obs,
                "action": torch.from_numpy(np.array(chunk.get_slice("action")[steps])),
                "reward": torch.from_numpy(np.array(chunk.get_slice("reward")[steps])),
            }


def _read_manifest(path: Path) -> dict:
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except (OSError, ValueError) as error:
        raise DatasetError(f"{path / MANIFEST}: {error}") from error
    if manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
        raise DatasetError(f"{path / MANIFEST}: not a {FORMAT} version {VERSION} manifest")
    return manifest


def _empty_tensors(manifest: dict) -> dict[str, np.ndarray]:
    tensors = {
        OBS_PREFIX + key: np.zeros((0, *spec["shape"]), dtype=spec["dtype"]) for key, spec in manifest["observations"].items()
    }
    tensors.update(
        action=np.zeros((0, len(manifest["action_low"])), np.float32),
        reward=np.zeros(0, np.float32),
        terminated=np.zeros(0, np.uint8),
        truncated=np.zeros(0, np.uint8),
        episode_length=np.zeros(0, np.int64),
    )
    return tensors


def _write_atomically(path: Path, write) -> None:
    temporary = path.with_name(f".{path.name}.tmp")
    write(temporary)
    with open(temporary, "rb+") as handle:
        os.fsync(handle.fileno())
    os.replace(temporary, path)


D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")


def import_d4rl(source: str | os.PathLike, out: str | os.PathLike, *, task: str, command: str | None = None) -> dict:
    """Converts a D4RL HDF5 file into a dataset folder `out`; returns its manifest.

    Episodes end at `terminals` or `timeouts`; a trailing unfinished episode is kept with its last
    step marked truncated. Each episode's observations are its `observations` rows plus the
    `next_observations` row of its last step. D4RL records no success, so `success_rate` is null.
    """
    import h5py
    from safetensors.numpy import save_file

    source, out = Path(source), Path(out)
    try:
        with h5py.File(source, "r") as handle:
            missing = [key for key in D4RL_KEYS if key not in handle]
            if missing:
                raise DatasetError(f"{source}: not a D4RL file: missing {', '.join(missing)} (needs {', '.join(D4RL_KEYS)})")
            data = {key: np.asarray(handle[key]) for key in D4RL_KEYS}
    except OSError as error:
        raise DatasetError(f"{source}: cannot read as HDF5: {error}") from error
    steps = len(data["actions"])
    for key in D4RL_KEYS:
        if len(data[key]) != steps:
            raise DatasetError(f"{source}: {key} has {len(data[key])} rows, actions has {steps}")
    observations = data["observations"].astype(np.float32).reshape(steps, -1)
    next_observations = data["next_observations"].astype(np.float32).reshape(steps, -1)
    actions = data["actions"].astype(np.float32).reshape(steps, -1)
    rewards = data["rewards"].astype(np.float32).reshape(steps)
    terminated = data["terminals"].astype(bool).reshape(steps)
    truncated = data["timeouts"].astype(bool).reshape(steps) & ~terminated
    if steps == 0:
        raise DatasetError(f"{source}: holds no transitions")
    for name, array in (("observations", observations), ("actions", actions), ("rewards", rewards)):
        if not np.isfinite(array).all():
            raise DatasetError(f"{source}: {name} row {int(np.argwhere(~np.isfinite(array))[0][0])} is not finite")
    if not (terminated[-1] or truncated[-1]):
        truncated[-1] = True
    ends = np.flatnonzero(terminated | truncated) + 1
    starts = np.concatenate([[0], ends[:-1]])

    if (out / MANIFEST).exists():
        raise DatasetError(f"{out} already holds a dataset")
    out.mkdir(parents=True, exist_ok=True)
    low = np.minimum(actions.min(axis=0), -1.0)
    high = np.maximum(actions.max(axis=0), 1.0)
    manifest = {
        "format": FORMAT, "version": VERSION, "task": task, "obs_mode": "state", "image_size": 84,
        "action_repeat": 1, "frame_stack": 1,
        "observations": {"state": {"dtype": "float32", "shape": [observations.shape[1]]}},
        "action_low": low.tolist(), "action_high": high.tolist(),
        "source_policy": f"d4rl:{source.name}",
        "command": command or f"fowm.dataset.import_d4rl({str(source)!r}, {str(out)!r}, task={task!r})",
        "seed": 0, "has_success": False, "episodes": 0, "steps": 0, "successes": 0, "success_rate": None,
        "chunks": [],
    }
    episode_bytes = [(end - start) * (observations.shape[1] * 8 + actions.shape[1] * 4 + 6) for start, end in zip(starts, ends)]
    chunk, size = [], 0
    for index, (start, end) in enumerate(zip(starts, ends)):
        chunk.append((start, end))
        size += episode_bytes[index]
        if len(chunk) == CHUNK_EPISODES or size >= CHUNK_BYTES or index == len(starts) - 1:
            first, last = chunk[0][0], chunk[-1][1]
            obs_rows = np.concatenate([np.concatenate([observations[s:e], next_observations[e - 1:e]]) for s, e in chunk])
            tensors = {
                "obs.state": obs_rows,
                "action": actions[first:last],
                "reward": rewards[first:last],
                "terminated": terminated[first:last].astype(np.uint8),
                "truncated": truncated[first:last].astype(np.uint8),
                "episode_length": np.array([e - s for s, e in chunk], dtype=np.int64),
            }
            name = f"chunk-{len(manifest['chunks']):05d}.safetensors"
            _write_atomically(out / name, lambda path: save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, path))
            manifest["chunks"].append({"file": name, "episodes": len(chunk), "steps": int(last - first), "successes": 0})
            manifest["episodes"] += len(chunk)
            manifest["steps"] += int(last - first)
            _write_atomically(out / MANIFEST, lambda path: path.write_text(json.dumps(manifest, indent=2)))
            chunk, size = [], 0
    return manifest


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fowm.dataset", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    d4rl = commands.add_parser("import-d4rl", help="convert a D4RL HDF5 file into a fowm dataset")
    d4rl.add_argument("source", help="the .hdf5 file")
    d4rl.add_argument("--task", required=True, help="task id to record, e.g. xarm/reach")
    d4rl.add_argument("--out", required=True, help="dataset folder to write")
    args = parser.parse_args(argv)
    try:
        manifest = import_d4rl(args.source, args.out, task=args.task, command=" ".join(["python -m fowm.dataset", *sys.argv[1:]]))
    except DatasetError as error:
        print(f"fowm.dataset: error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}: {manifest['episodes']} episodes, {manifest['steps']} steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
