"""A tiny untrained MonoForce over a toy sequence: enough to exercise prediction, evaluation and the CLI
(training itself is tested in test_train_*)."""
from __future__ import annotations

from pathlib import Path

import torch

from monoforce.learn.config import config_from_dict
from monoforce.learn.train import build_model
from monoforce.utils.io import atomic_save_torch

TINY_ENCODER = {"pretrained": False, "fuse_channels": 16, "feature_channels": 8, "bev_width": 8, "head_width": 8,
                "depth_step": 1.0, "drop_connect_rate": 0.0}


def tiny_config(seq, image_size=(32, 64), **fields):
    """A training config on ``seq`` with the tiny encoder on a 32 x 32 grid of 0.2 m (``fields`` added)."""
    return config_from_dict({"seed": 0, "grid": {"resolution": 0.2, "size": 32},
                             "data": {"train": [str(seq)], "image_size": list(image_size)},
                             "model": {"encoder": TINY_ENCODER}, **fields})


def tiny_checkpoint(seq, path, image_size=(32, 64)) -> Path:
    """Write an untrained tiny model's checkpoint to ``path`` (seeded: the same file every time)."""
    torch.manual_seed(0)
    atomic_save_torch(build_model(tiny_config(seq, image_size)).checkpoint_payload(), path)
    return Path(path)
