"""Puts the release binaries into the wheel: copied from the repository's target/release (or
$FOWM_WHEEL_BINARIES), debug info stripped, and their run-time path set to the mujoco wheel's
library folder relative to them (site-packages/fowm_server/bin → site-packages/mujoco)."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from hatchling.builders.hooks.plugin.interface import BuildHookInterface

BINARIES = ("fowm-server", "fowm-data")
# From site-packages/fowm_server/bin/ to site-packages/mujoco/ (libmujoco.so.3.17.0).
RUNPATH = "$ORIGIN/../../mujoco"


class BinariesHook(BuildHookInterface):
    PLUGIN_NAME = "custom"

    def initialize(self, version: str, build_data: dict) -> None:
        if self.target_name != "wheel":
            return
        source = Path(os.environ.get("FOWM_WHEEL_BINARIES") or Path(self.root).parents[1] / "target" / "release")
        missing = [name for name in BINARIES if not (source / name).is_file()]
        if missing:
            raise FileNotFoundError(f"{source}: no {', '.join(missing)}: build them first (make build in the repository)")
        self._scratch = tempfile.mkdtemp(prefix="fowm-wheel-")
        for name in BINARIES:
            copy = Path(self._scratch) / name
            shutil.copy2(source / name, copy)
            if shutil.which("strip"):
                subprocess.run(["strip", "--strip-debug", str(copy)], check=True)
            subprocess.run(["patchelf", "--set-rpath", RUNPATH, str(copy)], check=True)
            build_data["force_include"][str(copy)] = f"fowm_server/bin/{name}"
        build_data["pure_python"] = False
        build_data["tag"] = "py3-none-linux_x86_64"

    def finalize(self, version: str, build_data: dict, artifact_path: str) -> None:
        if getattr(self, "_scratch", None):
            shutil.rmtree(self._scratch, ignore_errors=True)
