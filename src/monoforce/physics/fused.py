"""Fused Euler rollout: the whole rollout is ONE ``torch.autograd.Function``.

Same model as :func:`monoforce.physics.engine.simulate` with ``method="euler"`` (it calls the
stage functions :func:`~monoforce.physics.integrator.kinematics` and
:func:`~monoforce.physics.integrator.dynamics` -- which call ``grid_coords``, ``interpolate`` and
``terrain_forces`` -- never copies of them), but without per-step autograd graphs:

* forward: a plain loop over the steps (autograd off inside the Function); it keeps only the
  per-step rigid-body states (CoG position/velocity, rotation, angular velocity: 18 numbers per
  rollout and step) and each point's grid cell (int32, ``[T, R, N]``);
* backward: a reverse loop; each step gathers its 4 corner rows of the node table
  (``index_select``, outside any compiled graph) and takes the vector-Jacobian product of the pure
  step function (which re-runs the step's kinematics and dynamics) with ``torch.func.vjp``. The
  gathered corner values ``[R, N, 4 ch, 4 corners]`` are a primal, so the map gradient is
  ``index_put_(accumulate=True)``-ed into ONE table-sized buffer for the whole rollout; nothing
  map-sized is allocated per step;
* with ``compile=True`` the forward step (gather inside) and the backward VJP step are each one
  ``torch.compile``d graph (cold compile 20-60 s on a loaded 2-core CPU, warm about 10 s).
  Without ``compile`` the eager ``torch.func.vjp`` is slower than the engine's autograd: use it for
  tests and small cases only.

Measured (``benchmarks/physics_fused.py --threads 1``, B = 64, marv, loaded 2-core machine,
compile=True, side by side in one process): fwd+bwd 2.6-3.3x faster than the straightforward
baseline and 2.6-4.8x faster than the eager engine (not the 10x once aimed at: the two
Inductor graphs themselves, about 3 ms forward and 5 ms backward per step for 12 k points, dominate).
Not twice differentiable (``once_differentiable``).

Gradients flow to the terrain tensors (height, stiffness, damping, friction), the controls, the
initial state (x, R, v, omega) and the robot's ``mass``, ``cog`` and ``inertia`` (not to
``point_masses`` or the body points). Supported: bilinear interpolation, normal force model,
``twist`` or ``tracks`` controls ``[B, T, C]`` / ``[B, K, T, C]``, one sub-step, no flippers, no
external force, no contact output; anything else falls back to :func:`engine.simulate`.
"""
from __future__ import annotations

import contextlib
import functools
import math

import torch

from ..errors import ConfigError
from .constants import DEFAULT_SAFETY
from .contact import corner_offsets, corner_rows
from .inputs import rollout_shape
from .integrator import Body, StepConfig, dynamics, kinematics
from .lookup import corner_table
from .placement import start_state
from .stability import max_stable_dt
from .state import State, Trajectory, cog_state, trajectory_from_cog
from .robot import Robot
from .terrain import Terrain

__all__ = ["simulate_fused", "fused_supported"]


# ----------------------------------------------------------------------------- per-step pure functions
def _step(xc, vc, Rm, w, vals, u, pb, mass, J, J_inv, m_pts, db, S: int, res: float, dt: float, vs: float):
    """One semi-implicit Euler step with the corner values ``vals [R, N, 4, 4]`` given (the cells are a
    piecewise-constant function of the state, so treating the gathered values as an input is exact)."""
    state = (xc, vc, Rm, w)
    pts = kinematics(state, pb, S, res)
    state, _ = dynamics(vals, pts, u, db, None, state, Body(mass, J, J_inv, m_pts), StepConfig(vs, S, res, dt))
    return state


def _forward_step(table, world_off, xc, vc, Rm, w, u, pb, mass, J, J_inv, m_pts, db, S: int, res: float, dt: float,
                  vs: float):
    """Kinematics, plain gather, dynamics (no autograd) -> next ``xc, vc, Rm, w``."""
    cell = kinematics((xc, vc, Rm, w), pb, S, res).cell
    vals = table[corner_rows(cell, world_off, S)].transpose(-1, -2)  # [R, N, 4 ch, 4 corners]
    # the cells are kept (int32) so the backward gathers the same corners without re-running kinematics
    return tuple(_step(xc, vc, Rm, w, vals, u, pb, mass, J, J_inv, m_pts, db, S, res, dt, vs)) + (cell.to(torch.int32),)


def _backward_step(vals, xc, vc, Rm, w, u, pb, mass, J, J_inv, m_pts, db, gxc, gvc, gR, gw, ox, ov, oR, ow, S: int,
                   res: float, dt: float, vs: float, want_params: bool):
    """VJP of one step at the state ``(xc, vc, Rm, w)`` with its gathered corners ``vals [R, N, 4, 4]``,
    for the cotangents ``g* + o*`` of its outputs (``g*`` from the next step, ``o*`` from the loss). The
    gather stays outside: Inductor's CPU code for indirect loads is scalar and de-vectorizes the graph
    around it (measured: 7 ms per step with it inside, 4.5 ms without).

    Returns the state cotangents, the corner-value cotangents as table rows ``[R N 4, C]`` (corner order
    of :func:`.contact.corner_rows`), ``g_u [R, N]`` and, with ``want_params``, the cotangents of ``pb [N, 3]``,
    ``mass``, ``J``, ``J_inv`` (else None)."""
    f = functools.partial(_step, m_pts=m_pts, db=db, S=S, res=res, dt=dt, vs=vs)
    gxc, gvc, gR, gw = gxc + ox, gvc + ov, gR + oR, gw + ow
    if want_params:
        _, vjp = torch.func.vjp(f, xc, vc, Rm, w, vals, u, pb, mass, J, J_inv)
        g = vjp((gxc, gvc, gR, gw))
        g_par = g[6:]
    else:
        _, vjp = torch.func.vjp(lambda *p: f(*p, pb, mass, J, J_inv), xc, vc, Rm, w, vals, u)
        g = vjp((gxc, gvc, gR, gw))
        g_par = None
    g_rows = g[4].transpose(-1, -2).reshape(-1, vals.shape[-2])
    return g[0], g[1], g[2], g[3], g_rows, g[5], g_par


_COMPILED = {}
#: Inductor options of the two compiled step graphs (e.g. ``{"cpp_wrapper": True}``); set before the first call.
COMPILE_OPTIONS: dict = {}


def _fast_guards(compile_: bool, k: int):
    """After the first call of a loop (full guards: picks or compiles the graph for these shapes), the
    remaining calls see identical shapes, dtypes and flags: evaluate only the guards that tell the cached
    graphs apart (the per-call guard check otherwise costs about as much as a small kernel)."""
    if compile_ and k > 0:
        return torch.compiler.set_stance("default", skip_guard_eval_unsafe=True)
    return contextlib.nullcontext()


def _get(name: str, compile_: bool):
    fn = {"fwd": _forward_step, "bwd": _backward_step}[name]
    if not compile_:
        return fn
    if name not in _COMPILED:
        _COMPILED[name] = torch.compile(fn, dynamic=False, options=dict(COMPILE_OPTIONS) or None)
    return _COMPILED[name]


# ----------------------------------------------------------------------------- the rollout function
class _Rollout(torch.autograd.Function):
    """``(table, u [T, R, N], xc0, vc0, R0, w0, pb, mass, J, J_inv)`` -> ``xc, vc [T, R, 3], Rm [T, R, 3, 3],
    w [T, R, 3]`` (the states after each step)."""

    @staticmethod
    def forward(ctx, cfg, table, world_off, u, xc0, vc0, R0, w0, pb, mass, J, J_inv, m_pts, db):
        S, res, dt, vs, compile_ = cfg
        step = _get("fwd", compile_)
        table, u, xc0, vc0, R0, w0, pb, mass, J, J_inv = (
            t.detach() for t in (table, u, xc0, vc0, R0, w0, pb, mass, J, J_inv))
        T = u.shape[0]
        xs, vcs, Rs, ws, cells = [], [], [], [], []
        xc, vc, Rm, w = xc0, vc0, R0, w0
        for k in range(T):
            with _fast_guards(compile_, k):
                xc, vc, Rm, w, cell = step(table, world_off, xc, vc, Rm, w, u[k], pb, mass, J, J_inv, m_pts, db, S, res,
                                           dt, vs)
            cells.append(cell)
            xs.append(xc)
            vcs.append(vc)
            Rs.append(Rm)
            ws.append(w)
        out = (torch.stack(xs), torch.stack(vcs), torch.stack(Rs), torch.stack(ws))
        ctx.cfg = cfg
        ctx.save_for_backward(table, world_off, u, xc0, vc0, R0, w0, pb, mass, J, J_inv, m_pts, db, torch.stack(cells),
                              *out)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_x, g_v, g_R, g_w):
        S, res, dt, vs, compile_ = ctx.cfg
        # detached: the compiled step then sees the same requires_grad flags at every step (no recompiles)
        (table, world_off, u, xc0, vc0, R0, w0, pb, mass, J, J_inv, m_pts, db, cells, X, V, Rt, W) = (
            t.detach() for t in ctx.saved_tensors)
        need = ctx.needs_input_grad  # (cfg, table, world_off, u, xc0, vc0, R0, w0, pb, mass, J, J_inv, m_pts)
        want_params = any(need[8:12])
        step = _get("bwd", compile_)
        T = u.shape[0]

        def z(g, like):
            return torch.zeros_like(like) if g is None else g

        g_x, g_v, g_R, g_w = (z(g, t).contiguous() for g, t in ((g_x, X), (g_v, V), (g_R, Rt), (g_w, W)))
        buf = torch.zeros_like(table) if need[1] else None  # ONE map-sized gradient for the whole rollout
        g_u = torch.empty_like(u) if need[3] else None
        par = [torch.zeros_like(t) for t in (pb, mass, J, J_inv)] if want_params else None
        C = table.shape[-1]
        corner_off = torch.tensor(corner_offsets(S), dtype=torch.long, device=table.device)  # as contact.corner_rows
        cx, cv, cR, cw = (torch.zeros_like(t) for t in (xc0, vc0, R0, w0))  # cotangent of the state after step k
        for k in range(T - 1, -1, -1):
            if k == 0:
                s = (xc0, vc0, R0, w0)
            else:
                s = (X[k - 1], V[k - 1], Rt[k - 1], W[k - 1])
            rows = ((cells[k].to(torch.long) + world_off).unsqueeze(-1) + corner_off).reshape(-1)  # [R N 4]
            vals = table.index_select(0, rows).view(*cells.shape[1:], 4, C).transpose(-1, -2)
            with _fast_guards(compile_, T - 1 - k):
                cx, cv, cR, cw, g_rows, gu_k, g_par = step(vals, *s, u[k], pb, mass, J, J_inv, m_pts, db, cx, cv, cR, cw,
                                                           g_x[k], g_v[k], g_R[k], g_w[k], S, res, dt, vs, want_params)
            if buf is not None:
                buf.index_put_((rows,), g_rows, accumulate=True)
            if g_u is not None:
                g_u[k] = gu_k
            if want_params:
                for acc, g in zip(par, g_par):
                    acc.add_(g)
        gp = par if want_params else [None] * 4
        return (None, buf, None, g_u, cx, cv, cR, cw, gp[0], gp[1], gp[2], gp[3], None, None)


# ----------------------------------------------------------------------------- public entry point
def fused_supported(robot: Robot, terrain: Terrain, controls=None, flippers=None, control_mode: str = "twist",
                    external_force=None, return_contacts: bool = False, substeps="auto", interpolation: str = "bilinear",
                    normal_model: str = "normal", friction_model: str = "regularized") -> bool:
    """Whether :func:`simulate_fused` runs these settings itself (else it calls ``engine.simulate``)."""
    return (interpolation == "bilinear" and normal_model == "normal" and external_force is None
            and friction_model == "regularized"
            and not return_contacts and substeps in (1, "auto") and control_mode in ("twist", "tracks")
            and flippers is None)


def simulate_fused(robot: Robot, terrain: Terrain, controls, dt: float = 0.01, state: State | None = None,
                   compile: bool = False, **kwargs) -> Trajectory:
    """:func:`monoforce.simulate` (``method="euler"``) as one fused autograd function.

    Args and result as :func:`engine.simulate`: ``controls [B, T, C]`` or ``[B, K, T, C]``, ``dt`` s,
    ``state`` initial :class:`State` or None (placed on the terrain). ``compile``: run the forward and
    backward step through ``torch.compile`` (much faster per step; cold compile tens of seconds on CPU).
    ``kwargs`` (``flippers``, ``control_mode``, ``external_force``, ``return_contacts``, ``substeps``,
    ``interpolation``, ``normal_model``, ``safety``) are those of ``engine.simulate``; settings this
    rollout does not support (see :func:`fused_supported`) or a ``dt`` needing sub-steps run
    ``engine.simulate`` instead (same result, slower backward).

    Returns:
        :class:`Trajectory` with rollout shape ``[B]`` or ``[B, K]`` (no contact forces).
    """
    opts = {k: kwargs[k] for k in ("flippers", "control_mode", "external_force", "return_contacts", "substeps",
                                   "interpolation", "normal_model", "friction_model") if k in kwargs}
    unknown = set(kwargs) - set(opts) - {"safety"}
    if unknown:
        raise ConfigError(f"simulate_fused got unknown arguments {sorted(unknown)}")
    if kwargs.get("method", "euler") != "euler":
        raise ConfigError("simulate_fused is the 'euler' method")
    if not isinstance(robot, Robot):
        raise ConfigError(f"robot must be a monoforce.Robot, got {type(robot).__name__}")
    if not isinstance(terrain, Terrain):
        raise ConfigError(f"terrain must be a monoforce.Terrain, got {type(terrain).__name__}")

    def fallback():
        from . import engine  # the general path (imported here: engine dispatches to this module)

        return engine.simulate(robot, terrain, controls, dt=dt, state=state, method="euler", compile=compile,
                               **kwargs)

    if not fused_supported(robot, terrain, **opts):
        return fallback()
    dtype, device = terrain.dtype, terrain.device
    robot = robot.to(device=device, dtype=dtype) if (robot.dtype != dtype or robot.device != device) else robot
    dt = float(dt)
    if not (dt > 0) or not math.isfinite(dt):
        raise ConfigError(f"dt must be a positive number of seconds, got {dt}")
    safety = kwargs.get("safety", DEFAULT_SAFETY)
    if dt > max_stable_dt(robot, terrain, safety):
        # sub-steps needed ("auto") or an UnstableTimeStepError to raise: the engine does both
        return fallback()
    control_mode = opts.get("control_mode", "twist")
    ctrl_in, lead, T, B, K, Rn, C = rollout_shape(robot, terrain, controls, control_mode)
    st0 = start_state(robot, terrain, state, lead)

    S = terrain.size
    res = float(terrain.resolution)
    table = corner_table(terrain.stacked())  # [B S S, 4], autograd to the terrain tensors outside the Function
    world = (torch.arange(Rn, device=device) // K) if terrain.batch_size == B else torch.zeros(
        Rn, dtype=torch.long, device=device)
    world_off = (world * S * S)[:, None]
    A = robot.drive_matrix(control_mode).to(dtype)
    u = (ctrl_in.reshape(Rn, T, C) @ A).transpose(0, 1).contiguous()  # [T, R, N] m/s, one contiguous slice a step
    mass, cog, J = robot.mass.to(dtype), robot.cog.to(dtype), robot.inertia.to(dtype)
    J_inv = torch.linalg.inv(J)
    pb = robot.points.to(dtype) - cog
    xc0, vc0, R0, w0 = cog_state(st0, cog, Rn)
    cfg = (S, res, dt, float(robot.slip_scale), bool(compile))
    m_pts = robot.point_masses.to(dtype).detach()
    X, V, Rt, W = _Rollout.apply(cfg, table, world_off, u, xc0.contiguous(), vc0.contiguous(), R0.contiguous(),
                                 w0.contiguous(), pb, mass, J, J_inv, m_pts, robot.drive_dir.to(dtype).detach())
    per_rollout = lambda Y: Y.transpose(0, 1)  # noqa: E731  [T, R, ...] -> [R, T, ...]
    return trajectory_from_cog(cog, 0.5 * S * res, per_rollout(X), per_rollout(Rt), per_rollout(V),
                              per_rollout(W), st0, lead, T, dt)
