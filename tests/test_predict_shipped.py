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


def test_a_checkpoint_with_wider_property_ranges_is_clamped_with_a_warning(tmp_path):
    """A checkpoint trained under wider property ranges than the physics' (e.g. before the physics
    narrowed them) must not make simulate fail: its maps are clamped, and the load says so."""
    from monoforce.encoder import EncoderConfig
    from monoforce.model import build_encoder
    from monoforce.physics import PROPERTY_RANGES
    from monoforce.utils.io import atomic_save_torch

    wide = {k: (float(lo) / 50, float(hi)) for k, (lo, hi) in PROPERTY_RANGES.items()}
    cfg = dict(image_size=(64, 96), pretrained=False, feature_channels=6, fuse_channels=8, grid_resolution=0.1,
               grid_size=32, bev_width=4, head_width=4, drop_connect_rate=0.0)
    enc = build_encoder(EncoderConfig(**cfg, property_ranges=wide))
    with torch.no_grad():  # the properties' logits far negative: the raw outputs sit at the range floor
        enc.heads.terrain.out.bias[1:] = -30.0
    path = tmp_path / "old.pt"
    atomic_save_torch({"format": "monoforce-checkpoint", "version": 1, "model": enc.state_dict(), "encoder_config": cfg,
                       "robot": "marv", "grid": {"resolution": 0.1, "size": 32}, "dt": 0.01,
                       "image_size": [64, 96]}, path)
    with pytest.warns(UserWarning, match="wider than the physics"):
        model = MonoForce.from_checkpoint(path)
    maps = {"height_terrain": torch.zeros(1, 32, 32)}
    for name in ("stiffness", "damping", "friction"):
        maps[name] = torch.full((1, 32, 32), wide[name][0])
    terrain = model.terrain(maps)
    for name in ("stiffness", "damping", "friction"):
        assert float(getattr(terrain, name).min()) >= PROPERTY_RANGES[name][0] - 1e-6, name
