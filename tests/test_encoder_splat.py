"""Lift/splat geometry of the terrain encoder: naive loop, known-depth pixel, fast == cumsum."""
import math

import pytest
import torch

from monoforce.encoder import (
    EncoderConfig,
    build_splat_index,
    frustum,
    frustum_to_map,
    splat,
    splat_cumsum,
    splat_geometry,
    splat_geometry_cumsum,
)
from monoforce.model import build_encoder  # fills in the physics' property ranges
from monoforce.encoder.augment import ImageAugmentation, post_transform
from monoforce.errors import ShapeError
from monoforce.geometry import GridSpec, invert_transform, project_points, transform_points, yaw_matrix

# optical frame (z fwd, x right, y down) -> base (x fwd, y left, z up) for a forward-looking camera
R_BASE_OPT = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)


def rig(n_cams, height=1.0, dtype=torch.float64, y_offset=0.0, pitch_down=0.0):
    """cam_to_map [1, n, 4, 4]: cameras at (0, y_offset, height) facing yaw = k * 2 pi / n."""
    T = torch.zeros(1, n_cams, 4, 4, dtype=dtype)
    c, s = math.cos(pitch_down), math.sin(pitch_down)
    # pitch the optical axis down about the base y axis (a positive rotation about +y tilts +x towards -z)
    Ry = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float64)
    for k in range(n_cams):
        T[0, k, :3, :3] = (yaw_matrix(torch.tensor(2 * math.pi * k / n_cams, dtype=torch.float64)) @ Ry @ R_BASE_OPT).to(dtype)
        T[0, k, :3, 3] = torch.tensor([0.0, y_offset, height], dtype=dtype)
        T[0, k, 3, 3] = 1.0
    return T


def naive_splat(depth, features, points, grid, z_min, z_max, z_bins):
    """Python loop over every (camera, bin, pixel) point: the definition of the splat."""
    B, N, D, fh, fw = depth.shape
    C = features.shape[2]
    out = torch.zeros(B, z_bins, C, grid.size, grid.size, dtype=depth.dtype)
    dz = (z_max - z_min) / z_bins
    for b in range(B):
        for n in range(N):
            for d in range(D):
                for r in range(fh):
                    for c in range(fw):
                        x, y, z = (float(v) for v in points[b, n, d, r, c])
                        i = math.floor((x + grid.half_length) / grid.resolution)
                        j = math.floor((y + grid.half_length) / grid.resolution)
                        k = math.floor((z - z_min) / dz)
                        if 0 <= i < grid.size and 0 <= j < grid.size and 0 <= k < z_bins:
                            out[b, k, :, i, j] += depth[b, n, d, r, c] * features[b, n, :, r, c]
    return out


def random_problem(seed=0, B=2, N=2, D=3, fh=2, fw=3, C=4, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    grid = GridSpec(resolution=0.5, size=8)
    # points spread over +-2.6 m (some outside the 4 m map) and z over +-1.5 m (some outside [-1, 1))
    pts = (torch.rand(B, N, D, fh, fw, 3, generator=g, dtype=dtype) - 0.5) * torch.tensor([5.2, 5.2, 3.0], dtype=dtype)
    # force collisions: duplicate some points so several land in the same voxel
    pts[:, :, 1] = pts[:, :, 0] + 0.01
    depth = torch.rand(B, N, D, fh, fw, generator=g, dtype=dtype)
    feats = torch.randn(B, N, C, fh, fw, generator=g, dtype=dtype)
    return grid, pts, depth, feats


@pytest.mark.parametrize("z_bins", [1, 2])
def test_splat_matches_naive_loop(z_bins):
    grid, pts, depth, feats = random_problem()
    index = build_splat_index(pts, grid, -1.0, 1.0, z_bins)
    assert 0 < index.num_points < pts[..., 0].numel()  # some points dropped, some kept
    want = naive_splat(depth, feats, pts, grid, -1.0, 1.0, z_bins)
    got = splat(depth, feats, index)
    assert got.shape == (2, z_bins, 4, 8, 8)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(splat_cumsum(depth, feats, pts, grid, -1.0, 1.0, z_bins), want, rtol=1e-10, atol=1e-10)
    # geometric channels: mass = splat of ones; mass * z by the naive loop on z as a "feature"
    ones = torch.ones_like(feats[:, :, :1])
    mass = naive_splat(depth, ones, pts, grid, -1.0, 1.0, z_bins)[:, :, 0]
    geo = splat_geometry(depth, index)
    torch.testing.assert_close(geo[:, :, 0], mass)
    torch.testing.assert_close(geo, splat_geometry_cumsum(depth, pts, grid, -1.0, 1.0, z_bins))


def test_fast_splat_equals_cumsum_values_and_gradients():
    grid, pts, depth, feats = random_problem(seed=3, B=1, N=3, D=5, fh=3, fw=4, C=6)
    depth.requires_grad_(True)
    feats.requires_grad_(True)
    index = build_splat_index(pts, grid, -1.0, 1.0, 2)
    w = torch.randn(1, 2, 6, 8, 8, dtype=torch.float64)
    a = splat(depth, feats, index)
    ga = torch.autograd.grad((a * w).sum(), (depth, feats))
    b = splat_cumsum(depth, feats, pts, grid, -1.0, 1.0, 2)
    gb = torch.autograd.grad((b * w).sum(), (depth, feats))
    torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    for x, y in zip(ga, gb):
        torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-10)
    assert ga[0].abs().sum() > 0 and ga[1].abs().sum() > 0


def test_pixel_with_known_depth_lands_in_expected_cell():
    """All depth mass of one pixel at one bin: the feature appears exactly in the cell GridSpec predicts."""
    grid = GridSpec(resolution=0.1, size=128)
    image_size, stride = (64, 96), 16
    bins = torch.arange(1.05, 7.0, 0.5, dtype=torch.float64)  # 1.05 .. 6.55 m, off the cell edges
    fr = frustum(image_size, stride, bins)
    D, fh, fw, _ = fr.shape
    r0, c0 = 2, 3  # the feature cell whose centre is the principal point
    u0, v0 = (c0 + 0.5) * stride - 0.5, (r0 + 0.5) * stride - 0.5
    f = 80.0
    K = torch.tensor([[f, 0, u0], [0, f, v0], [0, 0, 1]], dtype=torch.float64).expand(1, 1, 3, 3)
    T = rig(1, height=0.7, y_offset=0.23)  # forward camera, optical axis along +x, 0.7 m up, 0.23 m left
    pts = frustum_to_map(fr, K, None, T)
    index = build_splat_index(pts, grid, -2.0, 2.0, 1)
    for k_bin, extra in [(6, (0, 0)), (9, (1, -1))]:
        r, c = r0 + extra[0], c0 + extra[1]
        depth = torch.zeros(1, 1, D, fh, fw, dtype=torch.float64)
        depth[0, 0, k_bin, r, c] = 1.0
        feats = torch.zeros(1, 1, 2, fh, fw, dtype=torch.float64)
        feats[0, 0, :, r, c] = torch.tensor([1.0, 3.0])
        out = splat(depth, feats, index)[0, 0]  # [2, H, W]
        d = float(bins[k_bin])
        # pinhole by hand: optical x right = -y_map, optical y down = -z_map
        u, v = (c + 0.5) * stride - 0.5, (r + 0.5) * stride - 0.5
        x_exp, y_exp, z_exp = d, 0.23 - d * (u - u0) / f, 0.7 - d * (v - v0) / f
        i_exp, j_exp = grid.xy_to_cell(torch.tensor(x_exp, dtype=torch.float64), torch.tensor(y_exp, dtype=torch.float64))
        nz = torch.nonzero(out[0])
        assert nz.tolist() == [[int(i_exp), int(j_exp)]]
        assert float(out[1, i_exp, j_exp]) == pytest.approx(3.0)
        torch.testing.assert_close(pts[0, 0, k_bin, r, c], torch.tensor([x_exp, y_exp, z_exp], dtype=torch.float64))
        geo = splat_geometry(depth, index)[0, 0]
        assert float(geo[1, i_exp, j_exp] / geo[0, i_exp, j_exp]) == pytest.approx(z_exp)


def distorted_augmented_rig(image_size, pitch_down):
    """Two 960 x 600 px plumb_bob cameras 0.9 m up, resized, cropped, flipped and rotated into
    ``image_size``: ``K [1, 2, 3, 3]``, ``dist [1, 2, 5]``, ``cam_to_map [1, 2, 4, 4]``, ``post_rot``, ``post_tran``."""
    K = torch.tensor([[300.0, 0, 470.0], [0, 299.0, 300.0], [0, 0, 1]], dtype=torch.float64).expand(1, 2, 3, 3)
    dist = torch.tensor([-0.23, 0.07, 1e-4, -2e-4, 0.0], dtype=torch.float64).expand(1, 2, 5)
    T = rig(2, height=0.9, pitch_down=pitch_down)
    aug = ImageAugmentation(resized=(98, 157), crop=(30, 34), flip=True, angle=0.05)
    pr, pt = post_transform((600, 960), image_size, aug, dtype=torch.float64)
    return K, dist, T, pr.expand(1, 2, 3, 3), pt.expand(1, 2, 3)


def test_frustum_round_trip_with_distortion_and_augmentation():
    """Projecting the lifted points back (plumb_bob + post-transform) returns the network pixels and depths."""
    image_size, stride = (64, 96), 16
    bins = torch.tensor([1.5, 3.0, 6.0], dtype=torch.float64)
    fr = frustum(image_size, stride, bins)
    K, dist, T, post_rot, post_tran = distorted_augmented_rig(image_size, pitch_down=0.3)
    pts = frustum_to_map(fr, K, dist, T, post_rot, post_tran)  # [1, 2, D, fh, fw, 3]
    cam = transform_points(invert_transform(T)[:, :, None], pts.reshape(1, 2, 1, -1, 3))[:, :, 0]
    uv, z, valid = project_points(cam, K, dist)
    assert bool(valid.all())
    uvd = torch.cat([uv, z[..., None]], -1) @ post_rot.transpose(-1, -2) + post_tran[:, :, None]
    want = fr.reshape(1, 1, -1, 3).expand_as(uvd)
    torch.testing.assert_close(uvd, want, rtol=0, atol=1e-6)
    # distortion matters: ignoring it moves the points
    pts_pinhole = frustum_to_map(fr, K, None, T, post_rot, post_tran)
    assert (pts_pinhole - pts).norm(dim=-1).max() > 0.05


def test_model_splat_index_cache_and_methods_agree():
    cfg = EncoderConfig(image_size=(64, 96), pretrained=False, feature_channels=4, fuse_channels=8, depth_min=1.0,
                        depth_max=5.0, depth_step=1.0, grid_resolution=0.25, grid_size=32, bev_width=4, head_width=4,
                        z_bins=2)
    model = build_encoder(cfg).eval()
    K = torch.tensor([[60.0, 0, 47.5], [0, 60.0, 31.5], [0, 0, 1]]).expand(1, 4, 3, 3)
    T = rig(4, dtype=torch.float32, pitch_down=0.2)
    img = torch.rand(1, 4, 3, 64, 96, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a = model(img, K, None, T)
        assert len(model._splat_cache) == 1
        idx = next(iter(model._splat_cache.values()))
        b = model(img, K, None, T.clone())  # equal values, new tensor -> cache hit
        assert len(model._splat_cache) == 1 and next(iter(model._splat_cache.values())) is idx
        T2 = T.clone()
        T2[..., 2, 3] += 0.1
        model(img, K, None, T2)
        assert len(model._splat_cache) == 2
        c = model(img, K, None, T, splat_method="cumsum")
        explicit = model(img, K, None, T, splat_index=model.build_splat_index(K, None, T))
    for key in a:
        torch.testing.assert_close(a[key], b[key])
        torch.testing.assert_close(a[key], c[key], rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(a[key], explicit[key])


# the real sample lives next to the repository (../shared) or where MONOFORCE_REAL_DATA says
MARV = __import__("monoforce.data.testing", fromlist=["real_marv_sample"]).real_marv_sample()


@pytest.mark.skipif(not (MARV / "calibration").exists(), reason="real MARV sample not available")
def test_real_marv_rig_lifts_each_camera_to_its_side():
    """The real 4-camera calibration (plumb_bob): each camera's rays go out on its own side of the map."""
    import numpy as np
    import yaml

    tr = yaml.safe_load((MARV / "calibration" / "transformations.yaml").read_text())
    names = ["camera_front", "camera_left", "camera_rear", "camera_right"]
    Ks, ds, Ts = [], [], []
    for name in names:
        info = yaml.safe_load((MARV / "calibration" / "cameras" / f"{name}.yaml").read_text())
        Ks.append(np.array(info["camera_matrix"]["data"]).reshape(3, 3))
        ds.append(np.array(info["distortion_coefficients"]["data"]))
        Ts.append(np.array([float(v) for v in tr[f"T_base_link__{name}"]["data"]]).reshape(4, 4))
        src = (int(info["image_height"]), int(info["image_width"]))
    K, dist, T = (torch.tensor(np.stack(a), dtype=torch.float64)[None] for a in (Ks, ds, Ts))
    aug = __import__("monoforce.encoder", fromlist=["sample_augmentation"]).sample_augmentation(src, (256, 416))
    pr, pt = post_transform(src, (256, 416), aug, dtype=torch.float64)
    fr = frustum((256, 416), 16, torch.tensor([2.0, 5.0], dtype=torch.float64))
    pts = frustum_to_map(fr, K, dist, T, pr.expand(1, 4, 3, 3), pt.expand(1, 4, 3))
    centre = pts[0, :, 1, 8, 13]  # 5 m along the optical axis of each camera (roughly the image centre)
    directions = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]], dtype=torch.float64)
    cos = (centre[:, :2] * directions[:, :2]).sum(-1) / centre[:, :2].norm(dim=-1)
    assert bool((cos > 0.95).all()), cos
    index = build_splat_index(pts, GridSpec(), -2.0, 2.0, 1)
    assert index.num_points > 0


def test_expected_points_lie_at_the_expected_depth_between_the_bins():
    """A ray's frustum points are affine in the depth, so the probability-weighted point is the point at
    sum_k p_k d_k, with plumb_bob distortion and an augmentation (checked against a frustum built at it)."""
    from monoforce.encoder.frustum import frustum, frustum_to_map
    from monoforce.encoder.splat import expected_points

    B, N = 1, 2
    K = torch.tensor([[60.0, 0, 47.5], [0, 60.0, 31.5], [0, 0, 1]], dtype=torch.float64).expand(B, N, 3, 3)
    dist = torch.tensor([-0.23, 0.05, 0.001, -0.001, 0.0], dtype=torch.float64).expand(B, N, 5)
    T = rig(N, pitch_down=0.2).expand(B, N, 4, 4)
    post_rot = torch.tensor([[0.9, 0.05, 0], [-0.05, 0.9, 0], [0, 0, 1]], dtype=torch.float64).expand(B, N, 3, 3)
    post_tran = torch.tensor([3.0, -2.0, 0.0], dtype=torch.float64).expand(B, N, 3)
    bins = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)
    pts = frustum_to_map(frustum((64, 96), 16, bins), K, dist, T, post_rot, post_tran)  # [B, N, 4, 4, 6, 3]
    p = torch.rand(B, N, 4, 4, 6, dtype=torch.float64)
    p = p / p.sum(2, keepdim=True)
    got = expected_points(p, pts)
    dbar = (p * bins[:, None, None]).sum(2)  # [B, N, 4, 6]
    for n in range(N):
        for r in range(4):
            for c in range(6):
                one = frustum_to_map(frustum((64, 96), 16, dbar[0, n, r, c].reshape(1)), K, dist, T, post_rot, post_tran)
                torch.testing.assert_close(got[0, n, r, c], one[0, n, 0, r, c], atol=1e-9, rtol=0)
    with pytest.raises(ShapeError, match="points_map"):
        expected_points(p, pts[..., :2])


def test_points_splat_bilinearly_with_their_mean_height():
    from monoforce.encoder.splat import splat_points_bilinear

    grid = GridSpec(0.5, 8)  # cell centres at -1.75, -1.25, ..., 1.75 m
    pts = torch.tensor([[[0.25, 0.25, 0.4],     # a cell centre: all weight in one cell
                         [0.5, 0.25, 1.0],      # halfway between two centres along x: 0.5 / 0.5
                         [9.0, 0.0, 0.3],       # outside the map: dropped
                         [0.25, 0.25, 5.0]]],   # above z_max: dropped
                       dtype=torch.float64)
    count, height = splat_points_bilinear(pts, grid, z_min=-2.0, z_max=2.0)
    i, j = grid.xy_to_cell(torch.tensor(0.25), torch.tensor(0.25))
    assert float(count.sum()) == pytest.approx(2.0)
    assert float(count[0, i, j]) == pytest.approx(1.5) and float(count[0, i + 1, j]) == pytest.approx(0.5)
    assert float(height[0, i, j]) == pytest.approx((0.4 + 0.5 * 1.0) / 1.5)
    assert float(height[0, i + 1, j]) == pytest.approx(1.0)
    assert float(height.abs().sum() - height[0, i, j].abs() - height[0, i + 1, j].abs()) == 0.0
    # differentiable in x, y (through the weights) and z
    from torch.autograd import gradcheck

    q = torch.tensor([[[0.1, -0.3, 0.2], [0.6, 0.45, -0.7]]], dtype=torch.float64, requires_grad=True)
    assert gradcheck(lambda x: splat_points_bilinear(x, grid), (q,), atol=1e-7)


def test_depth_point_channels_feed_the_bev_net_on_every_splat_path():
    """depth_point_channels: two more BEV inputs; index, cumsum and cached-trunk paths agree; a checkpoint
    rebuilds the wider BEV input."""
    from monoforce.encoder import OUTPUT_KEYS, EncoderConfig, TerrainEncoder

    cfg = dict(image_size=(64, 96), pretrained=False, feature_channels=6, fuse_channels=8, depth_min=1.0,
               depth_max=6.0, depth_step=0.5, grid_resolution=0.2, grid_size=32, bev_width=4, head_width=4,
               drop_connect_rate=0.0, freeze_backbone=True, lift_upsample=2)
    enc = build_encoder(EncoderConfig(depth_point_channels=True, **cfg)).eval()
    plain = build_encoder(EncoderConfig(**cfg))
    assert enc.bev_in_channels == plain.bev_in_channels + 2
    g = torch.Generator().manual_seed(0)
    images = torch.rand(2, 2, 3, 64, 96, generator=g)
    K = torch.tensor([[60.0, 0, 47.5], [0, 60.0, 31.5], [0, 0, 1]]).expand(2, 2, 3, 3)
    T = rig(2, pitch_down=0.25, dtype=torch.float32).expand(2, 2, 4, 4)
    with torch.no_grad():
        a = enc(images, K, None, T, return_aux=True)
        b = enc(images, K, None, T, splat_method="cumsum")
        c = enc(None, K, None, T, trunk_features=enc.trunk_features(images))
        d = TerrainEncoder.from_checkpoint(enc.checkpoint()).eval()(images, K, None, T)
    assert float(a["bev_point_count"].sum()) > 0 and a["bev_point_height"].shape == (2, 32, 32)
    for k in OUTPUT_KEYS:
        assert torch.allclose(a[k], b[k], atol=1e-5), k
        assert torch.equal(a[k], c[k]) and torch.equal(a[k], d[k]), k
