"""A straightforward eager implementation of the same physics model, for speed comparison.

Written the way the published MonoForce code is: one tensor op at a time per step, the terrain
properties and the height gradient looked up with ``torch.nn.functional.grid_sample`` (so every
step's backward materialises a map-sized gradient), ``torch.linalg.cross``, Rodrigues for the
rotation. Same forces as ``monoforce.physics`` (normal spring-damper along the bilinear normal,
friction-circle traction bounded by μN, semi-implicit Euler with the gyroscopic term); the slope
maps are central differences of the height sampled bilinearly, as the published code does, so
trajectories agree with monoforce's to about a millimetre on smooth terrain (not bit for bit).
Not part of the package; used by ``benchmarks/physics.py``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def baseline_simulate(points, point_masses, part_speed_matrix, mass, cog, inertia, height, stiffness, damping,
                      friction, resolution, controls, x0, R0, v0=None, w0=None, dt=0.01, slip_scale=0.05,
                      g=9.81):
    """points ``[N, 3]`` (base_link), point_masses ``[N]``, part_speed_matrix ``[2, N]`` (twist -> point
    speed), maps ``[B, H, W]``, controls ``[B, T, 2]``, x0 ``[B, 3]`` CoG position, R0 ``[B, 3, 3]``.
    Returns CoG positions ``[B, T, 3]`` and rotations ``[B, T, 3, 3]``."""
    B, T, _ = controls.shape
    S = height.shape[-1]
    half = 0.5 * S * resolution
    maps = torch.stack([height, stiffness, damping, friction], 1)  # [B, 4, H, W]
    # height gradient maps (central differences; first index is x)
    hx = torch.zeros_like(height)
    hy = torch.zeros_like(height)
    hx[:, 1:-1] = (height[:, 2:] - height[:, :-2]) / (2 * resolution)
    hy[:, :, 1:-1] = (height[:, :, 2:] - height[:, :, :-2]) / (2 * resolution)
    maps = torch.cat([maps, hx[:, None], hy[:, None]], 1)  # [B, 6, H, W]
    pb = points - cog
    J_inv = torch.linalg.inv(inertia)
    xc = x0
    vc = torch.zeros_like(x0) if v0 is None else v0
    w = torch.zeros_like(x0) if w0 is None else w0
    Rm = R0
    xs, Rs = [], []
    eye = torch.eye(3, dtype=x0.dtype)
    for t in range(T):
        r = torch.einsum("bij,nj->bni", Rm, pb)
        q = xc[:, None, :] + r
        qd = vc[:, None, :] + torch.linalg.cross(w[:, None, :].expand_as(r), r, dim=-1)
        grid = torch.stack([q[..., 1] / half, q[..., 0] / half], -1)[:, None]  # grid_sample: x<->W, y<->H
        s = F.grid_sample(maps, grid, mode="bilinear", padding_mode="border", align_corners=False)[:, :, 0]  # [B,6,N]
        h, k, d, mu, gx, gy = s[:, 0], s[:, 1], s[:, 2], s[:, 3], s[:, 4], s[:, 5]
        n = torch.stack([-gx, -gy, torch.ones_like(gx)], -1)
        n = n / torch.linalg.norm(n, dim=-1, keepdim=True)
        dh = h - q[..., 2]
        contact = (dh > 0).float().to(x0.dtype)
        delta = dh * n[..., 2]
        vn = (qd * n).sum(-1)
        N = point_masses * torch.relu(k * delta - d * vn) * contact
        fn = N[..., None] * n
        u = controls[:, t] @ part_speed_matrix  # [B, N]
        ex = Rm[:, :, 0][:, None, :]
        tv = ex - (ex * n).sum(-1, keepdim=True) * n
        vt = qd - vn[..., None] * n
        slip = u[..., None] * tv - vt
        smag = torch.sqrt((slip ** 2).sum(-1) + 1e-12)
        ft = (mu * N * (2 * torch.sigmoid(smag / slip_scale) - 1) / smag)[..., None] * slip
        f = fn + ft
        Ftot = f.sum(1) + torch.tensor([0.0, 0.0, -1.0], dtype=x0.dtype) * mass * g
        tau = torch.linalg.cross(r, f, dim=-1).sum(1)
        Jw = Rm @ inertia @ Rm.transpose(1, 2)
        Jw_inv = Rm @ J_inv @ Rm.transpose(1, 2)
        gyro = torch.linalg.cross(w, (Jw @ w[..., None])[..., 0], dim=-1)
        wdot = (Jw_inv @ (tau - gyro)[..., None])[..., 0]
        vc = vc + dt * Ftot / mass
        w = w + dt * wdot
        xc = xc + dt * vc
        phi = w * dt
        theta = torch.linalg.norm(phi, dim=-1, keepdim=True)[..., None].clamp_min(1e-12)
        K = torch.zeros(B, 3, 3, dtype=x0.dtype)
        K[:, 0, 1] = -phi[:, 2]
        K[:, 0, 2] = phi[:, 1]
        K[:, 1, 0] = phi[:, 2]
        K[:, 1, 2] = -phi[:, 0]
        K[:, 2, 0] = -phi[:, 1]
        K[:, 2, 1] = phi[:, 0]
        dR = eye + torch.sin(theta) / theta * K + (1 - torch.cos(theta)) / theta ** 2 * (K @ K)
        Rm = dR @ Rm
        xs.append(xc)
        Rs.append(Rm)
    return torch.stack(xs, 1), torch.stack(Rs, 1)
