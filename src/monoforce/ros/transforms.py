"""Small numpy helpers for ROS interop: quaternions, 4x4 transforms, stamps.

Quaternions here are in ROS order ``(x, y, z, w)``, as on the wire (the rest of monoforce puts w
first: ``monoforce.geometry.matrix_to_quaternion``; these helpers convert). Rotations map body -> parent
(``p_parent = R p_body + t``), as everywhere in monoforce. Stamps are int
nanoseconds (``int64``) internally; ROS ``Time`` is ``(sec, nanosec)``.
"""
from __future__ import annotations

import numpy as np
import torch

from ..errors import ShapeError
from ..geometry import matrix_to_quaternion, quaternion_from_xyzw, quaternion_to_matrix, quaternion_to_xyzw


def to_numpy(a, dtype=np.float64) -> np.ndarray:
    """Tensor / array-like -> numpy array of ``dtype`` (detached, on CPU)."""
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=dtype)


def quat_to_matrix(q) -> np.ndarray:
    """``q [..., 4]`` in ROS order (x, y, z, w), any norm > 0 -> ``R [..., 3, 3]`` (float64).

    The ROS-order face of :func:`monoforce.geometry.quaternion_to_matrix` (which takes w first).
    """
    q = to_numpy(q)
    if q.shape[-1:] != (4,):
        raise ShapeError(f"quaternion must have shape [..., 4] (x, y, z, w), got {list(q.shape)}")
    return quaternion_to_matrix(torch.from_numpy(quaternion_from_xyzw(q))).numpy()


def matrix_to_quat(R) -> np.ndarray:
    """``R [..., 3, 3]`` -> unit quaternion ``[..., 4]`` in ROS order (x, y, z, w) with ``w >= 0`` (float64).

    The ROS-order face of :func:`monoforce.geometry.matrix_to_quaternion` (Shepperd's method,
    accurate for every rotation incl. 180 deg).
    """
    R = to_numpy(R)
    if R.shape[-2:] != (3, 3):
        raise ShapeError(f"rotation must have shape [..., 3, 3], got {list(R.shape)}")
    return quaternion_to_xyzw(matrix_to_quaternion(torch.from_numpy(np.ascontiguousarray(R))).numpy())


def make_transform(R=None, t=None) -> np.ndarray:
    """``R [..., 3, 3]``, ``t [..., 3]`` -> homogeneous ``T [..., 4, 4]``."""
    R = np.eye(3) if R is None else to_numpy(R)
    t = np.zeros(3) if t is None else to_numpy(t)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert(T) -> np.ndarray:
    """Inverse of rigid transforms ``T [..., 4, 4]``."""
    T = to_numpy(T)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def slerp(q0, q1, a) -> np.ndarray:
    """Spherical interpolation between unit quaternions ``[..., 4]`` with weight ``a [...]`` in [0, 1]."""
    q0, q1, a = to_numpy(q0), to_numpy(q1), to_numpy(a)
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where(dot[..., None] < 0, -q1, q1)  # shortest arc
    dot = np.abs(dot).clip(-1.0, 1.0)
    theta = np.arccos(dot)
    small = theta < 1e-6
    sin = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1 - a, np.sin((1 - a) * theta) / sin)
    w1 = np.where(small, a, np.sin(a * theta) / sin)
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate_transforms(stamps_ns, T, query_ns) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate rigid transforms at ``query_ns``: linear in translation, slerp in rotation.

    Args:
        stamps_ns: ``[N]`` int ns, sorted ascending.
        T: ``[N, 4, 4]``.
        query_ns: ``[M]`` int ns.
    Returns:
        ``T_q [M, 4, 4]`` and ``valid [M] bool`` (inside ``[stamps[0], stamps[-1]]``;
        outside, the nearest end is held).
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    query = np.asarray(query_ns, dtype=np.int64)
    T = to_numpy(T)
    if len(stamps) == 1:
        return np.repeat(T, len(query), axis=0), query == stamps[0]
    k = np.clip(np.searchsorted(stamps, query, side="right") - 1, 0, len(stamps) - 2)
    span = (stamps[k + 1] - stamps[k]).astype(np.float64)
    a = np.clip((query - stamps[k]).astype(np.float64) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    q = matrix_to_quat(T[:, :3, :3])
    t = T[k, :3, 3] * (1 - a)[:, None] + T[k + 1, :3, 3] * a[:, None]
    R = quat_to_matrix(slerp(q[k], q[k + 1], a))
    valid = (query >= stamps[0]) & (query <= stamps[-1])
    return make_transform(R, t), valid


# --- stamps -------------------------------------------------------------------
def stamps_to_ns(stamps) -> np.ndarray:
    """Stamps -> int64 ns. Integer arrays are taken as ns, floating arrays as seconds."""
    if hasattr(stamps, "detach"):
        stamps = stamps.detach().cpu().numpy()
    a = np.asarray(stamps)
    if np.issubdtype(a.dtype, np.integer):
        return a.astype(np.int64)
    # split to keep ns precision for epoch-sized floats as far as float64 allows
    sec = np.floor(a)
    return sec.astype(np.int64) * 1_000_000_000 + np.round((a - sec) * 1e9).astype(np.int64)


def ns_to_seconds(ns):
    """int ns (scalar or array) -> float64 s, correctly rounded (error <= 120 ns at epoch scale;
    ``ns * 1e-9`` would add the error of the product)."""
    a = np.asarray(ns, dtype=np.int64)
    out = (a // 1_000_000_000).astype(np.float64) + (a % 1_000_000_000).astype(np.float64) * 1e-9
    return float(out) if out.ndim == 0 else out


def ns_to_time(ns: int, store) -> object:
    """int ns -> ``builtin_interfaces/msg/Time`` of ``store``."""
    Time = store.types["builtin_interfaces/msg/Time"]
    ns = int(ns)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def time_to_ns(t) -> int:
    """ROS ``Time`` (``sec``, ``nanosec``) -> int ns."""
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)
