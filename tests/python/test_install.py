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
    print("INSTALLED OK")
""")


def test_pip_install_in_a_clean_virtualenv(tmp_path, server):
    target = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True, clear=True).create(target)
    python = target / "bin" / "python"
    install = subprocess.run(
        [str(python), "-m", "pip", "install", "--disable-pip-version-check", "-q", str(PACKAGE)],
        capture_output=True, text=True, timeout=600,
    )
    assert install.returncode == 0, install.stdout + install.stderr
    run = subprocess.run([str(python), "-c", SCRIPT, server.endpoint, server.namespace], capture_output=True, text=True,
                         timeout=120, cwd=tmp_path)
    assert run.returncode == 0 and "INSTALLED OK" in run.stdout, run.stdout + run.stderr
    assert sys.executable != str(python)
