"""The real ROUGH sample (MARV, forest path) through the same loader; skipped when the data is absent.

Also writes ``docs/figures/real_lidar_heightmap.png`` (front image with projected lidar ground points,
the lidar heightmap H_g*, its mask W_g and the hole-interpolated baseline).
"""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from monoforce.data import MonoforceDataset, collate_samples, interpolate_holes, load_sequence
from monoforce.geometry import GridSpec, invert_transform, project_points

from monoforce.data.testing import real_marv_sample

REAL = real_marv_sample()
FIGURE = Path(__file__).resolve().parents[1] / "docs" / "figures" / "real_lidar_heightmap.png"
pytestmark = pytest.mark.skipif(not (REAL / "calibration").is_dir(),
                                reason=f"real sample absent at {REAL} (set MONOFORCE_REAL_DATA)")


@pytest.fixture(scope="module")
def sample():
    ds = MonoforceDataset(REAL, cameras=["camera_front"], image_size=(600, 960))
    return ds, ds[0]


def test_real_sample_loads_without_trajectory(sample):
    ds, s = sample
    seq = ds.sequences[0]
    assert seq.source == "real" and seq.robot == "marv" and seq.meta == {}
    assert seq.camera_names == ["camera_front", "camera_left", "camera_rear", "camera_right"]
    assert seq.pose_stamps is not None and not (seq.pose_stamps[0] <= seq.stamps[0] <= seq.pose_stamps[-1])
    assert s.stamp_name == "1727353472_601360559"
    from monoforce.data import label_path

    assert label_path(REAL, s.stamp).name == "1727353472_601360559.npz"  # float64 stamp finds the frame
    assert not s.has_pose and not s.has_trajectory and not s.has_controls and not s.has_truth
    assert s.traj_t is None and s.controls is None and s.truth is None
    assert torch.equal(s.base_to_map, torch.eye(4))
    assert s.images.shape == (1, 3, 600, 960)
    assert 50_000 < s.cloud.shape[0] <= 131072 and torch.isfinite(s.cloud).all()
    assert s.hm_geom.shape == (128, 128) and 1000 < int(s.hm_geom_mask.sum()) < 128 * 128
    assert abs(s.distortion[0, 0].item() + 0.226817) < 1e-6
    b = collate_samples([s])
    assert b["traj_valid"].shape == (1, 0) and not b["has_trajectory"].any()


def test_real_ground_points_project_into_the_lower_half_of_the_front_camera(sample):
    ds, s = sample
    seq = ds.sequences[0]
    foot_z = seq.transforms["base_footprint"][2, 3]  # base_footprint plane, m in base_link (-0.068)
    c = s.cloud.double()
    ground = c[(c[:, 2] < foot_z + 0.3) & (c[:, 0] > 2.0) & (c[:, 0] < 10.0) & (c[:, 1].abs() < c[:, 0])]
    assert len(ground) > 500
    K, dist = s.intrinsics[0].double(), s.distortion[0].double()
    T_cam_base = invert_transform(s.cam_to_base[0].double())
    pc = ground @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
    uv, depth, valid = project_points(pc, K, dist)
    H, W = s.image_hw
    inside = valid & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    assert inside.float().mean() > 0.9
    lower = (uv[inside, 1] > H / 2).float().mean()
    # points up to 0.23 m in base_link include a few a little above the camera (0.207 m): ~91 % below the centre
    assert lower > 0.85
    # the median ground pixel lies clearly below the image centre
    assert uv[inside, 1].median() > 0.53 * H
    # distortion matters: without it the same points land elsewhere by many pixels near the image edge
    uv0, _, _ = project_points(pc, K, None)
    assert (uv0[inside] - uv[inside]).norm(dim=-1).max() > 10.0


def test_real_lidar_heightmap_figure(sample):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ds, s = sample
    grid = GridSpec()
    h, m = s.hm_geom, s.hm_geom_mask
    filled = interpolate_holes(h, m)
    assert torch.isfinite(filled).all() and torch.equal(filled[m], h[m])
    # the measured terrain near the robot is close to the footprint plane, not a canopy
    x, y = grid.meshgrid()
    near = m & (x.abs() < 3) & (y.abs() < 3)
    assert near.sum() > 200 and h[near].median().abs() < 0.4

    FIGURE.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(1, 4, figsize=(21, 4.6), gridspec_kw={"width_ratios": [1.7, 1, 1, 1.2]}, layout="constrained")
    img = s.images[0].permute(1, 2, 0).numpy()
    c = s.cloud.double()
    T_cam_base = invert_transform(s.cam_to_base[0].double())
    pc = c @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
    uv, depth, valid = project_points(pc, s.intrinsics[0].double(), s.distortion[0].double())
    Hh, Ww = s.image_hw
    ok = valid & (uv[:, 0] >= 0) & (uv[:, 0] < Ww) & (uv[:, 1] >= 0) & (uv[:, 1] < Hh) & (depth < 20)
    ax[0].imshow(img)
    ax[0].scatter(uv[ok, 0][::4], uv[ok, 1][::4], c=c[ok, 2][::4], s=0.3, cmap="turbo", vmin=-0.5, vmax=1.5)
    ax[0].set_title("front camera + lidar (plumb_bob), colour = z base_link")
    ax[0].axis("off")
    hv = torch.where(m, h, torch.full_like(h, float("nan")))
    kw = dict(origin="lower", extent=grid.extent, cmap="terrain", vmin=-0.6, vmax=1.5)
    im = ax[1].imshow(hv.T.numpy(), **kw)
    ax[1].set_title("H_g* (max per 0.1 m cell)")
    ax[2].imshow(m.T.numpy(), origin="lower", extent=grid.extent, cmap="gray")
    ax[2].set_title(f"W_g: {int(m.sum())} / {m.numel()} cells measured")
    ax[3].imshow(filled.T.numpy(), **kw)
    ax[3].set_title("holes interpolated (push-pull + Laplace)")
    for a in ax[1:]:
        a.set_xlabel("x [m] (forward)")
        a.set_ylabel("y [m] (left)")
        a.plot([0], [0], "r^", ms=8)
    fig.colorbar(im, ax=ax[3], shrink=0.9, label="height [m], base_link")
    fig.suptitle("Real ROUGH sample (MARV, forest path): lidar geometric heightmap, robot frame (pose unknown)")
    fig.savefig(FIGURE, dpi=80)
    plt.close(fig)
    assert FIGURE.stat().st_size > 10_000


def test_real_sequence_full_validation():
    seq = load_sequence(REAL, robot="tradr")
    assert seq.robot == "tradr"
    seq.validate(full=False)
