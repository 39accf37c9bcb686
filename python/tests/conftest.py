"""Fixtures of the Python package's suite: stores made by the real CLI from h5py-written robomimic
files (tests/e2e/py/make_robomimic.py, the end-to-end suite's fixture), and a runner for the CLI
so that every result here is checked against what `ptpdata` itself says."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def ptpdata_bin() -> str:
    """$PTPDATA_BIN, else the test build cargo made (scripts/test.sh runs cargo test first), else
    the release build."""
    env = os.environ.get("PTPDATA_BIN")
    if env:
        return env
    for p in (REPO / "target/debug/ptpdata", REPO / "target/release/ptpdata"):
        if p.exists():
            return str(p)
    pytest.exit("no ptpdata binary: run `cargo build` (or set PTPDATA_BIN)", returncode=2)


def cli(*args, check=True, json_out=False):
    """Runs the CLI; returns stdout (parsed when json_out)."""
    p = subprocess.run([ptpdata_bin(), *map(str, args)], capture_output=True, text=True)
    if check and p.returncode != 0:
        raise AssertionError(f"ptpdata {' '.join(map(str, args))} exited {p.returncode}:\n{p.stderr}")
    return json.loads(p.stdout) if json_out else p


def _make_store(tmp: Path, name: str) -> Path:
    h5 = tmp / f"{name}.hdf5"
    subprocess.run(
        [sys.executable, str(REPO / "tests/e2e/py/make_robomimic.py"), str(h5), "good"],
        check=True,
    )
    out = tmp / name
    cli("ingest", h5, "--out", out, "-q")
    return out


@pytest.fixture(scope="session")
def store_path(tmp_path_factory) -> Path:
    """5 robomimic demos (two 32×32 cameras, low-dim obs, 7-d actions), ingested by the CLI."""
    return _make_store(tmp_path_factory.mktemp("stores"), "good")


@pytest.fixture()
def fresh_store(tmp_path) -> Path:
    """A store of its own (for tests that write caches)."""
    return _make_store(tmp_path, "fresh")
