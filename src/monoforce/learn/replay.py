"""Recorded drives replayed through the physics: held commands, start states at recorded stamps, chunks.

A recording is padded per sample (``monoforce.data.collate_samples`` layout): pose stamps
``t [B, T]`` s after the sample time (ascending), base_link positions ``x [B, T, 3]`` m and
rotations ``R [B, T, 3, 3]`` (map frame), ``valid [B, T]``; commands ``control_t [B, Tc]`` s,
``controls [B, Tc, 2]`` (v m/s, ω rad/s), ``control_valid [B, Tc]``.

A replay starts at a recorded stamp, from the recorded pose with finite-difference velocities
(:func:`start_states`), holds the recorded commands on the physics steps (:func:`hold_controls`,
:func:`resample_controls`) and simulates (:func:`replay_commands`). Chunks are replays that start at
later recorded stamps (:func:`chunk_starts`). Terrain fitting (:mod:`monoforce.learn.fit_terrain`), the
trajectory loss (:func:`monoforce.learn.losses.make_trajectory_chunks`) and the evaluation
(:mod:`monoforce.evaluate.run`) all replay through these functions.
"""
from __future__ import annotations

import torch

from ..geometry import log_so3

#: s, a step start time this close after a command stamp counts as at it (float rounding of k dt)
HOLD_TOLERANCE = 5e-7


def hold_controls(control_t: torch.Tensor, controls: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
    """Zero-order hold of recorded commands: the last command at or before each time.

    ``control_t [..., Tc] s`` (ascending), ``controls [..., Tc, C]``, ``times [..., S] s`` -> ``[..., S, C]``
    (the leading dims shared, or none). Times before the first command take the first; after the
    last, the last (cmd_vel is a held set-point, so holding is what the robot did). A time within
    :data:`HOLD_TOLERANCE` before a stamp takes that stamp's command.
    """
    idx = torch.searchsorted(control_t.contiguous(), (times + HOLD_TOLERANCE).contiguous(), right=True) - 1
    idx = idx.clamp(0, controls.shape[-2] - 1)
    if controls.dim() == 2:
        return controls[idx]
    return torch.gather(controls, -2, idx[..., None].expand(*idx.shape, controls.shape[-1]))


def resample_controls(control_t, controls, control_valid, t_start, steps, dt):
    """Zero-order hold of recorded commands on the physics grid.

    Args:
        control_t: ``[B, Tc]`` s; controls ``[B, Tc, 2]``; control_valid ``[B, Tc]``.
        t_start: ``[B, K]`` s, start time of each rollout.
        steps: physics steps per rollout.

    Returns:
        ``[B, K, steps, 2]``: the latest command at or before each step's start time ``t_start + k dt``
        (control k is held during step k; the first command before the first stamp; zeros where a
        sample has none).
    """
    B, K = t_start.shape
    ts = t_start[..., None] + dt * torch.arange(steps, dtype=t_start.dtype, device=t_start.device)  # [B,K,S]
    big = torch.finfo(control_t.dtype).max
    ct = torch.where(control_valid, control_t, torch.full_like(control_t, big))  # padding never selected
    out = hold_controls(ct, controls, ts.reshape(B, -1)).reshape(B, K, steps, controls.shape[-1])
    has = control_valid.any(-1)
    return torch.where(has[:, None, None, None], out, torch.zeros_like(out))


def finite_difference_velocity(t, x, R, valid, index):
    """Base_link velocity ``[B, K, 3]`` m/s and angular velocity ``[B, K, 3]`` rad/s (map frame)
    at recorded pose ``index [B, K]``, by central differences (one-sided at the ends)."""
    B, T = t.shape
    n = valid.sum(-1, keepdim=True).clamp_min(1)  # [B, 1]
    i0 = (index - 1).clamp_min(0)
    i1 = torch.minimum(index + 1, n - 1)
    dt = (_gather(t, i1) - _gather(t, i0)).clamp_min(1e-6)
    v = (_gather(x, i1) - _gather(x, i0)) / dt[..., None]
    Ra, Rb = _gather(R, i0), _gather(R, i1)
    omega = log_so3(Rb @ Ra.transpose(-1, -2)) / dt[..., None]  # world frame: R_b = exp(ω Δt) R_a
    single = (i1 == i0)[..., None]
    return torch.where(single, torch.zeros_like(v), v), torch.where(single, torch.zeros_like(omega), omega)


def _gather(a, index):
    """``a [B, T, ...]`` at ``index [B, K]`` -> ``[B, K, ...]``."""
    B, K = index.shape
    return torch.gather(a, 1, index.reshape(B, K, *([1] * (a.dim() - 2))).expand(B, K, *a.shape[2:]))


def start_states(t, x, R, valid, index):
    """The recorded state at pose ``index [B, K]``: ``(x0 [B,K,3], R0 [B,K,3,3], v0 [B,K,3], omega0 [B,K,3],
    t0 [B,K])``, velocities by :func:`finite_difference_velocity`."""
    v, w = finite_difference_velocity(t, x, R, valid, index)
    return _gather(x, index), _gather(R, index), v, w, _gather(t, index)


def chunk_starts(t: torch.Tensor, duration: float, max_chunks: int | None = None, on_grid: bool = False) -> list[int]:
    """Indices into the recorded stamps ``t [T]`` (ascending, real ones only) where chunks of ``duration`` s start.

    Every chunk starts at a recorded stamp. Chained (default): the first at ``t[0]``, each next one at
    the first stamp at least ``duration`` s (less 1 µs) after the previous start, so that chunk c ends
    where chunk c+1 starts (multiple shooting ties them there). ``on_grid``: chunk c at the first stamp
    at or after ``c * duration`` s, so that the starts do not drift with jittered stamps. A start at the
    last stamp (nothing after it to compare with) ends the list, and so does ``max_chunks``.
    """
    starts: list[int] = []
    n = t.numel()
    while max_chunks is None or len(starts) < max_chunks:
        c = len(starts)
        if on_grid:
            k = int(torch.searchsorted(t, torch.tensor(c * duration, dtype=t.dtype, device=t.device)))
        elif c == 0:
            starts.append(0)
            continue
        else:
            k = int(torch.searchsorted(t, t[starts[-1]] + duration - 1e-6))
        if k >= n - 1:
            break
        starts.append(k)
    return starts



def replay_commands(robot, terrain, state, control_t, controls, control_valid, t_start, steps: int, dt: float,
                    **simulate_kwargs):
    """Simulate the recorded commands from ``state``: each rollout starts at its recorded stamp
    ``t_start`` (``[B]`` or ``[B, K]`` s, the batch of ``state``) and holds the commands on ``steps``
    physics steps of ``dt`` s (:func:`resample_controls`). Returns the physics ``Trajectory``."""
    from ..physics import simulate

    single = t_start.dim() == 1
    ctl = resample_controls(control_t, controls, control_valid, t_start[:, None] if single else t_start, steps, dt)
    return simulate(robot, terrain, ctl[:, 0] if single else ctl, dt=dt, state=state, **simulate_kwargs)
