"""A tiny, analytic sequence for tests (no world generator needed).

``write_toy_sequence`` writes a short drive over a known world through :class:`SequenceWriter`:
support height ``z = slope * x_world`` for ``x_world > 0`` (flat for ``x_world <= 0``; a ramp along +x
only, so any transposed or mirrored path shows), a lidar that returns points of that surface, two
small cameras with plumb_bob distortion, base poses at 10 Hz, controls at 20 Hz and truth maps.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .format import CameraCalibration, SequenceWriter

#: lidar mounted like MARV's os_sensor: yawed by 135 deg, 0.4 m up
T_BASE_LIDAR = np.array([[-0.70710678, -0.70710678, 0, 0.065], [0.70710678, -0.70710678, 0, 0.0],
                         [0, 0, 1, 0.408], [0, 0, 0, 1.0]])


#: environment variables naming the project's shared folder (``paper/``, ``data/``, ``robots/``) and the real
#: data folder (``rough-sample/``, ``terrain-mesh/``), for tests and benchmarks run away from a checkout
SHARED_ENV = "MONOFORCE_SHARED"
REAL_DATA_ENV = "MONOFORCE_REAL_DATA"


def shared_path(*parts: str) -> Path:
    """A path in the shared folder: ``$MONOFORCE_SHARED``, else ``../shared`` beside the source checkout."""
    root = os.environ.get(SHARED_ENV)
    base = Path(root) if root else Path(__file__).resolve().parents[3].parent / "shared"
    return base.joinpath(*parts)


def real_data_path(*parts: str) -> Path:
    """A path in the real data sample: ``$MONOFORCE_REAL_DATA``, else ``shared_path("data")``. The one lookup the
    tests use, so that wherever the sample is present they run instead of being skipped."""
    root = os.environ.get(REAL_DATA_ENV)
    return (Path(root) if root else shared_path("data")).joinpath(*parts)


def real_marv_sample() -> Path:
    """The real ROUGH MARV sequence folder (may not exist: check ``(path / "calibration").is_dir()``)."""
    return real_data_path("rough-sample", "marv")


def toy_cameras(width: int = 64, height: int = 40) -> list[CameraCalibration]:
    """A front and a left camera (optical frames) with MARV-like distortion."""
    K = np.array([[0.6 * width, 0, width / 2 - 0.5], [0, 0.6 * width, height / 2 - 0.5], [0, 0, 1.0]])
    dist = np.array([-0.2, 0.07, 0.0, 0.0, 0.0])
    front = np.array([[0, 0, 1, 0.285], [-1, 0, 0, 0], [0, -1, 0, 0.207], [0, 0, 0, 1.0]])
    left = np.array([[1, 0, 0, 0.065], [0, 0, 1, 0.139], [0, -1, 0, 0.207], [0, 0, 0, 1.0]])
    return [CameraCalibration("camera_front", width, height, K, dist, front),
            CameraCalibration("camera_left", width, height, K.copy(), dist.copy(), left)]


def ground_height(x, slope: float = 0.2):
    """World support height of the toy world, m."""
    return np.where(x > 0, slope * x, 0.0)


def rpy_matrix(roll, pitch, yaw) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


def toy_poses(stamps, start=(-3.0, 0.5), yaw=0.0, speed=0.5, height=0.3, roll=0.0, pitch=0.0) -> np.ndarray:
    """``T_world_base [T,4,4]``: straight drive at ``speed`` m/s from ``start`` heading ``yaw``."""
    T = np.tile(np.eye(4), (len(stamps), 1, 1))
    t = np.asarray(stamps) - stamps[0]
    T[:, :3, :3] = rpy_matrix(roll, pitch, yaw)
    T[:, 0, 3] = start[0] + speed * t * np.cos(yaw)
    T[:, 1, 3] = start[1] + speed * t * np.sin(yaw)
    T[:, 2, 3] = height
    return T


def toy_cloud(T_world_base: np.ndarray, slope: float = 0.2, n: int = 4000, seed: int = 0) -> np.ndarray:
    """Points of the toy ground around the robot (within 6 m), as a structured array in the lidar frame."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-6.0, 6.0, size=(n, 2)) + T_world_base[:2, 3]
    pw = np.stack([xy[:, 0], xy[:, 1], ground_height(xy[:, 0], slope)], -1)
    T_world_lidar = T_world_base @ T_BASE_LIDAR
    T_lw = np.linalg.inv(T_world_lidar)
    pl = pw @ T_lw[:3, :3].T + T_lw[:3, 3]
    out = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    out["x"], out["y"], out["z"] = pl[:, 0], pl[:, 1], pl[:, 2]
    out["intensity"] = rng.uniform(0, 1, n)
    return out


def toy_truth(size: int = 200, resolution: float = 0.1, slope: float = 0.2) -> dict:
    """World-frame truth maps (index i along +x, j along +y) of the toy world."""
    c = (np.arange(size) + 0.5) * resolution - size * resolution / 2
    x, y = np.meshgrid(c, c, indexing="ij")
    support = ground_height(x, slope)
    visible = support + np.where(y > 2.0, 0.4, 0.0)  # "grass" strip at y > 2 m
    material = np.where(y > 2.0, 1, 0).astype(np.int16)
    return {"support_height": support, "visible_height": visible, "stiffness": np.where(y > 2.0, 500.0, 20000.0),
            "damping": np.full_like(x, 100.0), "friction": np.where(x > 0, 0.8, 0.5), "material": material}


def write_toy_sequence(path, frames: int = 5, rate: float = 10.0, t0: float = 100.0, yaw: float = 0.0,
                       roll: float = 0.0, pitch: float = 0.0, start=(-3.0, 0.5), height: float = 0.3,
                       image_wh=(64, 40), with_controls: bool = True, with_truth: bool = True,
                       pose_frames: int | None = None, slope: float = 0.2, seed: int = 0) -> Path:
    """Write the toy sequence; returns its path. Poses at ``rate`` Hz for ``pose_frames`` (default ``frames + 20``)
    stamps from ``t0``; frames at the first ``frames`` of them; controls at twice the rate."""
    path = Path(path)
    cams = toy_cameras(*image_wh)
    npose = frames + 20 if pose_frames is None else pose_frames
    ps = t0 + np.arange(npose) / rate
    T = toy_poses(ps, start=start, yaw=yaw, height=height, roll=roll, pitch=pitch)
    rng = np.random.default_rng(seed)
    w = SequenceWriter(path, robot="marv", source="synthetic", cameras=cams, T_base_lidar=T_BASE_LIDAR,
                       extra_transforms={"base_footprint": np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -0.068], [0, 0, 0, 1.0]])},
                       meta={"seed": seed, "scene": "toy"}, overwrite=True)
    for k in range(frames):
        imgs = {c.name: rng.integers(0, 256, size=(c.height, c.width, 3), dtype=np.uint8) for c in cams}
        w.add_frame(ps[k], imgs, toy_cloud(T[k], slope, seed=seed + k))
    w.write_base_poses(ps, T)
    if with_controls:
        cs = t0 + np.arange(2 * npose) / (2 * rate)
        w.write_controls(cs, 0.5 + 0.01 * np.arange(len(cs)), 0.02 * np.sin(np.arange(len(cs))))
    if with_truth:
        w.write_truth(toy_truth(slope=slope), 0.1, ["ground", "grass"], meta={"slope": slope})
    w.close()
    return path
