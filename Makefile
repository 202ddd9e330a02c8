# The README's two commands: `make run` (the main job) and `make test`. Each sets up what it needs.
.PHONY: setup build server wheels lint run test test-rust test-python bench parity constants

PY := .venv/bin/python

setup:
	@scripts/setup

build: setup
	cargo build --release --workspace

# fowm-server alone (MuJoCo and zenoh; no torch, no libtorch): target/release/fowm-server.
server:
	@scripts/setup --server
	cargo build --release -p fowm-server

# The wheels a user installs without the repository: target/wheels/fowm-*.whl (the Python client)
# and fowm_server-*.whl (fowm-server and fowm-data, run-time path to the mujoco wheel's library;
# server/wheel). The agent (libtorch) stays a source build.
wheels: build
	$(PY) -m pip wheel --no-deps -q -w target/wheels clients/python server/wheel

# Style: rustfmt (rustfmt.toml) and clippy with warnings as errors (the release profile reuses the
# build's compiled build scripts); ruff and mypy on the Python package (clients/python/pyproject.toml).
lint: build
	cargo fmt --all --check
	cargo clippy --release --workspace --all-targets -- -D warnings
	$(PY) -m ruff check clients/python/fowm
	$(PY) -m mypy --config-file clients/python/pyproject.toml clients/python/fowm
	@# The layering: the server links no libtorch, plotters or safetensors; the lab no libtorch.
	@! cargo tree -p fowm-server -e normal --prefix none | grep -E '^(tch|torch-sys|plotters|safetensors) '
	@! cargo tree -p fowm-lab -e normal --prefix none | grep -E '^(tch|torch-sys) '

run: build
	scripts/demo

test: build test-rust test-python

# Tests run two at a time (cargo's test threads, a server beside an agent): one libtorch thread
# each, as two OpenMP teams of two on 2 cores spin-wait each other to a crawl (a test of 15 s
# took 200 s). Set OMP_NUM_THREADS to choose otherwise.
test-rust test-python: export OMP_NUM_THREADS ?= 1

# Slurm's Debian packages for the Slurm executor's test first (tests/tests/slurm.rs starts its own
# single-node cluster). Then the kernels once more on their portable loops (FOWM_KERNELS=portable):
# their own tests (AVX-512 against portable) and the agent's against libtorch's ops.
test-rust:
	@scripts/setup --slurm
	cargo test --release --workspace
	FOWM_KERNELS=portable cargo test --release --workspace --lib --test core

test-python:
	$(PY) -m pytest -q tests/python

# fowm-agent bench runs the authors' code beside ours from REF, or ../shared/reference/fowm if present.
BENCH_REF = $(or $(REF),$(wildcard ../shared/reference/fowm))

bench: build
	cargo bench --workspace
	target/release/fowm-agent bench $(if $(BENCH_REF),--reference $(BENCH_REF)) --run-estimate
	$(PY) scripts/bench_python.py

# Regenerates tests/fixtures/parity.* from the authors' code: make parity REF=../shared/reference/fowm
parity: build
	@test -n "$(REF)" || { echo "usage: make parity REF=PATH (the authors' fowm source tree)"; exit 2; }
	$(PY) scripts/parity/make_fixture.py --reference $(REF)

# Regenerates the Python package's copy of the wire's constants and task table from the Rust side
# (fowm-server's python::tests fails while the checked-in module is stale).
constants: build
	target/release/fowm-server python-constants > clients/python/fowm/_wire.py.tmp
	mv clients/python/fowm/_wire.py.tmp clients/python/fowm/_wire.py
