"""A small synthetic recording (ROS 1 or ROS 2 bag) with known content, for tests and demos.

Two cameras (``camera_front`` rgb8 ``Image``, ``camera_left`` png ``CompressedImage``
on ROS 2 / bgr8 ``Image`` on ROS 1), camera infos, an Ouster-like lidar
``PointCloud2`` in ``os_sensor``, base poses as ``nav_msgs/Odometry`` or as
``/tf`` ``odom -> base_link``, extrinsics on ``/tf_static`` and cmd_vel
(``TwistStamped`` on ROS 2, ``Twist`` on ROS 1). :func:`write_synthetic_bag`
returns everything it wrote so an import can be checked against it.
"""
from __future__ import annotations

import numpy as np

from .bag import BagWriter
from .messages import (
    camera_info_message, compressed_image_message, image_message, odometry_message, pointcloud2_message,
    tf_message, twist_message,
)
from .transforms import make_transform

#: topics of the synthetic bag, as an import config
SYNTHETIC_CONFIG = {
    "robot": "marv",
    "base_frame": "base_link",
    "cloud": "/points",
    "cameras": [
        {"name": "camera_front", "image": "/camera_front/image_color", "info": "/camera_front/camera_info"},
        {"name": "camera_left", "image": "/camera_left/image_color", "info": "/camera_left/camera_info"},
    ],
    "odometry": "/odom",
    "tf": "/tf",
    "tf_static": "/tf_static",
    "cmd_vel": "/cmd_vel",
    "sync": {"max_image_offset": 0.03},
}

# optical frame (z forward, x right, y down) of a camera looking along base +x / +y
_R_FRONT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
_R_LEFT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _yaw(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def write_synthetic_bag(path, version: int = 2, poses: str = "odometry", storage: str = "sqlite3",
                        num_scans: int = 5, seed: int = 0, width: int = 32, height: int = 24) -> dict:
    """Write the synthetic bag to ``path`` and return its content.

    Args:
        path: ROS 2 folder or ROS 1 ``.bag`` file.
        version: 1 or 2.
        poses: ``"odometry"`` (``/odom``) or ``"tf"`` (``/tf`` odom -> base_link only).
        num_scans: lidar scans at 10 Hz; one more scan at the end has no images near it
            (a frame the importer must skip).
    Returns:
        dict with ``t0_ns``, ``scan_ns [S]``, ``clouds`` (list of structured arrays), ``images``
        ``{camera: (stamps_ns [S], uint8 [S, H, W, 3])}``, ``K {camera: [3,3]}``, ``dist``, ``T_base``
        ``{frame: T_base_frame}``, ``pose_ns``, ``T_world_base [P,4,4]``, ``cmd_ns``, ``cmd [C,2]``, ``config``.
    """
    rng = np.random.default_rng(seed)
    v = version
    t0 = 1_700_000_000 * 1_000_000_000 + 123_456_789
    scan_ns = t0 + np.arange(num_scans + 1, dtype=np.int64) * 100_000_000
    offsets = {"camera_front": 10_000_000, "camera_left": -20_000_000}  # within the 30 ms tolerance
    frames = {"camera_front": "camera_front_optical_frame", "camera_left": "camera_left_optical_frame"}
    T_base = {
        "os_sensor": make_transform(_yaw(0.3), [0.1, 0.0, 0.5]),
        "camera_front_optical_frame": make_transform(_R_FRONT, [0.3, 0.0, 0.2]),
        "camera_left_optical_frame": make_transform(_R_LEFT, [0.0, 0.15, 0.2]),
        "base_footprint": make_transform(None, [0.0, 0.0, -0.07]),
    }
    K = {"camera_front": np.array([[30.0, 0, 15.5], [0, 31.0, 11.5], [0, 0, 1]]),
         "camera_left": np.array([[28.0, 0, 16.0], [0, 28.5, 12.0], [0, 0, 1]])}
    dist = {"camera_front": np.array([-0.2, 0.05, 1e-4, -1e-4, 0.0]), "camera_left": np.zeros(5)}
    out = {"t0_ns": t0, "scan_ns": scan_ns[:num_scans], "clouds": [], "images": {}, "K": K, "dist": dist,
           "T_base": T_base, "frames": frames, "config": SYNTHETIC_CONFIG}

    with BagWriter(path, version=v, storage=storage) as bag:
        static = [(t0, "base_link", f, T) for f, T in T_base.items()]
        bag.write("/tf_static", tf_message(static, ros_version=v), stamp=t0)
        for cam in K:
            bag.write(f"/{cam}/camera_info",
                      camera_info_message(K[cam], dist[cam], width, height, t0, frames[cam], ros_version=v))
        out["pose_ns"], out["T_world_base"] = _write_poses(bag, v, poses, t0, num_scans)
        out["cmd_ns"], out["cmd"] = _write_controls(bag, v, t0, num_scans)
        for cam, off in offsets.items():
            out["images"][cam] = _write_images(bag, v, rng, cam, frames[cam], scan_ns[:num_scans] + off, width, height)
        out["clouds"] = _write_clouds(bag, v, rng, scan_ns, num_scans)
    return out


def _write_poses(bag, v: int, poses: str, t0: int, num_scans: int):
    """Base poses at 50 Hz over the whole recording (+ margins), driving forward while turning with a bit
    of roll, on ``/odom`` or ``/tf``; returns ``(stamps ns, T_world_base)``."""
    pose_ns = t0 - 50_000_000 + np.arange(int((num_scans + 1) * 5 + 6), dtype=np.int64) * 20_000_000
    tt = (pose_ns - t0) * 1e-9
    yaw = 0.2 * tt
    T_wb = np.stack([make_transform(_yaw(a) @ make_transform(None)[:3, :3],
                                    [1.0 + 0.5 * t, 2.0 + 0.1 * t * t, 0.3]) for a, t in zip(yaw, tt)])
    # a bit of roll so rotations are not only about z
    for k, a in enumerate(0.05 * np.sin(tt)):
        c, s = np.cos(a), np.sin(a)
        T_wb[k, :3, :3] = T_wb[k, :3, :3] @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    for ns, T in zip(pose_ns, T_wb):
        if poses == "odometry":
            bag.write("/odom", odometry_message(T, int(ns), "odom", "base_link", ros_version=v))
        else:
            bag.write("/tf", tf_message([(int(ns), "odom", "base_link", T)], ros_version=v))
    return pose_ns, T_wb


def _write_controls(bag, v: int, t0: int, num_scans: int):
    """cmd_vel at 20 Hz (TwistStamped in ROS 2, Twist in ROS 1); returns ``(stamps ns, [C, 2])``."""
    cmd_ns = t0 + np.arange((num_scans + 1) * 2, dtype=np.int64) * 50_000_000
    cmd = np.stack([0.5 + 0.1 * np.sin(np.arange(len(cmd_ns))), 0.2 * np.cos(np.arange(len(cmd_ns)))], -1)
    for ns, (cv, cw) in zip(cmd_ns, cmd):
        if v == 2:
            bag.write("/cmd_vel", twist_message(cv, cw, stamp=int(ns), ros_version=v))
        else:
            bag.write("/cmd_vel", twist_message(cv, cw, ros_version=v), stamp=int(ns))
    return cmd_ns, cmd


def _write_images(bag, v: int, rng, cam: str, frame: str, stamps, width: int, height: int):
    """Random images of one camera at ``stamps`` (recorded 3 ms after capture: header stamp != bag stamp;
    the left camera compressed in ROS 2, bgr8 in ROS 1); returns ``(stamps, uint8 [S, H, W, 3])``."""
    imgs = rng.integers(0, 256, size=(len(stamps), height, width, 3), dtype=np.uint8)
    for ns, img in zip(stamps, imgs):
        if cam == "camera_left" and v == 2:
            msg = compressed_image_message(img, int(ns), frame, fmt="png", ros_version=v)
        else:
            msg = image_message(img, int(ns), frame, encoding="rgb8" if cam == "camera_front" else "bgr8",
                                ros_version=v)
        bag.write(f"/{cam}/image_color", msg, stamp=int(ns) + 3_000_000)
    return stamps, imgs


def _write_clouds(bag, v: int, rng, scan_ns, num_scans: int) -> list:
    """Random lidar scans at ``scan_ns`` (the last one has no images near it); returns the first
    ``num_scans`` clouds."""
    clouds = []
    for k, ns in enumerate(scan_ns):
        n = 50 + 10 * k
        cloud = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2")])
        for f in ("x", "y", "z"):
            cloud[f] = rng.uniform(-5, 5, n).astype(np.float32)
        cloud["intensity"] = rng.uniform(0, 100, n).astype(np.float32)
        cloud["ring"] = rng.integers(0, 64, n).astype(np.uint16)
        if k < num_scans:
            clouds.append(cloud)
        bag.write("/points", pointcloud2_message(cloud, int(ns), "os_sensor", ros_version=v), stamp=int(ns) + 5_000_000)
    return clouds
