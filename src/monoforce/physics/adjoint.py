"""``method="adjoint"``: the same forces integrated by torchdiffeq's ``odeint_adjoint``.

The state ``(x_c, v_c, R, ω)`` follows ``ẋ = v, v̇ = F/M, Ṙ = [ω]× R, ω̇ = J_w⁻¹(τ − ω × J_w ω)``
with torchdiffeq's fixed-step (explicit) ``euler`` solver at ``dt / substeps`` (as the published
code did). The backward pass solves the adjoint ODE backwards in time, so memory does not grow with
the horizon, at the price of re-evaluating the dynamics and of small gradient errors (the controls
are piecewise constant, so the backward solve sees each switch one step early). ``R`` is
re-orthonormalised (Gram-Schmidt) where it is used and on output, since explicit Euler on ``Ṙ``
drifts off SO(3).

Static friction (``friction_model="stick"``) adds the points' bristle deflections ``z [R, N, 3]`` to the state,
as the rate ``ż = (z' − z) / h`` with ``z'`` the bristles after one step ``h = dt / substeps`` of the stick law
(:func:`.contact.stick_friction`): the fixed-step Euler solve then reproduces the discrete law exactly, so
the forward pass equals ``method="euler"``. The yield makes the bristles' flow irreversible, and the backward
solve reconstructs the state backwards in time, so its gradients are approximate (as for the stiff contact).
"""
from __future__ import annotations

import torch

from ..geometry import cross, orthonormalize
from .contact import ContactModel
from .inputs import Options, Rollout, initial_bristles, world_row_offsets
from .integrator import Body, point_motion, rigid_body_rates
from .robot import flipper_pose
from .state import Trajectory, assemble_trajectory, cog_state


class _Dynamics(torch.nn.Module):
    def __init__(self, contact: ContactModel, body: Body, u_all, pts_fn, world_off, dt, external_force, T, h):
        super().__init__()
        self.h = h  # s, the solver's step (the stick law's bristle update is per step)
        self.contact = contact
        self.body = body
        self.u_all = u_all
        self.pts_fn = pts_fn
        self.world_off = world_off
        self.dt = dt
        self.ext = external_force
        self.T = T

    def forward(self, t, y):
        xc, vc, Rf, w = y[:4]
        bristle = y[4] if len(y) > 4 else None
        Rn = xc.shape[0]
        Rm = orthonormalize(Rf.view(Rn, 3, 3))
        k = min(self.T - 1, max(0, int(float(t.detach()) / self.dt + 1e-6)))
        u = self.u_all[:, k]
        pb, db = self.pts_fn(k)
        r, q, qd = point_motion(xc, vc, Rm, w, pb)
        f, _, moved = self.contact.point_forces(q, qd, u, torch.matmul(db, Rm.transpose(-1, -2)), self.world_off,
                                                bristle, self.h)
        if self.ext is not None:
            f = f + self.ext(q, qd, float(t))
        vdot, wdot = rigid_body_rates(f.sum(-2), cross(r, f).sum(-2), Rm, w, self.body)
        Rdot = torch.stack([cross(w, Rm[..., :, j]) for j in range(3)], -1)  # [ω]× R column by column
        rates = (vc, vdot, Rdot.reshape(Rn, 9), wdot)
        return rates if bristle is None else rates + ((moved - bristle) / self.h,)


def simulate_adjoint(robot, terrain, ro: Rollout, opt: Options) -> Trajectory:
    """The rollouts ``ro`` integrated by ``odeint_adjoint`` (``opt``: lookup, normal model, external force)."""
    from torchdiffeq import odeint_adjoint

    dt, st0, fmode, fl, lead = ro.dt, ro.st0, ro.fmode, ro.fl, ro.lead
    contact = ContactModel(robot, terrain, opt.interpolation, opt.normal_model, accumulate=False)
    dtype, device = terrain.dtype, terrain.device
    J = robot.inertia.to(dtype)
    body = Body(robot.mass.to(dtype), J, torch.linalg.inv(J), contact.m_pts)
    Rn, T = ro.controls.shape[:2]
    B, K = lead[0], ro.K
    world_off = world_row_offsets(terrain, Rn, B, K)
    u_all = ro.controls @ robot.drive_matrix(ro.control_mode).to(dtype)
    cog = robot.cog.to(dtype)

    def body_frame(pts, dirs):  # points relative to the CoG and drive directions (body axes)
        return pts - cog, dirs

    if fmode is None:
        const = body_frame(robot.points, robot.drive_dir.to(dtype))
        pts_fn = lambda k: const  # noqa: E731
    elif fmode == "const":
        const = body_frame(*flipper_pose(robot, fl))
        pts_fn = lambda k: const  # noqa: E731
    else:
        pts_fn = lambda k: body_frame(*flipper_pose(robot, fl[:, k]))  # noqa: E731
    xc0, vc0, R0, w0 = cog_state(st0, cog, Rn)
    y0 = (xc0, vc0, R0.reshape(Rn, 9), w0)
    if opt.stick:  # the start's bristles (a constant of the call)
        y0 = y0 + (initial_bristles(st0, Rn, robot.num_points, dtype, device),)
    h = dt / ro.n_sub
    func = _Dynamics(contact, body, u_all, pts_fn, world_off, dt, opt.external_force, T, h)
    params = [p for p in (contact.table.table, u_all, body.mass, body.J_inv, body.J, body.m_pts, cog, fl)
              if isinstance(p, torch.Tensor) and p.requires_grad]
    times = torch.arange(0, T + 1, dtype=dtype, device=device) * dt
    ys = odeint_adjoint(func, y0, times, method="euler", options={"step_size": h},
                        adjoint_params=tuple(params) if params else ())
    xc, vc, Rf, w = (y[1:] for y in ys[:4])  # [T, R, ...]
    Rm = orthonormalize(Rf.view(T, Rn, 3, 3))
    return assemble_trajectory(cog, contact.half, list(xc), list(Rm), list(vc), list(w), [], [], st0, lead, T, dt,
                               False, ys[4][-1] if opt.stick else None)
