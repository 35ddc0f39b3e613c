"""The ground-plane depth prior (``EncoderConfig.ground_depth_prior``): each ray's depth logits start from
where the ray meets the robot's ground plane."""
import math

import pytest
import torch

from monoforce.encoder import (OUTPUT_KEYS, EncoderConfig, TerrainEncoder, frustum, frustum_to_map,
                               ground_depth_log_prior, ground_plane_depth)
from monoforce.errors import ConfigError
from monoforce.model import build_encoder
from test_encoder_splat import distorted_augmented_rig, rig

CAM_HEIGHT = 1.0  # m above the map origin (rig's default)


def _camera(B=1, N=2, dtype=torch.float64, pitch=0.3):
    K = torch.tensor([[60.0, 0, 47.5], [0, 60.0, 31.5], [0, 0, 1]], dtype=dtype).expand(B, N, 3, 3)
    T = rig(N, height=CAM_HEIGHT, pitch_down=pitch, dtype=dtype).expand(B, N, 4, 4)
    return K, T


def test_the_crossing_lies_on_the_plane_with_distortion_and_augmentation():
    """A point lifted at the returned depth has z = plane_z (plumb_bob distortion and an augmentation
    included); rays at or above the horizon get inf; a lower plane is met farther away."""
    image_size, stride, plane_z = (64, 96), 8, -0.4
    K, dist, T, pr, pt = distorted_augmented_rig(image_size, pitch_down=0.2)
    d = ground_plane_depth(image_size, stride, K, dist, T, plane_z, pr, pt)  # [1, 2, 8, 12]
    assert d.shape == (1, 2, 8, 12)
    hit = torch.isfinite(d)
    assert 0 < int(hit.sum()) < d.numel()  # the image shows both ground and sky
    # lift every ray at its own crossing depth (one frustum per ray: the depth differs per pixel)
    fr = frustum(image_size, stride, torch.tensor([1.0], dtype=torch.float64))
    p1 = frustum_to_map(fr, K, dist, T, pr, pt)[:, :, 0]  # [1, 2, fh, fw, 3] at z-depth 1
    origin = T[:, :, None, None, :3, 3]
    p = origin + (p1 - origin) * torch.where(hit, d, torch.zeros_like(d))[..., None]
    torch.testing.assert_close(p[..., 2][hit], torch.full_like(p[..., 2][hit], plane_z), rtol=0, atol=1e-9)
    # rays that miss point at or above the horizon
    assert bool(((p1 - origin)[..., 2][~hit] >= -1e-9).all())
    lower = ground_plane_depth(image_size, stride, K, dist, T, plane_z - 0.2, pr, pt)
    assert bool((lower[hit] > d[hit]).all())


def test_the_log_prior_peaks_at_the_crossing_and_widens_with_depth():
    bins = torch.arange(1.0, 10.0, 0.5, dtype=torch.float64)  # 18 bins
    dg = torch.tensor([2.0, 5.0, 0.3, 40.0, float("inf")], dtype=torch.float64).view(1, 1, 5, 1)
    lp = ground_depth_log_prior(bins, dg, (0.25, 0.15))  # [1, 1, D, 5, 1]
    assert lp.shape == (1, 1, 18, 5, 1)
    peak = bins[lp[0, 0, :, :, 0].argmax(0)]
    torch.testing.assert_close(peak, torch.tensor([2.0, 5.0, 1.0, 9.5, 9.5], dtype=torch.float64))
    assert float(lp.max()) == 0.0
    p = lp[0, 0, :, :, 0].softmax(0)
    mean = (p * bins[:, None]).sum(0)
    sd = ((p * (bins[:, None] - mean) ** 2).sum(0)).sqrt()
    assert abs(float(mean[0]) - 2.0) < 0.05 and abs(float(mean[1]) - 5.0) < 0.05
    assert float(sd[0]) < float(sd[1])  # sigma 0.55 m at 2 m, 1.0 m at 5 m
    torch.testing.assert_close(sd[:2], torch.tensor([0.55, 1.0], dtype=torch.float64), rtol=0.05, atol=0.0)


def _cfg(**kw):
    base = dict(image_size=(64, 96), pretrained=False, feature_channels=6, fuse_channels=8, depth_min=1.0,
                depth_max=8.0, depth_step=0.5, grid_resolution=0.2, grid_size=64, bev_width=4, head_width=4,
                drop_connect_rate=0.0, freeze_backbone=True, lift_upsample=2, ground_depth_prior=True,
                height_init=-0.3)
    base.update(kw)
    return EncoderConfig(**base)


def test_an_untrained_model_lifts_ground_pixels_onto_the_ground_plane():
    """With the depth head silenced (its logits 0), the expected depth of every ground ray is its crossing
    with z = height_init, so within 4 m the splat's heights gather around that plane (their spread is the
    prior's width along slanted rays); without the prior the depth is uniform along each ray and the
    heights spread over most of a metre."""
    from monoforce.geometry import GridSpec

    torch.manual_seed(0)
    images = torch.rand(1, 2, 3, 64, 96)
    K, T = _camera(dtype=torch.float32)
    X, Y = GridSpec(0.2, 64).meshgrid()
    near_cells = (X ** 2 + Y ** 2).sqrt() < 4.0

    def splat_heights(prior):
        enc = build_encoder(_cfg(ground_depth_prior=prior)).eval()
        head = enc.cam_encoder.depthnet
        with torch.no_grad():
            head.weight[: enc.config.num_depth_bins].zero_()
            head.bias[: enc.config.num_depth_bins].zero_()
            out = enc(images, K, None, T, return_aux=True)
        mass, height = out["bev_mass"][0, 0] * near_cells, out["bev_height"][0, 0]
        w = mass / mass.sum()
        dz = height - enc.config.height_init
        return float((w * dz).sum()), float((w * dz * dz).sum().sqrt()), out

    bias_prior, rms_prior, out = splat_heights(True)
    _, rms_plain, _ = splat_heights(False)
    assert abs(bias_prior) < 0.1 and rms_prior < 0.4 * rms_plain, (bias_prior, rms_prior, rms_plain)
    # the feature-cell distributions (L_depth's) carry the prior too
    dg = ground_plane_depth((64, 96), 16, K, None, T, -0.3)
    bins = torch.arange(1.0, 8.0, 0.5)
    mean = (out["depth"] * bins.view(1, 1, -1, 1, 1)).sum(2)
    near = torch.isfinite(dg) & (dg > 1.5) & (dg < 6.0)
    assert float((mean - dg)[near].abs().max()) < 0.5


def test_the_prior_keeps_every_path_equal_learns_its_weight_and_survives_a_checkpoint():
    enc = build_encoder(_cfg())
    assert isinstance(enc.ground_prior_weight, torch.nn.Parameter)
    assert not hasattr(build_encoder(_cfg(ground_depth_prior=False)), "ground_prior_weight")
    images = torch.rand(2, 2, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    K, T = _camera(B=2, dtype=torch.float32)
    enc.eval()
    with torch.no_grad():
        a = enc(images, K, None, T)
        b = enc(images, K, None, T, splat_method="cumsum")
        c = enc(None, K, None, T, trunk_features=enc.trunk_features(images))
        d = TerrainEncoder.from_checkpoint(enc.checkpoint()).eval()(images, K, None, T)
    for k in OUTPUT_KEYS:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-4)  # float32 sums in another order
        assert torch.equal(a[k], c[k]) and torch.equal(a[k], d[k]), k
    enc.train()
    out = enc(images, K, None, T, return_aux=True)
    (out["height_terrain"].sum() + out["depth"][:, :, 3].sum()).backward()
    g = enc.ground_prior_weight.grad
    assert g is not None and torch.isfinite(g) and float(g.abs()) > 0


@pytest.mark.parametrize("sigma", [(0.0, 0.1), (0.25, -0.1), (0.25,), ("a", 1), (math.nan, 0.1)])
def test_bad_prior_widths_are_refused(sigma):
    with pytest.raises(ConfigError, match="ground_depth_sigma"):
        _cfg(ground_depth_sigma=sigma)
