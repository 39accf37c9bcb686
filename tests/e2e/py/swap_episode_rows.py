"""Swaps the first two rows of a store's episodes.parquet (a valid Parquet file, written by
pyarrow), as a hand edit or another tool might: readers must not splice episodes together."""
import sys

import pyarrow as pa
import pyarrow.parquet as pq

path = sys.argv[1]
t = pq.read_table(path)
idx = list(range(t.num_rows))
idx[0], idx[1] = idx[1], idx[0]
pq.write_table(t.take(pa.array(idx)), path)
