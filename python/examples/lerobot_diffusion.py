"""LeRobot's Diffusion Policy training example (lerobot 0.6.1, `examples/training/train_policy.py`)
on a ptpdata store: the lines marked `# ptpdata` are the ones that changed (docs/python.md shows
the diff). The policy, its configuration, the pre-processor with its normalisation and the loop
are LeRobot's own.

Usage: python lerobot_diffusion.py STORE CAMERA [--steps N] [--crop H W]
(run by python/tests/test_configs.py in .cache/venv-lerobot, where lerobot lives)
"""
import argparse

import torch
from lerobot.configs.types import FeatureType
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.feature_utils import dataset_to_policy_features

import ptpdata  # ptpdata
import ptpdata.torch as pt  # ptpdata

p = argparse.ArgumentParser()
p.add_argument("store")
p.add_argument("camera")
p.add_argument("--steps", type=int, default=5000)
p.add_argument("--crop", type=int, nargs=2, default=[84, 84])
args = p.parse_args()

device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
# the store's camera under the name LeRobot's PushT config uses
dataset_metadata = ptpdata.lerobot_meta(args.store, images=[args.camera], rename={args.camera: "observation.image"})  # ptpdata
features = dataset_to_policy_features(dataset_metadata.features)
output_features = {key: ft for key, ft in features.items() if ft.type is FeatureType.ACTION}
input_features = {key: ft for key, ft in features.items() if key not in output_features}
# crop_shape for the store's image size; no ImageNet weights (this machine is offline; LeRobot's
# default downloads them, and group norm goes with no pretrained weights, as in Diffusion
# Policy): settings of LeRobot's config, not changes for ptpdata
cfg = DiffusionConfig(input_features=input_features, output_features=output_features,
                      crop_shape=tuple(args.crop), pretrained_backbone_weights=None, use_group_norm=True)
policy = DiffusionPolicy(cfg)
policy.train()
policy.to(device)
preprocessor, postprocessor = make_pre_post_processors(cfg, dataset_stats=dataset_metadata.stats)

delta_timestamps = {
    "observation.image": [i / dataset_metadata.fps for i in cfg.observation_delta_indices],
    "observation.state": [i / dataset_metadata.fps for i in cfg.observation_delta_indices],
    "action": [i / dataset_metadata.fps for i in cfg.action_delta_indices],
}
dataset = pt.WindowDataset(args.store, names="lerobot", images=[args.camera],  # ptpdata
                           rename={args.camera: "observation.image"},  # ptpdata
                           delta_timestamps=delta_timestamps, transform=pt.lerobot_images)  # ptpdata

optimizer = torch.optim.Adam(policy.parameters(), lr=1e-4)
dataloader = torch.utils.data.DataLoader(
    dataset, num_workers=2, batch_size=8, shuffle=True, pin_memory=device.type != "cpu", drop_last=True,
    persistent_workers=True,
)
step, losses = 0, []
while step < args.steps:
    for batch in dataloader:
        batch = preprocessor(batch)
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        losses.append(loss.item())
        step += 1
        if step >= args.steps:
            break
print({"steps": step, "first_loss": losses[0], "last_loss": losses[-1],
       "keys": sorted(batch), "image_shape": list(batch["observation.image"].shape)})
