"""`pip install clients/python` works in a clean virtualenv, and the installed package drives a real
server (downloads the declared dependencies from PyPI, or takes them from pip's cache)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import venv
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[2] / "clients" / "python"

SCRIPT = textwrap.dedent("""
    import sys, numpy as np, gymnasium as gym, fowm
    assert "site-packages" in fowm.__file__, fowm.__file__
    env = gym.make("fowm/XarmReach-v0", connect=sys.argv[1], namespace=sys.argv[2])
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(np.zeros(3, np.float32))
    assert obs.shape == (14,) and "is_success" in info
    env.close()
    import importlib.util
    assert importlib.util.find_spec("torch") is None, "the client needs no torch"
    print("INSTALLED OK")
""")


def source_files() -> set[Path]:
    """Every file under clients/python but Python's own byte-code caches."""
    return {path for path in PACKAGE.rglob("*") if "__pycache__" not in path.parts}


def test_pip_install_in_a_clean_virtualenv(tmp_path, server):
    target = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True, clear=True).create(target)
    python = target / "bin" / "python"
    before = source_files()
    install = subprocess.run(
        [str(python), "-m", "pip", "install", "--disable-pip-version-check", "-q", str(PACKAGE)],
        capture_output=True, text=True, timeout=600,
    )
    assert install.returncode == 0, install.stdout + install.stderr
    written = sorted(str(path.relative_to(PACKAGE)) for path in source_files() - before)
    assert not written, f"pip install wrote into the source folder: {written}"
    run = subprocess.run([str(python), "-c", SCRIPT, server.endpoint, server.namespace], capture_output=True, text=True,
                         timeout=120, cwd=tmp_path)
    assert run.returncode == 0 and "INSTALLED OK" in run.stdout, run.stdout + run.stderr
    assert sys.executable != str(python)


def test_a_server_only_install_needs_no_torch():
    """`make server` builds fowm-server alone from scripts/requirements-server.txt: no torch wheel,
    and no libtorch in the server's dependency tree."""
    root = PACKAGE.parents[1]
    lines = (root / "scripts" / "requirements-server.txt").read_text().splitlines()
    packages = {line.split("==")[0] for line in lines if line and not line.startswith("#")}
    assert "mujoco" in packages and "torch" not in packages
    tree = subprocess.run(["cargo", "tree", "-p", "fowm-server", "-e", "normal", "--prefix", "none", "--offline"],
                          capture_output=True, text=True, cwd=root, timeout=120)
    assert tree.returncode == 0, tree.stderr
    crates = {line.split()[0] for line in tree.stdout.splitlines() if line.strip()}
    assert "mujoco-rs" in crates and "zenoh" in crates
    assert not crates & {"tch", "torch-sys"}, crates & {"tch", "torch-sys"}
