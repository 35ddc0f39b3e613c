"""Rotation helpers on batched tensors ``[..., 3, 3]`` (rotation matrices map body -> world).

Quaternions in monoforce are ``(w, x, y, z)`` (scalar first) everywhere except at the ROS boundary
(``monoforce.ros``), where messages and bag-import configs use ROS order ``(x, y, z, w)``; the ROS
helpers convert with :func:`quaternion_to_xyzw` / :func:`quaternion_from_xyzw`.
"""
from __future__ import annotations

import torch


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product ``a × b`` on the last dim (size 3) with broadcasting (cheaper than linalg.cross for the
    small, broadcast operands of the physics step)."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def skew(w: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix: ``skew(w) @ v == cross(w, v)``. ``w [..., 3] -> [..., 3, 3]``."""
    z = torch.zeros_like(w[..., 0])
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    return torch.stack(
        [torch.stack([z, -wz, wy], -1), torch.stack([wz, z, -wx], -1), torch.stack([-wy, wx, z], -1)], -2
    )


def exp_so3(phi: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: rotation by angle ``|phi|`` (rad) about ``phi/|phi|``. ``[..., 3] -> [..., 3, 3]``.

    Uses Taylor expansions near zero so that it is exact and differentiable at ``phi = 0``.
    """
    theta2 = (phi * phi).sum(-1, keepdim=True).unsqueeze(-1)  # [..., 1, 1]
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    K = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """Angle of a rotation ``[..., 3, 3] -> [...]`` rad, in [0, pi]; robust near 0 and pi."""
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]) - 1.0) * 0.5
    # atan2 of (|axis*sin|, cos) is better conditioned than acos near 0.
    s = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = 0.5 * torch.linalg.vector_norm(s, dim=-1)
    return torch.atan2(sin, cos.clamp(-1.0, 1.0))


def rotation_error(R: torch.Tensor, R_ref: torch.Tensor) -> torch.Tensor:
    """Angle ``[...]`` rad in [0, pi] of the rotation between ``R`` and ``R_ref`` (``[..., 3, 3]``):
    ``rotation_angle(R^T R_ref)``, the geodesic error used by every trajectory metric and fit."""
    return rotation_angle(R.transpose(-1, -2) @ R_ref)


def log_so3(R: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`exp_so3` for angles below pi: ``[..., 3, 3] -> [..., 3]`` rad."""
    theta = rotation_angle(R)
    s = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    small = theta < 1e-6
    factor = torch.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * torch.sin(theta).clamp_min(1e-12)))
    return s * factor.unsqueeze(-1)


def rpy_to_matrix(roll, pitch, yaw) -> torch.Tensor:
    """Z-Y-X (yaw, then pitch, then roll) Euler angles, rad -> ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    roll, pitch, yaw = torch.broadcast_tensors(torch.as_tensor(roll), torch.as_tensor(pitch), torch.as_tensor(yaw))
    cr, sr = torch.cos(roll), torch.sin(roll)
    cp, sp = torch.cos(pitch), torch.sin(pitch)
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    row0 = torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
    row1 = torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
    row2 = torch.stack([-sp, cp * sr, cp * cr], -1)
    return torch.stack([row0, row1, row2], -2)


def matrix_to_rpy(R: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`rpy_to_matrix`: ``[..., 3, 3] -> [..., 3]`` (roll, pitch, yaw) rad."""
    pitch = torch.asin((-R[..., 2, 0]).clamp(-1.0, 1.0))
    roll = torch.atan2(R[..., 2, 1], R[..., 2, 2])
    yaw = torch.atan2(R[..., 1, 0], R[..., 0, 0])
    return torch.stack([roll, pitch, yaw], -1)


def yaw_matrix(yaw) -> torch.Tensor:
    """Rotation about +z by ``yaw`` rad: ``[...] -> [..., 3, 3]``."""
    yaw = torch.as_tensor(yaw)
    z = torch.zeros_like(yaw)
    return rpy_to_matrix(z, z, yaw)


def orthonormalize(R: torch.Tensor) -> torch.Tensor:
    """Nearest-ish rotation by Gram-Schmidt on the first two columns (cheap, differentiable)."""
    a = R[..., :, 0]
    b = R[..., :, 1]
    x = a / torch.linalg.vector_norm(a, dim=-1, keepdim=True)
    b = b - (x * b).sum(-1, keepdim=True) * x
    y = b / torch.linalg.vector_norm(b, dim=-1, keepdim=True)
    z = torch.linalg.cross(x, y, dim=-1)
    return torch.stack([x, y, z], -1)


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """``R [..., 3, 3]`` -> unit quaternion ``[..., 4]`` (w, x, y, z), ``w >= 0`` (Shepperd's method: it
    divides by the largest of w, x, y, z, so it is accurate for every rotation, half turns included)."""
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cands = torch.stack([
        torch.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
        torch.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
        torch.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]], -1),
        torch.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
    ], -2)  # [..., 4 candidates, 4]
    diag = torch.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = torch.argmax(diag, dim=-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Quaternion ``[..., 4]`` (w, x, y, z; any norm > 0, normalised here) -> ``R [..., 3, 3]``."""
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quaternion_to_xyzw(q):
    """``(w, x, y, z)`` -> ROS order ``(x, y, z, w)`` on the last dim (tensor or numpy array)."""
    return q[..., [1, 2, 3, 0]]


def quaternion_from_xyzw(q):
    """ROS order ``(x, y, z, w)`` -> ``(w, x, y, z)`` on the last dim (tensor or numpy array)."""
    return q[..., [3, 0, 1, 2]]
