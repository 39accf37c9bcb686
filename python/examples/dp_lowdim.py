"""Diffusion Policy's low-dim transformer training (`train_diffusion_transformer_lowdim_workspace.py`
with `RobomimicReplayLowdimDataset`, config `square_lowdim`'s dataset and loader settings) on a
ptpdata store. The lines marked `# ptpdata` are the ones that changed (docs/python.md shows the
diff); the model is DP's `TransformerForDiffusion` (ptpdata.policy has it, weight for weight), the
noise scheduler diffusers' `DDPMScheduler` and the loss DP's `compute_loss` with
`obs_as_cond=True`.

Usage: python dp_lowdim.py STORE [--steps N] [--obs KEY ...]
(run by python/tests/test_configs.py)
"""
import argparse

import torch
import torch.nn.functional as F
from diffusers import DDPMScheduler
from torch.utils.data import DataLoader

import ptpdata  # ptpdata
import ptpdata.torch as pt  # ptpdata
from ptpdata.policy import TransformerForDiffusion

p = argparse.ArgumentParser()
p.add_argument("store")
p.add_argument("--steps", type=int, default=1000)
p.add_argument("--obs", nargs="+", default=["obs.object", "obs.robot0_eef_pos", "obs.robot0_eef_quat",
                                            "obs.robot0_gripper_qpos"])
args = p.parse_args()

horizon, n_obs_steps, n_action_steps = 10, 2, 8
device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
dataset = ptpdata.Windows(args.store, obs=args.obs, names="lerobot", rename={"observation.state": "obs"},  # ptpdata
                          n_obs=n_obs_steps, horizon=horizon, pad_before=n_obs_steps - 1,  # ptpdata
                          pad_after=n_action_steps - 1, val_ratio=0.02, split_seed=42)  # ptpdata
normalizer = pt.normalizer(dataset, "dp-lowdim")  # ptpdata
train_dataloader = DataLoader(pt.WindowDataset(dataset), batch_size=256, num_workers=1,  # ptpdata
                              shuffle=True, pin_memory=device.type != "cpu", persistent_workers=False)

obs_dim, action_dim = dataset.describe()["arrays"]["obs"]["dim"], dataset.describe()["action_dim"]
model = TransformerForDiffusion(input_dim=action_dim, output_dim=action_dim, horizon=horizon,
                                n_obs_steps=n_obs_steps, cond_dim=obs_dim, n_layer=8, n_head=4, n_emb=256,
                                p_drop_attn=0.3).to(device)
normalizer.to(device)
noise_scheduler = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                                prediction_type="epsilon")
optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.9, 0.95), weight_decay=1e-3)

step, losses = 0, []
while step < args.steps:
    for batch in train_dataloader:
        batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}  # DP's dict_apply
        nbatch = normalizer.normalize(batch)
        obs, action = nbatch["obs"], nbatch["action"]
        cond = obs[:, :n_obs_steps]  # obs_as_cond: the first To observations condition the model
        noise = torch.randn(action.shape, device=device)
        timesteps = torch.randint(0, noise_scheduler.config.num_train_timesteps, (action.shape[0],),
                                  device=device).long()
        noisy = noise_scheduler.add_noise(action, noise, timesteps)
        pred = model(noisy, timesteps, cond)
        loss = F.mse_loss(pred, noise)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        losses.append(loss.item())
        step += 1
        if step >= args.steps:
            break
print({"steps": step, "first_loss": losses[0], "last_loss": losses[-1], "obs_dim": obs_dim,
       "obs_shape": list(batch["obs"].shape), "keys": sorted(batch)})
