"""Minari datasets (Farama's offline RL format, the D4RL successor) to and from the fowm format
(docs/datasets.md, "Minari").

    from fowm.minari_format import import_minari, export_minari
    import_minari("D4RL/door/human-v2", "data/door", task="door")   # an id under MINARI_DATASETS_PATH, or a folder
    export_minari("data/reach", "fowm/reach/scripted-v0")            # then minari.load_dataset("fowm/reach/scripted-v0")

A Minari dataset is a folder `ID/data/` with `metadata.json` (spaces serialized as JSON, totals,
data_format) and, for data_format hdf5, `main_data.hdf5` with one group `episode_{i}` per episode:
observations (T + 1 rows, as ours: Minari keeps the final observation), actions, rewards,
terminations, truncations (T rows) and infos. Reads and writes the hdf5 format with h5py (the
`minari` extra: h5py, pillow for JPEG-encoded images), without the minari package.
"""

from __future__ import annotations

import io
import json
import os
import re
from pathlib import Path

import numpy as np

from fowm.dataset import DatasetError, _read_manifest, lazy, new_manifest, write_dataset_folder, write_episodes

METADATA = "metadata.json"
MAIN_FILE = "main_data.hdf5"
# The Minari version whose on-disk format this writes; every 0.5 release reads it.
WRITE_MINARI_VERSION = "0.5.0"
DATASET_ID_RE = re.compile(r"^(?:[-_\w][-_\w/]*[-_\w]+/)?[-_\w]+?-v\d+$")


def datasets_root() -> Path:
    """Where Minari keeps local datasets: $MINARI_DATASETS_PATH, else ~/.minari/datasets."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    return Path(root) if root else Path.home() / ".minari" / "datasets"


def resolve(source: str | os.PathLike) -> Path:
    """The `data` folder (holding metadata.json) of a Minari dataset folder or dataset id."""
    path = Path(source)
    for candidate in (path / "data", path):
        if (candidate / METADATA).is_file():
            return candidate
    by_id = datasets_root() / str(source) / "data"
    if (by_id / METADATA).is_file():
        return by_id
    raise DatasetError(f"{source}: not a Minari dataset folder ({path / 'data' / METADATA} missing) "
                       f"nor a dataset id under {datasets_root()} ({by_id / METADATA} missing)")


# ---------------------------------------------------------------------------------------------------
# Import


def import_minari(source: str | os.PathLike, out: str | os.PathLike, *, task: str, command: str | None = None,
                  state_keys: tuple[str, ...] | list[str] | None = None) -> dict:
    """Converts a local Minari dataset (a folder, or a dataset id under MINARI_DATASETS_PATH) into the fowm
    dataset folder `out`; returns its manifest.

    Observations: a Box space becomes obs `state` (float32, flattened per row), or obs `rgb` when it is an
    image (uint8, H x W x 3 or 3 x H x W, square); a Dict space gives its image subspace as `rgb` and its
    other Box subspaces concatenated (in the space's key order, or as `state_keys` lists them, the others
    left out) as `state`. Success comes from the infos
    `success` or `is_success` when every episode has it. An episode ending with neither termination nor
    truncation is marked truncated at its last step.
    """
    import h5py

    data_dir = resolve(source)
    metadata_file = data_dir / METADATA
    try:
        metadata = json.loads(metadata_file.read_text())
    except (OSError, ValueError) as error:
        raise DatasetError(f"{metadata_file}: cannot read as JSON: {error}") from error
    for key in ("dataset_id", "observation_space", "action_space"):
        if key not in metadata:
            raise DatasetError(f"{metadata_file}: missing field {key!r}")
    if metadata.get("data_format", "hdf5") != "hdf5":
        raise DatasetError(f"{metadata_file}: data_format {metadata.get('data_format')!r} is not supported (hdf5 only)")
    observation_space = _space(metadata["observation_space"], metadata_file, "observation_space")
    action_space = _space(metadata["action_space"], metadata_file, "action_space")
    if action_space.get("type") != "Box" or len(action_space.get("shape", [])) != 1:
        raise DatasetError(f"{metadata_file}: action_space must be a one-dimensional Box, got {action_space.get('type')} "
                           f"{action_space.get('shape')}")
    layout = _obs_layout(observation_space, metadata_file)
    if state_keys is not None:
        if observation_space["type"] != "Dict":
            raise DatasetError(f"{metadata_file}: state_keys pick subspaces of a Dict observation space, "
                               f"this one is a {observation_space['type']}")
        unknown = [key for key in state_keys if key not in layout["state"]]
        if unknown or not state_keys:
            raise DatasetError(f"{metadata_file}: state_keys {list(state_keys)}: "
                               f"{'no key' if not state_keys else ', '.join(map(repr, unknown)) + ' not'} among the "
                               f"non-image subspaces {layout['state']}")
        layout["state"] = list(state_keys)
    file = data_dir / MAIN_FILE
    try:
        handle = h5py.File(file, "r")
    except FileNotFoundError as error:
        raise DatasetError(f"{file}: missing") from error
    except OSError as error:
        raise DatasetError(f"{file}: cannot read as HDF5: {error}") from error
    with handle:
        names = sorted((name for name in handle if name.startswith("episode_")), key=lambda name: int(name.split("_")[1]))
        if not names:
            raise DatasetError(f"{file}: holds no episodes")
        has_success = all(_success_key(handle[name]) is not None for name in names)

        def episodes():
            for name in names:
                yield _read_episode(handle[name], f"{file} {name}", layout, has_success)

        stream = episodes()
        first = next(stream)
        observations = {key: {"dtype": str(rows.dtype), "shape": list(rows.shape[1:])} for key, rows in first["obs"].items()}
        action_dim = action_space["shape"][0]
        low = np.asarray(action_space["low"], dtype=np.float64).reshape(-1)
        high = np.asarray(action_space["high"], dtype=np.float64).reshape(-1)
        if len(low) != action_dim or not (np.isfinite(low).all() and np.isfinite(high).all()):
            low, high = np.full(action_dim, -1.0), np.full(action_dim, 1.0)  # unbounded: [-1, 1], widened to the data
        manifest = new_manifest(
            task=task, observations=observations, action_low=low, action_high=high,
            source_policy=f"minari:{metadata['dataset_id']}", has_success=has_success,
            image_size=first["obs"]["rgb"].shape[-1] if "rgb" in first["obs"] else 84,
            command=command or f"fowm.minari_format.import_minari({str(source)!r}, {str(out)!r}, task={task!r})",
        )

        def all_episodes():
            yield first
            yield from stream

        return write_episodes(out, manifest, all_episodes(), widen_action_bounds=True)


def _space(value, file: Path, field: str) -> dict:
    try:
        space = json.loads(value) if isinstance(value, str) else value
    except ValueError as error:
        raise DatasetError(f"{file}: {field} is not a serialized space: {error}") from error
    if not isinstance(space, dict) or "type" not in space:
        raise DatasetError(f"{file}: {field} is not a serialized space")
    return space


def _is_image(space: dict) -> bool:
    shape = space.get("shape", [])
    return space.get("type") == "Box" and space.get("dtype") == "uint8" and len(shape) == 3 and 3 in (shape[0], shape[-1])


def _obs_layout(space: dict, file: Path) -> dict:
    """{"rgb": subspace key or "" (the whole space) or None, "state": [subspace keys] (or [""])}."""
    if space["type"] == "Box":
        return {"rgb": "", "state": []} if _is_image(space) else {"rgb": None, "state": [""]}
    if space["type"] != "Dict":
        raise DatasetError(f"{file}: observation_space {space['type']} is not supported (Box or Dict of Boxes)")
    images: list[str] = []
    states: list[str] = []
    for key, subspace in space["subspaces"].items():
        if subspace.get("type") != "Box":
            raise DatasetError(f"{file}: observation_space subspace {key!r} is a {subspace.get('type')}, not a Box")
        (images if _is_image(subspace) else states).append(key)
    if len(images) > 1:
        raise DatasetError(f"{file}: observation_space has several images ({', '.join(images)}); fowm datasets hold one")
    return {"rgb": images[0] if images else None, "state": states}


def _success_key(group) -> str | None:
    infos = group.get("infos")
    if infos is None:
        return None
    return next((key for key in ("success", "is_success") if key in infos), None)


def _read_episode(group, name: str, layout: dict, has_success: bool) -> dict:
    import h5py

    def dataset(path: str) -> np.ndarray:
        if path not in group or not isinstance(group[path], h5py.Dataset):
            raise DatasetError(f"{name}: missing {path}")
        return group[path][()]

    steps = len(dataset("rewards"))
    obs: dict[str, np.ndarray] = {}
    if layout["rgb"] is not None:
        key = layout["rgb"]
        path = "observations" if key == "" else f"observations/{key}"
        raw = dataset(path)
        if raw.ndim in (1, 2):  # JPEG-encoded frames (Minari's jpeg_encoding), one byte string per row
            raw = _decode_jpeg(raw, name, path)
        if raw.ndim != 4:
            raise DatasetError(f"{name}: {path} has shape {list(raw.shape)}, expected images")
        if raw.shape[-1] == 3 and raw.shape[1] != 3:
            raw = raw.transpose(0, 3, 1, 2)
        if raw.shape[2] != raw.shape[3]:
            raise DatasetError(f"{name}: {path} images are {raw.shape[2]}x{raw.shape[3]}; fowm images are square")
        obs["rgb"] = np.ascontiguousarray(raw, dtype=np.uint8)
    if layout["state"]:
        parts = []
        for key in layout["state"]:
            path = "observations" if key == "" else f"observations/{key}"
            rows = dataset(path)
            parts.append(np.asarray(rows, dtype=np.float32).reshape(len(rows), -1))
        if len({len(part) for part in parts}) != 1:
            raise DatasetError(f"{name}: observation parts have different numbers of rows")
        obs["state"] = np.concatenate(parts, axis=1)
    for key, rows in obs.items():
        if len(rows) != steps + 1:
            raise DatasetError(f"{name}: observations ({key}) has {len(rows)} rows, expected {steps + 1} (rewards has {steps})")
    action = np.asarray(dataset("actions"), dtype=np.float32).reshape(steps if steps else 0, -1)
    reward = np.asarray(dataset("rewards"), dtype=np.float32).reshape(-1)
    terminated = np.asarray(dataset("terminations")).astype(bool).reshape(-1)
    truncated = np.asarray(dataset("truncations")).astype(bool).reshape(-1)
    for key, array in (("actions", action), ("terminations", terminated), ("truncations", truncated)):
        if len(array) != steps:
            raise DatasetError(f"{name}: {key} has {len(array)} rows, rewards has {steps}")
    for key, array in (("actions", action), ("rewards", reward), *((f"observations ({k})", v) for k, v in obs.items())):
        if array.dtype.kind == "f" and not np.isfinite(array).all():
            raise DatasetError(f"{name}: {key} row {int(np.argwhere(~np.isfinite(array))[0][0])} is not finite")
    ends = terminated | truncated
    if steps and ends[:-1].any():
        raise DatasetError(f"{name}: ends (terminations or truncations) at step {int(np.flatnonzero(ends)[0])}, before its last")
    if steps:
        truncated[-1] = not terminated[-1]
    success = None
    if has_success:
        values = np.asarray(group["infos"][_success_key(group)][()]).astype(bool).reshape(-1)
        if len(values) == steps + 1:
            values = values[1:]  # Minari's infos start with the reset's
        if len(values) != steps:
            raise DatasetError(f"{name}: infos/{_success_key(group)} has {len(values)} rows, expected {steps + 1}")
        success = values
    return {"obs": obs, "action": action, "reward": reward, "terminated": terminated, "truncated": truncated,
            "success": success}


def _decode_jpeg(raw: np.ndarray, name: str, path: str) -> np.ndarray:
    from PIL import Image

    try:
        return np.stack([np.asarray(Image.open(io.BytesIO(np.asarray(row, dtype=np.uint8).tobytes())).convert("RGB"))
                         for row in raw])
    except OSError as error:
        raise DatasetError(f"{name}: {path}: cannot decode JPEG images: {error}") from error


# ---------------------------------------------------------------------------------------------------
# Export


def export_minari(source: str | os.PathLike, dataset_id: str, *, out: str | os.PathLike | None = None,
                  author: str | None = None) -> Path:
    """Writes the fowm dataset `source` as the Minari dataset `dataset_id` (hdf5, images stored raw, not
    JPEG) in the new folder `out` (default: the id's folder under MINARI_DATASETS_PATH, where
    `minari.load_dataset(dataset_id)` finds it); returns that folder.

    Observations are a Box (`state` float32 unbounded, or `rgb` uint8 3 x S x S in [0, 255]) or, with
    both, a Dict of the two; the action space is the manifest's bounds; infos hold `success` (T + 1
    rows, the reset's first) when the dataset has success; episode `i` records seed `seed + i`.
    """
    import h5py

    if not DATASET_ID_RE.fullmatch(dataset_id):
        raise DatasetError(f"{dataset_id!r} is not a Minari dataset id ((namespace/)name-vN)")
    source = Path(source)
    out = Path(out) if out is not None else datasets_root() / dataset_id
    manifest = _read_manifest(source)
    data = lazy(source)
    specs = manifest["observations"]
    subspaces = {}
    for key, spec in specs.items():
        shape = [int(n) for n in spec["shape"]]
        if key == "rgb":
            count = int(np.prod(shape))
            subspaces[key] = {"type": "Box", "dtype": "uint8", "shape": shape,
                              "low": np.zeros(count, int).reshape(shape).tolist(),
                              "high": np.full(count, 255).reshape(shape).tolist()}
        else:
            subspaces[key] = {"type": "Box", "dtype": "float32", "shape": shape, "low": [float("-inf")] * int(np.prod(shape)),
                              "high": [float("inf")] * int(np.prod(shape))}
            subspaces[key]["low"] = np.array(subspaces[key]["low"]).reshape(shape).tolist()
            subspaces[key]["high"] = np.array(subspaces[key]["high"]).reshape(shape).tolist()
    single = len(specs) == 1
    observation_space = next(iter(subspaces.values())) if single else {"type": "Dict", "subspaces": subspaces}
    action_space = {"type": "Box", "dtype": "float32", "shape": [len(manifest["action_low"])],
                    "low": [float(x) for x in manifest["action_low"]], "high": [float(x) for x in manifest["action_high"]]}
    has_success = bool(manifest["has_success"])

    def write(folder: Path) -> None:
        data_dir = folder / "data"
        data_dir.mkdir()
        total_steps = 0
        with h5py.File(data_dir / MAIN_FILE, "w", track_order=True) as handle:
            for index, episode in enumerate(data.episodes()):
                steps = len(episode["action"])
                group = handle.create_group(f"episode_{index}")
                group.attrs["id"] = index
                group.attrs["seed"] = int(manifest["seed"]) + index
                group.attrs["total_steps"] = steps
                if single:
                    group.create_dataset("observations", data=next(iter(episode["obs"].values())))
                else:
                    obs_group = group.create_group("observations")
                    for key, rows in episode["obs"].items():
                        obs_group.create_dataset(key, data=rows)
                group.create_dataset("actions", data=np.asarray(episode["action"], dtype=np.float32))
                group.create_dataset("rewards", data=np.asarray(episode["reward"], dtype=np.float64))
                group.create_dataset("terminations", data=np.asarray(episode["terminated"]).astype(bool))
                group.create_dataset("truncations", data=np.asarray(episode["truncated"]).astype(bool))
                infos = group.create_group("infos")
                if has_success:
                    infos.create_dataset("success", data=np.concatenate([[False], np.asarray(episode["success"]).astype(bool)]))
                total_steps += steps
        metadata = {
            "dataset_id": dataset_id, "total_episodes": len(data), "total_steps": total_steps, "data_format": "hdf5",
            "jpeg_encoding": False, "observation_space": json.dumps(observation_space), "action_space": json.dumps(action_space),
            "minari_version": WRITE_MINARI_VERSION, "author": [author or "fowm"],
            "description": f"fowm dataset {source.name}: task {manifest['task']}, policy {manifest['source_policy']}, "
                           f"action repeat {manifest['action_repeat']} (converted by fowm.minari_format)",
            "dataset_size": round((data_dir / MAIN_FILE).stat().st_size / 2**20, 1),
        }
        (data_dir / METADATA).write_text(json.dumps(metadata))

    write_dataset_folder(out, write)
    return out
