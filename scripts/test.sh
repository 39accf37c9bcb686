#!/usr/bin/env bash
# README command 2: the whole test suite (unit + end-to-end). On its first run it installs the test
# oracles (`scripts/setup.sh --dev`: PyTorch, Ray, moto, polars, duckdb, the LeRobot and zarr 3
# venvs, ...); stamps make later runs skip what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh --dev
export PTPDATA_PYTHON="$PWD/.venv/bin/python"
# The Python extension (python/) has no Rust tests and its test harness cannot link without
# libpython (an extension module leaves those symbols to the interpreter): pytest tests it below.
cargo test --workspace --exclude ptpdata-python --all-targets -- --test-threads 2
# The Python package's suite (real PyTorch; includes a 2-process torchrun test).
.venv/bin/python -m pytest -q python/tests
