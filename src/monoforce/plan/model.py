"""The dynamics model used by every planner here: batched ``monoforce.simulate`` on one terrain.

:class:`PhysicsModel` wraps a robot, a single-map terrain and a time step, and
rolls out ``K`` control sequences at once, either from one state (controls
``[1, K, T, 2]``, the engine's "K sequences per world" mode: the terrain is
not copied) or from ``K`` different states (state batch ``[1, K]``, used by
the lattice search and the pytorch_mppi adapter). Controls are given as
*knots* held for ``control_dt`` s each and expanded to the simulation rate.

:func:`reduced_robot` builds a planning robot with fewer contact points
(farthest-point sampled per driving part, keeping the total mass, CoG and
inertia of the full robot): rollouts cost roughly in proportion to the number
of points, and a planner rarely needs all of them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from ..errors import ConfigError, ShapeError
from ..geometry.grid import GridSpec
from ..geometry.rotation import matrix_to_rpy, yaw_matrix
from ..physics.constants import GRAVITY, INTERPOLATION
from ..physics import Trajectory


@dataclass
class Rollout(Trajectory):
    """The physics' :class:`~monoforce.physics.Trajectory` of ``K`` rollouts on one map (batch ``[K]``:
    ``x [K, T, 3]``, ``initial`` a State ``[K]``, ...), plus the planners' contact-load measure.

    Attributes:
        force_ratio: ``[K, T]`` total contact force / robot weight, or None when not simulated.
    """

    force_ratio: Optional[torch.Tensor] = None

    def select(self, k) -> "Rollout":
        """Rollout(s) ``k`` (int keeps a leading dim of 1)."""
        if isinstance(k, int):
            k = slice(k, k + 1)
        fr = None if self.force_ratio is None else self.force_ratio[k]
        zT = None if self.final_bristle is None else self.final_bristle[k]
        return Rollout(t=self.t, x=self.x[k], R=self.R[k], v=self.v[k], omega=self.omega[k], left_map=self.left_map[k],
                       initial=self.initial[k], dt=self.dt, final_bristle=zT, force_ratio=fr)


def reduced_robot(robot, n_points: int = 48):
    """A copy of ``robot`` with about ``n_points`` contact points (per-part farthest-point sampling).

    Point masses are rescaled so each kept point carries the mass of the points it
    stands for (the total stays ``robot.mass``); ``mass``, ``cog`` and ``inertia``
    are those of the full robot, so the rigid-body dynamics are unchanged and
    only the contact is coarser. Flippers are not supported (returns the robot
    unchanged if it has any).
    """
    from ..physics.robot import Robot, farthest_point_indices

    N = robot.num_points
    if n_points >= N or robot.num_flippers > 0:
        return robot
    keep = []
    parts = torch.unique(robot.part)
    for p in parts.tolist():
        idx = torch.nonzero(robot.part == p).flatten()
        n = max(2, int(round(n_points * idx.numel() / N)))
        keep.append(idx[farthest_point_indices(robot.points[idx], min(n, idx.numel()))])
    keep = torch.cat(keep)
    pm = robot.point_masses[keep]
    # every point of a part is represented by the kept ones of that part
    scale = torch.ones_like(pm)
    for p in parts.tolist():
        sel = robot.part[keep] == p
        scale[sel] = robot.point_masses[robot.part == p].sum() / pm[sel].sum()
    reduced = Robot.from_points(
        robot.points[keep], pm * scale, robot.part[keep], robot.part_names, robot.part_side, robot.track_width,
        name=robot.name, slip_scale=robot.slip_scale, drive_dir=robot.drive_dir[keep], dtype=robot.dtype,
        device=robot.device,
    )
    return reduced.replace(mass=robot.mass, cog=robot.cog, inertia=robot.inertia)


class PhysicsModel:
    """Batched rollouts of one robot on one terrain map.

    Args:
        robot: :class:`monoforce.Robot`.
        terrain: :class:`monoforce.Terrain` with batch 1 (one map).
        sim_dt: physics step, s (default: the largest stable of 0.025, 0.0125, 0.01, 0.005, ... s).
        external_force: optional per-point force callable for ``simulate`` (e.g. vegetation drag).
        simulate_kwargs: more keyword arguments for ``simulate`` (``substeps``, ``compile``, ``interpolation``...).
            The default surface is simulate's cliff surface; on maps with walls and steps its faces need a
            2.5x shorter step than the bilinear surface (``interpolation="bilinear"``), and planning costs that
            much more (BENCHMARKS.md, "Planning and control").
    """

    def __init__(self, robot, terrain, sim_dt: float | None = None, external_force=None, **simulate_kwargs):
        from ..physics import max_stable_dt

        if terrain.batch_size != 1:
            raise ShapeError(f"PhysicsModel needs a terrain with one map (batch 1), got batch {terrain.batch_size}")
        self.robot = robot.to(device=terrain.device, dtype=terrain.dtype)
        self.terrain = terrain
        self.surface = simulate_kwargs.get("interpolation", INTERPOLATION)
        if sim_dt is None:
            # the largest stable step from a list of "round" steps that divide 0.05 s knots evenly
            limit = 0.98 * max_stable_dt(self.robot, terrain, interpolation=self.surface)  # faces: shorter steps
            sim_dt = next((c for c in (0.025, 0.0125, 0.01, 0.005, 0.0025, 0.00125) if c <= limit), 0.001)
        self.sim_dt = float(sim_dt)
        self.external_force = external_force
        self.simulate_kwargs = simulate_kwargs

    # ------------------------------------------------------------------ properties
    @property
    def dtype(self):
        return self.terrain.dtype

    @property
    def device(self):
        return self.terrain.device

    @property
    def grid(self) -> GridSpec:
        return self.terrain.grid

    @property
    def half_length(self) -> float:
        return self.grid.half_length

    def steps_per_knot(self, control_dt: float) -> int:
        n = int(round(control_dt / self.sim_dt))
        if n < 1 or abs(n * self.sim_dt - control_dt) > 1e-6 * max(1.0, control_dt):
            raise ConfigError(f"control_dt ({control_dt} s) must be a multiple of sim_dt ({self.sim_dt} s)")
        return n

    # ------------------------------------------------------------------ states
    def states_at(self, xy: torch.Tensor, yaw: torch.Tensor):
        """At rest on the terrain (geometric placement, zero penetration) at ``xy [S, 2]`` m, ``yaw [S]`` rad -> State ``[S]``."""
        from ..physics import place_on_terrain

        xy = torch.as_tensor(xy, dtype=self.dtype, device=self.device).reshape(-1, 2)
        yaw = torch.as_tensor(yaw, dtype=self.dtype, device=self.device).reshape(-1)
        S = xy.shape[0]
        terr = self.terrain
        if S > 1:  # place_on_terrain works per terrain batch; expand the single map without copying
            terr = terr.replace(height=terr.height.expand(S, -1, -1), stiffness=terr.stiffness.expand(S, -1, -1),
                                damping=terr.damping.expand(S, -1, -1), friction=terr.friction.expand(S, -1, -1))
        return place_on_terrain(self.robot, terr, xy[:, 0], xy[:, 1], yaw, interpolation=self.surface)

    @staticmethod
    def cat_states(states: list, repeat: int = 1):
        """Concatenate States of batch ``[n_i]`` into ``[sum n_i * repeat]`` (each repeated ``repeat`` times in a row);
        the bristles too when every state has them (else all start relaxed)."""
        from ..physics import State

        names = ["x", "R", "v", "omega"] + (["bristle"] if all(s.bristle is not None for s in states) else [])
        trail = {"x": 1, "R": 2, "v": 1, "omega": 1, "bristle": 2}
        cat = lambda n: torch.cat([getattr(s, n).reshape(-1, *getattr(s, n).shape[-trail[n]:]) for s in states], 0)  # noqa: E731
        return State(**{n: cat(n).repeat_interleave(repeat, 0) for n in names})

    @staticmethod
    def index_state(state, k: int):
        """State ``k`` of a flat batch, keeping a batch dim of 1."""
        return state[k:k + 1]

    @staticmethod
    def planar_pose(state):
        """``xy [S, 2]`` m and heading ``yaw [S]`` rad of a State (flattened batch)."""
        x = state.x.reshape(-1, 3)
        R = state.R.reshape(-1, 3, 3)
        return x[:, :2], torch.atan2(R[:, 1, 0], R[:, 0, 0])

    @staticmethod
    def pose(state):
        """``x [S, 3]`` m and ``R [S, 3, 3]`` of a State (flattened batch)."""
        return state.x.reshape(-1, 3), state.R.reshape(-1, 3, 3)

    @staticmethod
    def final_states(rollout: Rollout):
        """State after the last step of each rollout, batch ``[K]``."""
        return rollout.final

    # ------------------------------------------------------------------ rollouts
    def expand_knots(self, knots: torch.Tensor, control_dt: float) -> torch.Tensor:
        """``[K, Tk, 2]`` knots -> ``[K, Tk * n, 2]`` per-step controls (``n = control_dt / sim_dt``)."""
        return knots.repeat_interleave(self.steps_per_knot(control_dt), dim=-2)

    def rollout(self, state, knots: torch.Tensor, control_dt: float, contact_forces: bool = False,
                requires_grad: bool = False) -> Rollout:
        """Simulate ``K`` knot sequences.

        Args:
            state: physics State with batch ``[1]``/``[]`` (all rollouts start there) or ``[K]``.
            knots: ``[K, Tk, 2]`` (v m/s, omega rad/s), each held ``control_dt`` s.
            contact_forces: also compute ``force_ratio`` (total contact force / weight).
            requires_grad: keep the autograd graph (for gradient-based control).
        """
        if knots.dim() != 3 or knots.shape[-1] != 2:
            raise ShapeError(f"knots must have shape [K, Tk, 2], got {list(knots.shape)}")
        controls = self.expand_knots(knots.to(self.device, self.dtype), control_dt)
        return self.rollout_controls(state, controls, contact_forces, requires_grad)

    def rollout_controls(self, state, controls: torch.Tensor, contact_forces: bool = False,
                         requires_grad: bool = False) -> Rollout:
        """Simulate per-step controls ``[K, T, 2]`` at ``sim_dt`` from ``state`` (batch 1 or K). The state's
        static-friction bristles are used when they are this model's robot's (one per point), else the
        rollouts start with relaxed friction (e.g. from the state of a robot with all its points)."""
        from ..physics import State, simulate

        K = controls.shape[0]
        bs = tuple(state.x.shape[:-1])
        n = int(torch.Size(bs).numel())
        z = getattr(state, "bristle", None)
        N = self.robot.num_points
        if z is not None and z.shape[-2] != N:
            z = None
        if n == K and K > 1:
            st = State(state.x.reshape(1, K, 3), state.R.reshape(1, K, 3, 3), state.v.reshape(1, K, 3),
                       state.omega.reshape(1, K, 3), None if z is None else z.reshape(1, K, N, 3))
        elif n == 1:
            st = State(state.x.reshape(1, 3), state.R.reshape(1, 3, 3), state.v.reshape(1, 3), state.omega.reshape(1, 3),
                       None if z is None else z.reshape(1, N, 3))
        else:
            raise ShapeError(f"state batch must be 1 or K = {K}, got {list(bs)}")
        ctx = torch.enable_grad() if requires_grad else torch.no_grad()
        with ctx:
            traj = simulate(self.robot, self.terrain, controls[None], dt=self.sim_dt, state=st,
                            external_force=self.external_force, return_contacts="total" if contact_forces else False,
                            **self.simulate_kwargs)
        ratio = None
        if contact_forces and traj.contact_force_total is not None:
            total = traj.contact_force_total[0]  # [K, T, 3] N
            ratio = torch.linalg.vector_norm(total, dim=-1) / (self.robot.mass.to(total) * GRAVITY)
        initial = st[0] if n == K and K > 1 else st.expand(K)
        zT = None if traj.final_bristle is None else traj.final_bristle[0]
        return Rollout(t=traj.t, x=traj.x[0], R=traj.R[0], v=traj.v[0], omega=traj.omega[0], left_map=traj.left_map[0],
                       initial=initial, dt=self.sim_dt, final_bristle=zT, force_ratio=ratio)

    def rpy(self, rollout: Rollout) -> torch.Tensor:
        """``[K, T, 3]`` roll, pitch, yaw (rad)."""
        return matrix_to_rpy(rollout.R)


def yaw_rotation(yaw) -> torch.Tensor:
    """Rotation about +z (re-exported for callers building poses)."""
    return yaw_matrix(yaw)
