"""One rank of the torchrun test (test_ddp.py): windows of epoch 0 from WindowBatches under
torch.distributed (gloo), then a few DDP steps of a tiny model on them. Writes OUT/rank-R.json."""

import json
import sys

import torch
import torch.distributed as dist

import ptpdata.torch as pt


def main(store, out):
    dist.init_process_group("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    torch.manual_seed(0)
    ds = pt.WindowBatches(store, batch_size=4, seed=5, n_obs=3, horizon=6)
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=1)
    ds.set_epoch(0)
    anchors, batches = [], []
    for b in loader:
        anchors += list(zip(b["episode_index"].tolist(), b["t"].tolist()))
        batches.append(b)
    obs_key = ds.windows.obs_keys[0]
    d_in = batches[0][obs_key].shape[-1] * 3
    d_out = batches[0]["action"].shape[-1] * 6
    model = torch.nn.parallel.DistributedDataParallel(torch.nn.Linear(d_in, d_out))
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    losses = []
    for b in batches[:3]:
        x = b[obs_key].reshape(b[obs_key].shape[0], -1)
        y = b["action"].reshape(b["action"].shape[0], -1)
        loss = torch.nn.functional.mse_loss(model(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    params = [p.detach().reshape(-1).tolist() for p in model.parameters()]
    with open(f"{out}/rank-{rank}.json", "w") as f:
        json.dump({"rank": rank, "world": world, "anchors": anchors, "batches": len(batches),
                   "len": len(ds), "losses": losses, "params": params}, f)
    dist.destroy_process_group()


if __name__ == "__main__":
    main(*sys.argv[1:])
