"""Third-party packages that only some tests need, installed once into a cached test-only folder
(`.cache/test-packages/NAME/`, never the project's environment) with exactly the pinned
requirements given, none of their other dependencies."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

CACHE = Path(__file__).resolve().parents[2] / ".cache" / "test-packages"


def install(name: str, requirements: list[str]) -> Path:
    """Installs `requirements` (exact pins, no dependencies resolved) into CACHE/name once, and
    puts that folder first on sys.path; returns it. A changed list installs afresh."""
    folder = CACHE / name
    stamp = folder / ".requirements"
    wanted = "\n".join(requirements)
    if not stamp.is_file() or stamp.read_text() != wanted:
        subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--disable-pip-version-check", "--no-deps",
                        "--upgrade", "--target", str(folder), *requirements], check=True)
        stamp.write_text(wanted)
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))
        importlib.invalidate_caches()
    return folder
