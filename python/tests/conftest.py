"""Fixtures of the Python package's suite: stores made by the real CLI from h5py-written robomimic
files (tests/e2e/py/make_robomimic.py, the end-to-end suite's fixture), and a runner for the CLI
so that every result here is checked against what `ptpdata` itself says."""

import json
import os
import socket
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


BUCKET = "ptpdata-test"


@pytest.fixture(scope="session")
def s3(tmp_path_factory):
    """A moto server (scripts/setup.sh --dev installs moto[server]) on a free loopback port with one
    bucket; the AWS_* environment points at it (the CLI child processes, the native module and
    Ray workers started after it all read it)."""
    import boto3
    from moto.server import ThreadedMotoServer

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    env = {
        "AWS_ENDPOINT_URL": endpoint,
        "AWS_ALLOW_HTTP": "true",
        "AWS_ACCESS_KEY_ID": "test",
        "AWS_SECRET_ACCESS_KEY": "test",
        "AWS_REGION": "us-east-1",
        "PTPDATA_STAGING": str(tmp_path_factory.mktemp("s3-staging")),
        "PTPDATA_CACHE_HOME": str(tmp_path_factory.mktemp("s3-cache-home")),
    }
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1").create_bucket(Bucket=BUCKET)
    yield endpoint
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    server.stop()
