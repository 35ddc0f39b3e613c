"""The paper's trajectory metrics (Sec. "Trajectory Estimation Accuracy").

For predicted poses ``(x_i, R_i)`` and ground-truth poses ``(x*_i, R*_i)`` at the
ground-truth stamps ``i = 1..T`` that lie inside the predicted map region::

    Δx = 1/N Σ_i ‖x_i − x*_i‖                                 (m)
    ΔR = 1/N Σ_i arccos((tr(R_iᵀ R*_i) − 1) / 2)             (rad; tables print degrees)

plus the final-position error (at the last valid stamp) and the flip-over rate.

**[choice]** The paper averages over all poses of all samples (``N`` counts
poses). We report that pooled mean (``dx_m``, ``dR_deg``) and also keep the
per-sample means so the spread over samples and seeds can be shown.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..geometry.grid import GridSpec
from ..geometry.rotation import rotation_error
from ..utils.checks import check_shape

FAR_OFF_M = 0.2
"""A sample whose mean Δx exceeds this is "far off" (``far_off_share``; for the ``flat_ground`` row: a
sample where assuming flat ground is wrong, i.e. where seeing the terrain matters)."""

FLIP_ANGLE_RAD = math.radians(70.0)
"""A predicted pose whose body z axis tilts more than this from vertical counts as flipped over."""


@dataclass
class TrajectoryErrors:
    """Errors of a batch of predicted trajectories.

    All per-sample tensors are ``[B]``; samples with no valid pose are NaN and
    excluded from the pooled values.
    """

    dx_per_sample: torch.Tensor  # [B] m, mean translation error over valid poses
    dR_per_sample: torch.Tensor  # [B] rad, mean rotation error over valid poses
    final_dx: torch.Tensor  # [B] m, translation error at the last valid pose
    flipped: torch.Tensor  # [B] bool, predicted trajectory flips over
    n_poses: torch.Tensor  # [B] long, number of valid poses
    extras: dict = field(default_factory=dict)

    @property
    def dx_m(self) -> float:
        """Pooled Δx over all valid poses (the paper's definition), m."""
        n = self.n_poses.to(self.dx_per_sample.dtype)
        ok = n > 0
        return float((self.dx_per_sample[ok] * n[ok]).sum() / n[ok].sum()) if ok.any() else float("nan")

    @property
    def dR_deg(self) -> float:
        """Pooled ΔR over all valid poses, degrees."""
        n = self.n_poses.to(self.dR_per_sample.dtype)
        ok = n > 0
        return math.degrees(float((self.dR_per_sample[ok] * n[ok]).sum() / n[ok].sum())) if ok.any() else float("nan")

    def summary(self) -> dict:
        ok = self.n_poses > 0
        return {
            "dx_m": self.dx_m,
            "dR_deg": self.dR_deg,
            "final_dx_m": float(self.final_dx[ok].mean()) if ok.any() else float("nan"),
            "flip_rate": float(self.flipped[ok].float().mean()) if ok.any() else float("nan"),
            "far_off_share": float((self.dx_per_sample[ok] > FAR_OFF_M).float().mean()) if ok.any() else float("nan"),
            "n": int(ok.sum()),
            "n_poses": int(self.n_poses.sum()),
        }


def inside_map(x: torch.Tensor, grid: GridSpec) -> torch.Tensor:
    """``x [..., 3]`` m (map frame) -> ``[...]`` bool, True inside the map region."""
    return grid.contains(x[..., 0], x[..., 1])


def flipped_over(R: torch.Tensor, valid: torch.Tensor | None = None, angle: float = FLIP_ANGLE_RAD) -> torch.Tensor:
    """``R [B, T, 3, 3]`` -> ``[B]`` bool: body z axis ever tilted more than ``angle`` from world z."""
    tilt_cos = R[..., 2, 2]  # z-component of the body z axis in the world
    bad = tilt_cos < math.cos(angle)
    if valid is not None:
        bad = bad & valid
    return bad.any(-1)


def trajectory_errors(
    x_pred: torch.Tensor,
    R_pred: torch.Tensor,
    x_true: torch.Tensor,
    R_true: torch.Tensor,
    valid: torch.Tensor | None = None,
    grid: GridSpec | None = GridSpec(),
) -> TrajectoryErrors:
    """Δx, ΔR, final error and flip-over of predicted vs ground-truth poses at the same stamps.

    Args:
        x_pred, x_true: ``[B, T, 3]`` m, map frame.
        R_pred, R_true: ``[B, T, 3, 3]`` body -> map rotations.
        valid: ``[B, T]`` bool, ground-truth poses that exist (padding False). Default all.
        grid: only poses whose ground truth lies inside this map count (the paper's
            "trajectory parts inside the predicted heightmap region"); None disables.
    """
    check_shape("x_pred", x_pred, (None, None, 3))
    B, T = x_pred.shape[:2]
    check_shape("x_true", x_true, (B, T, 3))
    check_shape("R_pred", R_pred, (B, T, 3, 3))
    check_shape("R_true", R_true, (B, T, 3, 3))
    if valid is None:
        valid = torch.ones(B, T, dtype=torch.bool, device=x_pred.device)
    check_shape("valid", valid, (B, T))
    valid = valid.bool()
    if grid is not None:
        valid = valid & inside_map(x_true, grid)
    # Non-finite predictions (a simulation that blew up) count as invalid poses
    # only if the ground truth is missing; otherwise they are an error of the method.
    dx = torch.linalg.vector_norm(x_pred - x_true, dim=-1)  # [B, T]
    dR = rotation_error(R_pred, R_true)  # [B, T]
    w = valid.to(dx.dtype)
    n = valid.sum(-1)
    denom = w.sum(-1)
    nan = torch.full_like(denom, float("nan"))
    dx_mean = torch.where(n > 0, (torch.nan_to_num(dx, nan=1e3) * w).sum(-1) / denom.clamp_min(1), nan)
    dR_mean = torch.where(n > 0, (torch.nan_to_num(dR, nan=math.pi) * w).sum(-1) / denom.clamp_min(1), nan)
    idx = torch.arange(T, device=x_pred.device).expand(B, T)
    last = torch.where(valid, idx, torch.full_like(idx, -1)).max(-1).values  # [B]
    final = torch.where(n > 0, dx.gather(1, last.clamp_min(0)[:, None])[:, 0], nan)
    flips = flipped_over(R_pred, valid)
    return TrajectoryErrors(dx_mean, dR_mean, final, flips, n)
