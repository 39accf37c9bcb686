"""Stores on S3-compatible object storage from Python: a store the CLI ingested to ``s3://`` on
a loopback moto server opens with ``ptpdata.Store("s3://…")`` and gives the same episode table,
frames and statistics as the local store; its version directory is plain Parquet that pyarrow's
own S3 file system reads."""

import json

import pyarrow.parquet as pq
import pytest

import ptpdata
from conftest import BUCKET, cli


def test_an_s3_store_opens_in_python_as_the_local_one(s3, store_path, tmp_path):
    url = f"s3://{BUCKET}/py/good"
    src = store_path.with_suffix(".hdf5")
    assert src.exists(), src
    r = cli("ingest", src, "--out", url, "-q", "--json", json_out=True)
    assert r["version"] == 1
    local, remote = ptpdata.Store(store_path), ptpdata.Store(url)
    assert remote.path == url
    assert remote.info()["content_hash"] == local.info()["content_hash"]
    assert remote.episodes().equals(local.episodes())
    assert remote.stats() == local.stats()
    for e in range(local.info()["num_episodes"]):
        assert remote.frames(episodes=[e]).equals(local.frames(episodes=[e])), e
    # windows assembled in Rust from the remote store: the same batches
    wl, wr = local.windows(n_obs=2, horizon=8), remote.windows(n_obs=2, horizon=8)
    assert len(wl) == len(wr)
    a, b = wl.get(range(len(wl))), wr.get(range(len(wr)))
    assert a.keys() == b.keys()
    for k in a:
        assert (a[k] == b[k]).all(), k

    # the version directory is plain Parquet: pyarrow's own S3 file system reads it unchanged
    from pyarrow import fs

    s3fs = fs.S3FileSystem(
        endpoint_override=s3, scheme="http", access_key="test", secret_key="test", region="us-east-1"
    )
    rec = json.loads(s3fs.open_input_stream(f"{BUCKET}/py/good/_ptpdata/versions/{1:020}.json").read())
    frames = pq.read_table(f"{BUCKET}/py/good/{rec['dir']}/frames", filesystem=s3fs)
    assert frames.num_rows == local.info()["num_frames"]
    assert frames.column("actions").equals(
        pq.read_table(store_path / "frames").column("actions")
    )
