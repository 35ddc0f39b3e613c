"""The torch engine and :func:`simulate`, the entry point that checks the inputs and runs a rollout on the
C kernel (:mod:`.kernel`), the torch engine, the fused rollout (:mod:`.fused_rollout`) or the adjoint
(:mod:`.adjoint`). Formulas: docs/physics.md.

The model's pieces live in one module each: :mod:`.state` (State, Trajectory), :mod:`.contact` (lookup and
contact forces), :mod:`.integrator` (the semi-implicit Euler step), :mod:`.stability` (the stable time
step), :mod:`.inputs` and :mod:`.placement` (checked inputs, initial states); their public names are
re-exported here. :func:`initial_state` lives here because settling the robot simulates.
"""
from __future__ import annotations

import math
from typing import Callable

import torch

from ..errors import ConfigError, UnstableTimeStepError
from .constants import DEFAULT_SAFETY, FRICTION_MODEL, GRAVITY, INTERPOLATION, SLIP_EPS  # noqa: F401  (re-exported)
from .contact import ContactModel, grid_coords, interpolate, terrain_forces  # noqa: F401
from .fused_rollout import fused_rollout, fused_stable, fused_supported
from .inputs import (Options, Rollout, flipper_schedule, initial_bristles, rollout_shape, simulate_args,  # noqa: F401
                     world_row_offsets)
from .integrator import Body, StepConfig, compiled, dynamics, full_step, kinematics  # noqa: F401
from .placement import place_on_terrain, start_state  # noqa: F401
from .robot import Robot, flipper_pose
from .stability import contact_mode_factor, max_stable_dt  # noqa: F401
from .state import (State, Trajectory, assemble_trajectory, cog_state, interpolate_states,  # noqa: F401
                    trajectory_from_cog)
from .terrain import Terrain
from .validate import check_options


class _Model(ContactModel):
    """The torch engine's per-simulate constants (contact model, body parameters, drive matrix) and step."""

    def __init__(self, robot: Robot, terrain: Terrain, control_mode: str, interpolation: str, normal_model: str,
                 accumulate: bool = True):
        super().__init__(robot, terrain, interpolation, normal_model, accumulate)
        dtype = terrain.dtype
        self.cog = robot.cog.to(dtype)
        J = robot.inertia.to(dtype)
        self.body = Body(robot.mass.to(dtype), J, torch.linalg.inv(J), self.m_pts)
        self.A = robot.drive_matrix(control_mode).to(dtype)  # [C, N]

    def step(self, state, u, pb, db, world_off, dt, t, external_force=None, want_forces=False, compile_=False):
        """Semi-implicit Euler step of ``state = (xc, vc, Rm, w)`` (``[R, 3]``, ``[R, 3]``, ``[R, 3, 3]``,
        ``[R, 3]``); u ``[R, N]`` m/s; pb ``[N, 3]`` or ``[R, N, 3]`` m points relative to the CoG in body
        axes, db their drive directions (same shape, body axes). Returns the next state, the forces and the
        points (the last two only with ``want_forces``).

        Three stages: kinematics (points, grid cells), the gather of the corner table (custom autograd,
        accumulated map gradient), dynamics (forces, integration). With ``compile_`` the first and last
        run as ``torch.compile``d graphs."""
        cfg = StepConfig(self.vs, self.S, self.res, dt, self.nearest, self.vertical, self.cliff)
        if compile_ and not self.table.accumulate and external_force is None:
            # no map gradient needed: one graph with the gather inside (Inductor fuses the loads)
            state, f, q = compiled("full")(self.table.table, world_off, state, u, pb, db, self.body, cfg)
        else:
            kin, dyn = (compiled("kin"), compiled("dyn")) if compile_ else (kinematics, dynamics)
            pts = kin(state, pb, self.S, self.res)
            vals = self.gather_corners(pts.cell, world_off)
            ext = None if external_force is None else external_force(pts.q, pts.qd, t)
            state, f = dyn(vals, pts, u, db, ext, state, self.body, cfg)
            q = pts.q
        return state, (f if want_forces else None), (q if want_forces else None)


# ----------------------------------------------------------------------------- simulate
# simulate() is long because its docstring documents every argument of the public entry point; its body
# (checks, then one dispatch per backend) is about 50 lines.
def simulate(robot: Robot, terrain: Terrain, controls, dt: float = 0.01, state: State | None = None,
             flippers=None, method: str = "euler", control_mode: str = "twist",
             external_force: Callable | None = None, return_contacts: bool | str = False, substeps="auto",
             interpolation: str = INTERPOLATION, normal_model: str = "normal", safety: float = DEFAULT_SAFETY,
             compile: bool = False, backend: str = "auto", friction_model: str = FRICTION_MODEL) -> Trajectory:
    """Simulate robots driving over terrain.

    Args:
        robot: the :class:`Robot` (its dtype/device follow the terrain's).
        terrain: ``Terrain`` with batch B (or 1, shared by all rollouts).
        controls: ``[B, T, C]`` or ``[B, K, T, C]`` (K sequences per world, terrain not copied).
            ``control_mode="twist"``: C = 2, ``(v m/s, ω rad/s)``; ``"tracks"``: C = P part speeds m/s.
            Control k is held during step k.
        dt: s, time step (output sampling).
        state: initial :class:`State` (base_link pose/velocity, and under static friction optionally the
            bristles ``[..., N, 3]``, e.g. a previous call's ``Trajectory.final``) with batch ``[B]``, ``[B, K]``
            or broadcastable; None = at rest on the terrain at the origin heading +x (geometric
            placement, :func:`place_on_terrain`, relaxed friction).
        flippers: rad (positive raises the tip), ``[F]``, ``[B, F]``, ``[B, K, F]`` (constant) or
            ``[B, T, F]`` / ``[B, K, T, F]`` (per step). Robots with flippers default to 0.
        method: ``"euler"`` (semi-implicit, fixed step, default), ``"adjoint"`` (torchdiffeq
            ``odeint_adjoint`` with its fixed-step euler solver; memory constant in the horizon) or
            ``"fused"`` (the same Euler model as one autograd Function with a per-step VJP and one
            accumulated map gradient, :mod:`monoforce.physics.fused_rollout`; with ``compile=True`` about 3x
            faster forward+backward; unsupported options fall back to ``"euler"``).
        external_force: ``f(points [R, N, 3] m, velocities [R, N, 3] m/s, t float s) -> [R, N, 3] N``
            added per point (R = all rollouts flattened); the torch engine calls it every sub-step. A
            :class:`~monoforce.physics.layer.PenetrableLayer` (vegetation) is such a callable that the C
            kernel also applies itself, when no gradient is required.
        return_contacts: ``True``: also return ``contact_forces [..., T, N, 3]`` N, world ``points`` and
            ``contact_force_total [..., T, 3]`` N; ``"total"``: only ``contact_force_total`` (what
            traversability costs need; the kernel computes it, differentiably).
        substeps: ``"auto"`` (default): the smallest count making ``dt / substeps`` stable on this terrain
            (steep faces and high friction need more, see :func:`max_stable_dt`); or an int, and an
            :class:`UnstableTimeStepError` if ``dt / substeps`` is not stable.
        interpolation: ``"cliff"`` (default: bilinear, but a jump between neighbouring nodes steeper than 56°
            over the cell, which the neighbouring edges do not continue, becomes a near-vertical face,
            docs/physics.md "Cliffs"), ``"bilinear"`` (the paper's surface: a step is a ramp one cell wide) or
            ``"nearest"`` (piecewise constant, vertical normals).
        normal_model: ``"normal"`` (force along the surface normal, default) or ``"vertical"``.
        safety: fraction of the explicit stability limit allowed (see :func:`max_stable_dt`).
        compile: run the torch engine's step through ``torch.compile`` (warm-up cost; see BENCHMARKS.md).
        friction_model: ``"stick"`` (default: static friction, a tangential spring-damper per contact capped
            at μN, so a robot below the friction angle stays put; its per-point deflections are
            ``State.bristle``, carried by ``Trajectory.final``; every method and backend) or ``"regularized"``
            (the paper's regularized Coulomb law, smooth in the slip, but a parked robot creeps).
        backend: how ``method="euler"`` is computed — ``"auto"`` (default): the compiled C rollout kernel
            (:mod:`monoforce.physics.kernel`, forward and hand-derived reverse pass, parallel over
            rollouts) when the call is on the CPU and uses only what it supports, else the torch engine;
            ``"kernel"``: the kernel or a ConfigError saying why not; ``"torch"``: the torch engine
            (autograd through every step; the reference the kernel is tested against). Same model and
            results (to float rounding) either way.

    Returns:
        :class:`Trajectory` with rollout shape ``[B]`` or ``[B, K]``.

    Raises:
        ShapeError, NonFiniteError, UnstableTimeStepError, ConfigError.
    """
    # over 80 lines only by the docstring above: the one public entry point documents every option; the
    # body validates, places the robot and dispatches to a backend
    dt, substeps, safety = simulate_args(robot, terrain, controls, dt, state, substeps, safety, flippers)  # inputs.py
    check_options(method, return_contacts, backend, interpolation, normal_model, friction_model)
    dtype, device = terrain.dtype, terrain.device
    robot = robot.to(device=device, dtype=dtype) if (robot.dtype != dtype or robot.device != device) else robot
    if method == "fused":
        if fused_supported(robot, terrain, flippers=flippers, control_mode=control_mode,
                           external_force=external_force, return_contacts=return_contacts, substeps=substeps,
                           interpolation=interpolation, normal_model=normal_model,
                           friction_model=friction_model) and fused_stable(robot, terrain, dt, safety, interpolation):
            return fused_rollout(robot, terrain, controls, dt, state, control_mode, compile, interpolation,
                                 friction_model)
        method, backend = "euler", "auto"  # what the fused rollout does not implement: the Euler engine, any backend
    controls, lead, T, B, K, Rn, C = rollout_shape(robot, terrain, controls, control_mode)
    n_sub = _substeps(robot, terrain, dt, substeps, safety, normal_model, interpolation)
    fmode, fl = flipper_schedule(robot, flippers, lead, T, dtype, device)
    st0 = start_state(robot, terrain, state, lead, flippers=_placement_flippers(robot, terrain, state, fmode, fl, B, K),
                      interpolation=interpolation)
    ro = Rollout(controls.reshape(Rn, T, C), dt, n_sub, st0, fmode, fl, control_mode, lead, K)
    opt = Options(interpolation, normal_model, friction_model, external_force, return_contacts, compile)
    if method == "euler" and backend != "torch":
        from . import kernel

        why = kernel.unsupported_reason(robot, terrain, external_force=external_force, return_contacts=return_contacts,
                                        interpolation=interpolation, normal_model=normal_model,
                                        control_mode=control_mode,
                                        point_elements=Rn * T * robot.num_points * 3 if fmode == "time" else 0,
                                        needs_grad=external_force is not None
                                        and _needs_grad(robot, terrain, controls, state, flippers, external_force))
        if why is None:
            return _run_kernel(robot, terrain, ro, opt)
        if backend == "kernel":
            raise ConfigError(f"backend='kernel' cannot run this call: {why}")
    if method == "adjoint":
        from .adjoint import simulate_adjoint

        return simulate_adjoint(robot, terrain, ro, opt)
    return _run_torch_engine(robot, terrain, ro, opt)


def initial_state(robot: Robot, terrain: Terrain, x=0.0, y=0.0, yaw=0.0, settle: bool = True,
                  settle_time: float = 1.5, dt: float = 0.01, flippers=None, interpolation: str = INTERPOLATION,
                  friction_model: str = FRICTION_MODEL) -> State:
    """A state at rest on the terrain at ``(x, y)`` m with heading ``yaw`` rad (default: the map origin,
    heading +x). ``x, y, yaw`` scalars or ``[B]``; returns batch ``[B]`` (B = terrain batch).

    ``settle=False``: geometric placement (:func:`place_on_terrain`, zero penetration, so the robot
    first sinks by its static sinkage). ``settle=True``: then simulate ``settle_time`` s with zero
    controls and return the final pose with zero velocities and, under static friction, the settled
    bristles (the robot rests at its static sinkage, its friction already carrying its weight on a slope;
    under the regularized law it may have crept a little, see docs/physics.md). Differentiable w.r.t. the
    terrain (the bristles are not).
    ``interpolation`` and ``friction_model``: the surface and the friction law, as in :func:`simulate` (pass the
    ones the rollouts will use).
    """
    st = place_on_terrain(robot, terrain, x, y, yaw, flippers, interpolation=interpolation)
    if not settle:
        return st
    T = max(1, int(round(settle_time / dt)))
    B = terrain.batch_size
    ctrl = torch.zeros(B, T, 2, dtype=terrain.dtype, device=terrain.device)
    traj = simulate(robot, terrain, ctrl, dt=dt, state=st, flippers=flippers, substeps="auto",
                    interpolation=interpolation, friction_model=friction_model)
    fin = traj.final  # at rest, its static friction keeps the load it settled with (the bristles)
    return State(fin.x, fin.R, torch.zeros_like(fin.v), torch.zeros_like(fin.omega), fin.bristle)


def _placement_flippers(robot: Robot, terrain: Terrain, state, fmode, fl, B: int, K: int):
    """Flipper angles ``[B or 1, F]`` rad to place the robot with when ``state`` is None (each world's first
    sequence, first step), else None."""
    if state is not None or fmode is None:
        return None
    fl0 = (fl if fmode == "const" else fl[:, 0]).reshape(B, K, robot.num_flippers)[:, 0]
    return fl0[:1] if terrain.batch_size == 1 else fl0


def _needs_grad(robot: Robot, terrain: Terrain, controls, state, flippers, external_force) -> bool:
    """Whether autograd would need a reverse pass through this call (some input requires a gradient)."""
    if not torch.is_grad_enabled():
        return False
    ts = [terrain.height, terrain.stiffness, terrain.damping, terrain.friction, controls, robot.points,
          robot.point_masses, robot.mass, robot.cog, robot.inertia,
          *(getattr(external_force, n, None) for n in ("top", "support", "stiffness", "drag", "point_masses"))]
    if state is not None:
        ts += [state.x, state.R, state.v, state.omega]
    if isinstance(flippers, torch.Tensor):
        ts.append(flippers)
    return any(isinstance(t, torch.Tensor) and t.requires_grad for t in ts)


def _run_kernel(robot: Robot, terrain: Terrain, ro: Rollout, opt: Options) -> Trajectory:
    """The C rollout kernel on the rollouts ``ro`` (the caller checked that it supports the call and ``opt``)."""
    from . import kernel

    Rn, T = ro.controls.shape[:2]
    pts, dirs = (None, None) if ro.fmode is None else flipper_pose(robot, ro.fl)  # [R, N, 3] or [R, T, N, 3]
    cog = robot.cog.to(terrain.dtype)
    z0 = initial_bristles(ro.st0, Rn, robot.num_points, terrain.dtype, terrain.device) if opt.stick else None
    xc, vc, Rm, w, Ft, zT = kernel.rollout(robot, terrain, ro.controls, ro.dt, *cog_state(ro.st0, cog, Rn), ro.n_sub,
                                           ro.control_mode, ro.K, points=pts, drive_dirs=dirs, bristle=z0,
                                           layer=opt.external_force, cliff=opt.cliff)
    out = trajectory_from_cog(cog, 0.5 * terrain.size * terrain.resolution, xc, Rm, vc, w, ro.st0, ro.lead, T, ro.dt,
                              zT)
    if opt.return_contacts:
        out.contact_force_total = Ft.reshape(*ro.lead, T, 3)
    return out


def _substeps(robot: Robot, terrain: Terrain, dt: float, substeps, safety: float, normal_model: str,
              interpolation: str) -> int:
    """Sub-steps per output step: the smallest stable count (``"auto"``), or ``substeps`` checked."""
    dt_max = max_stable_dt(robot, terrain, safety, normal_model=normal_model, interpolation=interpolation)
    if substeps == "auto":
        return max(1, int(math.ceil(dt / dt_max - 1e-9)))
    else:  # a positive int (validate.check_substeps)
        n_sub = int(substeps)
        if dt / n_sub > dt_max:
            raise UnstableTimeStepError(
                f"dt / substeps = {dt / n_sub:.4g} s is too large for the contact on this terrain (max stiffness "
                f"{float(terrain.stiffness.detach().max()):.4g} s^-2, damping {float(terrain.damping.detach().max()):.4g} "
                f"s^-1, friction {float(terrain.friction.detach().max()):.3g}, steepest slope included; largest "
                f"stable dt {dt_max:.4g} s at safety {safety}); use dt <= {dt_max:.4g}, substeps >= "
                f"{int(math.ceil(dt / dt_max - 1e-9))} or substeps='auto' (the default)")
    return n_sub


def _run_torch_engine(robot: Robot, terrain: Terrain, ro: Rollout, opt: Options) -> Trajectory:
    """The torch engine on the rollouts ``ro``: the step as torch ops with autograd through every step
    (``backend="torch"``); ``opt.stick``: static friction (per-point bristle deflections carried in the step
    state)."""
    dtype, device = terrain.dtype, terrain.device
    Rn, T = ro.controls.shape[:2]
    B = ro.lead[0]
    model = _Model(robot, terrain, ro.control_mode, opt.interpolation, opt.normal_model)
    world_off = world_row_offsets(terrain, Rn, B, ro.K)  # [R, 1] first node row of each rollout's map
    u_all = ro.controls @ model.A  # [R, T, N] per-point track speeds (cheap: one matmul for the whole horizon)
    cog = model.cog
    pts_const, dirs_const = robot.points, robot.drive_dir.to(dtype)
    if ro.fmode == "const":
        pts_const, dirs_const = flipper_pose(robot, ro.fl)  # [R, N, 3] each
    # CoG state from the base_link state
    state = cog_state(ro.st0, cog, Rn)
    if opt.stick:
        state = state + (initial_bristles(ro.st0, Rn, robot.num_points, dtype, device),)
    step = model.step
    xs, Rs, vs, ws, fs, qs = [], [], [], [], [], []
    hdt = ro.dt / ro.n_sub
    for k in range(T):
        pts, db = (pts_const, dirs_const) if ro.fmode != "time" else flipper_pose(robot, ro.fl[:, k])
        pb = pts - cog
        u = u_all[:, k].contiguous()  # same strides for every horizon (no torch.compile recompiles)
        for j in range(ro.n_sub):
            want = bool(opt.return_contacts) and j == ro.n_sub - 1
            state, f, q = step(state, u, pb, db, world_off, hdt, (k * ro.n_sub + j) * hdt, opt.external_force, want,
                               opt.compile)
        xc, vc, Rm, w = state[:4]
        xs.append(xc)
        Rs.append(Rm)
        vs.append(vc)
        ws.append(w)
        if opt.return_contacts == "total":
            fs.append(f.sum(-2))
        elif opt.return_contacts:
            fs.append(f)
            qs.append(q)
    return assemble_trajectory(cog, model.half, xs, Rs, vs, ws, fs, qs, ro.st0, ro.lead, T, ro.dt,
                               opt.return_contacts, state[4] if opt.stick else None)

