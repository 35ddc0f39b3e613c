"""Small stand-ins shared by the training tests (no tests in this module).

* :class:`TinyEncoder`: the encoder's forward signature, a one-conv "backbone"
  and a linear BEV decoder, so trainer tests run in milliseconds without the LSS encoder.
* :class:`FakeDataset`: random samples shaped like ``monoforce.data.Sample`` batches
  (dicts), with a lidar heightmap and terrain labels that depend on the images
  (so a model can fit them).
"""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.utils.data import Dataset, default_collate

GRID = 16
IMG = (32, 32)
CAMS = 2


class TinyEncoder(nn.Module):
    def __init__(self, cfg: dict | None = None):
        super().__init__()
        cfg = dict(cfg or {})
        self.size = int(cfg.get("grid_size", GRID))
        self.backbone = nn.Sequential(nn.Conv2d(3, 8, 3, stride=4, padding=1), nn.ReLU(),
                                      nn.Conv2d(8, 8, 3, stride=2, padding=1), nn.ReLU())
        self.decoder = nn.Linear(8, 3 * self.size * self.size)

    def forward(self, images, intrinsics, distortion, cam_to_map, post_rot, post_tran):
        B, C = images.shape[:2]
        f = self.backbone(images.flatten(0, 1)).mean((-1, -2)).view(B, C, -1).mean(1)  # [B, 8]
        # a little use of the calibration so it takes part in the graph like in LSS
        f = f + 0.0 * cam_to_map[..., :3, 3].sum((1, 2))[:, None]
        out = self.decoder(f).view(B, 3, self.size, self.size)
        hg = out[:, 0]
        hd = nn.functional.softplus(out[:, 1] - 3.0)
        prop = torch.sigmoid(out[:, 2])
        return {
            "height_geom": hg, "height_diff": hd, "height_terrain": hg - hd,
            "stiffness": 2000.0 + 8000.0 * prop, "damping": 100.0 + 200.0 * prop, "friction": 0.5 + 0.5 * prop,
        }


def tiny_encoder_factory(cfg):
    return TinyEncoder(cfg)


class FakeDataset(Dataset):
    """``n`` samples; each has its own brightness that sets its ground height (learnable)."""

    collate_fn = staticmethod(default_collate)

    def __init__(self, n: int = 8, seed: int = 0, grid: int = GRID, image_size=IMG, horizon: float = 2.0):
        g = torch.Generator().manual_seed(seed)
        self.items = []
        h, w = image_size
        for i in range(n):
            level = float(torch.rand((), generator=g))
            images = (level + 0.1 * torch.rand(CAMS, 3, h, w, generator=g)).clamp(0, 1)
            K = torch.tensor([[w / 2, 0, w / 2], [0, w / 2, h / 2], [0, 0, 1.0]]).expand(CAMS, 3, 3).clone()
            cam_to_base = torch.eye(4).expand(CAMS, 4, 4).clone()
            cam_to_base[:, :3, :3] = torch.tensor([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])
            cam_to_base[:, 2, 3] = 0.5
            ramp = torch.linspace(-0.3, 0.3, grid)[:, None].expand(grid, grid)
            hm_geom = (level - 0.5) + ramp
            mask = torch.rand(grid, grid, generator=g) > 0.3
            hm_terrain = hm_geom - 0.05
            tmask = torch.zeros(grid, grid, dtype=torch.bool)
            tmask[grid // 2 - 2: grid // 2 + 2, grid // 2:] = True
            T = int(horizon * 10) + 1
            t = torch.linspace(0.0, horizon, T)
            x = torch.stack([0.5 * t, torch.zeros_like(t), torch.zeros_like(t)], -1)
            R = torch.eye(3).expand(T, 3, 3).clone()
            control_t = torch.linspace(0.0, horizon, 2 * T)
            controls = torch.stack([0.5 * torch.ones_like(control_t), torch.zeros_like(control_t)], -1)
            self.items.append(dict(
                images=images, intrinsics=K, distortion=torch.zeros(CAMS, 5), cam_to_base=cam_to_base,
                base_to_map=torch.eye(4), hm_geom=hm_geom, hm_geom_mask=mask, hm_terrain=hm_terrain,
                hm_terrain_mask=tmask, traj_t=t, traj_x=x, traj_R=R, controls=controls, control_t=control_t,
                has_trajectory=torch.tensor(True),
            ))

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def tiny_config(out_dir, **over) -> dict:
    """A nested config dict for the fakes above (CPU, tiny grid, no augmentation, no progress bar)."""
    cfg = {
        "seed": 0, "device": "cpu", "out_dir": str(out_dir), "threads": 1,
        "grid": {"resolution": 0.25, "size": GRID},
        "data": {"train": ["unused"], "image_size": list(IMG), "batch_size": 2, "augment": False},
        "model": {"robot": "marv"},
        "optim": {"lr": 3e-3, "epochs": 2, "scheduler": "constant", "grad_clip": None},
        "log": {"progress": False, "every_steps": 1},
    }
    for key, value in over.items():
        section, _, name = key.partition("__")
        if name:
            cfg.setdefault(section, {})[name] = value
        else:
            cfg[section] = value
    return cfg


def finite(x) -> bool:
    return math.isfinite(float(x))
