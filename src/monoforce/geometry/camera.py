"""Pinhole camera geometry with the ROS ``plumb_bob`` distortion model.

Conventions
-----------
* Camera (optical) frame: z forward along the optical axis, x right, y down.
* ``K [3, 3]`` intrinsics, ``dist [5] = (k1, k2, p1, p2, k3)``.
* Extrinsics are 4x4 homogeneous transforms ``T_a_b`` that map points given in
  frame ``b`` into frame ``a`` (``p_a = T_a_b @ p_b``); e.g. ``T_base_link__camera_front``
  of the ROUGH calibration files maps camera points into base_link.
* Pixel coordinates ``(u, v)``: u to the right (column), v down (row); the
  centre of the top-left pixel is ``(0, 0)``.
"""
from __future__ import annotations

import numpy as np
import torch


def resize_matrix(sx: float, sy: float, dtype=torch.float64) -> torch.Tensor:
    """``[3, 3]`` homogeneous map from the pixels of an image to those of the image resized by ``sx``
    (width) and ``sy`` (height): ``u' = (u + 0.5) sx - 0.5`` (pixel-centre convention above)."""
    return torch.tensor([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]], dtype=dtype)


def scale_intrinsics(K, sx: float, sy: float):
    """Intrinsics ``K [3, 3]`` of the same camera for its image resized by ``sx`` (width), ``sy`` (height).

    ``K' = resize_matrix(sx, sy) @ K``: ``fx' = sx fx``, ``cx' = sx (cx + 0.5) - 0.5`` (same for y);
    distortion acts on normalized coordinates and is unchanged. Takes and returns a tensor (its dtype and
    device) or a numpy array (float64); ``K`` is not modified.
    """
    if isinstance(K, torch.Tensor):
        return resize_matrix(sx, sy).to(K) @ K
    return resize_matrix(sx, sy).numpy() @ np.asarray(K, dtype=np.float64)


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply ``T [..., 4, 4]`` to ``points [..., N, 3]`` -> ``[..., N, 3]``."""
    return points @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def invert_transform(T: torch.Tensor) -> torch.Tensor:
    """Inverse of a rigid transform ``[..., 4, 4]``."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def distort_normalized(xy: torch.Tensor, dist: torch.Tensor | None) -> torch.Tensor:
    """Apply plumb_bob distortion to normalized coordinates ``xy [..., N, 2]`` (x/z, y/z).

    ``dist`` is ``[5]`` or batched ``[..., 5]`` (one row per leading index of ``xy``).
    """
    if dist is None:
        return xy
    if dist.dim() > 1:
        dist = dist.unsqueeze(-2)  # [..., 1, 5] broadcasts against the N points
    k1, k2, p1, p2, k3 = (dist[..., i] for i in range(5))
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return torch.stack([xd, yd], -1)


def undistort_normalized(xy_d: torch.Tensor, dist: torch.Tensor | None, iterations: int = 20) -> torch.Tensor:
    """Invert :func:`distort_normalized` by fixed-point iteration (as OpenCV does)."""
    if dist is None:
        return xy_d
    xy = xy_d.clone()
    for _ in range(iterations):
        err = distort_normalized(xy, dist) - xy_d
        xy = xy - err
    return xy


def project_points(points_cam: torch.Tensor, K: torch.Tensor, dist: torch.Tensor | None = None,
                   min_depth: float = 1e-3):
    """Project camera-frame points to pixels.

    Args:
        points_cam: ``[..., N, 3]`` m in the camera optical frame.
        K: ``[..., 3, 3]`` intrinsics (broadcast over N).
        dist: ``[5]`` or ``[..., 5]`` plumb_bob coefficients, or None for an ideal pinhole.
        min_depth: points with ``z <= min_depth`` are flagged invalid.

    Returns:
        ``uv [..., N, 2]`` pixels, ``depth [..., N]`` m (camera z), ``valid [..., N]`` bool (in front).
        Validity against the image size is the caller's business.
    """
    z = points_cam[..., 2]
    valid = z > min_depth
    zs = torch.where(valid, z, torch.ones_like(z))
    xy = points_cam[..., :2] / zs[..., None]
    xy = distort_normalized(xy, dist)
    fx, fy = K[..., 0, 0, None], K[..., 1, 1, None]
    cx, cy = K[..., 0, 2, None], K[..., 1, 2, None]
    u = fx * xy[..., 0] + K[..., 0, 1, None] * xy[..., 1] + cx
    v = fy * xy[..., 1] + cy
    return torch.stack([u, v], -1), z, valid


def pixel_rays(uv: torch.Tensor, K: torch.Tensor, dist: torch.Tensor | None = None) -> torch.Tensor:
    """Directions in the camera frame with unit z (``[x/z, y/z, 1]``) for pixels.

    Args:
        uv: ``[..., N, 2]`` pixels.
        K: ``[..., 3, 3]`` intrinsics (same leading dims as ``uv`` without N).
        dist: ``[5]`` or ``[..., 5]`` plumb_bob coefficients, or None.

    A point at depth ``d`` (camera z, m) along pixel ``uv`` is ``d * pixel_rays(uv, K, dist)``.
    """
    fx, fy = K[..., 0, 0, None], K[..., 1, 1, None]
    cx, cy = K[..., 0, 2, None], K[..., 1, 2, None]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - K[..., 0, 1, None] * y) / fx
    xy = undistort_normalized(torch.stack([x, y], -1), dist)
    return torch.cat([xy, torch.ones_like(xy[..., :1])], -1)
