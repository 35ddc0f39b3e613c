"""Rigid-body state and trajectories of the engine (map frame), and the CoG <-> base_link conversions."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from ..geometry import cross, exp_so3, log_so3


@dataclass
class State:
    """Rigid-body state of a batch of rollouts, all in the map frame.

    Attributes:
        x: ``[..., 3]`` m, position of the base_link origin.
        R: ``[..., 3, 3]`` rotation body -> map (``p_map = R p_body + x``).
        v: ``[..., 3]`` m/s, velocity of the base_link origin (map frame).
        omega: ``[..., 3]`` rad/s, angular velocity (map frame).
        bristle: ``[..., N, 3]`` m or None: under static friction (``friction_model="stick"``) the tangential
            deflection of each robot point's contact (map frame), the friction's memory; None = all relaxed
            (as after placement). :attr:`Trajectory.final` carries it, so a rollout continued from its final
            state continues the same contacts; it gets no gradient across calls.
    """

    x: torch.Tensor
    R: torch.Tensor
    v: torch.Tensor
    omega: torch.Tensor
    bristle: Optional[torch.Tensor] = None

    @property
    def batch_shape(self) -> torch.Size:
        return self.x.shape[:-1]

    def _with(self, fn) -> "State":
        """``fn`` applied to every field (the bristles too, when there are any)."""
        z = self.bristle
        return State(fn(self.x), fn(self.R), fn(self.v), fn(self.omega), None if z is None else fn(z))

    def to(self, *args, **kwargs) -> "State":
        return self._with(lambda t: t.to(*args, **kwargs))

    def detach(self) -> "State":
        return self._with(torch.Tensor.detach)

    def __getitem__(self, index) -> "State":
        return self._with(lambda t: t[index])

    def expand(self, *shape) -> "State":
        shape = tuple(shape)
        z = self.bristle
        return State(self.x.expand(*shape, 3), self.R.expand(*shape, 3, 3), self.v.expand(*shape, 3),
                     self.omega.expand(*shape, 3), None if z is None else z.expand(*shape, *z.shape[-2:]))

    @staticmethod
    def at_rest(x, R=None, dtype=torch.float32, device=None) -> "State":
        """Zero-velocity state at base positions ``x [..., 3]`` m (``R`` default identity)."""
        x = torch.as_tensor(x, dtype=dtype, device=device)
        if R is None:
            R = torch.eye(3, dtype=x.dtype, device=x.device).expand(*x.shape[:-1], 3, 3).clone()
        return State(x, R, torch.zeros_like(x), torch.zeros_like(x))


@dataclass
class Trajectory:
    """Result of :func:`simulate`. ``[...]`` is the rollout shape (``[B]`` or ``[B, K]``).

    Attributes:
        t: ``[T]`` s, ``t[k] = (k + 1) dt`` (the state after step k).
        x: ``[..., T, 3]`` m base_link position; R ``[..., T, 3, 3]``; v ``[..., T, 3]`` m/s base_link
            velocity; omega ``[..., T, 3]`` rad/s (all map frame).
        left_map: ``[..., T]`` bool, the CoG was outside the map (properties are edge-replicated there).
        contact_forces: ``[..., T, N, 3]`` N, terrain force (normal + tangential) on each point during step
            k, or None.
        contact_force_total: ``[..., T, 3]`` N, the same summed over the points (``return_contacts=True``
            or ``"total"``), or None.
        initial: the :class:`State` at t = 0.
        dt: s.
        final_bristle: ``[..., N, 3]`` m, the bristles after the last step under static friction, else None
            (part of :attr:`final`; detached).
    """

    t: torch.Tensor
    x: torch.Tensor
    R: torch.Tensor
    v: torch.Tensor
    omega: torch.Tensor
    left_map: torch.Tensor
    initial: State
    dt: float
    contact_forces: Optional[torch.Tensor] = None
    points: Optional[torch.Tensor] = None  # [..., T, N, 3] m world points where contact_forces[k] act
    # (the points at the start of step k, i.e. of the state after step k - 1)
    contact_force_total: Optional[torch.Tensor] = None  # [..., T, 3] N, contact_forces summed over the points
    final_bristle: Optional[torch.Tensor] = None

    @property
    def final(self) -> State:
        return self.state(-1)

    def state(self, k: int) -> State:
        """State after step ``k`` (``k = -1`` is the last); only the last one carries the bristles (the others
        are not kept), so a rollout continued from an earlier step starts with relaxed friction."""
        last = k in (-1, self.x.shape[-2] - 1)
        return State(self.x[..., k, :], self.R[..., k, :, :], self.v[..., k, :], self.omega[..., k, :],
                     self.final_bristle if last else None)

    def interpolate(self, times) -> tuple[torch.Tensor, torch.Tensor]:
        """Pose at arbitrary times, using the initial state at t = 0.

        Args:
            times: ``[M]`` s shared by all rollouts, or ``[..., M]`` s per rollout (clamped to
                ``[0, t[-1]]``).
        Returns:
            ``x [..., M, 3]`` m (linear) and ``R [..., M, 3, 3]`` (geodesic between neighbouring steps).
        """
        return interpolate_states(self.initial.x, self.initial.R, self.x, self.R, self.dt, times)


def interpolate_states(x0, R0, x, R, dt: float, times) -> tuple[torch.Tensor, torch.Tensor]:
    """Poses of rollouts at arbitrary times — the one implementation every replay uses.

    Args:
        x0 ``[..., 3]``, R0 ``[..., 3, 3]``: the state at t = 0.
        x ``[..., S, 3]``, R ``[..., S, 3, 3]``: the states at ``t_k = (k + 1) dt`` (Trajectory convention).
        times: ``[M]`` s (shared) or ``[..., M]`` s (per rollout), clamped to ``[0, S dt]``.
    Returns:
        ``x [..., M, 3]`` (linear) and ``R [..., M, 3, 3]`` (``R_k exp(a log(R_kᵀ R_{k+1}))``).
    """
    lead = x.shape[:-2]
    S = x.shape[-2]
    times = torch.as_tensor(times, dtype=x.dtype, device=x.device)
    if times.dim() == 1:
        times = times.expand(*lead, times.shape[0])
    xs = torch.cat([x0.unsqueeze(-2).expand(*lead, 1, 3), x], -2)  # [..., S+1, 3] at k dt
    Rs = torch.cat([R0.unsqueeze(-3).expand(*lead, 1, 3, 3), R], -3)
    s = (times / dt).clamp(0, S)
    k0 = torch.floor(s).long().clamp(max=S - 1)  # [..., M]
    a = (s - k0.to(s.dtype)).unsqueeze(-1)
    take = lambda y, k: torch.gather(y, len(lead), k.reshape(*k.shape, *([1] * (y.dim() - len(lead) - 1)))  # noqa: E731
                                     .expand(*k.shape, *y.shape[len(lead) + 1:]))
    x_a, x_b = take(xs, k0), take(xs, k0 + 1)
    R_a, R_b = take(Rs, k0), take(Rs, k0 + 1)
    rel = log_so3(R_a.transpose(-1, -2) @ R_b)
    return x_a + a * (x_b - x_a), R_a @ exp_so3(a * rel)



def cog_state(st0: State, cog: torch.Tensor, Rn: int):
    """The CoG state of base_link states ``st0`` (batch of ``Rn`` rollouts) for a CoG at ``cog [3]`` m
    (body axes) -> ``xc [Rn, 3]`` m, ``vc [Rn, 3]`` m/s, ``R [Rn, 3, 3]``, ``omega [Rn, 3]`` rad/s."""
    x0, R0 = st0.x.reshape(Rn, 3), st0.R.reshape(Rn, 3, 3)
    v0, w0 = st0.v.reshape(Rn, 3), st0.omega.reshape(Rn, 3)
    rc = (R0 @ cog.unsqueeze(-1)).squeeze(-1)
    return x0 + rc, v0 + cross(w0, rc), R0, w0


def trajectory_from_cog(cog, half, xc, Rm, vc, w, st0, lead, T, dt, bristle=None) -> Trajectory:
    """CoG states ``xc, vc, w [R, T, 3]``, ``Rm [R, T, 3, 3]`` of a robot with its CoG at ``cog [3]`` m (body
    axes), on a map of half-width ``half`` m, and the final bristles ``[R, N, 3]`` m (or None) -> the base_link
    :class:`Trajectory`."""
    rc = (Rm @ cog.unsqueeze(-1)).squeeze(-1)
    xb = xc - rc
    vb = vc - cross(w, rc)
    left = (xc[..., 0].abs() >= half) | (xc[..., 1].abs() >= half)
    t = torch.arange(1, T + 1, dtype=xb.dtype, device=xb.device) * dt
    return Trajectory(t=t, x=xb.reshape(*lead, T, 3), R=Rm.reshape(*lead, T, 3, 3), v=vb.reshape(*lead, T, 3),
                      omega=w.reshape(*lead, T, 3), left_map=left.reshape(*lead, T), initial=st0, dt=dt,
                      final_bristle=None if bristle is None else bristle.detach().reshape(*lead, *bristle.shape[-2:]))


def assemble_trajectory(cog, half, xs, Rs, vs, ws, fs, qs, st0, lead, T, dt, return_contacts,
                        bristle=None) -> Trajectory:
    """Per-step lists of CoG states ``[R, 3]`` / ``[R, 3, 3]`` (and contact forces ``fs``, points ``qs``; the
    final bristles ``[R, N, 3]`` or None) -> the base_link :class:`Trajectory` with ``contact_forces`` /
    ``contact_force_total`` as requested."""
    out = trajectory_from_cog(cog, half, torch.stack(xs, 1), torch.stack(Rs, 1), torch.stack(vs, 1),
                              torch.stack(ws, 1), st0, lead, T, dt, bristle)
    if return_contacts == "total":
        out.contact_force_total = torch.stack(fs, 1).reshape(*lead, T, 3)
    elif return_contacts:
        f = torch.stack(fs, 1)
        N = f.shape[-2]
        out.contact_forces = f.reshape(*lead, T, N, 3)
        out.points = torch.stack(qs, 1).reshape(*lead, T, N, 3)
        out.contact_force_total = out.contact_forces.sum(-2)
    return out
