"""The authors' FOWM / TD-MPC code (https://github.com/fyhMer/fowm, MIT), loaded on the CPU.

The reference tree is not part of this project and is not copied into it: `load_reference` copies
its `src/` to a temporary directory, rewrites the hard-coded CUDA device to the CPU there and
imports `algorithm.tdmpc` / `algorithm.helper` from that copy. Used by scripts/parity/make_fixture.py
(the parity fixture) and scripts/bench_authors.py (the reference side of `fowm-agent bench`).
"""

from __future__ import annotations

import re
import shutil
import sys
import types
from pathlib import Path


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
