"""scripts/profile_bench.py: perf samples sorted into kinds of work, and a real profile of an update."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fowm.servers.local_server import find_binary

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "profile_bench.py"


def load_script():
    spec = importlib.util.spec_from_file_location("profile_bench", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_samples_are_sorted_into_kinds_of_work():
    report = "\n".join(
        [
            "# Samples: 1K of event 'cpu-clock'",
            "    20.00%  [JIT] tid 4994        [.] 0x00007f9f32e3f0f1",
            "    10.00%  libgomp.so.1          [.] 0x000000000001de62",
            "     5.50%  libtorch_cpu.so       [.] at::native::AVX2::reduced_float_copy_kernel(at::TensorIteratorBase&, bool)",
            "     4.00%  fowm-agent            [.] fowm_kernels::rows::avx512::row",
            "     3.00%  fowm-agent            [.] fowm_agent::replay::sample_balanced",
            "     2.00%  libtorch_cpu.so       [.] Sleef_finz_expm1f16_u10avx512f",
            "     1.50%  [kernel.kallsyms]     [k] clear_page_erms",
            "     1.00%  libtorch_cpu.so       [.] at::native::LayerNormBackwardKernelImplInternal<float, float>",
            "     0.50%  libfoo.so             [.] mystery",
        ]
    )
    shares = load_script().shares(report)
    assert shares["matmuls and convolutions (oneDNN, MKL)"] == pytest.approx(20.0)
    assert shares["OpenMP waits and fork-joins (libgomp)"] == pytest.approx(10.0)
    assert shares["bf16 <-> fp32 casts (autocast)"] == pytest.approx(5.5)
    assert shares["our one-pass kernels (fowm-kernels)"] == pytest.approx(4.0)
    assert shares["our other code (sampling, planner glue)"] == pytest.approx(3.0)
    assert shares["activations forward and backward (libtorch)"] == pytest.approx(2.0)
    assert shares["allocator and page faults"] == pytest.approx(1.5)
    assert shares["LayerNorm forward and backward (libtorch)"] == pytest.approx(1.0)
    assert shares["other"] == pytest.approx(0.5)
    assert sum(shares.values()) == pytest.approx(47.5)
    assert sum(load_script().normalised(shares).values()) == pytest.approx(100.0)


def perf_records() -> bool:
    if shutil.which("perf") is None:
        return False
    probe = subprocess.run(
        ["perf", "record", "-q", "-o", "/dev/null", "--", "true"], capture_output=True, check=False
    )
    return probe.returncode == 0


@pytest.mark.skipif(not perf_records(), reason="perf is missing or may not sample here")
def test_a_real_profile_of_an_update_accounts_for_its_samples():
    agent = find_binary("fowm-agent")
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--case", "update_state", "--runs", "2", "--agent", str(agent)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("update, state only (35)")
    rows = [line for line in result.stdout.splitlines() if line.startswith("| ") and "%" in line]
    total = sum(float(line.rsplit("|", 2)[1].strip().rstrip(" %")) for line in rows)
    # Each share is printed to 0.1 %: the printed sum may exceed 100 % by up to 0.05 a row.
    assert 95.0 <= total <= 100.0 + 0.05 * len(rows) + 1e-9, result.stdout
    assert any("matmuls" in line for line in rows)


def test_a_missing_agent_binary_is_named(tmp_path):
    missing = tmp_path / "no-agent"
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--case", "plan", "--agent", str(missing)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode != 0
    assert str(missing) in result.stderr
