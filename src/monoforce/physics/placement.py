"""Putting a robot on the terrain: geometric placement and the initial state of a rollout (settling, which
simulates, is :func:`.engine.initial_state`)."""
from __future__ import annotations

import torch

from ..errors import ConfigError
from ..geometry import yaw_matrix
from .constants import INTERPOLATION
from .contact import ContactModel
from .inputs import as_tensor, broadcast_state
from .robot import Robot
from .state import State
from .terrain import Terrain
from .validate import check_options


def place_on_terrain(robot: Robot, terrain: Terrain, x=0.0, y=0.0, yaw=0.0, flippers=None,
                     interpolation: str = INTERPOLATION) -> State:
    """Geometric placement: heading ``yaw`` rad, roll/pitch of the least-squares plane of the terrain
    under the footprint, lowest point exactly on the support surface (zero penetration), at rest.

    ``x, y, yaw``: scalars or ``[B]`` (m, m, rad). ``interpolation``: the surface, as in ``simulate``.
    Returns a :class:`State` with batch ``[B]``, differentiable w.r.t. the terrain heights (through the
    plane fit and the lift).
    """
    dtype, device = terrain.dtype, terrain.device
    B = terrain.batch_size
    x = as_tensor(x, dtype, device).expand(B)
    y = as_tensor(y, dtype, device).expand(B)
    yaw = as_tensor(yaw, dtype, device).expand(B)
    pts = robot.points_at(None if flippers is None else as_tensor(flippers, dtype, device)).to(dtype)
    if pts.dim() == 2:
        pts = pts.expand(B, *pts.shape)
    Ryaw = yaw_matrix(yaw)  # [B, 3, 3]
    check_options(interpolation=interpolation)
    model = ContactModel(robot, terrain, interpolation=interpolation, accumulate=False)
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


def start_state(robot: Robot, terrain: Terrain, state, lead: tuple, flippers=None,
                interpolation: str = INTERPOLATION) -> State:
    """The initial :class:`State` broadcast to the rollout shape ``lead``: ``state`` itself, or (None) the
    robot placed at rest on the terrain (its ``interpolation`` surface) at the origin (with ``flippers``
    angles ``[B or 1, F]``)."""
    dtype, device = terrain.dtype, terrain.device
    if state is None:
        st0 = place_on_terrain(robot, terrain, flippers=flippers, interpolation=interpolation)
        if terrain.batch_size != lead[0]:
            st0 = st0.expand(lead[0])
        return broadcast_state(st0, lead, dtype, device)
    if not isinstance(state, State):
        raise ConfigError(f"state must be a monoforce.physics.State or None, got {type(state).__name__}")
    return broadcast_state(state, lead, dtype, device, robot.num_points)
