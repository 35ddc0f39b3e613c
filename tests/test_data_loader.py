"""Loader and Dataset behaviour: pose interpolation, map frame, future trajectory, controls, truth, collate."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from monoforce.data import MonoforceDataset, collate_samples, load_sequence
from monoforce.data.testing import rpy_matrix, write_toy_sequence
from monoforce.errors import CalibrationError
from monoforce.geometry import GridSpec, exp_so3, log_so3, rotation_angle


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("loader")


@pytest.fixture(scope="module")
def toy(root):
    return write_toy_sequence(root / "plain", frames=4)


def test_pose_interpolation_linear_position_and_slerp(toy):
    seq = load_sequence(toy)
    R0 = rpy_matrix(0.1, -0.2, 0.3)
    R1 = rpy_matrix(-0.2, 0.25, 1.4)
    T = np.tile(np.eye(4), (2, 1, 1))
    T[0, :3, :3], T[1, :3, :3] = R0, R1
    T[0, :3, 3], T[1, :3, 3] = [0, 0, 0], [1.0, -2.0, 0.5]
    seq.pose_stamps, seq.T_world_base = np.array([10.0, 12.0]), T
    out, valid = seq.pose_at([9.9, 10.0, 10.5, 11.0, 12.0, 12.1])
    assert valid.tolist() == [False, True, True, True, True, False]
    np.testing.assert_allclose(out[2, :3, 3], [0.25, -0.5, 0.125], atol=1e-12)
    np.testing.assert_allclose(out[1], T[0], atol=1e-12)
    np.testing.assert_allclose(out[4], T[1], atol=1e-12)
    # slerp: constant angular velocity along the geodesic
    phi = log_so3(torch.tensor(R0.T @ R1))
    want = R0 @ exp_so3(0.25 * phi).numpy()
    np.testing.assert_allclose(out[2, :3, :3], want, atol=1e-10)
    a01 = rotation_angle(torch.tensor(R0.T @ out[2, :3, :3])).item()
    a12 = rotation_angle(torch.tensor(out[2, :3, :3].T @ out[3, :3, :3])).item()
    assert abs(a01 - a12) < 1e-9 and abs(4 * a01 - rotation_angle(torch.tensor(R0.T @ R1)).item()) < 1e-9
    np.testing.assert_allclose(out[3, :3, :3] @ out[3, :3, :3].T, np.eye(3), atol=1e-12)


def test_future_trajectory_only_at_recorded_stamps(root):
    p = write_toy_sequence(root / "yawed", frames=4, yaw=np.pi / 2, pitch=0.15, roll=-0.1, pose_frames=12)
    ds = MonoforceDataset(p, horizon=1.0, load_images=False, heightmap=None)
    s = ds[0]
    assert s.has_pose and s.has_trajectory
    np.testing.assert_allclose(s.traj_t.numpy(), np.arange(11) / 10.0, atol=1e-5)
    # straight at 0.5 m/s along the heading: map frame x forward, no lateral/vertical motion
    np.testing.assert_allclose(s.traj_x.numpy(), np.stack([0.5 * s.traj_t.numpy(), 0 * s.traj_t.numpy(),
                                                            0 * s.traj_t.numpy()], -1), atol=1e-5)
    # map frame keeps roll and pitch: traj_R[0] == base_to_map rotation == Ry(pitch) Rx(roll)
    np.testing.assert_allclose(s.traj_R[0].numpy(), rpy_matrix(-0.1, 0.15, 0.0), atol=1e-5)
    np.testing.assert_allclose(s.base_to_map[:3, :3].numpy(), rpy_matrix(-0.1, 0.15, 0.0), atol=1e-5)
    # near the end of the recording the trajectory is shorter, never padded
    s3 = ds[3]
    assert len(s3.traj_t) == 12 - 3 and abs(s3.traj_t[-1].item() - 0.8) < 1e-5
    # frame at the last pose: only t = 0 is known -> no trajectory, but a valid sample
    p2 = write_toy_sequence(root / "short", frames=3, pose_frames=3)
    s_last = MonoforceDataset(p2, horizon=1.0, load_images=False, heightmap=None)[2]
    assert s_last.has_pose and not s_last.has_trajectory and len(s_last.traj_t) == 1


def test_controls_window_not_zero_filled(root):
    p = write_toy_sequence(root / "ctrl", frames=4, pose_frames=8)  # controls at 20 Hz for 0.8 s
    ds = MonoforceDataset(p, horizon=1.0, load_images=False, heightmap=None)
    s0 = ds[0]
    np.testing.assert_allclose(s0.control_t.numpy(), np.arange(16) / 20.0, atol=1e-5)
    np.testing.assert_allclose(s0.controls[:, 0].numpy(), 0.5 + 0.01 * np.arange(16), atol=1e-5)
    s2 = ds[2]  # the command in effect at t = 0 is carried with control_t < 0
    assert abs(s2.control_t[0].item() + 0.05) < 1e-5 and s2.control_t[-1].item() <= 0.55 + 1e-5
    assert len(s2.control_t) == 16 - 4 + 1
    p3 = write_toy_sequence(root / "noctrl", frames=2, with_controls=False)
    s = MonoforceDataset(p3, load_images=False, heightmap=None)[0]
    assert not s.has_controls and s.controls is None and s.control_t is None


def test_truth_resampled_into_the_yawed_map_frame(root):
    # heading +y in the world: map +x = world +y, map +y = world -x
    p = write_toy_sequence(root / "truth", frames=1, yaw=np.pi / 2, start=(1.0, 0.0), height=0.3)
    grid = GridSpec(0.1, 64)
    s = MonoforceDataset(p, grid=grid, load_images=False, heightmap=None)[0]
    assert s.has_truth and set(s.truth) >= {"support_height", "visible_height", "material", "friction", "valid"}
    xm, ym = grid.meshgrid(dtype=torch.float64)
    xw = 1.0 - ym
    yw = xm
    want = torch.where(xw > 0, 0.2 * xw, 0.0) - 0.3
    away_from_kink = (xw - 0.0).abs() > 0.15
    assert bool(s.truth["valid"].all())
    err = (s.truth["support_height"].double() - want).abs()[away_from_kink]
    assert err.max() < 1e-4
    grass = (yw > 2.0)
    edge = (yw - 2.0).abs() < 0.15
    assert bool((s.truth["material"].bool() == grass)[~edge].all())
    assert s.truth["material"].dtype == torch.long
    # visible - support = 0.4 m on the grass strip, 0 elsewhere
    d = (s.truth["visible_height"] - s.truth["support_height"]).double()
    assert (d[grass & ~edge] - 0.4).abs().max() < 1e-4 and d[~grass & ~edge].abs().max() < 1e-4


def test_lidar_heightmap_through_the_dataset_is_in_the_map_frame(root):
    # flat world seen from a pitched and rolled robot: the map frame must be level
    p = write_toy_sequence(root / "tilted", frames=1, slope=0.0, pitch=0.2, roll=0.1, height=0.3)
    s = MonoforceDataset(p, load_images=False)[0]
    h = s.hm_geom[s.hm_geom_mask]
    assert s.hm_geom_mask.sum() > 1000
    assert (h + 0.3).abs().max() < 1e-3
    # robot's own box is empty
    c = GridSpec().xy_to_cell(torch.tensor(0.0), torch.tensor(0.0))
    assert not bool(s.hm_geom_mask[c[0], c[1]])
    # ramp along world +x only, robot heading +x at the world origin: hm rises along i, not j
    p = write_toy_sequence(root / "ramp", frames=1, slope=0.2, start=(0.0, 0.0), height=0.3)
    s = MonoforceDataset(p, load_images=False)[0]
    grid = GridSpec()
    x, y = grid.meshgrid()
    m = s.hm_geom_mask
    up = m & (x > 0.1)
    flat = m & (x < -0.1)
    # "max" statistic: the highest point of a cell lies within half a cell uphill of its centre
    assert ((s.hm_geom - (0.2 * x - 0.3))[up]).abs().max() < 0.2 * 0.05 + 1e-3
    assert (s.hm_geom[flat] + 0.3).abs().max() < 1e-3


def test_images_resize_and_camera_subset(toy):
    ds = MonoforceDataset(toy, image_size=(20, 32), cameras=["camera_left"], heightmap=None)
    s = ds[1]
    assert s.images.shape == (1, 3, 20, 32) and s.camera_names == ["camera_left"]
    assert 0.0 <= s.images.min() and s.images.max() <= 1.0 and s.images.dtype == torch.float32
    full = MonoforceDataset(toy, heightmap=None)[1]
    assert full.images.shape == (2, 3, 40, 64)
    assert abs(s.intrinsics[0, 0, 0].item() - full.intrinsics[1, 0, 0].item() / 2) < 1e-5
    assert abs(s.intrinsics[0, 0, 2].item() - ((full.intrinsics[1, 0, 2].item() + 0.5) / 2 - 0.5)) < 1e-5
    np.testing.assert_allclose(s.cam_to_base[0].numpy(), full.cam_to_base[1].numpy())
    with pytest.raises(CalibrationError, match="camera_rear"):
        MonoforceDataset(toy, cameras=["camera_rear"])


def test_collate_pads_with_masks(root):
    p = write_toy_sequence(root / "coll", frames=4, pose_frames=6)
    ds = MonoforceDataset(p, horizon=1.0)
    batch = collate_samples([ds[0], ds[3], ds[5 - 4]])
    assert batch["images"].shape == (3, 2, 3, 40, 64)
    assert batch["traj_valid"].sum(1).tolist() == [6, 3, 5]
    assert batch["traj_x"].shape == (3, 6, 3) and batch["traj_R"].shape == (3, 6, 3, 3)
    assert torch.equal(batch["traj_R"][1, 3:], torch.eye(3).repeat(3, 1, 1))
    assert batch["hm_geom"].shape == (3, 128, 128) and batch["hm_geom_mask"].dtype == torch.bool
    assert isinstance(batch["cloud"], list) and batch["cloud"][0].shape[1] == 3
    assert batch["has_truth"].all() and batch["truth"]["support_height"].shape == (3, 128, 128)
    assert not batch["has_labels"].any() and not batch["hm_terrain_mask"].any()
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate_samples)
    assert next(iter(loader))["intrinsics"].shape == (2, 2, 3, 3)


def test_heightmap_cache(root, tmp_path):
    p = write_toy_sequence(root / "cache", frames=1)
    ds = MonoforceDataset(p, load_images=False, cache_dir=tmp_path / "cache")
    a = ds[0]
    assert len(list((tmp_path / "cache").rglob("*.pt"))) == 1
    b = ds[0]
    assert torch.equal(a.hm_geom, b.hm_geom) and torch.equal(a.hm_geom_mask, b.hm_geom_mask)


def test_root_folder_expands_and_workers_can_load(root):
    write_toy_sequence(root / "many" / "a", frames=2)
    write_toy_sequence(root / "many" / "b", frames=3)
    ds = MonoforceDataset(root / "many", load_images=False)
    assert len(ds.sequences) == 2 and len(ds) == 5
    import pickle

    ds2 = pickle.loads(pickle.dumps(ds))  # DataLoader workers get a copy
    assert torch.equal(ds2[4].hm_geom, ds[4].hm_geom)


def test_lidar_only_frames_load_without_images(tmp_path):
    """``world generate --image-every k`` writes scans every frame but images only every k-th."""
    import numpy as np

    from monoforce.data import MonoforceDataset, load_sequence
    from monoforce.data.format import SequenceWriter
    from monoforce.data.testing import T_BASE_LIDAR, toy_cameras, toy_cloud, toy_poses

    cams = toy_cameras(16, 10)
    stamps = 10.0 + np.arange(4) / 10.0
    T = toy_poses(stamps)
    w = SequenceWriter(tmp_path / "s", robot="marv", cameras=cams, T_base_lidar=T_BASE_LIDAR)
    for k in range(4):
        imgs = {c.name: np.zeros((c.height, c.width, 3), np.uint8) for c in cams} if k % 2 == 0 else {}
        w.add_frame(stamps[k], imgs, toy_cloud(T[k], n=500, seed=k))
    w.write_base_poses(stamps, T)
    w.close()
    seq = load_sequence(tmp_path / "s")
    assert [seq.has_images(k) for k in range(4)] == [True, False, True, False]
    ds = MonoforceDataset([tmp_path / "s"], horizon=0.2)
    assert ds[0].images is not None and ds[1].images is None
