"""Adapter for pytorch_mppi (UM-ARM-Lab) and other "dynamics(state, action) -> next_state" libraries.

pytorch_mppi calls ``dynamics(state [K, nx], action [K, nu]) -> next_state [K, nx]``
once per horizon step (with ``step_dependent_dynamics=True`` as
``dynamics(state, action, t)``), ``running_cost(state, action) -> [K]`` and
optionally ``terminal_state_cost(states [M, K, T, nx], actions [M, K, T, nu])``.
It may pass more leading batch dims (``[M, K, nx]``); they are flattened here.

Flat state layout (``layout="quat"``, ``nx = 13``)::

    [ x, y, z,  qw, qx, qy, qz,  vx, vy, vz,  wx, wy, wz ]
      base_link position m, map frame | rotation body->map (unit quaternion, w first,
      as everywhere in monoforce: ``monoforce.geometry.matrix_to_quaternion``)
      | base_link velocity m/s (map frame) | angular velocity rad/s (map frame)

``layout="rotmat"`` (``nx = 18``) stores the 9 entries of ``R`` (row-major)
instead of the quaternion (exact round trip, no normalisation).

One ``dynamics`` call simulates ``action_dt`` s (``action_dt / sim_dt``
physics steps) of constant action ``(v m/s, omega rad/s)`` for all K states in
one batched ``simulate`` call (state batch ``[1, K]`` on the shared map).
pytorch_mppi's loop is sequential in the horizon, so each call restarts the
engine (one ``simulate`` per step); :class:`monoforce.plan.MPPI` is faster
because it simulates whole sequences in one call. The flat state has no room
for static friction's per-point bristles (``State.bristle``), so each call
starts with relaxed friction: chained calls differ from one long rollout by
the friction's re-loading at each call (two 0.1 s calls of the test's turning
drives end up to 1.6 cm from one 0.2 s rollout; no difference with
``friction_model="regularized"`` in the model's ``simulate_kwargs``).
"""
from __future__ import annotations

import math

import torch

from ..errors import ConfigError, ShapeError
from ..geometry import matrix_to_quaternion, quaternion_to_matrix  # noqa: F401 (also importable from here)
from .costs import CostConfig
from .model import PhysicsModel

LAYOUTS = {"quat": 13, "rotmat": 18}


def state_to_flat(state, layout: str = "quat") -> torch.Tensor:
    """Physics State (batch ``[...]``) -> flat ``[..., nx]`` (see module docstring)."""
    if layout not in LAYOUTS:
        raise ConfigError(f"layout must be one of {list(LAYOUTS)}, got {layout!r}")
    rot = matrix_to_quaternion(state.R) if layout == "quat" else state.R.reshape(*state.R.shape[:-2], 9)
    return torch.cat([state.x, rot, state.v, state.omega], -1)


def flat_to_state(flat: torch.Tensor, layout: str = "quat"):
    """Flat ``[..., nx]`` -> physics State (batch ``[...]``)."""
    from ..physics import State

    nx = LAYOUTS.get(layout)
    if nx is None:
        raise ConfigError(f"layout must be one of {list(LAYOUTS)}, got {layout!r}")
    if flat.shape[-1] != nx:
        raise ShapeError(f"state must have shape [..., {nx}] for layout {layout!r}, got {list(flat.shape)}")
    nr = 4 if layout == "quat" else 9
    x = flat[..., :3]
    rot = flat[..., 3:3 + nr]
    R = quaternion_to_matrix(rot) if layout == "quat" else rot.reshape(*rot.shape[:-1], 3, 3)
    v = flat[..., 3 + nr:6 + nr]
    w = flat[..., 6 + nr:9 + nr]
    return State(x, R, v, w)


class PhysicsDynamics:
    """``dynamics(state [K, nx], action [K, 2]) -> next_state [K, nx]`` over ``monoforce.simulate``.

    Args:
        model: :class:`PhysicsModel` (robot, single-map terrain, ``sim_dt``).
        action_dt: seconds one action is held (one pytorch_mppi horizon step); a multiple of ``sim_dt``.
        layout: ``"quat"`` (nx 13) or ``"rotmat"`` (nx 18).

    ``dynamics.nx`` is the state dimension to pass to ``pytorch_mppi.MPPI(..., nx=...)``.
    """

    def __init__(self, model: PhysicsModel, action_dt: float = 0.1, layout: str = "quat"):
        if layout not in LAYOUTS:
            raise ConfigError(f"layout must be one of {list(LAYOUTS)}, got {layout!r}")
        self.model = model
        self.action_dt = float(action_dt)
        self.steps = model.steps_per_knot(self.action_dt)
        self.layout = layout
        self.nx = LAYOUTS[layout]
        self.nu = 2

    def initial(self, state) -> torch.Tensor:
        """Flat state ``[nx]`` of a physics State with one robot (for ``MPPI.command``)."""
        return state_to_flat(state, self.layout).reshape(-1, self.nx)[0]

    def __call__(self, state: torch.Tensor, action: torch.Tensor, t=None) -> torch.Tensor:
        if state.shape[-1] != self.nx:
            raise ShapeError(f"state must have shape [K, {self.nx}], got {list(state.shape)}")
        if action.shape[-1] != 2:
            raise ShapeError(f"action must have shape [K, 2] (v m/s, omega rad/s), got {list(action.shape)}")
        lead = state.shape[:-1]
        flat = state.reshape(-1, self.nx).to(self.model.device, self.model.dtype)
        act = action.reshape(-1, 2).to(flat)
        K = flat.shape[0]
        if act.shape[0] == 1 and K > 1:
            act = act.expand(K, 2)
        if act.shape[0] != K:
            raise ShapeError(f"action batch {act.shape[0]} does not match state batch {K}")
        st = flat_to_state(flat, self.layout)
        controls = act[:, None, :].expand(K, self.steps, 2)
        ro = self.model.rollout_controls(st, controls, requires_grad=torch.is_grad_enabled() and (
            flat.requires_grad or act.requires_grad))
        nxt = self.model.final_states(ro)
        out = state_to_flat(nxt, self.layout)
        return out.reshape(*lead, self.nx).to(state.dtype)


class TraversabilityRunningCost:
    """``running_cost(state [K, nx], action [K, 2]) -> [K]`` for pytorch_mppi.

    ``w_goal * |xy - goal| + w_tilt * max(|roll|/roll_limit, |pitch|/pitch_limit)^2
    + flip_cost * [tilt > flip_angle] + left_map_cost * [outside the map] + w_action * |action|^2``.
    """

    def __init__(self, goal, half_length: float, layout: str = "quat", costs: CostConfig | None = None,
                 w_goal: float = 1.0, w_tilt: float = 1.0, w_action: float = 0.0):
        self.goal = torch.as_tensor(goal, dtype=torch.float64).reshape(2)
        self.half = float(half_length)
        self.layout = layout
        self.costs = costs or CostConfig()
        self.w_goal, self.w_tilt, self.w_action = w_goal, w_tilt, w_action

    def __call__(self, state: torch.Tensor, action: torch.Tensor, t=None) -> torch.Tensor:
        st = flat_to_state(state, self.layout)
        R = st.R
        xy = st.x[..., :2]
        d = torch.linalg.vector_norm(xy - self.goal.to(xy), dim=-1)
        roll = torch.atan2(R[..., 2, 1], R[..., 2, 2])
        pitch = torch.asin((-R[..., 2, 0]).clamp(-1, 1))
        c = self.costs
        tilt_term = torch.maximum(roll.abs() / c.roll_limit, pitch.abs() / c.pitch_limit).clamp(max=2.0) ** 2
        flipped = R[..., 2, 2] < math.cos(c.flip_angle)
        out = (xy.abs() >= self.half).any(-1)
        cost = self.w_goal * d + self.w_tilt * tilt_term + c.flip_cost * flipped.to(d.dtype) + c.left_map_cost * out.to(d.dtype)
        if self.w_action:
            cost = cost + self.w_action * (action.to(d) ** 2).sum(-1)
        return cost
