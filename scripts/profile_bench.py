#!/usr/bin/env python3
"""Where a `fowm-agent bench` case spends its time: samples it with `perf record` and sorts the
samples' functions into kinds of work (matmuls, OpenMP waits, casts, copies, LayerNorm,
activations, other elementwise ops, our kernels, the allocator, ...). Prints a Markdown table.

    scripts/profile_bench.py --case plan            # or update_state, update_rgb
    scripts/profile_bench.py --case update_state --runs 40 --agent target/release/fowm-agent

Needs `perf` (linux-perf). The bench's own set-up (building the models, filling the buffer) is
sampled too; `--runs` large enough (the default) makes it a small share.
"""

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# (kind of work, test on (dso, symbol)); the first match wins.
KINDS = [
    (
        "matmuls and convolutions (oneDNN, MKL)",
        lambda d, s: (
            d.startswith("[JIT]") or re.search(r"mkl_|dnnl|brgemm|gemm|jit_", s)
        ),
    ),
    ("OpenMP waits and fork-joins (libgomp)", lambda d, s: d.startswith("libgomp")),
    ("bf16 <-> fp32 casts (autocast)", lambda d, s: "reduced_float_copy" in s),
    (
        "copies (cat, stack, contiguous, index)",
        lambda d, s: re.search(
            r"direct_copy|copy_kernel|memmove|memcpy|index_select|cpu_padding", s
        ),
    ),
    (
        "LayerNorm forward and backward (libtorch)",
        lambda d, s: re.search(r"LayerNorm|layer_norm|RowwiseMoments", s),
    ),
    (
        "activations forward and backward (libtorch)",
        lambda d, s: re.search(
            r"tanh|elu|sigmoid|expm1|Sleef|clamp_min|threshold|mish|softplus",
            s,
            re.IGNORECASE,
        ),
    ),
    (
        "our one-pass kernels (fowm-kernels)",
        lambda d, s: d == "fowm-agent" and re.search(r"fowm_kernels::|fused::", s),
    ),
    (
        "other elementwise ops and reductions (libtorch)",
        lambda d, s: re.search(
            r"add_kernel|mul_kernel|addcmul|div_|sub_|sum|reduce|fill_|lerp|where|"
            r"clamp|abs|pow|sqrt|neg|Loop2d|binary_kernel|vectorized",
            s,
        ),
    ),
    ("our other code (sampling, planner glue)", lambda d, s: d == "fowm-agent"),
    (
        "allocator and page faults",
        lambda d, s: d.startswith("[kernel") or re.search(r"malloc|free|_int_", s),
    ),
    (
        "libtorch dispatch and autograd bookkeeping",
        lambda d, s: re.search(r"libtorch|libc10", d),
    ),
]
OTHER = "other"


SAMPLE_LINE = re.compile(r"^\s*([\d.]+)%\s+(\S+(?: tid \d+)?)\s+\[[.k]\]\s+(.*)$")


def shares(report: str) -> dict[str, float]:
    """The share (%) of each kind of work in a `perf report --sort dso,sym --stdio` text."""
    totals = {name: 0.0 for name, _ in KINDS} | {OTHER: 0.0}
    for text in report.splitlines():
        match = SAMPLE_LINE.match(text)
        if match:
            share, dso, symbol = float(match[1]), match[2], match[3]
            kind = next((name for name, test in KINDS if test(dso, symbol)), OTHER)
            totals[kind] += share
    return totals


def normalised(totals: dict[str, float]) -> dict[str, float]:
    """`totals` as shares of their sum: perf prints each line's share to 0.01 %, and over
    thousands of lines those roundings add up to tenths of a percent."""
    sampled = sum(totals.values())
    return {kind: 100.0 * total / sampled for kind, total in totals.items()} if sampled else totals


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--case", required=True, choices=["plan", "update_state", "update_rgb"]
    )
    parser.add_argument(
        "--runs", type=int, default=30, help="timed runs of the case (default 30)"
    )
    parser.add_argument("--agent", default=str(ROOT / "target/release/fowm-agent"))
    parser.add_argument("--frequency", type=int, default=999, help="samples per second")
    args = parser.parse_args()
    if not Path(args.agent).exists():
        sys.exit(
            f"profile_bench: no agent binary at {args.agent} (build it: cargo build --release)"
        )
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "perf.data"
        bench = [args.agent, "bench", "--case", args.case, "--runs", str(args.runs)]
        record = [
            "perf",
            "record",
            "-q",
            "-F",
            str(args.frequency),
            "-o",
            str(data),
            "--",
            *bench,
        ]
        try:
            run = subprocess.run(record, capture_output=True, text=True, check=False)
        except FileNotFoundError:
            sys.exit("profile_bench: `perf` is not installed (Debian: linux-perf)")
        if run.returncode != 0:
            sys.exit(f"profile_bench: perf record failed:\n{run.stderr}")
        report = subprocess.run(
            [
                "perf",
                "report",
                "-i",
                str(data),
                "--no-children",
                "--sort",
                "dso,sym",
                "--stdio",
                "-g",
                "none",
            ],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    timed = [
        line.rstrip()
        for line in run.stdout.splitlines()
        if re.match(r"(update|plan one)", line)
    ]
    print("\n".join(timed), end="\n\n")
    print(f"| where `bench --case {args.case}` spends its time | share of samples |")
    print("| --- | --- |")
    for name, share in sorted(normalised(shares(report)).items(), key=lambda kv: -kv[1]):
        if share >= 0.05:
            print(f"| {name} | {share:.1f} % |")


if __name__ == "__main__":
    main()
