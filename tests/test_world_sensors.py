"""Sensors: camera model consistent with monoforce.geometry, lidar on the visible surface, material look."""
import math

import numpy as np
import pytest
import torch

from monoforce.geometry import invert_transform, project_points, transform_points
from monoforce.world import (LidarConfig, SceneConfig, default_rig, lidar_scan, make_world, raycast, render_cameras,
                             uniform_world)
from monoforce.world.materials import GRASS, MUD, ROCK, SOIL


def _pose(z):
    T = torch.eye(4)
    T[2, 3] = z
    return T


def test_rig_is_the_real_marv_calibration_scaled():
    rig = default_rig((256, 416))
    assert rig.names == ["camera_left", "camera_front", "camera_right", "camera_rear"]
    front = rig.cameras[1]
    assert (front.height, front.width) == (256, 416)
    assert front.K[0, 0] == pytest.approx(1179.41625 * 416 / 1920, rel=1e-5)
    assert front.K[1, 2] == pytest.approx((596.74537 + 0.5) * 256 / 1200 - 0.5, rel=1e-5)
    assert front.dist[0] == pytest.approx(-0.226817)
    # optical axis of the front camera looks along base_link +x, 0.285 m ahead, 0.207 m up
    R = front.T_base_camera[:3, :3]
    assert torch.allclose(R @ torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0]), atol=1e-3)
    assert torch.allclose(front.T_base_camera[:3, 3], torch.tensor([0.285, 0.0, 0.207]), atol=1e-6)
    Rl = rig.T_base_lidar[:3, :3]
    assert torch.allclose(Rl @ Rl.T, torch.eye(3), atol=1e-5)  # re-orthonormalized (sample rounds to 0.707)
    assert rig.T_base_lidar[2, 3] == pytest.approx(0.408)


def test_known_point_projects_to_the_right_pixel():
    rig = default_rig((120, 192))
    front = rig.cameras[1]
    T = _pose(0.5)
    # a point 10 m straight ahead of the front camera's optical centre lies on its principal point
    cam_c = (T @ front.T_base_camera)[:3, 3]
    uv, z, ok = front.project(torch.stack([cam_c + torch.tensor([10.0, 0, 0])]), T)
    assert bool(ok[0]) and float(z[0]) == pytest.approx(10.0, abs=1e-4)
    assert torch.allclose(uv[0], front.K[:2, 2], atol=1e-3)
    # every pixel's ray, taken to 7 m depth, projects back to that pixel through geometry.project_points
    for cam in rig.cameras:
        d = cam.rays()
        pts = d * (7.0 / d[:, 2:3])
        uv, _, val = project_points(pts, cam.K, cam.dist)
        v, u = torch.meshgrid(torch.arange(cam.height), torch.arange(cam.width), indexing="ij")
        want = torch.stack([u.flatten(), v.flatten()], -1).float()
        assert bool(val.all())
        assert float((uv - want).abs().max()) < 0.05, cam.name
    # and a rendered hit point lands on its pixel: cast the front camera's centre-column rays at the ground
    w = uniform_world(SOIL, size=256)
    uvs = torch.tensor([[96.0, 100.0], [20.0, 110.0], [180.0, 90.0]])
    from monoforce.geometry import pixel_rays

    Twc = T @ front.T_base_camera
    dc = pixel_rays(uvs, front.K, front.dist)
    dc = dc / dc.norm(dim=-1, keepdim=True)
    dw = dc @ Twc[:3, :3].T
    t = raycast(w, Twc[:3, 3].expand_as(dw), dw)
    hit = Twc[:3, 3] + t[:, None] * dw
    assert torch.allclose(hit[:, 2], torch.zeros(3), atol=2e-3)  # on the flat ground
    uv, _, ok = front.project(hit, T)
    assert bool(ok.all()) and float((uv - uvs).abs().max()) < 0.05


def _bare_hills():
    cfg = SceneConfig(grass_cover=0.0, bush_density=0.0, mud_cover=0.0, rock_density=0.0, log_density=0.0,
                      wall_density=0.0, hill_amplitude=0.5, ditches=0)
    return make_world("mixed", seed=5, size=256, config=cfg)


def test_lidar_points_lie_on_the_visible_surface():
    w = _bare_hills()
    T = _pose(float(w.support_height[127:129, 127:129].mean()) + 0.3)
    cfg = LidarConfig(beams=16, azimuths=256, range_noise=0.02, dropout=0.0)
    cloud = lidar_scan(w, T, config=cfg, seed=0)
    assert cloud.dtype.names[:4] == ("x", "y", "z", "intensity")
    p_l = torch.from_numpy(np.stack([cloud["x"], cloud["y"], cloud["z"]], -1))
    p_w = transform_points(T @ default_rig().T_base_lidar, p_l)
    h = w.lookup("visible_height", p_w[:, 0], p_w[:, 1])
    err = (p_w[:, 2] - h).abs()
    assert len(cloud) > 0.4 * 16 * 256  # the lower half of the beams hits the ground
    assert float(err.median()) < 0.02
    assert float(torch.quantile(err, 0.99)) < 0.1  # range noise 2 cm along slanted rays
    # and the range noise is there: not exactly on the surface
    assert float(err.mean()) > 1e-3


def test_lidar_partly_penetrates_vegetation():
    w = uniform_world(GRASS, size=256, vegetation_height=0.5)
    T = _pose(0.9)
    cloud = lidar_scan(w, T, config=LidarConfig(beams=16, azimuths=256, range_noise=0.005), seed=1)
    p_l = torch.from_numpy(np.stack([cloud["x"], cloud["y"], cloud["z"]], -1))
    p_w = transform_points(T @ default_rig().T_base_lidar, p_l)
    top = w.lookup("visible_height", p_w[:, 0], p_w[:, 1])
    on_top = ((p_w[:, 2] - top).abs() < 0.03).float().mean()
    at_ground = (p_w[:, 2].abs() < 0.03).float().mean()
    assert 0.2 < float(on_top) < 0.8
    assert float(at_ground) > 0.1  # some beams reach the support
    assert float(p_w[:, 2].min()) > -0.05  # nothing below the support


def _ground_patch(material, seed=0):
    w = uniform_world(material, size=256, vegetation_height=0.35, seed=seed)
    rig = default_rig((96, 156))
    img = render_cameras(w, _pose(0.75), rig, seed=seed)["camera_front"]
    return img[60:, :].reshape(-1, 3).astype(np.float64) / 255.0  # lower part: the ground near the robot


def test_images_differ_by_material_and_are_textured():
    patches = {m: _ground_patch(m) for m in (SOIL, GRASS, MUD, ROCK)}
    means = {m: p.mean(0) for m, p in patches.items()}
    keys = list(patches)
    for i in range(len(keys)):
        for j in range(i + 1, len(keys)):
            assert np.linalg.norm(means[keys[i]] - means[keys[j]]) > 0.04, (keys[i], keys[j])
    for m, p in patches.items():
        lum = p.mean(1)
        assert lum.std() > 0.015, m  # not a flat colour
    # grass is much more textured than mud
    assert patches[GRASS].mean(1).std() > 1.5 * patches[MUD].mean(1).std()
    # green dominates on grass, not on rock
    assert means[GRASS][1] > means[GRASS][0] and means[GRASS][1] > means[GRASS][2]
    assert abs(means[ROCK][0] - means[ROCK][1]) < 0.05


def test_render_is_deterministic_and_has_sky():
    w = uniform_world(SOIL, size=128)
    rig = default_rig((48, 78))
    a = render_cameras(w, _pose(0.5), rig, seed=3)
    b = render_cameras(w, _pose(0.5), rig, seed=3)
    for k in a:
        assert a[k].dtype == np.uint8 and a[k].shape == (48, 78, 3)
        assert np.array_equal(a[k], b[k])
    top = a["camera_front"][:8].reshape(-1, 3).mean(0)
    assert top[2] > top[0]  # blue sky above the horizon


def test_rig_is_read_by_the_dataset_calibration_readers_and_scales_like_them():
    """load_rig reads through monoforce.data.format (one calibration reader, one intrinsics rescaling)."""
    from importlib import resources
    from pathlib import Path

    from monoforce.data.format import read_camera_info, read_transformations

    folder = Path(str(resources.files("monoforce") / "assets" / "world" / "marv_calibration"))
    tfs = read_transformations(folder / "transformations.yaml")
    native, small = default_rig(None), default_rig((120, 192))
    for cam, cam_small in zip(native.cameras, small.cameras):
        cal = read_camera_info(folder / "cameras" / f"{cam.name}.yaml", tfs[cam.name], cam.name)
        assert (cam.width, cam.height) == (cal.width, cal.height)
        assert np.allclose(cam.K.numpy(), cal.K) and np.allclose(cam.T_base_camera.numpy(), cal.T_base_camera, atol=1e-6)
        res = cal.resized(192, 120)
        assert (cam_small.width, cam_small.height) == (192, 120)
        assert np.allclose(cam_small.K.numpy(), res.K, rtol=1e-6)
        assert np.allclose(cam.scaled(120, 192).K.numpy(), res.K, rtol=1e-6)
        # pixel-centre convention: the image centre stays the image centre
        assert np.isclose((res.K[0, 2] + 0.5) / 192, (cal.K[0, 2] + 0.5) / cal.width)
