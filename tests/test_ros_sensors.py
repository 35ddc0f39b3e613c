"""Sensor message decoding corner cases, and the Terrain / Trajectory / map-frame helpers."""
import numpy as np
import pytest
import torch

import monoforce
from monoforce.errors import DataFormatError
from monoforce.ros import (
    camera_info_to_arrays, gridmap_to_arrays, image_message, image_to_array, map_frame_tf_message, path_to_arrays,
    pointcloud2_message, pointcloud2_to_array, terrain_gridmap_message, trajectory_path_message, typestore,
)
from monoforce.ros.messages import header
from monoforce.ros.transforms import interpolate_transforms, make_transform, quat_to_matrix


def test_image_encodings_and_row_padding():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    for enc in ("rgb8", "bgr8"):
        assert np.array_equal(image_to_array(image_message(img, 1.0, "cam", encoding=enc)), img)
    mono = img[..., 0]
    assert np.array_equal(image_to_array(image_message(mono, 1.0, "cam", encoding="mono8")), np.stack([mono] * 3, -1))
    # rgba8 with 3 bytes of padding per row (step > width * 4)
    Image = typestore(2).types["sensor_msgs/msg/Image"]
    rgba = np.concatenate([img, np.full((5, 7, 1), 255, np.uint8)], -1).reshape(5, 28)
    padded = np.concatenate([rgba, np.zeros((5, 3), np.uint8)], 1)
    msg = Image(header=header(1.0, "cam"), height=5, width=7, encoding="rgba8", is_bigendian=0, step=31,
                data=padded.reshape(-1))
    assert np.array_equal(image_to_array(msg), img)
    msg.encoding = "16UC1"
    with pytest.raises(DataFormatError, match="16UC1"):
        image_to_array(msg)


def test_pointcloud_organized_padded_bigendian_and_invalid_points():
    # an organized 2 x 3 cloud, big endian, 4 padding bytes per point and 8 per row
    dt = np.dtype({"names": ["x", "y", "z", "intensity"], "formats": [">f4"] * 4,
                   "offsets": [0, 4, 8, 16], "itemsize": 20})
    pts = np.zeros((2, 3), dt)
    pts["x"] = [[1, 2, np.nan], [0, 4, 5]]
    pts["y"] = [[1, 1, 1], [0, 2, 2]]
    pts["z"] = [[3, 3, 3], [0, 1, 1]]
    pts["intensity"] = [[10, 20, 30], [40, 50, 60]]
    rows = np.concatenate([pts.view(np.uint8).reshape(2, 60), np.zeros((2, 8), np.uint8)], 1)
    t = typestore(2).types
    PF = t["sensor_msgs/msg/PointField"]
    fields = [PF(name=n, offset=o, datatype=7, count=1) for n, o in zip("xyz", (0, 4, 8))]
    fields.append(PF(name="intensity", offset=16, datatype=7, count=1))
    msg = t["sensor_msgs/msg/PointCloud2"](header=header(1.0, "os_sensor"), height=2, width=3, fields=fields,
                                           is_bigendian=True, point_step=20, row_step=68, data=rows.reshape(-1),
                                           is_dense=False)
    out = pointcloud2_to_array(msg)
    assert out["x"].tolist() == [1, 2, 4, 5] and out["intensity"].tolist() == [10, 20, 50, 60]
    assert out.dtype["x"] == np.float32 and len(pointcloud2_to_array(msg, drop_invalid=False)) == 6
    # our own writer round-trips every field, incl. integer ones
    c = np.zeros(4, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("ring", "<u2"), ("t", "<u4")])
    c["x"], c["ring"], c["t"] = [1, 2, 3, 4], [0, 1, 2, 63], [7, 8, 9, 2**31]
    back = pointcloud2_to_array(pointcloud2_message(c, 1.0, "os_sensor"))
    assert back.dtype.names == c.dtype.names and all(np.array_equal(back[f], c[f]) for f in c.dtype.names)


def test_camera_info_models():
    from monoforce.ros import camera_info_message

    K = np.array([[100.0, 0, 50], [0, 101, 40], [0, 0, 1]])
    for v in (1, 2):
        msg = camera_info_message(K, [0.1, -0.01, 0, 0, 0.001], 100, 80, 1.0, "cam", ros_version=v)
        K2, D, w, h = camera_info_to_arrays(msg)
        assert np.allclose(K2, K) and np.allclose(D, [0.1, -0.01, 0, 0, 0.001]) and (w, h) == (100, 80)
    msg.distortion_model = "equidistant"
    with pytest.raises(DataFormatError, match="equidistant"):
        camera_info_to_arrays(msg)


def test_terrain_and_rollout_helpers():
    robot = monoforce.Robot.preset("marv")
    terrain = monoforce.Terrain.flat(batch=2, size=16, resolution=0.1, friction=0.7)
    controls = torch.zeros(2, 10, 2)
    controls[..., 0] = 0.5
    traj = monoforce.simulate(robot, terrain, controls, dt=0.01)
    g = terrain_gridmap_message(terrain, 1, geometric_height=torch.full((16, 16), 0.2), stamp=5.0)
    maps, res, _ = gridmap_to_arrays(g)
    assert res == pytest.approx(0.1) and g.header.frame_id == "monoforce_map"
    assert np.allclose(maps["friction"], 0.7) and np.allclose(maps["geometric_height"], 0.2)
    assert np.allclose(maps["stiffness"], terrain.stiffness[1].numpy())
    p = trajectory_path_message(traj, 1, stamp=5.0)
    x, R, ns, _ = path_to_arrays(p)
    assert len(x) == 11 and ns[0] == 5_000_000_000 and abs(int(ns[-1]) - 5_100_000_000) <= 1
    assert np.allclose(x[1:], traj.x[1].numpy(), atol=1e-6) and np.allclose(R[1:], traj.R[1].numpy(), atol=1e-5)


def test_map_frame_drops_roll_and_pitch():
    R = quat_to_matrix([0.1, 0.05, 0.3, 0.9])
    T = make_transform(R, [1.0, 2.0, 3.0])
    tr = map_frame_tf_message(T, 5.0, "odom").transforms[0]
    assert (tr.header.frame_id, tr.child_frame_id) == ("odom", "monoforce_map")
    q = tr.transform.rotation
    Rm = quat_to_matrix([q.x, q.y, q.z, q.w])
    assert np.allclose(Rm[:, 2], [0, 0, 1])  # z up
    heading = R[:2, 0] / np.linalg.norm(R[:2, 0])
    assert np.allclose(Rm[:2, 0], heading)  # x along the projected heading
    assert (tr.transform.translation.x, tr.transform.translation.z) == (1.0, 3.0)


def test_interpolate_transforms_midpoint():
    T0 = make_transform(np.eye(3), [0, 0, 0])
    T1 = make_transform(quat_to_matrix([0, 0, np.sin(0.5), np.cos(0.5)]), [2, 0, 0])  # yaw 1 rad
    T, valid = interpolate_transforms([0, 10], np.stack([T0, T1]), [5, 11])
    assert np.allclose(T[0, :3, 3], [1, 0, 0]) and np.isclose(np.arctan2(T[0, 1, 0], T[0, 0, 0]), 0.5)
    assert valid.tolist() == [True, False]
