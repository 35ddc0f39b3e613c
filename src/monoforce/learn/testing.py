"""Known-truth problems for the terrain fitter, for tests and benchmarks (no data on disk needed).

:func:`synthetic_case`: a robot drives through a vegetation patch on gently rolling ground; the
recording is simulated by the physics on the true support while the lidar sees the grass tops.
"""
from __future__ import annotations

import math

import torch

from ..geometry import GridSpec, yaw_matrix
from .fit_terrain import FitBatch, _physics


def synthetic_case(robot=None, batch: int = 2, grid: GridSpec = GridSpec(0.1, 64), duration: float = 3.0,
                   speed: float = 0.6, grass_height: float = 0.3, grass_drag: float = 0.0,
                   grass_stiffness: float | None = None, seed: int = 0, dtype=torch.float32):
    """A known-truth fitting problem: a robot drives through a vegetation patch on gently rolling ground.

    The true support is a slope plus a mound (``support``); the vegetation patch ahead of the robot
    makes a lidar-like visible height ``support + grass_height`` (+ 1 cm noise, 10 % holes).
    The robot settles at the world origin, the sample's map frame is its base_link then (x along
    the heading, z up), and the recording is simulated on the true map-frame terrain with the
    physics itself (optionally with a velocity-proportional vegetation drag ``grass_drag`` N s/m per
    kg that the fitted model does not have, and a softer grass ``grass_stiffness`` s^-2).

    Returns:
        ``(FitBatch, robot)``; ``FitBatch.truth_height`` is the true support ``[B, H, W]`` m.
    """
    phys = _physics()
    if robot is None:
        robot = phys.Robot.preset("marv", dtype=dtype)
    g = torch.Generator().manual_seed(seed)
    B, S = batch, grid.size
    support, grass, turn = _random_ground(g, B, grid, dtype)
    truth, visible, gmask, R0 = _maps_in_the_map_frame(phys, robot, B, grid, support, grass, grass_height, dtype)
    # the recording: cmd_vel at 10 Hz, poses at 10 Hz, simulated on the true support
    dt = 0.01
    steps = int(round(duration / dt))
    tc = torch.arange(0, steps, 10, dtype=torch.float64) * dt
    v = speed * torch.clamp(tc / 0.5, max=1.0)  # gentle start
    w = turn[:, None] * torch.sin(2 * math.pi * tc / max(duration, 1e-3))[None]
    cmd = torch.stack([v.expand(B, -1), w], -1).to(dtype)  # [B, Tc, 2]
    traj_t, traj_x, traj_R = _record(phys, robot, grid, truth, visible, gmask, R0, cmd, steps, dt, grass_drag,
                                     grass_stiffness, dtype)
    # the lidar map: visible height with noise and holes
    holes = torch.rand(B, S, S, generator=g) < 0.1
    noisy = visible + 0.01 * torch.randn(B, S, S, generator=g).to(dtype)
    hm = torch.where(holes, torch.full_like(noisy, float("nan")), noisy)
    fb = FitBatch(hm_geom=hm, hm_geom_mask=~holes, traj_t=traj_t.clone(), traj_x=traj_x.double(),
                  traj_R=traj_R.double(), traj_valid=torch.ones(B, traj_t.shape[1], dtype=torch.bool),
                  control_t=tc[None].expand(B, -1).clone(), controls=cmd.double(),
                  control_valid=torch.ones(B, len(tc), dtype=torch.bool), grid=grid, truth_height=truth)
    return fb, robot


def _random_ground(g: torch.Generator, B: int, grid: GridSpec, dtype):
    """Per-sample ground and drive drawn from ``g``: ``support(x, y, b)`` m (slope plus a mound) and
    ``grass(x, y, b)`` (1 inside the vegetation patch ahead of the robot) in world coordinates, and
    the turn-rate amplitude ``[B]`` rad/s."""
    L = grid.half_length
    mound_x = 0.45 * L + 0.2 * L * torch.rand(B, generator=g)
    mound_y = (torch.rand(B, generator=g) - 0.5) * 0.3 * L
    slope = (torch.rand(B, generator=g) - 0.5) * 0.06
    turn = (torch.rand(B, generator=g) - 0.5) * 0.3  # rad/s
    grass_x0 = 0.15 * L + 0.1 * L * torch.rand(B, generator=g)

    def support(xw, yw, b):
        return (slope[b] * xw + 0.12 * torch.exp(-((xw - mound_x[b]) ** 2 + (yw - mound_y[b]) ** 2) / (0.08 * L * L)))

    def grass(xw, yw, b):
        return ((xw > grass_x0[b]) & (xw < grass_x0[b] + 0.5 * L) & (yw.abs() < 0.4 * L)).to(dtype)

    return support, grass, turn


def _maps_in_the_map_frame(phys, robot, B: int, grid: GridSpec, support, grass, grass_height: float, dtype):
    """Settle the robot at the world origin; the maps in each sample's map frame (origin at base_link,
    x along the heading, z up): true support, visible height and grass mask ``[B, H, W]``, and the
    base_to_map rotation ``R0 [B, 3, 3]`` (roll and pitch only)."""
    xg, yg = grid.meshgrid(dtype=dtype)
    world_h = torch.stack([support(xg, yg, b) for b in range(B)]).to(dtype)
    st = phys.initial_state(robot, phys.Terrain(world_h, resolution=grid.resolution), settle=True, settle_time=1.0)
    yaw = torch.atan2(st.R[:, 1, 0], st.R[:, 0, 0])
    truth, visible, gmask = [], [], []
    for b in range(B):
        Rz = yaw_matrix(yaw[b]).to(dtype)
        xw = st.x[b, 0] + Rz[0, 0] * xg + Rz[0, 1] * yg
        yw = st.x[b, 1] + Rz[1, 0] * xg + Rz[1, 1] * yg
        hs = support(xw, yw, b) - st.x[b, 2]
        gr = grass(xw, yw, b)
        truth.append(hs)
        gmask.append(gr)
        visible.append(hs + grass_height * gr)
    R0 = yaw_matrix(-yaw).to(dtype) @ st.R
    return torch.stack(truth), torch.stack(visible), torch.stack(gmask), R0


def _grass_drag_force(robot, grid: GridSpec, gmask, visible, grass_drag: float, dtype):
    """External force of the vegetation: drag ``-grass_drag m v`` on the robot points inside the grass
    layer (above the support, below the grass tops)."""
    B, S = gmask.shape[0], grid.size
    masses = robot.point_masses.to(dtype)

    def ext(points, vel, t):
        R_ = points.shape[0]
        gi, gj = grid.xy_to_ij(points[..., 0], points[..., 1])
        ii = gi.round().long().clamp(0, S - 1)
        jj = gj.round().long().clamp(0, S - 1)
        bidx = torch.arange(R_)[:, None].expand_as(ii) * B // R_
        inside = gmask[bidx, ii, jj] * (points[..., 2] < visible[bidx, ii, jj]).to(dtype)
        return -grass_drag * masses[None, :, None] * vel * inside[..., None]

    return ext


def _record(phys, robot, grid: GridSpec, truth, visible, gmask, R0, cmd, steps: int, dt: float, grass_drag: float,
            grass_stiffness: float | None, dtype):
    """Simulate the drive of ``cmd [B, Tc, 2]`` (10 Hz) on the true support from rest at the map origin;
    the recorded poses at 10 Hz with the t = 0 pose first: ``t [B, T]`` s, ``x [B, T, 3]``, ``R [B, T, 3, 3]``."""
    B = truth.shape[0]
    state = phys.State(x=torch.zeros(B, 3, dtype=dtype), R=R0, v=torch.zeros(B, 3, dtype=dtype),
                       omega=torch.zeros(B, 3, dtype=dtype))
    ctl = cmd.repeat_interleave(10, dim=1)[:, :steps]
    props = {}
    if grass_stiffness is not None:
        props["stiffness"] = 3000.0 + (grass_stiffness - 3000.0) * gmask
    ext = _grass_drag_force(robot, grid, gmask, visible, grass_drag, dtype) if grass_drag > 0 else None
    terrain = phys.Terrain(truth, resolution=grid.resolution, **props)
    traj = phys.simulate(robot, terrain, ctl, dt=dt, state=state, external_force=ext, substeps="auto")
    keep = torch.arange(9, steps, 10)  # poses at 10 Hz: t = 0.1, 0.2, ...
    traj_t = torch.cat([torch.zeros(1, dtype=torch.float64), (keep + 1).double() * dt])[None].expand(B, -1)
    traj_x = torch.cat([state.x[:, None], traj.x[:, keep]], 1)
    traj_R = torch.cat([R0[:, None], traj.R[:, keep]], 1)
    return traj_t, traj_x, traj_R
