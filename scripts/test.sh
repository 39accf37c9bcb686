#!/usr/bin/env bash
# README command 2: the whole test suite (unit + end-to-end), after making sure the set-up is done.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
export PTPDATA_PYTHON="$PWD/.venv/bin/python"
# The Python extension (python/) has no Rust tests and its test harness cannot link without
# libpython (an extension module leaves those symbols to the interpreter): pytest tests it below.
cargo test --workspace --exclude ptpdata-python --all-targets -- --test-threads 2
# The Python package's suite (real PyTorch; includes a 2-process torchrun test).
.venv/bin/python -m pytest -q python/tests
