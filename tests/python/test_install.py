"""`pip install clients/python` works in a clean virtualenv, and the installed package drives a real
server (downloads the declared dependencies from PyPI, or takes them from pip's cache); the wheels
`make wheels` builds give a working embedded server with no repository and no Rust toolchain."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import venv
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[2] / "clients" / "python"
SERVER_WHEEL = PACKAGE.parents[1] / "server" / "wheel"

# The README's Python example, with no connect=: the embedded server, started from the server wheel.
EMBEDDED = textwrap.dedent("""
    import shutil, numpy as np, fowm
    assert shutil.which("cargo") is None, "no Rust toolchain on PATH"
    env = fowm.make("xarm/push", obs="all", image_size=84, action_repeat=2, render_mode="rgb_array")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs["rgb"].shape == (3, 84, 84) and env.render().shape == (224, 224, 3)
    env.close()
    from fowm.servers.local_server import find_binary
    assert "site-packages/fowm_server/bin" in str(find_binary("fowm-server")), find_binary("fowm-server")
    print("EMBEDDED OK")
""")

# A client-only install names the package that has the server.
CLIENT_ONLY = textwrap.dedent("""
    from fowm.servers.local_server import find_binary
    try:
        find_binary("fowm-server")
    except FileNotFoundError as error:
        print(error)
""")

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
    bare = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    missing = subprocess.run([str(python), "-c", CLIENT_ONLY], capture_output=True, text=True, timeout=60, cwd=tmp_path,
                             env=bare, check=False)
    assert "pip install fowm-server" in missing.stdout, missing.stdout + missing.stderr


def test_the_wheels_run_the_embedded_server_without_the_repository(tmp_path):
    """What `make wheels` builds (the same pip wheel command), installed into a fresh venv with a bare
    environment: no cargo on PATH, no FOWM_SERVER_BIN, run outside the repository."""
    wheels = tmp_path / "wheels"
    sources = {path for path in SERVER_WHEEL.rglob("*") if "__pycache__" not in path.parts}
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(PACKAGE),
                            str(SERVER_WHEEL)], capture_output=True, text=True, timeout=600, check=False)
    assert build.returncode == 0, build.stdout + build.stderr
    assert {path for path in SERVER_WHEEL.rglob("*") if "__pycache__" not in path.parts} == sources, "nothing written there"
    target = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True, clear=True).create(target)
    python = target / "bin" / "python"
    install = subprocess.run([str(python), "-m", "pip", "install", "--disable-pip-version-check", "-q",
                              *map(str, sorted(wheels.glob("*.whl")))], capture_output=True, text=True, timeout=600,
                             check=False)
    assert install.returncode == 0, install.stdout + install.stderr
    bare = {"PATH": f"{target / 'bin'}:/usr/bin:/bin", "HOME": str(tmp_path)}
    version = subprocess.run(["fowm-server", "--version"], capture_output=True, text=True, timeout=60, env=bare,
                             check=False)
    assert version.returncode == 0 and "fowm-server" in version.stdout, version.stdout + version.stderr
    run = subprocess.run([str(python), "-c", EMBEDDED], capture_output=True, text=True, timeout=180, cwd=tmp_path,
                         env=bare, check=False)
    assert run.returncode == 0 and "EMBEDDED OK" in run.stdout, run.stdout + run.stderr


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
