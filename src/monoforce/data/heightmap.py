"""Lidar geometric heightmap ``H_g*`` and its mask ``W_g`` (the paper's geometric loss target),
and hole interpolation (the paper's "heightmap interpolation from a lidar scan" baseline).

All maps are in the sample's map frame on a :class:`monoforce.geometry.GridSpec` grid
(first index along +x, second along +y).

Which points count
------------------
1. Non-finite points and points closer than ``min_range`` to the sensor are dropped.
2. The robot's own points (tracks, flippers, mast) are dropped: a box around base_link,
   ``robot_box = (x_min, x_max, y_min, y_max, z_min, z_max)`` m in the base_link frame.
3. **Height cap relative to the robot** (vegetation tops and overhanging branches are not ground):
   points with map-frame ``z`` outside ``height_limits = (lo, hi)`` m (relative to base_link's
   origin) are *dropped, not clamped* -- a branch 2 m up says nothing about the ground below it,
   and clamping would build a fake wall of height ``hi``. Within each cell, points more than
   ``max_above_cell_min`` above the lowest point of that cell are also dropped (an overhang
   above measured ground: the ground is what matters, a tree trunk still reads as an obstacle
   of that height). Vegetation *tops* below these limits are kept: ``H_g*`` is the geometric
   (visible) surface, which is what the paper's geometric loss compares with.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..errors import DataFormatError, ShapeError
from ..geometry import GridSpec

STATISTICS = ("max", "mean", "median", "min")

#: Default robot box (m, base_link): MARV with flippers is about 1.3 x 0.65 m, mast/lidar up to ~0.6 m.
#: Ground under the robot is occluded by the robot anyway, so the box reaches down to -1 m.
DEFAULT_ROBOT_BOX = (-0.8, 0.8, -0.45, 0.45, -1.0, 0.8)


@dataclass(frozen=True)
class HeightmapConfig:
    """Settings of :func:`lidar_heightmap` (dataclass so datasets and caches can key on it)."""

    statistic: str = "max"
    robot_box: tuple | None = DEFAULT_ROBOT_BOX
    height_limits: tuple = (-2.5, 1.5)
    max_above_cell_min: float | None = 1.0
    min_range: float = 0.3
    min_points: int = 1


def lidar_heightmap(points_map: torch.Tensor, grid: GridSpec = GridSpec(), statistic: str = "max",
                    robot_box=DEFAULT_ROBOT_BOX, height_limits=(-2.5, 1.5), base_to_map: torch.Tensor | None = None,
                    max_above_cell_min: float | None = 1.0, min_points: int = 1, sensor_origin=None,
                    min_range: float = 0.3):
    """Per-cell height statistic of one scan.

    Args:
        points_map: ``[P, 3]`` m, points in the map frame (base_link with roll/pitch removed).
        grid: the map grid.
        statistic: ``"max"`` (default; the geometric top surface), ``"mean"``, ``"median"``, ``"min"``.
        robot_box: ``(x_min, x_max, y_min, y_max, z_min, z_max)`` m in base_link; points inside are the
            robot's own and are dropped. ``None`` keeps everything.
        height_limits: ``(lo, hi)`` m relative to base_link's origin (map-frame z); points outside are dropped.
        base_to_map: ``[4, 4]`` map <- base_link (roll/pitch); used to test the robot box in base_link.
            ``None``: the box is tested in the map frame (exact when roll = pitch = 0).
        max_above_cell_min: drop points this far (m) above the lowest point of their cell; ``None`` disables.
        min_points: cells with fewer surviving points are unmeasured.
        sensor_origin: ``[3]`` m, lidar origin in the map frame for the ``min_range`` filter (None: skip it).
        min_range: m.

    Returns:
        ``height [H, W]`` m (map frame; 0 where unmeasured), ``mask [H, W]`` bool (W_g: measured cells).
    """
    if statistic not in STATISTICS:
        raise ValueError(f"statistic must be one of {STATISTICS}, got {statistic!r}")
    if not isinstance(points_map, torch.Tensor):
        points_map = torch.as_tensor(points_map)
    if points_map.dim() != 2 or points_map.shape[-1] != 3:
        raise ShapeError(f"points_map must have shape [P, 3], got {list(points_map.shape)}")
    pts = points_map if points_map.is_floating_point() else points_map.float()
    device, dtype = pts.device, pts.dtype
    H = W = grid.size
    keep = torch.isfinite(pts).all(-1)
    if sensor_origin is not None:
        o = torch.as_tensor(sensor_origin, dtype=dtype, device=device)
        keep &= torch.linalg.vector_norm(pts - o, dim=-1) >= min_range
    if robot_box is not None:
        pb = pts
        if base_to_map is not None:
            T = torch.as_tensor(base_to_map, dtype=dtype, device=device)
            pb = (pts - T[:3, 3]) @ T[:3, :3]  # map -> base_link: R^T (p - t)
        x0, x1, y0, y1, z0, z1 = robot_box
        inside = (pb[:, 0] >= x0) & (pb[:, 0] <= x1) & (pb[:, 1] >= y0) & (pb[:, 1] <= y1) & (pb[:, 2] >= z0) & (pb[:, 2] <= z1)
        keep &= ~inside
    lo, hi = height_limits
    keep &= (pts[:, 2] >= lo) & (pts[:, 2] <= hi)
    ci, cj = grid.xy_to_cell(pts[:, 0], pts[:, 1])
    keep &= (ci >= 0) & (ci < H) & (cj >= 0) & (cj < W)
    z = pts[keep, 2]
    cell = ci[keep] * W + cj[keep]
    n = H * W
    if max_above_cell_min is not None and z.numel():
        zmin = torch.full((n,), float("inf"), dtype=dtype, device=device).scatter_reduce(0, cell, z, "amin")
        ok = z <= zmin[cell] + max_above_cell_min
        z, cell = z[ok], cell[ok]
    count = torch.zeros(n, dtype=torch.long, device=device).scatter_add_(0, cell, torch.ones_like(cell))
    mask = count >= max(1, int(min_points))
    if statistic in ("max", "min"):
        init = float("-inf") if statistic == "max" else float("inf")
        h = torch.full((n,), init, dtype=dtype, device=device).scatter_reduce(0, cell, z, "amax" if statistic == "max" else "amin")
    elif statistic == "mean":
        h = torch.zeros(n, dtype=dtype, device=device).scatter_add_(0, cell, z) / count.clamp_min(1)
    else:  # median: sort by z, then stably by cell -> each cell's points are contiguous and z-sorted
        order = torch.argsort(z, stable=True)
        order = order[torch.argsort(cell[order], stable=True)]
        zs = z[order]
        start = torch.cumsum(count, 0) - count
        mid = (start + (count - 1).clamp_min(0) // 2).clamp(max=max(zs.numel() - 1, 0))
        h = zs[mid] if zs.numel() else torch.zeros(n, dtype=dtype, device=device)
    h = torch.where(mask, h, torch.zeros_like(h))
    return h.view(H, W), mask.view(H, W)


def interpolate_holes(height: torch.Tensor, mask: torch.Tensor, smooth_iterations: int = 100,
                      fill_value: float = float("nan")) -> torch.Tensor:
    """Fill unmeasured cells of a heightmap by harmonic (Laplace) interpolation of the measured ones.

    Method: push-pull (a multi-scale normalized convolution: mask-weighted 2x2 averages up an image
    pyramid until every coarse cell has support, then bilinear upsampling back down, filling only the
    holes at each level), followed by ``smooth_iterations`` Jacobi sweeps of the Laplace equation on
    the hole cells with the measured cells held fixed. Far from data it tends to the (smooth) harmonic
    surface spanned by the surrounding measurements; measured cells are returned unchanged.

    Args:
        height: ``[..., H, W]`` m.
        mask: ``[..., H, W]`` bool, True where measured.
        smooth_iterations: Jacobi sweeps after push-pull (0 = push-pull only).
        fill_value: value for maps without a single measured cell.

    Returns:
        ``[..., H, W]`` m, equal to ``height`` where ``mask``.
    """
    if height.shape != mask.shape or height.dim() < 2:
        raise ShapeError(f"height and mask must have the same shape [..., H, W], got {list(height.shape)} and {list(mask.shape)}")
    lead = height.shape[:-2]
    Hh, Ww = height.shape[-2:]
    h = height.reshape(-1, 1, Hh, Ww)
    w = mask.reshape(-1, 1, Hh, Ww).to(h.dtype)
    h = torch.where(w > 0, h, torch.zeros_like(h))
    # --- pull: pyramid of mask-weighted averages
    levels = [(h, w)]
    while min(levels[-1][0].shape[-2:]) > 1:
        hh, ww = levels[-1]
        hw = _sum2x2(hh * ww)
        ws = _sum2x2(ww)
        hc = hw / ws.clamp_min(1e-12)
        levels.append((hc, ws.clamp(max=1.0)))
    # --- push: coarse-to-fine, fill holes from the upsampled coarser level
    filled = levels[-1][0]
    for hh, ww in reversed(levels[:-1]):
        up = F.interpolate(filled, size=hh.shape[-2:], mode="bilinear", align_corners=False)
        filled = ww * hh + (1 - ww) * up  # partially supported coarse cells blend; measured fine cells keep ww = 1
    # --- Laplace smoothing of the holes (measured cells fixed); replicate padding = zero-flux border
    known = levels[0][1] > 0
    # (slicing, not conv2d: a 1-channel 3x3 conv2d is ~100x slower on CPU here)
    for _ in range(int(smooth_iterations)):
        p = torch.cat([filled[..., :1, :], filled, filled[..., -1:, :]], -2)
        p = torch.cat([p[..., :1], p, p[..., -1:]], -1)
        avg = 0.25 * (p[..., :-2, 1:-1] + p[..., 2:, 1:-1] + p[..., 1:-1, :-2] + p[..., 1:-1, 2:])
        filled = torch.where(known, h, avg)
    filled = torch.where(known, h, filled)
    empty = ~known.flatten(1).any(1)
    if empty.any():
        filled[empty] = fill_value
    return filled.reshape(*lead, Hh, Ww)


def _sum2x2(x: torch.Tensor) -> torch.Tensor:
    """Sum over 2x2 blocks of ``[N, 1, H, W]`` (odd sizes zero-padded) -> ``[N, 1, ceil(H/2), ceil(W/2)]``."""
    H, W = x.shape[-2:]
    if H % 2 or W % 2:
        x = F.pad(x, (0, W % 2, 0, H % 2))
    n, c, H2, W2 = x.shape
    return x.view(n, c, H2 // 2, 2, W2 // 2, 2).sum((3, 5))


def cloud_to_map(cloud_base: torch.Tensor, base_to_map: torch.Tensor) -> torch.Tensor:
    """``[P, 3]`` base_link points -> map frame with ``base_to_map [4, 4]``."""
    T = base_to_map.to(cloud_base.dtype)
    return cloud_base @ T[:3, :3].T + T[:3, 3]


def heightmap_from_config(points_map, grid: GridSpec, config: HeightmapConfig, base_to_map=None, sensor_origin=None):
    """:func:`lidar_heightmap` with a :class:`HeightmapConfig`."""
    if config.statistic not in STATISTICS:
        raise DataFormatError(f"HeightmapConfig.statistic must be one of {STATISTICS}, got {config.statistic!r}")
    return lidar_heightmap(points_map, grid, config.statistic, config.robot_box, config.height_limits, base_to_map,
                           config.max_above_cell_min, config.min_points, sensor_origin, config.min_range)
