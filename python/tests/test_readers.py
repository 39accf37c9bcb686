"""The store is plain Parquet that polars and duckdb open unchanged (the README's claim), and the
package's Arrow streams feed them without pyarrow in between: episodes, frames, an image column,
a cache shard."""

import glob

import duckdb
import numpy as np
import polars as pl
import pyarrow.parquet as pq

import ptpdata
from conftest import cli


def test_polars_and_duckdb_read_the_store_files(store_path):
    parts = sorted(glob.glob(str(store_path / "frames" / "*.parquet")))
    want = ptpdata.Store(store_path).frames()
    # polars
    eps = pl.read_parquet(store_path / "episodes.parquet")
    assert eps.height == 5 and eps["length"].sum() == want.num_rows
    frames = pl.concat([pl.read_parquet(p) for p in parts])
    assert frames.height == want.num_rows
    assert frames["episode_index"].to_list() == want["episode_index"].to_pylist()
    img = frames["obs.agentview_image"]
    assert img.dtype == pl.Binary and len(img[0]) == 32 * 32 * 3
    assert img[7] == want["obs.agentview_image"][7].as_py()
    # duckdb
    con = duckdb.connect()
    glob_s = str(store_path / "frames" / "*.parquet")
    n, eps_n = con.execute(f"select count(*), count(distinct episode_index) from read_parquet('{glob_s}')").fetchone()
    assert (n, eps_n) == (want.num_rows, 5)
    lens = con.execute(f"select episode_index, count(*) from read_parquet('{glob_s}') group by 1 order by 1").fetchall()
    assert lens == [(r["episode_index"], r["length"]) for r in eps.select("episode_index", "length").to_dicts()]
    px = con.execute(f"select \"obs.agentview_image\" from read_parquet('{glob_s}') order by episode_index, frame_index limit 1").fetchone()[0]
    assert bytes(px) == want["obs.agentview_image"][0].as_py()


def test_polars_and_duckdb_take_the_arrow_streams(store_path):
    s = ptpdata.Store(store_path)
    df = pl.DataFrame(s._native.frames(["episode_index", "actions"], [2, 0]))  # the PyCapsule stream
    assert set(df["episode_index"].unique().to_list()) == {0, 2}
    rel = duckdb.from_arrow(s._native.episodes())
    assert rel.aggregate("sum(length)").fetchall()[0][0] == s.info()["num_frames"]


def test_a_cache_shard_reads_in_polars_and_duckdb(fresh_store):
    r = cli("cache", "--encoder", "identity", "--lowdim-keys", "obs.robot0_eef_pos", fresh_store, "--json",
            json_out=True)
    shards = sorted(glob.glob(str(fresh_store / "cache" / r["key"] / "shards" / "*.parquet")))
    assert shards
    want = pq.read_table(shards[0])
    df = pl.read_parquet(shards[0])
    assert df.columns == want.column_names and df.height == want.num_rows
    emb = np.asarray(df["embedding"].to_list(), np.float32)
    assert emb.shape == (want.num_rows, 3)
    got = duckdb.connect().execute(f"select embedding from read_parquet('{shards[0]}') limit 1").fetchone()[0]
    np.testing.assert_allclose(np.float32(got), emb[0])
