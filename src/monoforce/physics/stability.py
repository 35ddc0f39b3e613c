"""The explicit stability limit of the contact (docs/physics.md, "Stability")."""
from __future__ import annotations

import math

import torch

from .constants import DEFAULT_SAFETY, GRAVITY, INTERPOLATION
from .contact import cliff_widths, may_have_faces
from .robot import Robot, point_inertia
from .terrain import Terrain
from .validate import check_safety


def max_stable_dt(robot: Robot, terrain: Terrain, safety: float = DEFAULT_SAFETY, normal_model: str = "normal",
                  interpolation: str = INTERPOLATION) -> float:
    """Largest dt (s) at which semi-implicit Euler is stable on the stiffest contact mode.

    Two modes are checked (docs/physics.md, "Stability"):

    * along the contact normal, ``dt² k_eff + 2 dt d_eff <= 4 safety`` with ``k_eff = c max_cells k L²`` and
      ``d_eff = c max_cells d L``, ``L² = 1 + |∇h|²`` (the contact's stiffness and damping along the
      potential's gradient: a steep face is stiff horizontally);
    * along the ground, the friction law's damping rate at the robot's weight, ``2 dt d_f <= 4 safety`` with
      ``d_f = c μ_max g / (2 v_s)`` (beyond it the friction chatters around zero slip).

    ``c = max(1, Σm_i / M, λmax(J⁻¹ J_points)) >= 1`` accounts for a replaced mass or inertia smaller than
    the point distribution's.
    """
    safety = check_safety(safety)
    c = contact_mode_factor(robot)
    with torch.no_grad():
        k, d = terrain.stiffness.detach(), terrain.damping.detach()
        if normal_model == "normal" and interpolation in ("bilinear", "cliff"):
            k, d = steep_contact(terrain.height.detach(), k, d, terrain.resolution, cliff=interpolation == "cliff")
        k = c * float(k.max())
        d = c * float(d.max())
        d_f = c * float(terrain.friction.detach().max()) * GRAVITY / (2.0 * float(robot.slip_scale))
    dt_normal = float("inf") if d <= 0 else 2.0 * safety / d
    if k > 0:
        dt_normal = (-d + math.sqrt(d * d + 4.0 * safety * k)) / k
    dt_friction = float("inf") if d_f <= 0 else 2.0 * safety / d_f
    return min(dt_normal, dt_friction)


def steep_contact(height: torch.Tensor, stiffness: torch.Tensor, damping: torch.Tensor, res: float,
                  cliff: bool = False):
    """Per cell ``[B, S-1, S-1]``: ``max k · L²`` s^-2 and ``max d · L`` s^-1 with ``L² = 1 + max hx² + max hy²``
    over the cell's corners and edges — the stiffness and damping of the contact along the potential's
    gradient, bounded over the bilinear cell (``cliff``: over the narrowed faces of ``interpolation="cliff"``,
    a jump ``Δh`` across a ramp ``w`` cells wide)."""
    hx2 = ((height[:, 1:, :] - height[:, :-1, :]) / res) ** 2  # [B, S-1, S] slope along x on each x-edge
    hy2 = ((height[:, :, 1:] - height[:, :, :-1]) / res) ** 2  # [B, S, S-1]
    hx2 = torch.maximum(hx2[:, :, 1:], hx2[:, :, :-1])
    hy2 = torch.maximum(hy2[:, 1:, :], hy2[:, :-1, :])
    if cliff and may_have_faces(height, res):
        w = cliff_widths(height, res)[:, :, :-1, :-1]
        hx2, hy2 = hx2 / w[:, 0] ** 2, hy2 / w[:, 1] ** 2

    def cell_max(t):
        return torch.maximum(torch.maximum(t[:, 1:, 1:], t[:, :-1, :-1]), torch.maximum(t[:, 1:, :-1], t[:, :-1, 1:]))

    L2 = 1.0 + hx2 + hy2
    return cell_max(stiffness) * L2, cell_max(damping) * torch.sqrt(L2)


def contact_mode_factor(robot: Robot) -> float:
    with torch.no_grad():
        pm = robot.point_masses.double()
        M = float(robot.mass.detach())
        Jp = point_inertia(robot.points.double(), pm, robot.cog.detach().double())
        J = robot.inertia.detach().double()
        lam = torch.linalg.eigvals(torch.linalg.solve(J, Jp)).real.max()
        return max(1.0, float(pm.sum()) / M, float(lam))
