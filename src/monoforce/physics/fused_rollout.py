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
``point_masses`` or the body points). Supported: bilinear or cliff interpolation, normal force model, either
friction law (static friction's bristles are carried in the state and saved per step),
``twist`` or ``tracks`` controls ``[B, T, C]`` / ``[B, K, T, C]``, one sub-step, no flippers, no
external force, no contact output (:func:`fused_supported`), a ``dt`` stable without sub-steps
(:func:`fused_stable`); the callers (``engine.simulate`` with ``method="fused"`` and
:func:`monoforce.physics.fused.simulate_fused`) run ``method="euler"`` for anything else.
"""
from __future__ import annotations

import contextlib
import functools
from typing import NamedTuple

import torch

from .constants import FRICTION_MODEL, INTERPOLATION
from .contact import corner_offsets, corner_rows, face_widths, node_table
from .inputs import initial_bristles, rollout_shape, world_row_offsets
from .integrator import Body, StepConfig, dynamics, kinematics
from .placement import start_state
from .stability import max_stable_dt
from .state import State, Trajectory, cog_state, trajectory_from_cog
from .robot import Robot
from .terrain import Terrain

__all__ = ["fused_rollout", "fused_supported", "fused_stable"]


# ----------------------------------------------------------------------------- per-step pure functions
class Params(NamedTuple):
    """The robot parameters a step is differentiated in: ``pb [N, 3]`` m (points about the CoG, body axes),
    ``mass`` [] kg, inertia ``J`` and its inverse ``J_inv`` ``[3, 3]`` (body axes, about the CoG)."""

    pb: torch.Tensor
    mass: torch.Tensor
    J: torch.Tensor
    J_inv: torch.Tensor


class Static(NamedTuple):
    """The constants of a rollout that get no gradient, built once per call: point masses ``m_pts [N]`` kg,
    drive directions ``db [N, 3]`` (body axes), ``world_off [R, 1]`` (first table row of each rollout's map),
    the step settings ``cfg`` and ``stick`` (static friction: the state carries the points' bristles)."""

    m_pts: torch.Tensor
    db: torch.Tensor
    world_off: torch.Tensor
    cfg: StepConfig
    stick: bool = False


def _step(state, vals, u, par: Params, static: Static):
    """One semi-implicit Euler step of ``state = (xc, vc, Rm, w[, bristle])`` with the corner values ``vals [R, N, 4, 4]``
    given (the cells are a piecewise-constant function of the state, so treating the gathered values as an
    input is exact)."""
    cfg = static.cfg
    pts = kinematics(state, par.pb, cfg.S, cfg.res)
    state, _ = dynamics(vals, pts, u, static.db, None, state, Body(par.mass, par.J, par.J_inv, static.m_pts), cfg)
    return state


def _forward_step(table, state, u, par: Params, static: Static):
    """Kinematics, plain gather, dynamics (no autograd) -> the next state (``xc, vc, Rm, w[, bristle]``) and the
    points' cells."""
    S = static.cfg.S
    cell = kinematics(state, par.pb, S, static.cfg.res).cell
    vals = table[corner_rows(cell, static.world_off, S)].transpose(-1, -2)  # [R, N, 4 ch, 4 corners]
    # the cells are kept (int32) so the backward gathers the same corners without re-running kinematics
    return tuple(_step(state, vals, u, par, static)) + (cell.to(torch.int32),)


def _backward_step(vals, state, u, par: Params, g_next, g_out, static: Static, want_params: bool):
    """VJP of one step at ``state = (xc, vc, Rm, w[, bristle])`` with its gathered corners ``vals [R, N, 4, 4]``,
    for the cotangents ``g_next + g_out`` of its outputs (``g_next`` from the next step, ``g_out`` from the loss;
    each a tuple like the state). ``state``, ``vals``, ``u`` and (with ``want_params``) ``par`` are the primals;
    ``static`` is closed over. The gather stays outside: Inductor's CPU code for indirect loads is scalar and
    de-vectorizes the graph around it (measured: 7 ms per step with it inside, 4.5 ms without).

    Returns the state cotangents (a tuple like the state), the corner-value cotangents as table rows ``[R N 4, C]`` (corner
    order of :func:`.contact.corner_rows`), ``g_u [R, N]`` and, with ``want_params``, the cotangents of
    ``par`` (a :class:`Params`; else None)."""
    f = functools.partial(_step, static=static)
    g = tuple(a + b for a, b in zip(g_next, g_out))
    if want_params:
        _, vjp = torch.func.vjp(f, state, vals, u, par)
        g_state, g_vals, g_u, g_par = vjp(g)
    else:
        _, vjp = torch.func.vjp(lambda s, v, uu: f(s, v, uu, par), state, vals, u)
        g_state, g_vals, g_u = vjp(g)
        g_par = None
    g_rows = g_vals.transpose(-1, -2).reshape(-1, vals.shape[-2])
    return g_state, g_rows, g_u, g_par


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
    """``(static, compile_, table, u [T, R, N], xc0, vc0, R0, w0, pb, mass, J, J_inv, z0)`` -> ``xc, vc [T, R, 3],
    Rm [T, R, 3, 3], w [T, R, 3]`` (the states after each step) and the bristles after the last step ``[R, N, 3]``
    (``z0``: those at the start; both empty without static friction, and neither differentiated). The tensors
    that get a gradient are arguments of their own (autograd tracks only those); the constants come as one
    :class:`Static`."""

    @staticmethod
    def forward(ctx, static: Static, compile_: bool, table, u, xc0, vc0, R0, w0, pb, mass, J, J_inv, z0):
        step = _get("fwd", compile_)
        table, u, xc0, vc0, R0, w0, pb, mass, J, J_inv = (
            t.detach() for t in (table, u, xc0, vc0, R0, w0, pb, mass, J, J_inv))
        par = Params(pb, mass, J, J_inv)
        T = u.shape[0]
        state = (xc0, vc0, R0, w0)
        if static.stick:  # the start's bristles: a constant of this call (no cotangent)
            state = state + (z0.detach(),)
        states, cells = [], []
        for k in range(T):
            with _fast_guards(compile_, k):
                *state, cell = step(table, state, u[k], par, static)
            state = tuple(state)
            cells.append(cell)
            states.append(state)
        # every step's bristles are saved as the backward's primals; only the last ones are returned
        stacked = tuple(torch.stack(s) for s in zip(*states))
        out = stacked[:4]
        zT = state[4] if static.stick else xc0.new_empty(0)
        ctx.static, ctx.compile_ = static, compile_
        ctx.save_for_backward(table, u, xc0, vc0, R0, w0, pb, mass, J, J_inv, torch.stack(cells), *stacked,
                              *((z0.detach(),) if static.stick else ()))
        ctx.mark_non_differentiable(zT)
        return out + (zT,)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_x, g_v, g_R, g_w, g_zT):
        static, compile_ = ctx.static, ctx.compile_
        # detached: the compiled step then sees the same requires_grad flags at every step (no recompiles)
        (table, u, xc0, vc0, R0, w0, pb, mass, J, J_inv, cells, *states) = (t.detach() for t in ctx.saved_tensors)
        z0 = states.pop() if static.stick else None
        need = ctx.needs_input_grad  # (static, compile_, table, u, xc0, vc0, R0, w0, pb, mass, J, J_inv)
        want_params = any(need[8:12])
        par = Params(pb, mass, J, J_inv)
        step = _get("bwd", compile_)
        T = u.shape[0]

        def z(g, like):
            return torch.zeros_like(like) if g is None else g

        g_out = [z(g, t).contiguous() for g, t in zip((g_x, g_v, g_R, g_w), states)]
        s0 = (xc0, vc0, R0, w0)
        # no loss reads the bristles (one zero cotangent serves every step), and the start's are a constant
        no_loss = (torch.zeros_like(z0),) if static.stick else ()
        if static.stick:
            s0 = s0 + (z0,)
        buf = torch.zeros_like(table) if need[2] else None  # ONE map-sized gradient for the whole rollout
        g_u = torch.empty_like(u) if need[3] else None
        acc_par = [torch.zeros_like(t) for t in par] if want_params else None
        C = table.shape[-1]
        S = static.cfg.S
        corner_off = torch.tensor(corner_offsets(S), dtype=torch.long, device=table.device)  # as contact.corner_rows
        c = tuple(torch.zeros_like(t) for t in s0)  # cotangent of the state after step k
        for k in range(T - 1, -1, -1):
            s = s0 if k == 0 else tuple(t[k - 1] for t in states)
            rows = ((cells[k].to(torch.long) + static.world_off).unsqueeze(-1) + corner_off).reshape(-1)  # [R N 4]
            vals = table.index_select(0, rows).view(*cells.shape[1:], 4, C).transpose(-1, -2)
            with _fast_guards(compile_, T - 1 - k):
                c, g_rows, gu_k, g_par = step(vals, s, u[k], par, c, tuple(g[k] for g in g_out) + no_loss, static,
                                              want_params)
            if buf is not None:
                buf.index_put_((rows,), g_rows, accumulate=True)
            if g_u is not None:
                g_u[k] = gu_k
            if want_params:
                for acc, g in zip(acc_par, g_par):
                    acc.add_(g)
        gp = acc_par if want_params else [None] * 4
        cx, cv, cR, cw = c[:4]
        return (None, None, buf, g_u, cx, cv, cR, cw, gp[0], gp[1], gp[2], gp[3], None)


# ----------------------------------------------------------------------------- entry points
def fused_supported(robot: Robot, terrain: Terrain, controls=None, flippers=None, control_mode: str = "twist",
                    external_force=None, return_contacts: bool = False, substeps="auto",
                    interpolation: str = INTERPOLATION, normal_model: str = "normal",
                    friction_model: str = FRICTION_MODEL) -> bool:
    """Whether the fused rollout implements these settings (else the caller runs ``engine.simulate``'s
    ``method="euler"``); a ``dt`` that needs sub-steps also goes there (:func:`fused_stable`). Either
    ``friction_model`` is implemented."""
    return (interpolation in ("bilinear", "cliff") and normal_model == "normal" and external_force is None
            and not return_contacts and substeps in (1, "auto") and control_mode in ("twist", "tracks")
            and flippers is None)


def fused_stable(robot: Robot, terrain: Terrain, dt: float, safety: float, interpolation: str = INTERPOLATION) -> bool:
    """Whether ``dt`` s is stable without sub-steps (the fused rollout has none; else sub-steps or an
    UnstableTimeStepError are ``engine.simulate``'s to give). ``robot`` in the terrain's dtype and device."""
    return not (dt > max_stable_dt(robot, terrain, safety, interpolation=interpolation))


def fused_rollout(robot: Robot, terrain: Terrain, controls, dt: float, state: State | None, control_mode: str,
                  compile_: bool, interpolation: str = INTERPOLATION,
                  friction_model: str = FRICTION_MODEL) -> Trajectory:
    """The fused rollout itself, for settings :func:`fused_supported` and :func:`fused_stable` accept:
    ``controls [B, T, C]`` or ``[B, K, T, C]``, ``dt`` s (a float), ``state`` initial :class:`State` or None
    (placed on the terrain), ``robot`` in the terrain's dtype and device, ``interpolation`` ``"bilinear"`` or
    ``"cliff"``, ``friction_model`` ``"regularized"`` or ``"stick"`` (the bristles, ``[T, R, N, 3]``, are kept
    for the backward like the rigid-body states). Returns a :class:`Trajectory` with rollout shape ``[B]`` or ``[B, K]`` (no contact forces)."""
    dtype = terrain.dtype
    ctrl_in, lead, T, B, K, Rn, C = rollout_shape(robot, terrain, controls, control_mode)
    st0 = start_state(robot, terrain, state, lead, interpolation=interpolation)

    S = terrain.size
    res = float(terrain.resolution)
    widths = face_widths(terrain, interpolation)
    cliff = widths is not None
    table = node_table(terrain, widths)  # [B S S, C], autograd to the terrain tensors outside the Function
    world_off = world_row_offsets(terrain, Rn, B, K)
    A = robot.drive_matrix(control_mode).to(dtype)
    u = (ctrl_in.reshape(Rn, T, C) @ A).transpose(0, 1).contiguous()  # [T, R, N] m/s, one contiguous slice a step
    mass, cog, J = robot.mass.to(dtype), robot.cog.to(dtype), robot.inertia.to(dtype)
    J_inv = torch.linalg.inv(J)
    pb = robot.points.to(dtype) - cog
    xc0, vc0, R0, w0 = cog_state(st0, cog, Rn)
    static = Static(robot.point_masses.to(dtype).detach(), robot.drive_dir.to(dtype).detach(), world_off,
                    StepConfig(float(robot.slip_scale), S, res, dt, cliff=cliff), friction_model == "stick")
    stick = friction_model == "stick"
    z0 = initial_bristles(st0, Rn, robot.num_points, dtype, terrain.device) if stick else xc0.new_empty(0)
    X, V, Rt, W, zT = _Rollout.apply(static, bool(compile_), table, u, xc0.contiguous(), vc0.contiguous(),
                                     R0.contiguous(), w0.contiguous(), pb, mass, J, J_inv, z0)
    per_rollout = lambda Y: Y.transpose(0, 1)  # noqa: E731  [T, R, ...] -> [R, T, ...]
    return trajectory_from_cog(cog, 0.5 * S * res, per_rollout(X), per_rollout(Rt), per_rollout(V),
                              per_rollout(W), st0, lead, T, dt, zT if stick else None)
