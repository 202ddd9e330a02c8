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
    python -m fowm.dataset import-lerobot LEROBOT_DIR --task xarm/lift --out data/lift-lerobot
    python -m fowm.dataset export-lerobot data/reach --out lerobot/reach
    python -m fowm.dataset import-minari MINARI_DIR_OR_ID --task xarm/reach --out data/reach-minari
    python -m fowm.dataset export-minari data/reach --dataset-id fowm/reach/scripted-v0

Needs the `datasets` extra (`pip install fowm[datasets]`: safetensors, h5py); LeRobot import and export
also the `lerobot` extra (pyarrow, av, pillow), Minari the `minari` extra (h5py, pillow).
"""

from __future__ import annotations

import json
import os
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
    """Loads the dataset in folder `path` into numpy arrays.

    Each chunk is opened with safetensors' `safe_open`, which maps the file, and every tensor is copied
    once from the map into its place in arrays sized for the whole dataset: memory holds the dataset
    once (no per-chunk copies to concatenate). For datasets larger than memory use `lazy` or `Windows`.
    """
    from safetensors import safe_open

    path = Path(path)
    manifest = _read_manifest(path)
    # First pass: each chunk's tensor names, dtypes and shapes (headers only), to size the outputs.
    layouts: list[dict[str, tuple[str, list[int]]]] = []
    for chunk in manifest["chunks"]:
        file = path / chunk["file"]
        try:
            with safe_open(str(file), framework="numpy") as handle:
                layouts.append({name: (handle.get_slice(name).get_dtype(), handle.get_slice(name).get_shape())
                                for name in handle.keys()})
        except Exception as error:  # safetensors raises its own error types
            raise DatasetError(f"{file}: cannot load: {error}") from error
    if not layouts:
        return Dataset(manifest, _empty_tensors(manifest))
    names = list(layouts[0])
    for chunk, layout in zip(manifest["chunks"], layouts):
        if set(layout) != set(names):
            raise DatasetError(f"{path / chunk['file']}: holds tensors {sorted(layout)}, the first chunk {sorted(names)}")
    tensors: dict[str, np.ndarray] = {}
    for name in names:
        rows = sum(layout[name][1][0] for layout in layouts)
        first = np.dtype(_SAFETENSORS_DTYPES.get(layouts[0][name][0], layouts[0][name][0].lower()))
        tensors[name] = np.empty((rows, *layouts[0][name][1][1:]), dtype=first)
    offsets = dict.fromkeys(names, 0)
    for chunk, _layout in zip(manifest["chunks"], layouts):
        file = path / chunk["file"]
        try:
            with safe_open(str(file), framework="numpy") as handle:
                for name in names:
                    array = handle.get_slice(name)[:]
                    start = offsets[name]
                    if array.shape[1:] != tensors[name].shape[1:] or array.dtype != tensors[name].dtype:
                        raise DatasetError(f"{file}: {name} is {array.dtype} {list(array.shape)}, the first chunk's "
                                           f"{tensors[name].dtype} [N, {', '.join(map(str, tensors[name].shape[1:]))}]")
                    tensors[name][start:start + len(array)] = array
                    offsets[name] = start + len(array)
        except DatasetError:
            raise
        except Exception as error:  # safetensors raises its own error types
            raise DatasetError(f"{file}: cannot load: {error}") from error
    return Dataset(manifest, tensors)


# safetensors' dtype names, as numpy spells them.
_SAFETENSORS_DTYPES = {"F64": "float64", "F32": "float32", "F16": "float16", "I64": "int64", "I32": "int32",
                       "I16": "int16", "I8": "int8", "U64": "uint64", "U32": "uint32", "U16": "uint16", "U8": "uint8",
                       "BOOL": "bool"}


class LazyDataset:
    """A dataset read on demand: each chunk is opened with safetensors' `safe_open` (which maps the
    file) and only the rows an episode needs are read, so memory stays at what is asked for.
    `episodes()` streams them in order; `episode(i)` reads one."""

    def __init__(self, path: Path, manifest: dict):
        self.path = path
        self.manifest = manifest
        # (chunk index, episode index within it, first step, steps) per episode; filled per chunk.
        self._index: list[tuple[int, int, int, int]] = []
        for number, _chunk in enumerate(manifest["chunks"]):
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


def write_dataset_folder(out: Path, write) -> None:
    """Makes folder `out` all at once: `write(folder)` fills a temporary sibling folder, which is then
    renamed to `out`; if `write` fails the temporary folder is removed, so nothing partial is left."""
    import secrets
    import shutil

    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DatasetError(f"{out} already exists and is not an empty folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    temporary = out.parent / f".{out.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp"
    temporary.mkdir()  # with the umask's permissions, as the folder it becomes
    try:
        write(temporary)
        if out.exists():
            out.rmdir()
        os.replace(temporary, out)
    except BaseException:
        shutil.rmtree(temporary, ignore_errors=True)
        raise


def new_manifest(*, task: str, observations: dict, action_low, action_high, source_policy: str, command: str,
                 image_size: int = 84, action_repeat: int = 1, seed: int = 0, has_success: bool = False) -> dict:
    """A manifest for a dataset about to be written with `write_episodes` (totals and chunks still empty)."""
    keys = set(observations)
    if not keys or not keys <= {"state", "rgb"}:
        raise DatasetError(f"observations must be state and/or rgb, got {sorted(keys)}")
    obs_mode = "all" if keys == {"state", "rgb"} else next(iter(keys))
    return {
        "format": FORMAT, "version": VERSION, "task": task, "obs_mode": obs_mode, "image_size": int(image_size),
        "action_repeat": int(action_repeat), "frame_stack": 1,
        "observations": {key: {"dtype": spec["dtype"], "shape": [int(n) for n in spec["shape"]]}
                         for key, spec in sorted(observations.items(), key=lambda item: item[0] != "rgb")},
        "action_low": [float(x) for x in action_low], "action_high": [float(x) for x in action_high],
        "source_policy": source_policy, "command": command, "seed": int(seed), "has_success": bool(has_success),
        "episodes": 0, "steps": 0, "successes": 0, "success_rate": None, "chunks": [],
    }


def write_episodes(out: str | os.PathLike, manifest: dict, episodes, *, widen_action_bounds: bool = False) -> dict:
    """Writes `episodes` (an iterable of dicts as `Dataset.episodes` yields them: `obs` with T + 1 rows per
    key, `action`, `reward`, `terminated`, `truncated`, `success` with T rows) as a dataset in the new
    folder `out`, in chunks as the Rust writer makes them, all at once (see `write_dataset_folder`).
    Checks each episode against the manifest first; with `widen_action_bounds` the manifest's action
    bounds are widened to the actions' min and max. `manifest` may be another dataset's (to rewrite it,
    e.g. relabelled): its totals and chunks are not carried over, and it is not modified. Returns the
    completed manifest."""
    from safetensors.numpy import save_file

    out = Path(out)
    manifest = {**manifest, "episodes": 0, "steps": 0, "successes": 0, "success_rate": None, "chunks": []}
    obs_specs = manifest["observations"]
    action_dim = len(manifest["action_low"])

    def check(number: int, episode: dict) -> dict:
        steps = len(episode["action"])
        if steps < 1:
            raise DatasetError(f"episode {number}: has no steps")
        tensors = {}
        for key, spec in obs_specs.items():
            rows = np.asarray(episode["obs"][key])
            if rows.dtype != np.dtype(spec["dtype"]) or list(rows.shape) != [steps + 1, *spec["shape"]]:
                raise DatasetError(f"episode {number}: obs.{key} is {rows.dtype} {list(rows.shape)}, "
                                   f"expected {spec['dtype']} {[steps + 1, *spec['shape']]}")
            tensors[OBS_PREFIX + key] = rows
        columns = {"action": (np.float32, (steps, action_dim)), "reward": (np.float32, (steps,)),
                   "terminated": (np.uint8, (steps,)), "truncated": (np.uint8, (steps,))}
        if manifest["has_success"]:
            columns["success"] = (np.uint8, (steps,))
        for name, (dtype, shape) in columns.items():
            array = np.asarray(episode[name]).astype(dtype)
            if array.shape != shape:
                raise DatasetError(f"episode {number}: {name} has shape {list(array.shape)}, expected {list(shape)}")
            tensors[name] = array
        for name, array in tensors.items():
            if array.dtype.kind == "f" and not np.isfinite(array).all():
                raise DatasetError(f"episode {number}: {name} row {int(np.argwhere(~np.isfinite(array))[0][0])} is not finite")
        ends = tensors["terminated"].astype(bool) | tensors["truncated"].astype(bool)
        if not ends[-1] or ends[:-1].any() or (tensors["terminated"][-1] and tensors["truncated"][-1]):
            raise DatasetError(f"episode {number}: exactly its last step must be terminated or truncated (not both)")
        return tensors

    def write(folder: Path) -> None:
        pending: list[dict] = []
        size = 0

        def flush() -> None:
            chunk = {name: np.concatenate([episode[name] for episode in pending]) for name in pending[0]}
            chunk["episode_length"] = np.array([len(episode["action"]) for episode in pending], dtype=np.int64)
            name = f"chunk-{len(manifest['chunks']):05d}.safetensors"
            _write_atomically(folder / name, lambda path: save_file({k: np.ascontiguousarray(v) for k, v in chunk.items()}, path))
            steps = int(chunk["episode_length"].sum())
            successes = sum(int(episode["success"][-1]) for episode in pending) if manifest["has_success"] else 0
            manifest["chunks"].append({"file": name, "episodes": len(pending), "steps": steps, "successes": successes})
            manifest["episodes"] += len(pending)
            manifest["steps"] += steps
            manifest["successes"] += successes
            pending.clear()

        for number, episode in enumerate(episodes):
            tensors = check(number, episode)
            if widen_action_bounds:
                manifest["action_low"] = np.minimum(manifest["action_low"], tensors["action"].min(axis=0)).tolist()
                manifest["action_high"] = np.maximum(manifest["action_high"], tensors["action"].max(axis=0)).tolist()
            pending.append(tensors)
            size += sum(array.nbytes for array in tensors.values())
            if len(pending) == CHUNK_EPISODES or size >= CHUNK_BYTES:
                flush()
                size = 0
        if pending:
            flush()
        if manifest["episodes"] == 0:
            raise DatasetError("no episodes to write")
        if manifest["has_success"]:
            manifest["success_rate"] = manifest["successes"] / manifest["episodes"]
        _write_atomically(folder / MANIFEST, lambda path: path.write_text(json.dumps(manifest, indent=2)))

    write_dataset_folder(out, write)
    return manifest


D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
# Absent from the AntMaze (and older) files: then the next row's observation is the next one, as
# d4rl.qlearning_dataset reads them.
D4RL_NEXT = "next_observations"


def import_d4rl(source: str | os.PathLike, out: str | os.PathLike, *, task: str, command: str | None = None) -> dict:
    """Converts a D4RL HDF5 file into a dataset folder `out`; returns its manifest.

    Episodes end at `terminals` or `timeouts`; a trailing unfinished episode is kept with its last
    step marked truncated. Each episode's observations are its `observations` rows plus the
    `next_observations` row of its last step. A file without `next_observations` (AntMaze's) is read
    as `d4rl.qlearning_dataset` reads it: a step's next observation is the next row's, so each
    timeout step and the file's last row, whose next observation is unknown, are dropped (the step
    before ends the episode, truncated), and a terminal step ends on the next row. Other keys
    (`infos/*`, `metadata/*`) are ignored. D4RL records no success, so `success_rate` is null.
    """
    import h5py

    source, out = Path(source), Path(out)
    try:
        with h5py.File(source, "r") as handle:
            missing = [key for key in D4RL_KEYS if key not in handle]
            if missing:
                raise DatasetError(f"{source}: not a D4RL file: missing {', '.join(missing)} (needs {', '.join(D4RL_KEYS)})")
            data = {key: np.asarray(handle[key]) for key in (*D4RL_KEYS, D4RL_NEXT) if key in handle}
    except OSError as error:
        raise DatasetError(f"{source}: cannot read as HDF5: {error}") from error
    steps = len(data["actions"])
    for key in data:
        if len(data[key]) != steps:
            raise DatasetError(f"{source}: {key} has {len(data[key])} rows, actions has {steps}")
    observations = data["observations"].astype(np.float32).reshape(steps, -1)
    actions = data["actions"].astype(np.float32).reshape(steps, -1)
    rewards = data["rewards"].astype(np.float32).reshape(steps)
    terminated = data["terminals"].astype(bool).reshape(steps)
    truncated = data["timeouts"].astype(bool).reshape(steps) & ~terminated
    if D4RL_NEXT in data:
        next_observations = data[D4RL_NEXT].astype(np.float32).reshape(steps, -1)
    else:
        # qlearning_dataset: the next row is the next observation; steps without one are dropped.
        keep = ~data["timeouts"].astype(bool).reshape(steps)  # every timeout row, terminal or not
        keep[-1] = False
        next_observations = np.concatenate([observations[1:], observations[-1:]])
        cut = np.zeros(steps, bool)  # kept steps followed by a dropped one: where episodes now end
        cut[:-1] = keep[:-1] & ~keep[1:]
        truncated = cut & ~terminated
        observations, next_observations, actions = observations[keep], next_observations[keep], actions[keep]
        rewards, terminated, truncated = rewards[keep], terminated[keep], truncated[keep]
        steps = int(keep.sum())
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
    manifest = new_manifest(
        task=task, observations={"state": {"dtype": "float32", "shape": [observations.shape[1]]}},
        action_low=np.minimum(actions.min(axis=0), -1.0), action_high=np.maximum(actions.max(axis=0), 1.0),
        source_policy=f"d4rl:{source.name}",
        command=command or f"fowm.dataset.import_d4rl({str(source)!r}, {str(out)!r}, task={task!r})",
    )
    episodes = ({
        "obs": {"state": np.concatenate([observations[s:e], next_observations[e - 1:e]])},
        "action": actions[s:e], "reward": rewards[s:e], "terminated": terminated[s:e], "truncated": truncated[s:e],
    } for s, e in zip(starts, ends))
    try:
        return write_episodes(out, manifest, episodes)
    except DatasetError as error:
        raise DatasetError(f"{source}: {error}") from error
