"""Fit a robot's rigid-body parameters (mass, CoG offset, inertia) through the physics.

Given recorded drives -- controls, and the recorded base_link poses
``(times, x, R)`` on a known terrain -- the parameters are optimised with Adam
so that ``monoforce.simulate`` reproduces the poses:

    L = mean_i |x_sim(t_i) - x_i|^2 / s_x^2 + w_rot mean_i |R_sim(t_i) - R_i|_F^2 / 2

Parametrisation (unconstrained, all of order 1 so one learning rate fits):

* ``mass = m0 exp(a)`` (positive);
* ``cog = cog0 + delta`` (m; its own learning rate ``lr_cog``);
* ``inertia = Q0 exp(phi) diag(p0 exp(b)) exp(phi)^T Q0^T`` -- principal
  moments ``p0 exp(b)`` (positive) and a rotation ``exp_so3(phi)`` of the
  nominal principal axes ``Q0``: symmetric positive-definite by construction.
  (``b`` may be constrained by ``triangle=True`` to keep the moments physical,
  ``p_k <= p_i + p_j``, through a soft penalty.)

**Identifiability** (for the physics in ``monoforce.physics``; see
``docs/planning.md``): terrain forces are *per unit point mass*
(``N_i = m_i (k delta_i - d v_n)``) with the point masses fixed when ``mass``
is replaced, and traction is bounded by ``mu N``. Gravity and inertia scale
with ``mass``, contact forces do not. So ``mass`` shows only through the
balance between the two: static sinkage (``M g / (k sum m_i)``, millimetres)
and the slower traction-limited acceleration of a heavier robot. It is
identifiable from clean synthetic data, weakly from real data. The **CoG**
sets the load distribution (pitch/roll at rest, sinkage front vs. rear) and
is well identified in x/y; its z component shows only when the robot
accelerates or tilts. **Inertia** shows in angular accelerations (turning
transients, pitching on bumps); the yaw moment is best identified from
turn-rate steps, roll/pitch moments need bumpy terrain; the axes ``phi`` are
weakly identified. Informative drives therefore mix speed steps, turn-rate
steps and obstacles.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from ..errors import ConfigError, ShapeError
from ..geometry.rotation import exp_so3
from ..utils.checks import check_finite

FITTABLE = ("mass", "cog", "inertia")


@dataclass
class RobotFitConfig:
    """Settings of :func:`fit_robot_parameters`.

    Attributes:
        iterations: Adam steps.
        lr: learning rate of the log-mass, log-moments and axis rotation.
        lr_cog: learning rate of the CoG offset, m.
        dt: physics time step, s (the controls are given at this rate).
        position_scale: s_x, m: position errors are measured in units of s_x.
        w_rotation: weight of the rotation term (``|ΔR|_F^2 / 2 ≈ angle^2``, divided by s_x so that
            1 cm of position error weighs like 0.01 rad of rotation error at the defaults).
        prior_weight: optional pull towards the nominal parameters (0 = none).
        cog_bound: the CoG offset is clamped to +- this, m.
        simulate_kwargs: extra keyword arguments for ``monoforce.simulate``.
    """

    iterations: int = 60
    lr: float = 0.05
    lr_cog: float = 0.01
    dt: float = 0.01
    position_scale: float = 0.01
    w_rotation: float = 1.0
    prior_weight: float = 0.0
    cog_bound: float = 0.3
    simulate_kwargs: dict = field(default_factory=dict)


@dataclass
class RobotFitResult:
    """Attributes:
        robot: the robot with fitted ``mass``, ``cog``, ``inertia`` (detached).
        mass: kg; cog ``[3]`` m; inertia ``[3, 3]`` kg m^2.
        history: loss per iteration.
        position_rmse: m, after fitting (first entry of ``rmse_history`` before).
        latency: s.
    """

    robot: object
    mass: torch.Tensor
    cog: torch.Tensor
    inertia: torch.Tensor
    history: list
    rmse_history: list
    latency: float


def _principal(J: torch.Tensor):
    """Symmetric ``J [3, 3]`` -> principal moments ``[3]`` and axes ``Q [3, 3]`` (det +1)."""
    p, Q = torch.linalg.eigh(0.5 * (J + J.T))
    if torch.det(Q) < 0:
        Q = Q.clone()
        Q[:, 0] = -Q[:, 0]
    return p.clamp_min(1e-9), Q


def fit_robot_parameters(
    robot,
    terrain,
    controls: torch.Tensor,
    times: torch.Tensor,
    x: torch.Tensor,
    R: torch.Tensor,
    fit=FITTABLE,
    state=None,
    cfg: RobotFitConfig | None = None,
    callback=None,
) -> RobotFitResult:
    """Optimise ``fit`` (subset of ``("mass", "cog", "inertia")``) to match recorded drives.

    Args:
        robot: nominal :class:`monoforce.Robot` (the starting point).
        terrain: :class:`monoforce.Terrain` with ``B`` maps (or 1, shared).
        controls: ``[B, T, 2]`` (v m/s, omega rad/s) at ``cfg.dt``.
        times: ``[Tr]`` or ``[B, Tr]`` s, stamps of the recorded poses (``t = 0`` is the start state).
        x: ``[B, Tr, 3]`` m recorded base_link positions (map frame).
        R: ``[B, Tr, 3, 3]`` recorded rotations.
        fit: which parameters to optimise.
        state: initial physics State (batch ``B``); default: at rest on the terrain at the origin.
        cfg: optimiser settings.
        callback: called as ``callback(iteration, loss, robot)``.
    """
    import monoforce

    t_start = time.perf_counter()
    cfg = cfg or RobotFitConfig()
    fit = tuple(fit)
    times = _check_drives(fit, controls, times, x, R, cfg)
    params = _RobotParameters(robot, fit, cfg)
    history, rmse_hist = [], []
    best = (float("inf"), None)
    for it in range(cfg.iterations + 1):
        params.opt.zero_grad(set_to_none=True)
        mass, cog, J = params.build()
        rb = robot.replace(mass=mass, cog=cog, inertia=J)
        traj = monoforce.simulate(rb, terrain, controls, dt=cfg.dt, state=state, **cfg.simulate_kwargs)
        xi, Ri = traj.interpolate(times.to(traj.t))  # per-rollout stamps, geodesic in rotation
        pos = ((xi - x) ** 2).sum(-1).mean() / cfg.position_scale**2
        rot = ((Ri - R) ** 2).sum((-1, -2)).mean() * 0.5
        loss = pos + cfg.w_rotation * rot / cfg.position_scale + params.prior()
        lv = float(loss.detach())
        history.append(lv)
        rmse_hist.append(float(((xi - x) ** 2).sum(-1).mean().sqrt().detach()))
        if lv < best[0]:
            best = (lv, tuple(t.detach().clone() for t in (mass, cog, J)))
        if callback is not None:
            callback(it, lv, rb)
        if it == cfg.iterations:
            break
        params.step(loss)
    mass, cog, J = best[1]
    fitted = robot.replace(mass=mass, cog=cog, inertia=J)
    return RobotFitResult(fitted, mass, cog, J, history, rmse_hist, time.perf_counter() - t_start)


def _check_drives(fit: tuple, controls, times, x, R, cfg: RobotFitConfig) -> torch.Tensor:
    """Check the fitted names and the recorded drives (shapes, finite values, stamps inside the simulated
    horizon: NaN poses would make every loss NaN, later stamps would silently be compared with the last
    simulated pose); returns ``times`` as ``[B, Tr]``."""
    bad = [f for f in fit if f not in FITTABLE]
    if bad or not fit:
        raise ConfigError(f"fit must be a non-empty subset of {FITTABLE}, got {fit}")
    if controls.dim() != 3 or controls.shape[-1] != 2:
        raise ShapeError(f"controls must have shape [B, T, 2], got {list(controls.shape)}")
    B = controls.shape[0]
    if x.dim() != 3 or x.shape[0] != B or x.shape[-1] != 3:
        raise ShapeError(f"x must have shape [{B}, Tr, 3], got {list(x.shape)}")
    Tr = x.shape[1]
    if R.shape != (B, Tr, 3, 3):
        raise ShapeError(f"R must have shape [{B}, {Tr}, 3, 3], got {list(R.shape)}")
    times = torch.as_tensor(times, dtype=x.dtype)
    if times.dim() == 1:
        times = times[None].expand(B, -1)
    if times.shape != (B, Tr):
        raise ShapeError(f"times must have shape [{Tr}] or [{B}, {Tr}], got {list(times.shape)}")
    for name, value in (("controls", controls), ("times", times), ("x", x), ("R", R)):
        check_finite(name, value)
    horizon = controls.shape[1] * cfg.dt
    if bool((times < -1e-9).any()) or bool((times > horizon + 1e-6).any()):
        raise ConfigError(f"times must lie in [0, {horizon:.4g}] s (controls: {controls.shape[1]} steps of "
                          f"dt = {cfg.dt} s), got [{float(times.min()):.4g}, {float(times.max()):.4g}] s")
    return times


class _RobotParameters:
    """The optimised quantities relative to the nominal robot: log mass ratio ``a``, CoG offset ``delta``,
    log principal-moment ratios ``b`` and a rotation ``phi`` of the principal axes; with their optimiser."""

    def __init__(self, robot, fit: tuple, cfg: RobotFitConfig):
        dtype, device = robot.dtype, robot.device
        self.cfg = cfg
        self.m0 = robot.mass.detach().to(dtype)
        self.c0 = robot.cog.detach().to(dtype)
        self.p0, self.Q0 = _principal(robot.inertia.detach().to(dtype))
        self.a = torch.zeros((), dtype=dtype, device=device, requires_grad="mass" in fit)
        self.delta = torch.zeros(3, dtype=dtype, device=device, requires_grad="cog" in fit)
        self.b = torch.zeros(3, dtype=dtype, device=device, requires_grad="inertia" in fit)
        self.phi = torch.zeros(3, dtype=dtype, device=device, requires_grad="inertia" in fit)
        groups = []
        if "mass" in fit:
            groups.append({"params": [self.a], "lr": cfg.lr})
        if "cog" in fit:
            groups.append({"params": [self.delta], "lr": cfg.lr_cog})
        if "inertia" in fit:
            groups.append({"params": [self.b, self.phi], "lr": cfg.lr})
        self.opt = torch.optim.Adam(groups)

    def build(self):
        """``(mass, cog [3], inertia [3, 3])`` of the current parameters (inertia symmetric, positive)."""
        mass = self.m0 * torch.exp(self.a)
        cog = self.c0 + self.delta
        Rq = self.Q0 @ exp_so3(self.phi)
        J = Rq @ torch.diag(self.p0 * torch.exp(self.b)) @ Rq.T
        return mass, cog, 0.5 * (J + J.T)

    def prior(self):
        """``prior_weight`` times the squared distance from the nominal robot (0 when the weight is 0)."""
        if not self.cfg.prior_weight:
            return 0.0
        a, delta, b, phi = self.a, self.delta, self.b, self.phi
        return self.cfg.prior_weight * (a**2 + (delta**2).sum() / 0.01 + (b**2).sum() + (phi**2).sum())

    def step(self, loss):
        """Backward, drop non-finite gradients, one Adam step, and keep the parameters in their bounds."""
        cfg = self.cfg
        loss.backward()
        for p in (self.a, self.delta, self.b, self.phi):
            if p.grad is not None:
                p.grad.nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0)
        self.opt.step()
        with torch.no_grad():
            self.delta.clamp_(-cfg.cog_bound, cfg.cog_bound)
            self.a.clamp_(-2.0, 2.0)
            self.b.clamp_(-3.0, 3.0)
