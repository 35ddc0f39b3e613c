"""The checkpoint shipped in the package: small, fp16, rebuilds the model it was trained as, predicts."""
from __future__ import annotations

import pytest
import torch

from monoforce.model import MonoForce, load_checkpoint, shipped_checkpoint_path

SHIPPED = shipped_checkpoint_path("synthetic")
pytestmark = pytest.mark.skipif(not SHIPPED.is_file(), reason="shipped checkpoint not produced yet")


def test_shipped_checkpoint_is_small_fp16_and_complete():
    assert SHIPPED.stat().st_size < 40e6
    ck = load_checkpoint("synthetic")
    assert ck["weights_dtype"] == "float16"
    assert all(v.dtype == torch.float16 for v in ck["model"].values() if v.is_floating_point())
    assert ck["robot"] == "marv" and ck["grid"] == {"resolution": 0.1, "size": 128}
    assert "optimizer" not in ck and ck.get("trained_on")


def test_shipped_model_predicts_physical_maps():
    model = MonoForce.from_checkpoint("synthetic")
    h, w = model.image_size
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[0.6 * w, 0, w / 2], [0, 0.6 * w, h / 2], [0, 0, 1.0]])
    cam = torch.eye(4)
    cam[:3, :3] = torch.tensor([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])
    cam[2, 3] = 0.4
    batch = {"images": torch.rand(1, 1, 3, h, w, generator=g), "intrinsics": K[None, None],
             "distortion": torch.zeros(1, 1, 5), "cam_to_base": cam[None, None], "base_to_map": torch.eye(4)[None]}
    with torch.no_grad():
        maps = model.predict_terrain(batch)
    from monoforce.physics import PROPERTY_RANGES

    assert maps["height_terrain"].shape == (1, 128, 128)
    assert torch.all(maps["height_diff"] >= 0)
    for name in ("stiffness", "damping", "friction"):
        lo, hi = PROPERTY_RANGES[name]
        assert torch.all(maps[name] >= lo - 1e-3) and torch.all(maps[name] <= hi + 1e-3), name
