"""The mask W_t: map cells under the robot's ground-contact footprint along a trajectory.

The paper's terrain loss (``L_t = ||W_t o (H_t - H_t*)||^2``) only trusts the
fitted terrain H_t* where the recorded trajectory can have informed it: the
cells the robot drove over. We rasterise the robot's footprint -- the x-y
bounding rectangle of its ground-contact points in the body frame, rotated by
the heading -- at every recorded pose (densified so that consecutive
footprints overlap) and take the union.

**[choice]** The heading-only (yaw) rotation is used, not the full 3-D
rotation: a pitched robot's footprint projected on the map shrinks by
``cos(pitch)`` which is < 2 % below 11 deg, and the yaw-only form cannot be
fooled by a badly estimated roll/pitch.
"""
from __future__ import annotations

import math

import torch

from ..errors import ShapeError
from ..geometry import GridSpec
from ..utils.checks import check_shape


def footprint_box(points: torch.Tensor, part: torch.Tensor | None = None,
                  contact_height: float = 0.15) -> tuple[float, float, float, float]:
    """The x-y rectangle of the robot's ground-contact points, body frame.

    Args:
        points: ``[N, 3]`` m, robot points in base_link.
        part: ``[N]`` long, part index (-1 = body, no drive). When given and some points
            belong to drive parts, only those are used (tracks/wheels touch the ground).
        contact_height: points within this height (m) of the lowest point count as
            ground contact (a body point near the bottom may touch, a mast never does).

    Returns:
        ``(x_min, x_max, y_min, y_max)`` m in the body frame.
    """
    check_shape("points", points, (None, 3))
    p = points.detach()
    sel = p[:, 2] <= p[:, 2].min() + contact_height
    if part is not None and bool((part >= 0).any()):
        drive = part.to(p.device) >= 0
        if bool((drive & sel).any()):
            sel = sel | drive  # a track's whole x-y extent touches in rough terrain
        else:
            sel = drive
    q = p[sel]
    return (float(q[:, 0].min()), float(q[:, 0].max()), float(q[:, 1].min()), float(q[:, 1].max()))


def _densify(xy: torch.Tensor, yaw: torch.Tensor, step: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Insert poses between consecutive ones so that they are at most ``step`` m apart."""
    if xy.shape[0] < 2:
        return xy, yaw
    d = torch.linalg.vector_norm(xy[1:] - xy[:-1], dim=-1)
    dyaw = torch.remainder(yaw[1:] - yaw[:-1] + math.pi, 2 * math.pi) - math.pi
    n = torch.clamp(torch.ceil(torch.maximum(d / step, dyaw.abs() / 0.1)), min=1).long()
    out_xy, out_yaw = [xy[:1]], [yaw[:1]]
    for k in range(xy.shape[0] - 1):
        s = torch.arange(1, int(n[k]) + 1, dtype=xy.dtype, device=xy.device) / n[k]
        out_xy.append(xy[k] + s[:, None] * (xy[k + 1] - xy[k]))
        out_yaw.append(yaw[k] + s * dyaw[k])
    return torch.cat(out_xy), torch.cat(out_yaw)


def footprint_mask(traj_x: torch.Tensor, traj_R: torch.Tensor, grid: GridSpec,
                   box: tuple[float, float, float, float] | None = None, robot=None,
                   valid: torch.Tensor | None = None, margin: float = 0.0) -> torch.Tensor:
    """W_t: cells whose centre lies under the robot's footprint at some pose of the trajectory.

    Args:
        traj_x: ``[T, 3]`` or ``[B, T, 3]`` m, base_link positions in the map frame.
        traj_R: ``[T, 3, 3]`` or ``[B, T, 3, 3]``, base_link -> map rotations.
        grid: the map grid.
        box: ``(x_min, x_max, y_min, y_max)`` m, footprint in the body frame; default
            from ``robot`` (:func:`footprint_box` of its points and parts).
        robot: a ``monoforce.Robot`` (used only when ``box`` is None).
        valid: ``[T]`` / ``[B, T]`` bool, poses to use (padding and NaN poses are skipped
            anyway).
        margin: m added on every side of the footprint.

    Returns:
        ``[H, W]`` or ``[B, H, W]`` bool mask (first index along +x).
    """
    if traj_x.dim() == 2:
        return footprint_mask(traj_x[None], traj_R[None], grid, box, robot,
                              None if valid is None else valid[None], margin)[0]
    check_shape("traj_x", traj_x, (None, None, 3))
    check_shape("traj_R", traj_R, (traj_x.shape[0], traj_x.shape[1], 3, 3))
    if box is None:
        if robot is None:
            raise ShapeError("footprint_mask needs box=(x_min, x_max, y_min, y_max) or robot=Robot")
        box = footprint_box(robot.points, getattr(robot, "part", None))
    x0, x1, y0, y1 = box
    x0, x1, y0, y1 = x0 - margin, x1 + margin, y0 - margin, y1 + margin
    B, T = traj_x.shape[:2]
    dev = traj_x.device
    cx, cy = grid.meshgrid(device=dev, dtype=torch.float32)
    masks = torch.zeros(B, grid.size, grid.size, dtype=torch.bool, device=dev)
    half_diag = 0.5 * math.hypot(x1 - x0, y1 - y0) + math.hypot(0.5 * (x0 + x1), 0.5 * (y0 + y1))
    for b in range(B):
        ok = torch.isfinite(traj_x[b].detach()).all(-1) & torch.isfinite(traj_R[b].detach()).flatten(1).all(-1)
        if valid is not None:
            ok &= valid[b].to(dev).bool()
        if not bool(ok.any()):
            continue
        xy = traj_x[b, ok, :2].detach().float()
        R = traj_R[b, ok].detach().float()
        yaw = torch.atan2(R[:, 1, 0], R[:, 0, 0])
        # unwrap so that densification interpolates the short way round
        xy, yaw = _densify(xy, yaw, step=0.5 * grid.resolution)
        # only the cells near the path can be inside: a bounding-box crop keeps this cheap
        lo = xy.min(0).values - half_diag
        hi = xy.max(0).values + half_diag
        i0, j0 = grid.xy_to_cell(lo[0], lo[1])
        i1, j1 = grid.xy_to_cell(hi[0], hi[1])
        i0, j0 = max(int(i0), 0), max(int(j0), 0)
        i1, j1 = min(int(i1) + 1, grid.size), min(int(j1) + 1, grid.size)
        if i0 >= i1 or j0 >= j1:
            continue
        px = cx[i0:i1, j0:j1].reshape(-1)
        py = cy[i0:i1, j0:j1].reshape(-1)
        hit = torch.zeros_like(px, dtype=torch.bool)
        c, s = torch.cos(yaw), torch.sin(yaw)
        for k0 in range(0, xy.shape[0], 256):  # chunks bound memory: [256, cells]
            dx = px[None] - xy[k0:k0 + 256, 0:1]
            dy = py[None] - xy[k0:k0 + 256, 1:2]
            cb, sb = c[k0:k0 + 256, None], s[k0:k0 + 256, None]
            bx = cb * dx + sb * dy  # body-frame coordinates of the cell centre
            by = -sb * dx + cb * dy
            inside = (bx >= x0) & (bx <= x1) & (by >= y0) & (by <= y1)
            hit |= inside.any(0)
        masks[b, i0:i1, j0:j1] = hit.reshape(i1 - i0, j1 - j0)
    return masks
