"""Drives: a robot driven through a world with smooth random controls, simulated on the TRUE support.

What the recorded drives contain that the learned model (``monoforce.simulate`` on a predicted
terrain at dt = 0.01 s) does not:

* a finer integration step (default 0.005 s);
* the vegetation layer's own forces, through ``simulate(external_force=...)``: every robot point
  inside the layer (support < z < visible top) gets a weak upward spring towards the visible top
  (``m_i k_veg (h_visible − z)``) and a velocity drag (``−m_i d_veg v_i``);
* SLAM-like noise on the recorded poses (smooth drift + jitter); sensors see the true pose.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

from ..errors import ConfigError
from ..geometry import rpy_to_matrix, yaw_matrix
from .materials import LOG, ROCK, VEGETATION_MAX_LIFT, WALL
from .terrain import World


@dataclass(frozen=True)
class DriveConfig:
    """Settings of one drive.

    Attributes:
        duration: s of driving (>= 10 s recommended).
        dt: s, simulation step (finer than the model's default 0.01 s).
        rate: Hz at which poses and controls are recorded.
        speed: (min, max) commanded forward speed, m/s.
        turn_rate: max |commanded yaw rate|, rad/s.
        segment: (min, max) s between new speed/turn targets; the command follows them smoothly.
        aim_probability: chance that the drive starts heading at an obstacle (step, ditch, rock, log,
            wall or bush) from a free spot ``aim_distance`` beyond its edge, the obstacle chosen with
            probability proportional to
            ``aim_weights`` (``(type, weight)`` pairs, 1 for unlisted types; bushes 0.25 by default,
            so most aimed drives meet relief that supports the robot, not vegetation it drives through).
        aim_distance: (min, max) m from the start to the aimed obstacle (close enough that the
            first seconds of the drive, which the recorded frames see, meet it).
        vegetation_forces: apply the vegetation spring/drag (False = plain support physics).
        drift_rate: m/s^0.5, random-walk strength of the SLAM position drift (yaw: /10 rad).
        jitter: (m, rad) std of white pose noise.
        start_margin: m kept between the start and the world edge.
        min_rise: m. **Drives that meet relief**: with a random start and random controls, the start and
            controls are drawn again (up to ``redraws`` more times) until the true base height changes by
            at least this much within the first ``rise_within`` s; when no draw does, the draw with the
            largest change is kept. 0 (default): the first draw. The base height is what a flat-ground
            prediction holds constant, so this selects drives on which "the ground is flat" is wrong
            (by the world and drive alone, not by any model's error).
        rise_within: s from the start over which ``min_rise`` is checked.
        redraws: extra draws at most (each costs one simulated drive).
    """

    duration: float = 15.0
    dt: float = 0.005
    rate: float = 10.0
    speed: tuple = (0.3, 1.0)
    turn_rate: float = 0.5
    segment: tuple = (2.0, 4.0)
    aim_probability: float = 0.9
    aim_distance: tuple = (1.0, 3.0)
    aim_weights: tuple = (("bush", 0.25),)
    vegetation_forces: bool = True
    drift_rate: float = 0.004
    jitter: tuple = (0.01, 0.002)
    start_margin: float = 10.0
    min_rise: float = 0.0
    rise_within: float = 3.0
    redraws: int = 8


@dataclass
class Drive:
    """A recorded drive. ``T`` = number of records at ``rate`` Hz.

    Attributes:
        stamps: ``[T]`` s from the start (0, 0.1, ...).
        T_world_base_true: ``[T, 4, 4]`` true base_link poses (world frame) — what the sensors see.
        T_world_base: ``[T, 4, 4]`` recorded (SLAM-noisy) poses.
        controls: ``[T, 2]`` commanded (v m/s, ω rad/s), held for ``1/rate`` s from each stamp.
        start: (x m, y m, yaw rad). aimed_at: the obstacle dict aimed at, or None.
        trajectory: the fine-step :class:`monoforce.physics.Trajectory` (batch 1).
    """

    stamps: np.ndarray
    T_world_base_true: np.ndarray
    T_world_base: np.ndarray
    controls: np.ndarray
    start: tuple
    aimed_at: dict | None = None
    trajectory: object = None
    info: dict = field(default_factory=dict)


def vegetation_force(world: World, robot, dtype=torch.float32, device=None, max_lift: float = VEGETATION_MAX_LIFT):
    """The vegetation as a :class:`monoforce.physics.layer.PenetrableLayer` for ``simulate(external_force=...)``
    (a callable ``(points [R, N, 3] m, velocities [R, N, 3] m/s, t s) -> [R, N, 3] N`` that the C kernel also
    applies itself, on the world's grid).

    Points inside the layer (support − 5 cm < z < visible) get
    ``m_i (−d v_x, −d v_y, min(k (h_vis − z), max_lift) − d v_z)`` with the layer's
    ``vegetation_stiffness`` k (s^-2), ``vegetation_drag`` d (s^-1) and ``max_lift`` m/s^2.
    """
    from ..physics.layer import PenetrableLayer

    f = lambda t: t.to(device=device, dtype=dtype)[None]  # noqa: E731
    return PenetrableLayer(top=f(world.visible_height), support=f(world.support_height),
                           stiffness=f(world.vegetation_stiffness), drag=f(world.vegetation_drag),
                           point_masses=robot.point_masses.to(device=device, dtype=dtype),
                           resolution=world.resolution, max_lift=max_lift)


def _smooth_controls(rng: np.random.Generator, n: int, rate: float, cfg: DriveConfig, v0: float | None = None):
    """Smooth random (v, ω) ``[n, 2]`` at ``rate`` Hz: piecewise targets, first-order followed."""
    out = np.zeros((n, 2))
    v_t = rng.uniform(*cfg.speed) if v0 is None else v0
    w_t = 0.0
    v, w = 0.0, 0.0
    next_change = rng.uniform(*cfg.segment)
    tau = 0.8  # s, time constant with which the command follows its target
    a = 1.0 - math.exp(-1.0 / (rate * tau))
    for k in range(n):
        t = k / rate
        if t >= next_change:
            v_t = rng.uniform(*cfg.speed)
            w_t = rng.uniform(-cfg.turn_rate, cfg.turn_rate) * (rng.random() < 0.7)
            next_change = t + rng.uniform(*cfg.segment)
        v += a * (v_t - v)
        w += a * (w_t - w)
        out[k] = (v, w)
    return out


def _is_free(world: World, x: float, y: float) -> bool:
    """No rigid obstacle within 1 m and less than 0.35 m of support relief under a 2 m square."""
    mat = world.material
    i, j = world.grid.xy_to_cell(np.array(x), np.array(y))
    r = 10  # 1 m at 0.1 m
    if not (0 <= int(i) < world.size and 0 <= int(j) < world.size):
        return False
    sl = (slice(max(int(i) - r, 0), int(i) + r + 1), slice(max(int(j) - r, 0), int(j) + r + 1))
    patch = mat[sl]
    rigid = (patch == ROCK) | (patch == LOG) | (patch == WALL)
    sup = world.support_height[sl]
    return not bool(rigid.any()) and float(sup.max() - sup.min()) < 0.35


def _free_start(world: World, rng: np.random.Generator, margin: float, tries: int = 200):
    """A start (x, y) away from rigid obstacles and steep ground."""
    L2 = world.grid.half_length
    lim = max(L2 - margin, 1.0)
    best = (0.0, 0.0)
    for _ in range(tries):
        x, y = rng.uniform(-lim, lim, size=2)
        if _is_free(world, float(x), float(y)):
            return float(x), float(y)
    return best


def _aimed_start(world: World, rng: np.random.Generator, cfg: "DriveConfig", tries: int = 60):
    """An obstacle (by ``cfg.aim_weights``) and a free start ``cfg.aim_distance`` from its edge,
    heading at it: ``(x, y, yaw, obstacle)`` or None when no obstacle has a free spot around it."""
    L2 = world.grid.half_length
    lim = max(L2 - cfg.start_margin, 1.0)
    cands = [o for o in world.obstacles if abs(o["x"]) < lim + 3 and abs(o["y"]) < lim + 3]
    if not cands:
        return None
    weights = dict(cfg.aim_weights)
    w = np.array([float(weights.get(o["type"], 1.0)) for o in cands])
    if w.sum() <= 0:
        return None
    for _ in range(tries):
        o = cands[int(rng.choice(len(cands), p=w / w.sum()))]
        # from the obstacle's edge: rocks and bushes from any side (size = radius); long ones (steps,
        # ditches, logs, walls: "angle" is their long axis) across their long side
        if "angle" in o:
            bearing = o["angle"] + math.pi / 2 + math.pi * int(rng.integers(2)) + rng.normal(0, 0.3)
            edge = {"step": float(o["size"]), "ditch": float(o["size"])}.get(o["type"], 0.5)
        else:
            bearing = rng.uniform(-math.pi, math.pi)
            edge = min(float(o.get("size", 0.5)), 1.5)
        dist = edge + rng.uniform(*cfg.aim_distance)
        x, y = o["x"] + dist * math.cos(bearing), o["y"] + dist * math.sin(bearing)
        if abs(x) < lim and abs(y) < lim and _is_free(world, x, y):
            yaw = math.atan2(o["y"] - y, o["x"] - x) + rng.normal(0, 0.05)
            return x, y, yaw, o
    return None


def drive(world: World, robot="marv", seed: int = 0, duration: float | None = None,
          config: DriveConfig | None = None, start=None, controls=None, dtype=torch.float32,
          threads: int | None = 1) -> Drive:
    """Drive ``robot`` (a preset name or :class:`monoforce.Robot`) through ``world``.

    Args:
        seed: seeds the start, the controls and the pose noise (numpy Generator).
        duration: s (overrides ``config.duration``).
        start: optional (x, y, yaw); default a random free spot (heading at an obstacle with
            probability ``aim_probability``).
        controls: optional ``[T, 2]`` (v, ω) at ``rate`` Hz instead of the random ones.

    Returns:
        :class:`Drive` recorded at ``config.rate`` Hz.

    ``threads``: torch intra-op threads during the simulation (small tensors: 1 is fastest here).
    """
    from .sensors import intra_op_threads

    with intra_op_threads(threads):
        return _drive(world, robot, seed, duration, config, start, controls, dtype)


def _drive(world, robot, seed, duration, config, start, controls, dtype):
    from ..physics import Robot

    cfg = config or DriveConfig()
    if duration is not None:
        cfg = DriveConfig(**{**cfg.__dict__, "duration": float(duration)})
    if cfg.duration <= 0 or cfg.dt <= 0 or cfg.rate <= 0:
        raise ConfigError(f"drive: duration, dt and rate must be > 0, got {cfg.duration}, {cfg.dt}, {cfg.rate}")
    if not (cfg.min_rise >= 0 and cfg.rise_within > 0 and int(cfg.redraws) >= 0):
        raise ConfigError(f"drive: min_rise must be >= 0 m, rise_within > 0 s and redraws >= 0, got {cfg.min_rise}, "
                          f"{cfg.rise_within}, {cfg.redraws}")
    per = int(round(1.0 / (cfg.rate * cfg.dt)))
    if abs(per * cfg.dt * cfg.rate - 1.0) > 1e-6:
        raise ConfigError(f"drive: 1/rate ({1 / cfg.rate} s) must be a multiple of dt ({cfg.dt} s)")
    rob = Robot.preset(robot, dtype=dtype) if isinstance(robot, str) else robot.to(dtype=dtype)
    rng = np.random.default_rng(int(seed))
    n = int(round(cfg.duration * cfg.rate))

    terrain = world.to_terrain(dtype=dtype)
    ext = vegetation_force(world, rob, dtype) if cfg.vegetation_forces else None
    redraw = start is None and controls is None and cfg.min_rise > 0
    best, tried = None, 0
    # a redrawn drive is simulated for its first rise_within s only; the kept one is then simulated whole
    # (from its start, so that it is the same drive as without redraws, bit for bit)
    prefix = int(round(cfg.rise_within * cfg.rate)) if redraw else None
    for k in range(1 + (int(cfg.redraws) if redraw else 0)):
        d = _draw_and_simulate(world, rob, rng, cfg, n, per, start, controls, terrain, ext, dtype, prefix)
        tried += 1
        if best is None or d.rise > best[1].rise:
            best = (k, d)
        if not redraw or d.rise >= cfg.min_rise:
            break
    draw, d = best
    x, y, yaw, aimed, st, ctrl, rise = d.x, d.y, d.yaw, d.aimed, d.state, d.controls, d.rise
    traj = _simulate_drive(rob, terrain, st, ctrl, per, ext, dtype, cfg.dt) if redraw else d.trajectory
    n = ctrl.shape[0]
    # records at k / rate: k = 0 is the initial state, k > 0 the state after step k * per - 1
    xs = torch.cat([st.x.reshape(1, 3), traj.x[0, per - 1::per][: n - 1]])
    Rs = torch.cat([st.R.reshape(1, 3, 3), traj.R[0, per - 1::per][: n - 1]])
    T_true = np.tile(np.eye(4), (n, 1, 1))
    T_true[:, :3, :3] = Rs.double().numpy()
    T_true[:, :3, 3] = xs.double().numpy()
    stamps = np.arange(n) / cfg.rate
    T_rec = slam_noise(T_true, stamps, rng, cfg.drift_rate, cfg.jitter)
    info = {"start": [x, y, yaw], "aimed_at": aimed["type"] if aimed else None, "dt": cfg.dt,
            "vegetation_forces": cfg.vegetation_forces, "left_map": bool(traj.left_map.any()),
            "rise_m": round(float(rise), 4), "draw": int(draw), "draws": int(tried)}
    return Drive(stamps, T_true, T_rec, ctrl.astype(np.float64), (x, y, yaw), aimed, traj, info)


class _Draw(NamedTuple):
    """One drawn start and command sequence, simulated (perhaps only its first seconds)."""

    x: float
    y: float
    yaw: float
    aimed: dict | None
    state: object  # physics State at the start
    trajectory: object  # physics Trajectory
    controls: np.ndarray  # [n, 2] (v m/s, w rad/s) at the record rate
    rise: float  # m: largest base height change from the start within rise_within s


def _draw_and_simulate(world, rob, rng, cfg, n, per, start, controls, terrain, ext, dtype, prefix=None) -> _Draw:
    """One draw of start and controls (unless given), simulated (its first ``prefix`` records only, when
    given)."""
    from ..physics import initial_state

    aimed = None
    if start is None:
        picked = _aimed_start(world, rng, cfg) if rng.random() < cfg.aim_probability and world.obstacles else None
        if picked is not None:
            x, y, yaw, aimed = picked
        else:
            x, y = _free_start(world, rng, cfg.start_margin)
            yaw = rng.uniform(-math.pi, math.pi)
    else:
        x, y, yaw = (float(s) for s in start)
    if controls is None:
        ctrl = _smooth_controls(rng, n, cfg.rate, cfg)
        if aimed is not None:  # head straight for the obstacle until it is reached
            reach = int(min(n, (math.hypot(aimed["x"] - x, aimed["y"] - y) + 2.0) / max(ctrl[:, 0].mean(), 0.2) * cfg.rate))
            ctrl[:reach, 1] *= 0.1
    else:
        ctrl = np.asarray(controls, dtype=np.float64).reshape(-1, 2)
    st = initial_state(rob, terrain, x=x, y=y, yaw=yaw)
    traj = _simulate_drive(rob, terrain, st, ctrl if prefix is None else ctrl[:prefix], per, ext, dtype, cfg.dt)
    return _Draw(x, y, yaw, aimed, st, traj, ctrl, _rise(traj, st, cfg.rise_within, cfg.dt))


def _simulate_drive(rob, terrain, st, ctrl, per, ext, dtype, dt):
    """The fine-step trajectory of the 10 Hz commands ``ctrl [n, 2]`` held ``per`` steps each."""
    from ..physics import simulate

    fine = torch.as_tensor(np.repeat(ctrl, per, axis=0), dtype=dtype)[None]  # zero-order hold
    return simulate(rob, terrain, fine, dt=dt, state=st, external_force=ext)


def _rise(traj, st, within: float, dt: float) -> float:
    """m: the largest change of the base height from the start within the first ``within`` s."""
    k = max(1, int(round(within / dt)))
    z = traj.x[0, :k, 2]
    return float((z - st.x.reshape(-1)[2]).abs().max()) if z.numel() else 0.0


def slam_noise(T_true: np.ndarray, stamps: np.ndarray, rng: np.random.Generator, drift_rate: float = 0.01,
               jitter=(0.01, 0.002)) -> np.ndarray:
    """SLAM-like pose noise: a smooth drift (integrated random walk of position and yaw, starting at
    zero) applied in the world frame, plus white jitter of position and roll/pitch/yaw.

    ``T_true [T, 4, 4]`` at ``stamps [T]`` s -> noisy ``[T, 4, 4]``.
    """
    n = len(stamps)
    dt = np.diff(stamps, prepend=stamps[0])
    # drift velocity is a random walk -> position drift is smooth (no jumps)
    dv = rng.normal(0, drift_rate, size=(n, 4)) * np.sqrt(np.maximum(dt, 0))[:, None]
    vel = np.cumsum(dv, 0)
    drift = np.cumsum(vel * dt[:, None], 0)
    drift[:, 3] *= 0.1  # yaw drift, rad
    out = T_true.copy()
    Rz = yaw_matrix(torch.as_tensor(drift[:, 3])).numpy()
    out[:, :3, :3] = Rz @ T_true[:, :3, :3]
    p0 = T_true[:1, :3, 3]  # the drift rotates about the start, as a SLAM map anchored there would
    out[:, :3, 3] = (Rz @ (T_true[:, :3, 3] - p0)[..., None])[..., 0] + p0 + drift[:, :3]
    jp = rng.normal(0, jitter[0], size=(n, 3))
    jr = rng.normal(0, jitter[1], size=(n, 3))
    Rj = rpy_to_matrix(*(torch.as_tensor(jr[:, k]) for k in range(3))).numpy()
    out[:, :3, :3] = out[:, :3, :3] @ Rj
    out[:, :3, 3] += jp
    return out
