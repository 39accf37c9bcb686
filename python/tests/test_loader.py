"""The torch datasets: DataLoader workers see every window exactly once per epoch, the order is
seeded per epoch and independent of the number of workers, resume mid-epoch gives the same
remaining batches, tensors share the Rust-filled buffers."""

import numpy as np
import pytest
import torch

import ptpdata
import ptpdata.torch as pt

SPEC = dict(n_obs=3, horizon=6, subsample=1)


def anchors(batch):
    return list(zip(batch["episode_index"].tolist(), batch["t"].tolist()))


def all_anchors(store):
    w = ptpdata.Windows(store, **SPEC)
    return anchors(w.get(range(len(w))))


def epoch(loader):
    out, idx = [], []
    for b in loader:
        out += anchors(b)
        idx.append(b["batch_index"])
    return out, idx


def test_map_style_dataset_with_two_workers_covers_each_window_once(store_path):
    ds = pt.WindowDataset(store_path, **SPEC)
    loader = torch.utils.data.DataLoader(ds, batch_size=5, shuffle=True, num_workers=2)
    seen = []
    for b in loader:
        assert b["action"].dtype == torch.float32 and b["action"].shape[1:] == (6, 7)
        seen += anchors(b)
    assert sorted(seen) == sorted(all_anchors(store_path))
    one = ds[3]
    assert one["action"].shape == (6, 7) and one["obs_is_pad"].dtype == torch.bool


@pytest.mark.parametrize("workers", [0, 2])
def test_iterable_covers_each_window_once_in_the_same_order_for_any_worker_count(store_path, workers):
    ds = pt.WindowBatches(store_path, batch_size=4, seed=3, **SPEC)
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=workers)
    ds.set_epoch(0)
    e0, idx = epoch(loader)
    assert idx == list(range(len(ds)))
    assert sorted(e0) == sorted(all_anchors(store_path)) and len(e0) == len(set(e0))
    ref = pt.WindowBatches(store_path, batch_size=4, seed=3, **SPEC)
    ref.set_epoch(0)
    assert e0 == [a for b in ref for a in anchors(b)]  # same order without workers
    ds.set_epoch(1)
    e1, _ = epoch(loader)
    assert sorted(e1) == sorted(e0) and e1 != e0  # reshuffled per epoch


def test_drop_last_and_unshuffled_order(store_path):
    n = len(ptpdata.Windows(store_path, **SPEC))
    ds = pt.WindowBatches(store_path, batch_size=4, seed=None, drop_last=True, **SPEC)
    batches = list(ds)
    assert len(batches) == len(ds) == n // 4
    assert all(b["action"].shape[0] == 4 for b in batches)
    assert [a for b in batches for a in anchors(b)] == all_anchors(store_path)[: n // 4 * 4]


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_mid_epoch_gives_the_same_remaining_batches(store_path, workers):
    def run(ds):
        return torch.utils.data.DataLoader(ds, batch_size=None, num_workers=workers)

    full = pt.WindowBatches(store_path, batch_size=3, seed=11, **SPEC)
    full.set_epoch(2)
    want = [anchors(b) for b in run(full)]
    part = pt.WindowBatches(store_path, batch_size=3, seed=11, **SPEC)
    part.set_epoch(2)
    it = iter(run(part))
    got = [anchors(next(it)) for _ in range(4)]
    last = None
    state = part.state_dict() if workers == 0 else None
    del it
    # with workers the main process sees only the batches: take the state from the last one
    part2 = pt.WindowBatches(store_path, batch_size=3, seed=11, **SPEC)
    part2.set_epoch(2)
    it = iter(run(part2))
    for _ in range(4):
        last = next(it)
    del it
    state2 = part2.state_after(last)
    if state is not None:
        assert state == state2
    resumed = pt.WindowBatches(store_path, batch_size=3, seed=11, **SPEC)
    resumed.load_state_dict(state2)
    rest = [anchors(b) for b in run(resumed)]
    assert got + rest == want
    # the epoch after the resumed one starts from its beginning
    resumed.set_epoch(3)
    assert len(list(run(resumed))) == len(full)
    with pytest.raises(ValueError, match="batch_size"):
        pt.WindowBatches(store_path, batch_size=5, seed=11, **SPEC).load_state_dict(state2)


def test_tensors_share_the_buffers_rust_filled(store_path):
    w = ptpdata.Windows(store_path, **SPEC)
    b = w.get([0, 1])
    t = pt.to_torch(b)
    assert t["action"].data_ptr() == b["action"].__array_interface__["data"][0]
    t["action"][0, 0, 0] = 123.0
    assert b["action"][0, 0, 0] == 123.0


def test_images_to_float_is_torchvisions_layout():
    x = torch.arange(2 * 4 * 5 * 3, dtype=torch.uint8).reshape(2, 4, 5, 3)
    y = pt.images_to_float(x)
    assert y.shape == (2, 3, 4, 5) and y.dtype == torch.float32
    assert torch.allclose(y[1, 2, 3, 4], x[1, 3, 4, 2].float() / 255)


def test_buffers_return_to_the_pool_only_when_the_last_view_is_gone(store_path):
    w = ptpdata.Windows(store_path, **SPEC)
    b = w.get([0, 1, 2])
    ptr = b["action"].__array_interface__["data"][0]
    t = torch.from_numpy(b["action"])
    want = t.clone()
    del b  # the tensor still views the buffer: it must not be reused
    other = w.get([3, 4, 5])
    assert other["action"].__array_interface__["data"][0] != ptr
    assert torch.equal(t, want)
    del t
    again = w.get([0, 1, 2])  # now the buffer is free and comes back
    assert again["action"].__array_interface__["data"][0] == ptr
    assert torch.equal(torch.from_numpy(again["action"]), want)


def test_spawned_workers_reopen_the_store_and_cover_the_epoch(store_path):
    # macOS and Windows start DataLoader workers by spawning: the dataset travels pickled
    ds = pt.WindowBatches(store_path, batch_size=4, seed=1, **SPEC)
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2, multiprocessing_context="spawn")
    got, idx = epoch(loader)
    assert idx == list(range(len(ds)))
    assert sorted(got) == sorted(all_anchors(store_path)) and len(got) == len(set(got))
