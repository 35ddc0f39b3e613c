"""The differentiable rigid-body / terrain contact engine (formulas in docs/physics.md).

Pure functions on a static :class:`~monoforce.physics.robot.Robot` and
:class:`~monoforce.physics.terrain.Terrain` plus a :class:`State`. The public entry point is
:func:`simulate`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace as dc_replace
from typing import Callable, Optional

import torch

from ..errors import ConfigError, NonFiniteError, ShapeError, UnstableTimeStepError
from ..geometry import exp_so3, log_so3, yaw_matrix
from ..utils.checks import check_finite
from .lookup import CornerTable, corner_table
from .robot import Robot, flipper_pose, point_inertia
from .terrain import Terrain
from .validate import check_safety, simulate_args

GRAVITY = 9.81  # m/s^2
SLIP_EPS = 1e-6  # m/s, regularizes |s| at zero slip (keeps the friction direction differentiable)
DEFAULT_SAFETY = 0.6  # fraction of the explicit stability limit that dt may use


# ----------------------------------------------------------------------------- state
@dataclass
class State:
    """Rigid-body state of a batch of rollouts, all in the map frame.

    Attributes:
        x: ``[..., 3]`` m, position of the base_link origin.
        R: ``[..., 3, 3]`` rotation body -> map (``p_map = R p_body + x``).
        v: ``[..., 3]`` m/s, velocity of the base_link origin (map frame).
        omega: ``[..., 3]`` rad/s, angular velocity (map frame).
    """

    x: torch.Tensor
    R: torch.Tensor
    v: torch.Tensor
    omega: torch.Tensor

    @property
    def batch_shape(self) -> torch.Size:
        return self.x.shape[:-1]

    def to(self, *args, **kwargs) -> "State":
        return State(self.x.to(*args, **kwargs), self.R.to(*args, **kwargs), self.v.to(*args, **kwargs),
                     self.omega.to(*args, **kwargs))

    def detach(self) -> "State":
        return State(self.x.detach(), self.R.detach(), self.v.detach(), self.omega.detach())

    def __getitem__(self, index) -> "State":
        return State(self.x[index], self.R[index], self.v[index], self.omega[index])

    def expand(self, *shape) -> "State":
        shape = tuple(shape)
        return State(self.x.expand(*shape, 3), self.R.expand(*shape, 3, 3), self.v.expand(*shape, 3),
                     self.omega.expand(*shape, 3))

    @staticmethod
    def at_rest(x, R=None, dtype=torch.float32, device=None) -> "State":
        """Zero-velocity state at base positions ``x [..., 3]`` m (``R`` default identity)."""
        x = torch.as_tensor(x, dtype=dtype, device=device)
        if R is None:
            R = torch.eye(3, dtype=x.dtype, device=x.device).expand(*x.shape[:-1], 3, 3).clone()
        return State(x, R, torch.zeros_like(x), torch.zeros_like(x))


@dataclass
class Trajectory:
    """Result of :func:`simulate`. ``[...]`` is the rollout shape (``[B]`` or ``[B, K]``).

    Attributes:
        t: ``[T]`` s, ``t[k] = (k + 1) dt`` (the state after step k).
        x: ``[..., T, 3]`` m base_link position; R ``[..., T, 3, 3]``; v ``[..., T, 3]`` m/s base_link
            velocity; omega ``[..., T, 3]`` rad/s (all map frame).
        left_map: ``[..., T]`` bool, the CoG was outside the map (properties are edge-replicated there).
        contact_forces: ``[..., T, N, 3]`` N, terrain force (normal + tangential) on each point during step
            k, or None.
        contact_force_total: ``[..., T, 3]`` N, the same summed over the points (``return_contacts=True``
            or ``"total"``), or None.
        initial: the :class:`State` at t = 0.
        dt: s.
    """

    t: torch.Tensor
    x: torch.Tensor
    R: torch.Tensor
    v: torch.Tensor
    omega: torch.Tensor
    left_map: torch.Tensor
    initial: State
    dt: float
    contact_forces: Optional[torch.Tensor] = None
    points: Optional[torch.Tensor] = None  # [..., T, N, 3] m world points where contact_forces[k] act
    # (the points at the start of step k, i.e. of the state after step k - 1)
    contact_force_total: Optional[torch.Tensor] = None  # [..., T, 3] N, contact_forces summed over the points

    @property
    def final(self) -> State:
        return State(self.x[..., -1, :], self.R[..., -1, :, :], self.v[..., -1, :], self.omega[..., -1, :])

    def state(self, k: int) -> State:
        """State after step ``k`` (``k = -1`` is the last)."""
        return State(self.x[..., k, :], self.R[..., k, :, :], self.v[..., k, :], self.omega[..., k, :])

    def interpolate(self, times) -> tuple[torch.Tensor, torch.Tensor]:
        """Pose at arbitrary times, using the initial state at t = 0.

        Args:
            times: ``[M]`` s shared by all rollouts, or ``[..., M]`` s per rollout (clamped to
                ``[0, t[-1]]``).
        Returns:
            ``x [..., M, 3]`` m (linear) and ``R [..., M, 3, 3]`` (geodesic between neighbouring steps).
        """
        return interpolate_states(self.initial.x, self.initial.R, self.x, self.R, self.dt, times)


def interpolate_states(x0, R0, x, R, dt: float, times) -> tuple[torch.Tensor, torch.Tensor]:
    """Poses of rollouts at arbitrary times — the one implementation every replay uses.

    Args:
        x0 ``[..., 3]``, R0 ``[..., 3, 3]``: the state at t = 0.
        x ``[..., S, 3]``, R ``[..., S, 3, 3]``: the states at ``t_k = (k + 1) dt`` (Trajectory convention).
        times: ``[M]`` s (shared) or ``[..., M]`` s (per rollout), clamped to ``[0, S dt]``.
    Returns:
        ``x [..., M, 3]`` (linear) and ``R [..., M, 3, 3]`` (``R_k exp(a log(R_kᵀ R_{k+1}))``).
    """
    lead = x.shape[:-2]
    S = x.shape[-2]
    times = torch.as_tensor(times, dtype=x.dtype, device=x.device)
    if times.dim() == 1:
        times = times.expand(*lead, times.shape[0])
    xs = torch.cat([x0.unsqueeze(-2).expand(*lead, 1, 3), x], -2)  # [..., S+1, 3] at k dt
    Rs = torch.cat([R0.unsqueeze(-3).expand(*lead, 1, 3, 3), R], -3)
    s = (times / dt).clamp(0, S)
    k0 = torch.floor(s).long().clamp(max=S - 1)  # [..., M]
    a = (s - k0.to(s.dtype)).unsqueeze(-1)
    take = lambda y, k: torch.gather(y, len(lead), k.reshape(*k.shape, *([1] * (y.dim() - len(lead) - 1)))  # noqa: E731
                                     .expand(*k.shape, *y.shape[len(lead) + 1:]))
    x_a, x_b = take(xs, k0), take(xs, k0 + 1)
    R_a, R_b = take(Rs, k0), take(Rs, k0 + 1)
    rel = log_so3(R_a.transpose(-1, -2) @ R_b)
    return x_a + a * (x_b - x_a), R_a @ exp_so3(a * rel)


# ----------------------------------------------------------------------------- helpers
def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product on the last dim with broadcasting (cheaper than linalg.cross here)."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def max_stable_dt(robot: Robot, terrain: Terrain, safety: float = DEFAULT_SAFETY, normal_model: str = "normal",
                  interpolation: str = "bilinear") -> float:
    """Largest dt (s) at which semi-implicit Euler is stable on the stiffest contact mode.

    Two modes are checked (docs/physics.md, "Stability"):

    * along the contact normal, ``dt² k_eff + 2 dt d_eff <= 4 safety`` with ``k_eff = c max_cells k (1 +
      |∇h|²)`` (the potential's stiffness along its gradient: a steep face is stiff horizontally) and
      ``d_eff = c d_max``;
    * along the ground, the friction law's damping rate at the robot's weight, ``2 dt d_f <= 4 safety`` with
      ``d_f = c μ_max g / (2 v_s)`` (beyond it the friction chatters around zero slip).

    ``c = max(1, Σm_i / M, λmax(J⁻¹ J_points)) >= 1`` accounts for a replaced mass or inertia smaller than
    the point distribution's.
    """
    safety = check_safety(safety)
    c = contact_mode_factor(robot)
    with torch.no_grad():
        k = terrain.stiffness.detach()
        if normal_model == "normal" and interpolation == "bilinear":
            k = _steep_stiffness(terrain.height.detach(), k, terrain.resolution)
        k = c * float(k.max())
        d = c * float(terrain.damping.detach().max())
        d_f = c * float(terrain.friction.detach().max()) * GRAVITY / (2.0 * float(robot.slip_scale))
    dt_normal = float("inf") if d <= 0 else 2.0 * safety / d
    if k > 0:
        dt_normal = (-d + math.sqrt(d * d + 4.0 * safety * k)) / k
    dt_friction = float("inf") if d_f <= 0 else 2.0 * safety / d_f
    return min(dt_normal, dt_friction)


def _steep_stiffness(height: torch.Tensor, stiffness: torch.Tensor, res: float) -> torch.Tensor:
    """Per cell ``max k · (1 + max hx² + max hy²)`` over the cell's corners and edges ``[B, S-1, S-1]`` s^-2:
    the stiffness of the contact potential along its gradient, bounded over the bilinear cell."""
    hx2 = ((height[:, 1:, :] - height[:, :-1, :]) / res) ** 2  # [B, S-1, S] slope along x on each x-edge
    hy2 = ((height[:, :, 1:] - height[:, :, :-1]) / res) ** 2  # [B, S, S-1]
    hx2 = torch.maximum(hx2[:, :, 1:], hx2[:, :, :-1])
    hy2 = torch.maximum(hy2[:, 1:, :], hy2[:, :-1, :])
    k = torch.maximum(torch.maximum(stiffness[:, 1:, 1:], stiffness[:, :-1, :-1]),
                      torch.maximum(stiffness[:, 1:, :-1], stiffness[:, :-1, 1:]))
    return k * (1.0 + hx2 + hy2)


def contact_mode_factor(robot: Robot) -> float:
    with torch.no_grad():
        pm = robot.point_masses.double()
        M = float(robot.mass.detach())
        Jp = point_inertia(robot.points.double(), pm, robot.cog.detach().double())
        J = robot.inertia.detach().double()
        lam = torch.linalg.eigvals(torch.linalg.solve(J, Jp)).real.max()
        return max(1.0, float(pm.sum()) / M, float(lam))


# ----------------------------------------------------------------------------- model
class _Model:
    """Per-simulate constants, laid out for the step function."""

    def __init__(self, robot: Robot, terrain: Terrain, control_mode: str, interpolation: str, normal_model: str,
                 accumulate: bool = True, max_penetration: float | None = None):
        dtype = terrain.dtype
        self.max_pen = max_penetration
        self.dtype = dtype
        self.robot = robot
        self.S = terrain.size
        self.res = terrain.resolution
        self.half = 0.5 * self.S * self.res
        self.mass = robot.mass.to(dtype)
        self.cog = robot.cog.to(dtype)
        self.J = robot.inertia.to(dtype)
        self.J_inv = torch.linalg.inv(self.J)
        self.m_pts = robot.point_masses.to(dtype)
        self.A = robot.drive_matrix(control_mode).to(dtype)  # [C, N]
        self.vs = float(robot.slip_scale)
        self.interpolation = interpolation
        self.normal_model = normal_model
        self.table = CornerTable(corner_table(terrain.stacked()), accumulate=accumulate)

    # --- lookup --------------------------------------------------------------
    def lookup(self, qx, qy, world_off):
        """Properties at points ``qx, qy [R, N]`` m -> h, k, d, mu, hx, hy, kx, ky (each ``[R, N]``; the
        slopes are None for the nearest/vertical options)."""
        cell, a, b, inx, iny = grid_coords(qx, qy, self.S, self.res)
        vals = self.gather_corners(cell, world_off)
        return interpolate(vals, a, b, inx, iny, self.res, self.interpolation == "nearest",
                           self.normal_model == "vertical")

    def gather_corners(self, cell, world_off):
        """Node rows of the 4 corners of each point's cell -> ``[R, N, 4 channels, 4 corners]``."""
        S = self.S
        n00 = world_off + cell
        idx = torch.stack([n00, n00 + S, n00 + 1, n00 + S + 1], -1)  # corners 00, 10, 01, 11
        return self.table.gather(idx.reshape(-1)).view(*cell.shape, 4, 4).transpose(-1, -2)

    # --- forces ----------------------------------------------------------------
    def point_forces(self, q, qd, u, ex, world_off):
        """Terrain forces ``[R, N, 3]`` N on points ``q [R, N, 3]`` m moving at ``qd`` m/s, track speed
        ``u [R, N]`` m/s, drive directions ``ex [R, N, 3]`` (map frame); also returns the penetration
        ``[R, N]`` m."""
        return terrain_forces(*self.lookup(q[..., 0], q[..., 1], world_off), q, qd, u, ex, self.m_pts, self.vs)

    # --- one step --------------------------------------------------------------
    def step(self, xc, vc, Rm, w, u, pb, db, world_off, dt, t, external_force=None, want_forces=False,
             compiled=False):
        """Semi-implicit Euler step. xc, vc, w ``[R, 3]``; Rm ``[R, 3, 3]``; u ``[R, N]`` m/s;
        pb ``[N, 3]`` or ``[R, N, 3]`` m points relative to the CoG in body axes, db their drive directions
        (same shape, body axes).

        Three stages: kinematics (points, grid cells), the gather of the corner table (custom autograd,
        accumulated map gradient), dynamics (forces, integration). With ``compiled`` the first and last
        run as ``torch.compile``d graphs."""
        if compiled and not self.table.accumulate and external_force is None:
            # no map gradient needed: one graph with the gather inside (Inductor fuses the loads)
            xc, vc, Rm, w, f, q = _compiled_full()(self.table.table, world_off, xc, vc, Rm, w, u, pb, db, self.m_pts,
                                                   self.mass, self.J, self.J_inv, self.vs, self.S, self.res, dt,
                                                   self.interpolation == "nearest", self.normal_model == "vertical")
            return xc, vc, Rm, w, (f if want_forces else None), (q if want_forces else None)
        kin, dyn = (_compiled_kin(), _compiled_dyn()) if compiled else (kinematics, dynamics)
        r, q, qd, cell, a, b, inx, iny = kin(xc, vc, Rm, w, pb, self.S, self.res)
        vals = self.gather_corners(cell, world_off)
        ext = None if external_force is None else external_force(q, qd, t)
        xc, vc, Rm, w, f = dyn(vals, a, b, inx, iny, r, q, qd, u, db, ext, xc, vc, Rm, w, self.m_pts, self.mass,
                               self.J, self.J_inv, self.vs, self.res, dt, self.interpolation == "nearest",
                               self.normal_model == "vertical")
        return xc, vc, Rm, w, (f if want_forces else None), (q if want_forces else None)


# ----------------------------------------------------------------------------- stage functions
def grid_coords(qx, qy, S: int, res: float):
    """Node index ``[R, N]`` long of each cell's (i, j) corner (``i S + j``), fractional offsets a, b and
    inside-the-nodes masks for points ``qx, qy [R, N]`` m (edge-replicated outside)."""
    s = 0.5 * S - 0.5
    fi_raw = qx / res + s
    fj_raw = qy / res + s
    fi = fi_raw.clamp(0.0, S - 1.0)
    fj = fj_raw.clamp(0.0, S - 1.0)
    i0 = torch.floor(fi.detach()).clamp(max=S - 2)
    j0 = torch.floor(fj.detach()).clamp(max=S - 2)
    a = fi - i0
    b = fj - j0
    cell = (i0 * S + j0).long()
    inx = (fi_raw >= 0) & (fi_raw <= S - 1)
    iny = (fj_raw >= 0) & (fj_raw <= S - 1)
    return cell, a, b, inx, iny


def interpolate(vals, a, b, inx, iny, res: float, nearest: bool, vertical: bool):
    """Bilinear (or nearest-node) properties from gathered corners ``vals [R, N, 4 ch, 4 corners]``.

    Returns ``h, k, d, mu, hx, hy, kx, ky`` (each ``[R, N]``): the properties, the slopes ``hx, hy`` of the
    bilinear height and ``kx, ky`` of the bilinear stiffness (s^-2 / m; all four zero outside the nodes,
    where the lookup is edge-replicated), or None for the slopes with the nearest/vertical options."""
    if nearest:
        a = (a.detach() >= 0.5).to(a.dtype)
        b = (b.detach() >= 0.5).to(b.dtype)
    a1, b1 = 1 - a, 1 - b
    w = torch.stack([a1 * b1, a * b1, a1 * b, a * b], -1)  # [R, N, 4]
    props = (vals * w.unsqueeze(-2)).sum(-1)  # [R, N, 4]
    h, k, d, mu = props.unbind(-1)
    if nearest or vertical:
        return h, k, d, mu, None, None, None, None
    sx = inx.to(a.dtype) / res
    sy = iny.to(a.dtype) / res
    hx, hy = _bilinear_slopes(vals[..., 0, :], a, b, a1, b1, sx, sy)
    kx, ky = _bilinear_slopes(vals[..., 1, :], a, b, a1, b1, sx, sy)
    return h, k, d, mu, hx, hy, kx, ky


def _bilinear_slopes(corners, a, b, a1, b1, sx, sy):
    """Analytic x and y derivatives of the bilinear interpolant of ``corners [..., 4]`` (order 00, 10, 01,
    11), scaled by ``sx, sy`` (1/res inside the nodes, 0 where the lookup is clamped)."""
    c00, c10, c01, c11 = corners.unbind(-1)
    return ((c10 - c00) * b1 + (c11 - c01) * b) * sx, ((c01 - c00) * a1 + (c11 - c10) * a) * sy


def terrain_forces(h, k, d, mu, hx, hy, kx, ky, q, qd, u, ex, m_pts, vs: float):
    """Passive spring-damper contact + friction-circle traction per point (docs/physics.md).

    The spring force is minus the gradient of the contact potential ``U_i = ½ m_i k φ_i²`` with
    ``φ = h(x, y) - q_z`` the vertical penetration of the bilinear surface (continuous, so the field is
    conservative even where the surface is steep); damping acts along the unit normal, and the normal
    load is clamped at zero (no adhesion), which only ever removes energy.

    Returns ``f [R, N, 3]`` N and the penetration ``φ [R, N]`` m."""
    phi = h - q[..., 2]
    inside = (phi > 0).to(q.dtype)
    if hx is None:  # vertical normal: the paper's simpler model (not passive on slopes, docs/physics.md)
        n = torch.zeros_like(q)
        n[..., 2] = 1.0
        stretch = torch.ones_like(phi)
    else:
        stretch = torch.sqrt(1.0 + hx * hx + hy * hy)  # |∇φ| = 1 / n_z
        n = torch.stack([-hx, -hy, torch.ones_like(hx)], -1) / stretch.unsqueeze(-1)
    vn = (qd * n).sum(-1)
    Nmag = m_pts * torch.relu(k * phi * stretch - d * vn) * inside  # [R, N] N, load along n
    # track surface velocity: u times the forward axis projected on the tangent plane (not
    # re-normalised: a face perpendicular to the forward axis, e.g. a wall, gets no drive along it)
    tv = ex - (ex * n).sum(-1, keepdim=True) * n
    slip = u.unsqueeze(-1) * tv - (qd - vn.unsqueeze(-1) * n)
    smag = torch.sqrt((slip * slip).sum(-1) + SLIP_EPS * SLIP_EPS)
    ft_scale = mu * Nmag * torch.tanh(smag * (0.5 / vs)) / smag  # 2σ(x)-1 = tanh(x/2)
    f = Nmag.unsqueeze(-1) * n + ft_scale.unsqueeze(-1) * slip
    if kx is not None:  # -∂U/∂(x, y) from the stiffness varying along the ground: -½ m φ² ∇k
        g = -0.5 * m_pts * phi * phi * inside
        f = f + torch.stack([g * kx, g * ky, torch.zeros_like(g)], -1)
    return f, phi


def kinematics(xc, vc, Rm, w, pb, S: int, res: float):
    """World points ``q``, velocities ``qd``, lever arms ``r`` ``[R, N, 3]`` and grid coordinates."""
    r = torch.matmul(pb, Rm.transpose(-1, -2))  # [R, N, 3]
    q = xc.unsqueeze(-2) + r
    qd = vc.unsqueeze(-2) + _cross(w.unsqueeze(-2), r)
    cell, a, b, inx, iny = grid_coords(q[..., 0], q[..., 1], S, res)
    return r, q, qd, cell, a, b, inx, iny


def dynamics(vals, a, b, inx, iny, r, q, qd, u, db, ext, xc, vc, Rm, w, m_pts, mass, J, J_inv, vs: float, res: float,
             dt: float, nearest: bool, vertical: bool):
    """Forces from the gathered corners, then one semi-implicit Euler step -> xc, vc, Rm, w, f. ``db``:
    drive directions ``[N, 3]`` or ``[R, N, 3]`` (body axes)."""
    f, _ = terrain_forces(*interpolate(vals, a, b, inx, iny, res, nearest, vertical), q, qd, u,
                          torch.matmul(db, Rm.transpose(-1, -2)), m_pts, vs)
    ftot = f if ext is None else f + ext
    F = ftot.sum(-2)
    tau = _cross(r, ftot).sum(-2)
    gz = torch.zeros(3, dtype=F.dtype, device=F.device)
    gz[2] = GRAVITY
    F = F - mass * gz
    # Euler's equation in body axes: J ω̇_b = τ_b - ω_b × J ω_b
    RT = Rm.transpose(-1, -2)
    wb = (RT @ w.unsqueeze(-1)).squeeze(-1)
    taub = (RT @ tau.unsqueeze(-1)).squeeze(-1)
    wdot_b = (taub - _cross(wb, wb @ J.T)) @ J_inv.T
    wdot = (Rm @ wdot_b.unsqueeze(-1)).squeeze(-1)
    vc = vc + dt * F / mass
    w = w + dt * wdot
    xc = xc + dt * vc
    Rm = exp_so3(w * dt) @ Rm
    return xc, vc, Rm, w, f


def full_step(table, world_off, xc, vc, Rm, w, u, pb, db, m_pts, mass, J, J_inv, vs: float, S: int, res: float, dt: float,
              nearest: bool, vertical: bool):
    """Kinematics, plain gather and dynamics in one function (the no-map-gradient compiled path)."""
    r, q, qd, cell, a, b, inx, iny = kinematics(xc, vc, Rm, w, pb, S, res)
    n00 = world_off + cell
    idx = torch.stack([n00, n00 + S, n00 + 1, n00 + S + 1], -1)
    vals = table[idx].transpose(-1, -2)  # [R, N, 4 channels, 4 corners]
    xc, vc, Rm, w, f = dynamics(vals, a, b, inx, iny, r, q, qd, u, db, None, xc, vc, Rm, w, m_pts, mass, J, J_inv, vs,
                                res, dt, nearest, vertical)
    return xc, vc, Rm, w, f, q


_COMPILED = {}


def _compiled_full():
    if "full" not in _COMPILED:
        _COMPILED["full"] = torch.compile(full_step, dynamic=False)
    return _COMPILED["full"]


def _compiled_kin():
    if "kin" not in _COMPILED:
        _COMPILED["kin"] = torch.compile(kinematics, dynamic=False)
    return _COMPILED["kin"]


def _compiled_dyn():
    if "dyn" not in _COMPILED:
        _COMPILED["dyn"] = torch.compile(dynamics, dynamic=False)
    return _COMPILED["dyn"]


# ----------------------------------------------------------------------------- inputs
def _as_tensor(x, dtype, device):
    return x.to(dtype=dtype, device=device) if isinstance(x, torch.Tensor) else torch.as_tensor(x, dtype=dtype, device=device)


def _broadcast_state(state: State, lead: tuple, dtype, device) -> State:
    st = State(*(_as_tensor(getattr(state, n), dtype, device) for n in ("x", "R", "v", "omega")))
    bs = tuple(st.x.shape[:-1])
    if st.R.shape[:-2] != st.x.shape[:-1] or st.v.shape != st.x.shape or st.omega.shape != st.x.shape:
        raise ShapeError(f"state fields must share a batch shape: x {list(st.x.shape)}, R {list(st.R.shape)}, "
                         f"v {list(st.v.shape)}, omega {list(st.omega.shape)}")
    if st.x.shape[-1] != 3 or st.R.shape[-2:] != (3, 3):
        raise ShapeError(f"state.x must be [..., 3] and state.R [..., 3, 3], got {list(st.x.shape)}, {list(st.R.shape)}")
    for n in ("x", "R", "v", "omega"):
        check_finite(f"state.{n}", getattr(st, n))
    if bs == lead:
        return st
    if len(bs) < len(lead) and lead[: len(bs)] == bs:  # [B] state for [B, K] controls
        extra = (1,) * (len(lead) - len(bs))
        st = State(st.x.reshape(*bs, *extra, 3), st.R.reshape(*bs, *extra, 3, 3), st.v.reshape(*bs, *extra, 3),
                   st.omega.reshape(*bs, *extra, 3))
    try:
        return st.expand(*lead)
    except RuntimeError:
        raise ShapeError(f"state batch shape {list(bs)} does not broadcast to the rollout shape {list(lead)}") from None


def _flipper_schedule(robot: Robot, flippers, lead, T, dtype, device):
    """-> None, constant ``[R, N, 3]`` body points, or a callable k -> ``[R, N, 3]``."""
    if flippers is None or robot.num_flippers == 0:
        if flippers is not None and robot.num_flippers == 0:
            raise ShapeError(f"flippers given but robot {robot.name!r} has no flippers")
        return None, None
    F = robot.num_flippers
    fl = _as_tensor(flippers, dtype, device)
    check_finite("flippers", fl)
    if fl.shape[-1] != F:
        raise ShapeError(f"flippers must have shape [..., {F}] for robot {robot.name!r}, got {list(fl.shape)}")
    R_ = int(torch.Size(lead).numel())
    if fl.dim() == len(lead) + 2:  # time-varying [..., T, F]
        if fl.shape[-2] != T:
            raise ShapeError(f"flippers [..., T, F] must have T = {T} like the controls, got {list(fl.shape)}")
        try:
            fl = fl.expand(*lead, T, F).reshape(R_, T, F)
        except RuntimeError:
            raise ShapeError(f"flippers {list(fl.shape)} do not broadcast to [{', '.join(map(str, lead))}, {T}, {F}]") from None
        return "time", fl
    try:
        if fl.dim() < len(lead) + 1 and fl.dim() > 1:
            fl = fl.reshape(*fl.shape[:-1], *([1] * (len(lead) + 1 - fl.dim())), F)
        fl = fl.expand(*lead, F).reshape(R_, F)
    except RuntimeError:
        raise ShapeError(f"flippers {list(fl.shape)} do not broadcast to [{', '.join(map(str, lead))}, {F}]") from None
    return "const", fl


# ----------------------------------------------------------------------------- initial state
def place_on_terrain(robot: Robot, terrain: Terrain, x=0.0, y=0.0, yaw=0.0, flippers=None) -> State:
    """Geometric placement: heading ``yaw`` rad, roll/pitch of the least-squares plane of the terrain
    under the footprint, lowest point exactly on the support surface (zero penetration), at rest.

    ``x, y, yaw``: scalars or ``[B]`` (m, m, rad). Returns a :class:`State` with batch ``[B]``,
    differentiable w.r.t. the terrain heights (through the plane fit and the lift).
    """
    dtype, device = terrain.dtype, terrain.device
    B = terrain.batch_size
    x = _as_tensor(x, dtype, device).expand(B)
    y = _as_tensor(y, dtype, device).expand(B)
    yaw = _as_tensor(yaw, dtype, device).expand(B)
    pts = robot.points_at(None if flippers is None else _as_tensor(flippers, dtype, device)).to(dtype)
    if pts.dim() == 2:
        pts = pts.expand(B, *pts.shape)
    Ryaw = yaw_matrix(yaw)  # [B, 3, 3]
    model = _Model(robot, terrain, "twist", "bilinear", "normal", accumulate=False)
    world_off = (torch.arange(B, device=device) * model.S ** 2)[:, None]
    # plane fit of terrain heights under the points' xy footprint
    pw = pts @ Ryaw.transpose(-1, -2)
    qx, qy = pw[..., 0] + x[:, None], pw[..., 1] + y[:, None]
    h = model.lookup(qx, qy, world_off)[0]  # [B, N]
    Amat = torch.stack([pw[..., 0], pw[..., 1], torch.ones_like(qx)], -1)  # [B, N, 3]
    # least squares through the normal equations: differentiable w.r.t. the heights h (Amat is geometry only)
    A64 = Amat.detach().double()
    sol = torch.linalg.solve(A64.transpose(-1, -2) @ A64,
                             (A64.transpose(-1, -2) @ h.double().unsqueeze(-1)))[..., 0].to(dtype)
    gx, gy = sol[:, 0], sol[:, 1]  # slopes dh/dx, dh/dy of the fitted plane
    n = torch.stack([-gx, -gy, torch.ones_like(gx)], -1)
    n = n / n.norm(dim=-1, keepdim=True)
    # rotate z to the plane normal while keeping the heading: R = [ex', ey', n]
    ex = torch.stack([torch.cos(yaw), torch.sin(yaw), torch.zeros_like(yaw)], -1)
    ex = ex - (ex * n).sum(-1, keepdim=True) * n
    ex = ex / ex.norm(dim=-1, keepdim=True)
    ey = torch.linalg.cross(n, ex, dim=-1)
    R = torch.stack([ex, ey, n], -1)
    pw = pts @ R.transpose(-1, -2)
    qx, qy = pw[..., 0] + x[:, None], pw[..., 1] + y[:, None]
    h = model.lookup(qx, qy, world_off)[0]
    z = (h - pw[..., 2]).max(-1).values  # lift until no point penetrates
    pos = torch.stack([x, y, z], -1)
    return State(pos, R, torch.zeros_like(pos), torch.zeros_like(pos))


def initial_state(robot: Robot, terrain: Terrain, x=0.0, y=0.0, yaw=0.0, settle: bool = True,
                  settle_time: float = 1.5, dt: float = 0.01, flippers=None) -> State:
    """A state at rest on the terrain at ``(x, y)`` m with heading ``yaw`` rad (default: the map origin,
    heading +x). ``x, y, yaw`` scalars or ``[B]``; returns batch ``[B]`` (B = terrain batch).

    ``settle=False``: geometric placement (:func:`place_on_terrain`, zero penetration, so the robot
    first sinks by its static sinkage). ``settle=True``: then simulate ``settle_time`` s with zero
    controls and return the final pose with zero velocities (the robot rests at its static sinkage;
    on a slope it may have crept a little, see docs/physics.md). Differentiable w.r.t. the terrain.
    """
    st = place_on_terrain(robot, terrain, x, y, yaw, flippers)
    if not settle:
        return st
    T = max(1, int(round(settle_time / dt)))
    B = terrain.batch_size
    ctrl = torch.zeros(B, T, 2, dtype=terrain.dtype, device=terrain.device)
    traj = simulate(robot, terrain, ctrl, dt=dt, state=st, flippers=flippers, substeps="auto")
    fin = traj.final
    return State(fin.x, fin.R, torch.zeros_like(fin.v), torch.zeros_like(fin.omega))


# ----------------------------------------------------------------------------- simulate
def simulate(robot: Robot, terrain: Terrain, controls, dt: float = 0.01, state: State | None = None,
             flippers=None, method: str = "euler", control_mode: str = "twist",
             external_force: Callable | None = None, return_contacts: bool | str = False, substeps="auto",
             interpolation: str = "bilinear", normal_model: str = "normal", safety: float = DEFAULT_SAFETY,
             compile: bool = False, backend: str = "auto") -> Trajectory:
    """Simulate robots driving over terrain.

    Args:
        robot: the :class:`Robot` (its dtype/device follow the terrain's).
        terrain: ``Terrain`` with batch B (or 1, shared by all rollouts).
        controls: ``[B, T, C]`` or ``[B, K, T, C]`` (K sequences per world, terrain not copied).
            ``control_mode="twist"``: C = 2, ``(v m/s, ω rad/s)``; ``"tracks"``: C = P part speeds m/s.
            Control k is held during step k.
        dt: s, time step (output sampling).
        state: initial :class:`State` (base_link pose/velocity) with batch ``[B]``, ``[B, K]`` or
            broadcastable; None = at rest on the terrain at the origin heading +x (geometric
            placement, :func:`place_on_terrain`).
        flippers: rad (positive raises the tip), ``[F]``, ``[B, F]``, ``[B, K, F]`` (constant) or
            ``[B, T, F]`` / ``[B, K, T, F]`` (per step). Robots with flippers default to 0.
        method: ``"euler"`` (semi-implicit, fixed step, default), ``"adjoint"`` (torchdiffeq
            ``odeint_adjoint`` with its fixed-step euler solver; memory constant in the horizon) or
            ``"fused"`` (the same Euler model as one autograd Function with a per-step VJP and one
            accumulated map gradient, :mod:`monoforce.physics.fused`; with ``compile=True`` about 3x
            faster forward+backward; unsupported options fall back to ``"euler"``).
        external_force: ``f(points [R, N, 3] m, velocities [R, N, 3] m/s, t float s) -> [R, N, 3] N``
            added per point (R = all rollouts flattened).
        return_contacts: ``True``: also return ``contact_forces [..., T, N, 3]`` N, world ``points`` and
            ``contact_force_total [..., T, 3]`` N; ``"total"``: only ``contact_force_total`` (what
            traversability costs need; the kernel computes it, differentiably).
        substeps: ``"auto"`` (default): the smallest count making ``dt / substeps`` stable on this terrain
            (steep faces and high friction need more, see :func:`max_stable_dt`); or an int, and an
            :class:`UnstableTimeStepError` if ``dt / substeps`` is not stable.
        interpolation: ``"bilinear"`` (default) or ``"nearest"`` (piecewise constant, vertical normals).
        normal_model: ``"normal"`` (force along the surface normal, default) or ``"vertical"``.
        safety: fraction of the explicit stability limit allowed (see :func:`max_stable_dt`).
        compile: run the torch engine's step through ``torch.compile`` (warm-up cost; see BENCHMARKS.md).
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
    dt, substeps, safety = simulate_args(robot, terrain, controls, dt, state, substeps, safety, flippers)  # validate.py
    if not isinstance(robot, Robot):
        raise ConfigError(f"robot must be a monoforce.Robot, got {type(robot).__name__}")
    if not isinstance(terrain, Terrain):
        raise ConfigError(f"terrain must be a monoforce.Terrain, got {type(terrain).__name__}")
    dtype, device = terrain.dtype, terrain.device
    robot = robot.to(device=device, dtype=dtype) if (robot.dtype != dtype or robot.device != device) else robot
    if method not in ("euler", "adjoint", "fused"):
        raise ConfigError(f"method must be 'euler', 'adjoint' or 'fused', got {method!r}")
    if return_contacts not in (False, True, "total"):
        raise ConfigError(f"return_contacts must be False, True or 'total', got {return_contacts!r}")
    if backend not in ("auto", "torch", "kernel"):
        raise ConfigError(f"backend must be 'auto', 'kernel' or 'torch', got {backend!r}")
    if backend == "kernel" and method != "euler":
        raise ConfigError(f"backend='kernel' computes method='euler', not {method!r}")
    if method == "fused":
        from .fused import simulate_fused

        return simulate_fused(robot, terrain, controls, dt=dt, state=state, compile=compile, flippers=flippers,
                              control_mode=control_mode, external_force=external_force,
                              return_contacts=return_contacts, substeps=substeps, interpolation=interpolation,
                              normal_model=normal_model, safety=safety)
    if interpolation not in ("bilinear", "nearest"):
        raise ConfigError(f"interpolation must be 'bilinear' or 'nearest', got {interpolation!r}")
    if normal_model not in ("normal", "vertical"):
        raise ConfigError(f"normal_model must be 'normal' or 'vertical', got {normal_model!r}")
    dt = float(dt)
    if not (dt > 0) or not math.isfinite(dt):
        raise ConfigError(f"dt must be a positive number of seconds, got {dt}")
    controls, lead, T, B, K, Rn, C = rollout_shape(robot, terrain, controls, control_mode)
    # --- stability
    dt_max = max_stable_dt(robot, terrain, safety, normal_model=normal_model, interpolation=interpolation)
    if substeps == "auto":
        n_sub = max(1, int(math.ceil(dt / dt_max - 1e-9)))
    else:
        n_sub = int(substeps)
        if n_sub < 1:
            raise ConfigError(f"substeps must be a positive int or 'auto', got {substeps!r}")
        if dt / n_sub > dt_max:
            raise UnstableTimeStepError(
                f"dt / substeps = {dt / n_sub:.4g} s is too large for the contact on this terrain (max stiffness "
                f"{float(terrain.stiffness.detach().max()):.4g} s^-2, damping {float(terrain.damping.detach().max()):.4g} "
                f"s^-1, friction {float(terrain.friction.detach().max()):.3g}, steepest slope included; largest "
                f"stable dt {dt_max:.4g} s at safety {safety}); use dt <= {dt_max:.4g}, substeps >= "
                f"{int(math.ceil(dt / dt_max - 1e-9))} or substeps='auto' (the default)")
    # --- initial state
    fmode, fl = _flipper_schedule(robot, flippers, lead, T, dtype, device)
    fl0 = None
    if state is None and fmode is not None:  # place with the first step's flipper angles of each world's first sequence
        F = robot.num_flippers
        fl0 = (fl if fmode == "const" else fl[:, 0]).reshape(B, K, F)[:, 0]
        fl0 = fl0[:1] if terrain.batch_size == 1 else fl0
    st0 = start_state(robot, terrain, state, lead, flippers=fl0)
    if method == "euler" and backend != "torch":
        from . import kernel

        why = kernel.unsupported_reason(robot, terrain, external_force=external_force, return_contacts=return_contacts,
                                        interpolation=interpolation, normal_model=normal_model,
                                        control_mode=control_mode,
                                        point_elements=Rn * T * robot.num_points * 3 if fmode == "time" else 0)
        if why is None:
            pts, dirs = (None, None) if fmode is None else flipper_pose(robot, fl)  # [R, N, 3] or [R, T, N, 3]
            cog = robot.cog.to(dtype)
            xc, vc, Rm, w, Ft = kernel.rollout(robot, terrain, controls.reshape(Rn, T, C), dt,
                                               *cog_state(st0, cog, Rn), n_sub, control_mode, K, points=pts,
                                               drive_dirs=dirs)
            out = _trajectory(robot, cog, 0.5 * terrain.size * terrain.resolution, xc, Rm, vc, w, st0, lead, T, dt)
            if return_contacts:
                out.contact_force_total = Ft.reshape(*lead, T, 3)
            return out
        if backend == "kernel":
            raise ConfigError(f"backend='kernel' cannot run this call: {why}")
    if method == "adjoint":
        if return_contacts:
            raise ConfigError("method='adjoint' does not return contact forces; use method='euler'")
        from .adjoint import simulate_adjoint

        return simulate_adjoint(robot, terrain, controls, dt, st0, fmode, fl, control_mode, external_force,
                                n_sub, interpolation, normal_model, lead)
    model = _Model(robot, terrain, control_mode, interpolation, normal_model)
    S = model.S
    world = (torch.arange(Rn, device=device) // K) if terrain.batch_size == B else torch.zeros(Rn, dtype=torch.long, device=device)
    world_off = (world * S * S)[:, None]  # [R, 1] first node row of each rollout's map
    ctrl = controls.reshape(Rn, T, C)
    u_all = ctrl @ model.A  # [R, T, N] per-point track speeds (cheap: one matmul for the whole horizon)
    cog = model.cog
    pts_const, dirs_const = robot.points, robot.drive_dir.to(dtype)
    if fmode == "const":
        pts_const, dirs_const = flipper_pose(robot, fl)  # [R, N, 3] each
    # CoG state from the base_link state
    xc, vc, Rm, w = cog_state(st0, cog, Rn)
    step = model.step
    xs, Rs, vs, ws, fs, qs = [], [], [], [], [], []
    hdt = dt / n_sub
    for k in range(T):
        pts, db = (pts_const, dirs_const) if fmode != "time" else flipper_pose(robot, fl[:, k])
        pb = pts - cog
        u = u_all[:, k].contiguous()  # same strides for every horizon (no torch.compile recompiles)
        for j in range(n_sub):
            want = bool(return_contacts) and j == n_sub - 1
            xc, vc, Rm, w, f, q = step(xc, vc, Rm, w, u, pb, db, world_off, hdt, (k * n_sub + j) * hdt,
                                       external_force, want, compile)
        xs.append(xc)
        Rs.append(Rm)
        vs.append(vc)
        ws.append(w)
        if return_contacts == "total":
            fs.append(f.sum(-2))
        elif return_contacts:
            fs.append(f)
            qs.append(q)
    return _assemble(robot, model, xs, Rs, vs, ws, fs, qs, st0, lead, T, dt, return_contacts)


def _assemble(robot, model, xs, Rs, vs, ws, fs, qs, st0, lead, T, dt, return_contacts) -> Trajectory:
    out = _trajectory(robot, model.cog, model.half, torch.stack(xs, 1), torch.stack(Rs, 1), torch.stack(vs, 1),
                      torch.stack(ws, 1), st0, lead, T, dt)
    if return_contacts == "total":
        out.contact_force_total = torch.stack(fs, 1).reshape(*lead, T, 3)
    elif return_contacts:
        N = robot.num_points
        out.contact_forces = torch.stack(fs, 1).reshape(*lead, T, N, 3)
        out.points = torch.stack(qs, 1).reshape(*lead, T, N, 3)
        out.contact_force_total = out.contact_forces.sum(-2)
    return out


def rollout_shape(robot: Robot, terrain: Terrain, controls, control_mode: str):
    """Checked controls and the rollout layout: ``controls`` as a terrain-typed tensor ``[B, T, C]`` or
    ``[B, K, T, C]``, ``lead`` (``(B,)`` or ``(B, K)``), ``T``, ``B``, ``K``, ``Rn = B K``, ``C``.

    Raises ConfigError (control mode), ShapeError (controls, terrain batch), NonFiniteError."""
    if control_mode not in ("twist", "tracks"):
        raise ConfigError(f"control_mode must be 'twist' or 'tracks', got {control_mode!r}")
    controls = _as_tensor(controls, terrain.dtype, terrain.device)
    C = 2 if control_mode == "twist" else robot.num_parts
    if controls.dim() not in (3, 4) or controls.shape[-1] != C or controls.shape[-2] < 1:
        want = f"[B, T, {C}] or [B, K, T, {C}]"
        raise ShapeError(f"controls must have shape {want} (control_mode={control_mode!r}), got {list(controls.shape)}")
    check_finite("controls", controls)
    lead = tuple(controls.shape[:-2])
    T = int(controls.shape[-2])
    B = lead[0]
    K = lead[1] if len(lead) == 2 else 1
    if terrain.batch_size not in (1, B):
        raise ShapeError(f"terrain batch {terrain.batch_size} must be 1 or equal the controls batch B = {B} "
                         f"(controls {list(controls.shape)})")
    return controls, lead, T, B, K, B * K, C


def start_state(robot: Robot, terrain: Terrain, state, lead: tuple, flippers=None) -> State:
    """The initial :class:`State` broadcast to the rollout shape ``lead``: ``state`` itself, or (None) the
    robot placed at rest on the terrain at the origin (with ``flippers`` angles ``[B or 1, F]``)."""
    dtype, device = terrain.dtype, terrain.device
    if state is None:
        st0 = place_on_terrain(robot, terrain, flippers=flippers)
        if terrain.batch_size != lead[0]:
            st0 = st0.expand(lead[0])
        return _broadcast_state(st0, lead, dtype, device)
    if not isinstance(state, State):
        raise ConfigError(f"state must be a monoforce.physics.State or None, got {type(state).__name__}")
    return _broadcast_state(state, lead, dtype, device)


def cog_state(st0: State, cog: torch.Tensor, Rn: int):
    """The CoG state of base_link states ``st0`` (batch of ``Rn`` rollouts) for a CoG at ``cog [3]`` m
    (body axes) -> ``xc [Rn, 3]`` m, ``vc [Rn, 3]`` m/s, ``R [Rn, 3, 3]``, ``omega [Rn, 3]`` rad/s."""
    x0, R0 = st0.x.reshape(Rn, 3), st0.R.reshape(Rn, 3, 3)
    v0, w0 = st0.v.reshape(Rn, 3), st0.omega.reshape(Rn, 3)
    rc = (R0 @ cog.unsqueeze(-1)).squeeze(-1)
    return x0 + rc, v0 + _cross(w0, rc), R0, w0


def _trajectory(robot, cog, half, xc, Rm, vc, w, st0, lead, T, dt) -> Trajectory:
    """CoG states ``xc, vc, w [R, T, 3]``, ``Rm [R, T, 3, 3]`` -> the base_link :class:`Trajectory`."""
    rc = (Rm @ cog.unsqueeze(-1)).squeeze(-1)
    xb = xc - rc
    vb = vc - _cross(w, rc)
    left = (xc[..., 0].abs() >= half) | (xc[..., 1].abs() >= half)
    t = torch.arange(1, T + 1, dtype=xb.dtype, device=xb.device) * dt
    return Trajectory(t=t, x=xb.reshape(*lead, T, 3), R=Rm.reshape(*lead, T, 3, 3), v=vb.reshape(*lead, T, 3),
                      omega=w.reshape(*lead, T, 3), left_map=left.reshape(*lead, T), initial=st0, dt=dt)

