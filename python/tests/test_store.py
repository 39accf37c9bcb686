"""`ptpdata.Store`: metadata and tables through the Arrow C stream, equal to what pyarrow reads
from the files themselves; errors name the file and what was expected."""

import glob
import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import ptpdata
from conftest import cli


def parts_table(path):
    files = sorted(glob.glob(os.path.join(path, "frames", "*.parquet")))
    return pa.concat_tables([pq.read_table(f) for f in files])


def test_info_episodes_stats_match_the_files_and_the_cli(store_path):
    s = ptpdata.Store(store_path)
    info = s.info()
    with open(store_path / "manifest.json") as f:
        manifest = json.load(f)
    assert info["num_episodes"] == manifest["num_episodes"] == 5
    assert [f["name"] for f in info["features"]] == [f["name"] for f in manifest["features"]]
    eps = s.episodes()
    assert isinstance(eps, pa.Table)
    assert eps.equals(pq.read_table(store_path / "episodes.parquet"))
    with open(store_path / "stats.json") as f:
        assert s.stats() == json.load(f)
    assert s.caches() == cli("cache", "list", store_path, "--json", json_out=True)


def test_frames_equal_pyarrow_reading_the_parts(store_path):
    s = ptpdata.Store(store_path)
    want = parts_table(store_path)
    got = s.frames()
    assert got.column_names == want.column_names
    assert got.equals(want.cast(got.schema)) or got.to_pydict() == want.to_pydict()
    # a projection, episodes in the order asked, columns in the order asked
    eps = [3, 0]
    cols = ["action", "episode_index", "frame_index"] if "action" in got.column_names else None
    action = next(f["name"] for f in s.info()["features"] if f["kind"] == "action")
    cols = [action, "episode_index", "frame_index"]
    t = s.frames(columns=cols, episodes=eps)
    assert t.column_names == cols
    ep = np.asarray(t["episode_index"])
    n3 = int((np.asarray(want["episode_index"]) == 3).sum())
    assert list(ep[:n3]) == [3] * n3 and set(ep[n3:]) == {0}
    rows = np.concatenate([np.flatnonzero(np.asarray(want["episode_index"]) == e) for e in eps])
    assert t[action].to_pylist() == want[action].take(pa.array(rows)).to_pylist()


def test_streams_feed_pyarrow_readers_lazily_and_again(store_path):
    s = ptpdata.Store(store_path)
    r = s.frame_stream(columns=["episode_index"])
    batches = list(r)
    assert len(batches) == 5  # one batch per episode
    raw = s._native.frames(["episode_index"], None)
    assert pa.table(raw).equals(pa.table(raw))  # every export is a new pass


def test_bad_input_raises_with_the_file_and_what_was_expected(store_path, tmp_path):
    with pytest.raises(ptpdata.PtpdataError, match=str(tmp_path / "missing")):
        ptpdata.Store(tmp_path / "missing")
    s = ptpdata.Store(store_path)
    with pytest.raises(ValueError, match=r'no column "nope" .*columns: episode_index'):
        s.frames(columns=["nope"])
    with pytest.raises(ValueError, match=r"no episode 9 .*0\.\.5"):
        s.frames(episodes=[9])
    # a flipped byte in a frame part is found at the first read, naming the part
    bad = tmp_path / "bad"
    import shutil

    shutil.copytree(store_path, bad)
    part = sorted(glob.glob(str(bad / "frames" / "*.parquet")))[0]
    with open(part, "r+b") as f:
        f.seek(100)
        b = f.read(1)
        f.seek(100)
        f.write(bytes([b[0] ^ 0xFF]))
    with pytest.raises(ptpdata.PtpdataError, match="part-00000"):
        ptpdata.Store(bad).frames()


def test_the_extension_links_no_libtorch_and_no_libpython():
    import shutil
    import subprocess

    if shutil.which("readelf") is None:
        pytest.skip("readelf (binutils) is not installed")
    out = subprocess.run(["readelf", "-d", ptpdata._native.__file__], capture_output=True, text=True, check=True).stdout
    needed = [l.split("[")[1].rstrip("]") for l in out.splitlines() if "(NEEDED)" in l]
    assert needed and not [n for n in needed if "torch" in n or "c10" in n or "python" in n], needed


def test_a_store_replaced_after_open_is_an_error_not_new_data(fresh_store, tmp_path):
    """Issue 34, item 7: a long-lived reader opened before `ingest --overwrite` used to serve the
    new store's frames under the old manifest (or fail with a Parquet size error); it now says
    the store was replaced, and a reader opened afterwards reads the new version."""
    s = ptpdata.Store(fresh_store)
    before = s.frames()
    h5 = tmp_path / "fresh.hdf5"
    cli("ingest", h5, "--out", fresh_store, "-q", "--overwrite", "--part-mib", "1")
    with pytest.raises(Exception, match="replaced after it was opened") as e:
        s.frames()
    assert str(fresh_store) in str(e.value)
    again = ptpdata.Store(fresh_store).frames()
    assert again.num_rows == before.num_rows
