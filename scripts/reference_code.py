"""The authors' FOWM / TD-MPC code (https://github.com/fyhMer/fowm, MIT), loaded on the CPU.

The reference tree is not part of this project and is not copied into it: `load_reference` copies
its `src/` to a temporary directory, rewrites the hard-coded CUDA device to the CPU there and
imports `algorithm.tdmpc` / `algorithm.helper` from that copy. `authors_config` merges their config
files as their cfg.py does. Used by scripts/parity/make_fixture.py (the parity fixture),
scripts/bench_authors.py (the reference side of `fowm-agent bench`) and scripts/authors_offline.py
(their agent trained on our datasets and evaluated in our envs).
"""

from __future__ import annotations

import re
import shutil
import sys
import types
from pathlib import Path
from typing import Any


def load_reference(reference: Path, workdir: Path):
    """Copy `reference/src` into workdir, point its CUDA devices at the CPU, import it from there.

    Returns (tdmpc module, helper module, list of rewrites made)."""
    src = reference / "src"
    for name in ("tdmpc.py", "helper.py"):
        if not (src / "algorithm" / name).is_file():
            sys.exit(f"{src / 'algorithm' / name} not found: --reference must be the fowm tree")
    dst = workdir / "src"
    shutil.copytree(src, dst)
    rewrites = []
    for path in sorted((dst / "algorithm").glob("*.py")):
        path.chmod(0o644)
        text = path.read_text()
        new = text.replace("torch.device('cuda')", "torch.device('cpu')").replace(".cuda()", ".cpu()")
        if new != text:
            rewrites.append(f"{path.name}: torch.device('cuda') -> torch.device('cpu'), .cuda() -> .cpu()")
            path.write_text(new)
        leftover = [m.group(0) for m in re.finditer(r".{0,20}cuda.{0,20}", new) if "is_cuda" not in m.group(0)]
        if leftover:
            sys.exit(f"unhandled CUDA use left in {path.name}: {leftover}")

    stub = None
    try:  # tdmpc.py imports tqdm at the top but never calls it in the parts used here
        import tqdm  # noqa: F401
    except ImportError:
        stub = types.ModuleType("tqdm")
        stub.tqdm = lambda iterable=None, *args, **kwargs: iterable
        sys.modules["tqdm"] = stub

    sys.path.insert(0, str(dst))
    import algorithm.helper as helper
    import algorithm.tdmpc as tdmpc
    if stub is not None:  # gone again: torch's own lazy imports look tqdm up and reject the stub
        del sys.modules["tqdm"]
    for module in (tdmpc, helper):
        if not Path(module.__file__).resolve().is_relative_to(dst.resolve()):
            sys.exit(f"imported {module.__name__} from {module.__file__}, not from the CPU copy")
    return tdmpc, helper, rewrites


def parse_value(text: str) -> Any:
    """A config value as their files write it: an int, a float, true/false, or the text itself."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text, text)


def read_yaml(path: Path) -> dict:
    """The flat `key: value  # comment` lines of one of their config files."""
    values: dict[str, Any] = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        key, _, text = line.partition(":")
        values[key.strip()] = parse_value(text.strip().strip("'\""))
    return values


def authors_config(reference: Path, task_file: str, *, pixels: bool, overrides: dict) -> types.SimpleNamespace:
    """Their config as their cfg.py merges it: cfgs/config.yaml, then cfgs/pixels.yaml (with `pixels`),
    then cfgs/tasks/`task_file`, `${key}` references resolved, then `overrides` (what their train script
    sets beside the files: modality, obs_shape, action_dim, devices; and any hyperparameter)."""
    values = read_yaml(reference / "cfgs" / "config.yaml")
    if pixels:
        values.update(read_yaml(reference / "cfgs" / "pixels.yaml"))
    task = reference / "cfgs" / "tasks" / task_file
    if not task.is_file():
        sys.exit(f"{task} not found: --reference must be the fowm tree")
    values.update(read_yaml(task))
    for key, value in values.items():
        if isinstance(value, str) and value.startswith("${") and value.endswith("}"):
            values[key] = values[value[2:-1]]
    values.update(overrides)
    return types.SimpleNamespace(**values)
