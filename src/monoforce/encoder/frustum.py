"""Lift geometry: the frustum of (pixel, depth-bin) points and its pose in the map frame.

Conventions (docs/DESIGN.md): camera optical frame z forward, x right, y down;
pixel ``(u, v)`` with the centre of the top-left pixel at ``(0, 0)``; depth is
the camera **z-depth** along the optical axis (as in LSS), not the range.

The network sees *augmented* images. An augmentation maps original pixels to
network pixels by ``[u', v', d]^T = post_rot @ [u, v, d]^T + post_tran``
(LSS convention: ``post_rot [3, 3]`` with row/column 2 the identity, so depth
is untouched, and ``post_tran [3]`` with a zero third entry).
"""
from __future__ import annotations

import torch

from ..errors import ShapeError
from ..geometry import pixel_rays
from ..utils.checks import check_shape


def depth_bins(depth_min: float, depth_max: float, depth_step: float, device=None, dtype=torch.float32) -> torch.Tensor:
    """Depth-bin centres ``[D]`` m: ``depth_min + k * depth_step < depth_max``."""
    from .config import depth_bin_centers

    return torch.tensor(depth_bin_centers(depth_min, depth_max, depth_step), device=device, dtype=dtype)


def frustum(image_size: tuple[int, int], feature_stride: int, depth_bins: torch.Tensor) -> torch.Tensor:
    """Frustum points in network-image coordinates.

    Feature cell ``(r, c)`` of a stride-``s`` feature map covers input pixels
    ``[c s, (c+1) s)``; its centre is at ``u = (c + 0.5) s - 0.5`` (pixel-centre
    convention), likewise ``v`` for rows.

    Args:
        image_size: (h, w) pixels of the network input.
        feature_stride: s, pixels per feature cell.
        depth_bins: ``[D]`` m depth-bin centres.

    Returns:
        ``[D, fh, fw, 3]`` with ``(u, v, d)`` (pixels, pixels, m), ``fh = h // s``, ``fw = w // s``.
    """
    h, w = image_size
    fh, fw = h // feature_stride, w // feature_stride
    if fh < 1 or fw < 1:
        raise ShapeError(f"image_size {tuple(image_size)} is smaller than one feature cell of stride {feature_stride}")
    dev, dt = depth_bins.device, depth_bins.dtype
    u = (torch.arange(fw, device=dev, dtype=dt) + 0.5) * feature_stride - 0.5
    v = (torch.arange(fh, device=dev, dtype=dt) + 0.5) * feature_stride - 0.5
    D = depth_bins.shape[0]
    uu = u.view(1, 1, fw).expand(D, fh, fw)
    vv = v.view(1, fh, 1).expand(D, fh, fw)
    dd = depth_bins.view(D, 1, 1).expand(D, fh, fw)
    return torch.stack([uu, vv, dd], -1)


def check_camera_inputs(intrinsics, distortion, cam_to_map, post_rot, post_tran):
    """Validate the camera tensors ``[B, N, ...]``; fill identity post-transforms. Returns the five tensors."""
    if intrinsics.dim() != 4:
        raise ShapeError(f"intrinsics must have shape [B, Ncam, 3, 3], got {list(intrinsics.shape)}")
    B, N = intrinsics.shape[:2]
    check_shape("intrinsics", intrinsics, (B, N, 3, 3))
    check_shape("cam_to_map", cam_to_map, (B, N, 4, 4))
    if distortion is not None:
        check_shape("distortion", distortion, (B, N, 5))
    eye = torch.eye(3, device=intrinsics.device, dtype=intrinsics.dtype)
    if post_rot is None:
        post_rot = eye.expand(B, N, 3, 3)
    if post_tran is None:
        post_tran = torch.zeros(B, N, 3, device=intrinsics.device, dtype=intrinsics.dtype)
    check_shape("post_rot", post_rot, (B, N, 3, 3))
    check_shape("post_tran", post_tran, (B, N, 3))
    return intrinsics, distortion, cam_to_map, post_rot, post_tran


def frustum_to_map(frustum: torch.Tensor, intrinsics: torch.Tensor, distortion: torch.Tensor | None,
                   cam_to_map: torch.Tensor, post_rot: torch.Tensor | None = None,
                   post_tran: torch.Tensor | None = None) -> torch.Tensor:
    """Map-frame coordinates of every frustum point of every camera.

    Steps: undo the augmentation (``post_rot^-1 (p - post_tran)``) to get
    original pixels, turn them into rays with the plumb_bob model
    (:func:`monoforce.geometry.pixel_rays`, so lens distortion is honoured),
    scale the unit-z rays by the z-depth, and transform by ``cam_to_map``.

    Args:
        frustum: ``[D, fh, fw, 3]`` (u, v, d) from :func:`frustum`.
        intrinsics: ``[B, N, 3, 3]`` of the *original* (un-augmented) images.
        distortion: ``[B, N, 5]`` plumb_bob (k1, k2, p1, p2, k3), or None (pinhole).
        cam_to_map: ``[B, N, 4, 4]`` camera optical frame -> map frame
            (``base_to_map @ cam_to_base``).
        post_rot: ``[B, N, 3, 3]`` or None (identity).
        post_tran: ``[B, N, 3]`` pixels, or None (zero).

    Returns:
        ``[B, N, D, fh, fw, 3]`` m in the map frame.
    """
    intrinsics, distortion, cam_to_map, post_rot, post_tran = check_camera_inputs(
        intrinsics, distortion, cam_to_map, post_rot, post_tran)
    if frustum.dim() != 4 or frustum.shape[-1] != 3:
        raise ShapeError(f"frustum must have shape [D, fh, fw, 3], got {list(frustum.shape)}")
    B, N = intrinsics.shape[:2]
    D, fh, fw, _ = frustum.shape
    frustum = frustum.to(intrinsics.dtype)
    # Rays do not depend on depth (post_rot leaves d alone): undistort fh*fw pixels, not D*fh*fw.
    pix = frustum[0].reshape(1, 1, fh * fw, 3).expand(B, N, fh * fw, 3)
    pix = pix - post_tran[:, :, None, :]
    pix = pix @ torch.linalg.inv(post_rot).transpose(-1, -2)
    rays = pixel_rays(pix[..., :2], intrinsics, distortion)  # [B, N, P, 3], unit z
    d = frustum[:, 0, 0, 2]  # [D]
    pts_cam = rays[:, :, None, :, :] * d.view(1, 1, D, 1, 1)  # [B, N, D, P, 3]
    R = cam_to_map[:, :, None, :3, :3]
    t = cam_to_map[:, :, None, None, :3, 3]
    pts_map = pts_cam @ R.transpose(-1, -2) + t
    return pts_map.reshape(B, N, D, fh, fw, 3)


def ground_plane_depth(image_size: tuple[int, int], stride: int, intrinsics: torch.Tensor,
                       distortion: torch.Tensor | None, cam_to_map: torch.Tensor, plane_z: float,
                       post_rot: torch.Tensor | None = None, post_tran: torch.Tensor | None = None) -> torch.Tensor:
    """Camera z-depth ``[B, N, fh, fw]`` m at which each frustum ray (one per ``stride`` pixels, the
    :func:`frustum` convention) meets the horizontal plane ``z = plane_z`` m of the map frame; ``inf``
    where the ray never meets it in front of the camera (at or above the horizon, or a camera below
    the plane looking up).

    A ray's map-frame points are affine in the z-depth d, ``p(d) = o + d r``, so two frustum depths give
    ``o`` and ``r`` exactly (lens distortion and the augmentation included) and the crossing is
    ``d = (plane_z - o_z) / r_z`` for ``r_z < 0``. Same camera tensors as :func:`frustum_to_map`."""
    two = torch.tensor([1.0, 2.0], dtype=intrinsics.dtype, device=intrinsics.device)
    pts = frustum_to_map(frustum(image_size, stride, two), intrinsics, distortion, cam_to_map, post_rot, post_tran)
    z1, z2 = pts[:, :, 0, ..., 2], pts[:, :, 1, ..., 2]
    rz = z2 - z1
    oz = z1 - rz
    down = rz < -1e-9
    d = (plane_z - oz) / torch.where(down, rz, -torch.ones_like(rz))
    return torch.where(down & (d > 0), d, torch.full_like(d, float("inf")))


def ground_depth_log_prior(bins: torch.Tensor, ground_depth: torch.Tensor, sigma: tuple[float, float]) -> torch.Tensor:
    """Log of a Gaussian over the depth bins centred on where each ray meets the ground plane.

    Args:
        bins: ``[D]`` m depth-bin centres.
        ground_depth: ``[B, N, fh, fw]`` m from :func:`ground_plane_depth` (``inf`` = no crossing).
        sigma: ``(sigma_0 m, sigma_1)``: the width ``sigma_0 + sigma_1 d_g`` m.

    Returns:
        ``[B, N, D, fh, fw]``: ``-1/2 ((d_k - d_g) / sigma)^2`` (unnormalised; a softmax over the bins
        ignores a per-ray constant), with ``d_g`` clamped into ``[bins[0], bins[-1]]``, so a ray that
        misses the plane or meets it beyond the last bin favours the last bin."""
    dg = ground_depth.clamp(float(bins[0]), float(bins[-1]))
    s = sigma[0] + sigma[1] * dg
    z = (bins.view(1, 1, -1, 1, 1).to(dg.dtype) - dg[:, :, None]) / s[:, :, None]
    return -0.5 * z * z
