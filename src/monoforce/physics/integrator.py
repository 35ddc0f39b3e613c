"""One semi-implicit Euler step of the rigid body: point kinematics, the forces on the points summed into
a force and torque about the CoG, Euler's equation and the update (docs/physics.md, "Dynamics").

Stage functions shared by the torch engine (:mod:`.engine`), the fused rollout (:mod:`.fused_rollout`) and the
adjoint (:mod:`.adjoint`); the C kernel (:mod:`.kernel`) implements the same formulas.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from ..geometry import cross, exp_so3
from .constants import GRAVITY
from .contact import corner_rows, grid_coords, interpolate, terrain_forces


class Body(NamedTuple):
    """The rigid-body parameters of a step: ``mass`` [] kg, inertia ``J`` and its inverse ``J_inv``
    ``[3, 3]`` (body axes, about the CoG), point masses ``m_pts [N]`` kg (the contact scale)."""

    mass: torch.Tensor
    J: torch.Tensor
    J_inv: torch.Tensor
    m_pts: torch.Tensor


class StepConfig(NamedTuple):
    """Static settings of a step: slip scale ``vs`` m/s, map size ``S`` cells and resolution ``res`` m,
    step ``dt`` s, and the ``nearest`` / ``vertical`` / ``cliff`` lookup options."""

    vs: float
    S: int
    res: float
    dt: float
    nearest: bool = False
    vertical: bool = False
    cliff: bool = False


class Points(NamedTuple):
    """World kinematics of the points ``[R, N, 3]`` (lever arms ``r``, positions ``q``, velocities ``qd``)
    and their grid coordinates (``cell`` node index, offsets ``a, b``, inside-the-nodes masks)."""

    r: torch.Tensor
    q: torch.Tensor
    qd: torch.Tensor
    cell: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor
    inx: torch.Tensor
    iny: torch.Tensor


def point_motion(xc, vc, Rm, w, pb):
    """Lever arms ``r``, positions ``q`` m and velocities ``qd`` m/s ``[R, N, 3]`` (map frame) of the body
    points ``pb [N, 3]`` or ``[R, N, 3]`` m (relative to the CoG, body axes) of the CoG state ``xc, vc [R, 3]``,
    ``Rm [R, 3, 3]``, ``w [R, 3]``."""
    r = torch.matmul(pb, Rm.transpose(-1, -2))  # [R, N, 3]
    q = xc.unsqueeze(-2) + r
    qd = vc.unsqueeze(-2) + cross(w.unsqueeze(-2), r)
    return r, q, qd


def kinematics(state, pb, S: int, res: float) -> Points:
    """Points of the CoG ``state = (xc [R, 3], vc [R, 3], Rm [R, 3, 3], w [R, 3][, bristle])`` with body points
    ``pb [N, 3]`` or ``[R, N, 3]`` m relative to the CoG (body axes)."""
    r, q, qd = point_motion(*state[:4], pb)
    return Points(r, q, qd, *grid_coords(q[..., 0], q[..., 1], S, res))


def rigid_body_rates(F, tau, Rm, w, body: Body):
    """Linear and angular acceleration ``[R, 3]`` (map frame) from the total point force ``F [R, 3]`` N and
    torque about the CoG ``tau [R, 3]`` N m: gravity at the CoG, and Euler's equation in body axes
    ``J ω̇_b = τ_b − ω_b × J ω_b``."""
    gz = torch.zeros(3, dtype=F.dtype, device=F.device)
    gz[2] = GRAVITY
    vdot = F / body.mass - gz
    RT = Rm.transpose(-1, -2)
    wb = (RT @ w.unsqueeze(-1)).squeeze(-1)
    taub = (RT @ tau.unsqueeze(-1)).squeeze(-1)
    wdot_b = (taub - cross(wb, wb @ body.J.T)) @ body.J_inv.T
    return vdot, (Rm @ wdot_b.unsqueeze(-1)).squeeze(-1)


def dynamics(vals, pts: Points, u, db, ext, state, body: Body, cfg: StepConfig):
    """Forces from the gathered corners ``vals [R, N, C ch, 4 corners]`` (C = 4, or 6 with the cliff option's
    ramp widths, :func:`~.contact.interpolate`), then one semi-implicit Euler step.

    ``u [R, N]`` m/s track speeds, ``db`` drive directions ``[N, 3]`` or ``[R, N, 3]`` (body axes), ``ext``
    external forces ``[R, N, 3]`` N or None. ``state`` is ``(xc, vc, Rm, w)``, with a fifth entry, the
    points' bristle deflections ``[R, N, 3]`` m, under static friction. Returns the next ``state`` and the
    terrain forces ``f [R, N, 3]``."""
    xc, vc, Rm, w = state[:4]
    bristle = state[4] if len(state) > 4 else None
    props = interpolate(vals, pts.a, pts.b, pts.inx, pts.iny, cfg.res, cfg.nearest, cfg.vertical, cfg.cliff)
    f, _, bristle = terrain_forces(props, pts.q, pts.qd, u, torch.matmul(db, Rm.transpose(-1, -2)), body.m_pts, cfg.vs,
                                   bristle, cfg.dt)
    ftot = f if ext is None else f + ext
    vdot, wdot = rigid_body_rates(ftot.sum(-2), cross(pts.r, ftot).sum(-2), Rm, w, body)
    dt = cfg.dt
    vc = vc + dt * vdot
    w = w + dt * wdot
    xc = xc + dt * vc
    Rm = exp_so3(w * dt) @ Rm
    return ((xc, vc, Rm, w) if bristle is None else (xc, vc, Rm, w, bristle)), f


def full_step(table, world_off, state, u, pb, db, body: Body, cfg: StepConfig):
    """Kinematics, plain gather and dynamics in one function (the no-map-gradient compiled path) ->
    next state, forces, points."""
    pts = kinematics(state, pb, cfg.S, cfg.res)
    vals = table[corner_rows(pts.cell, world_off, cfg.S)].transpose(-1, -2)  # [R, N, C channels, 4 corners]
    state, f = dynamics(vals, pts, u, db, None, state, body, cfg)
    return state, f, pts.q


_COMPILED = {}


def compiled(name: str):
    """``torch.compile``d ``kinematics`` / ``dynamics`` / ``full_step`` (compiled once per process)."""
    if name not in _COMPILED:
        _COMPILED[name] = torch.compile({"kin": kinematics, "dyn": dynamics, "full": full_step}[name], dynamic=False)
    return _COMPILED[name]
