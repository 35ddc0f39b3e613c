"""Checked, broadcast inputs of :func:`monoforce.simulate`: the argument checks (:func:`simulate_args`,
with the value checks of :mod:`.validate` and the terrain's range check), controls and the rollout layout,
initial states, flipper schedules, and the two bundles the kernel, the torch engine and the adjoint take
(:class:`Rollout`, what is simulated, and :class:`Options`, how)."""
from __future__ import annotations

from typing import Callable, NamedTuple

import torch

from ..errors import ConfigError, ShapeError
from ..utils.checks import check_finite
from .constants import FRICTION_MODEL, INTERPOLATION
from .robot import Robot
from .state import State
from .terrain import Terrain, check_terrain_ranges
from .validate import as_real_tensor, check_dt, check_safety, check_state, check_substeps


class Rollout(NamedTuple):
    """The checked rollouts of one :func:`~monoforce.physics.simulate` call, built once after validation:
    ``controls [R, T, C]`` (terrain dtype; R = B K rollouts, rollout ``r`` on world ``r // K``, or all on
    world 0 when the terrain batch is 1), output step ``dt`` s with ``n_sub`` sub-steps each, the start
    state ``st0`` (base_link, batch ``lead``), the flipper schedule ``fmode`` (None, ``"const"`` or
    ``"time"``) with its angles ``fl`` (None, ``[R, F]`` or ``[R, T, F]`` rad, :func:`flipper_schedule`),
    ``control_mode`` (``"twist"`` or ``"tracks"``), the rollout shape ``lead`` (``(B,)`` or ``(B, K)``)
    and ``K``."""

    controls: torch.Tensor
    dt: float
    n_sub: int
    st0: State
    fmode: str | None
    fl: torch.Tensor | None
    control_mode: str
    lead: tuple
    K: int


class Options(NamedTuple):
    """How a backend computes the rollouts (the options of :func:`~monoforce.physics.simulate`, checked):
    ``interpolation``, ``normal_model``, ``friction_model``, ``external_force`` (or None),
    ``return_contacts`` and ``compile`` (the torch engine only)."""

    interpolation: str = INTERPOLATION
    normal_model: str = "normal"
    friction_model: str = FRICTION_MODEL
    external_force: Callable | None = None
    return_contacts: bool | str = False
    compile: bool = False

    @property
    def stick(self) -> bool:
        """Static friction (bristle deflections carried in the step state)."""
        return self.friction_model == "stick"

    @property
    def cliff(self) -> bool:
        """Steep jumps read as faces (``interpolation="cliff"``)."""
        return self.interpolation == "cliff"


def world_row_offsets(terrain: Terrain, n_rollouts: int, B: int, K: int) -> torch.Tensor:
    """``[R, 1]`` long: the first row of each rollout's map in the stacked corner table (``S * S`` rows per
    world; rollout ``r`` on world ``r // K``, or every rollout on world 0 when the terrain batch is 1)."""
    S = terrain.size
    if terrain.batch_size == B:
        world = torch.arange(n_rollouts, device=terrain.device) // K
    else:
        world = torch.zeros(n_rollouts, dtype=torch.long, device=terrain.device)
    return (world * S * S)[:, None]


def simulate_args(robot, terrain, controls, dt, state, substeps, safety, flippers=None):
    """Check the inputs of :func:`~monoforce.physics.simulate` that its own shape logic does not:
    types, dtypes, devices, finiteness, rotations and the scalar options. Returns ``dt, substeps, safety``
    normalised (float, int or ``"auto"``, float)."""
    if not isinstance(robot, Robot):
        raise ConfigError(f"robot must be a monoforce.Robot, got {type(robot).__name__}")
    if not isinstance(terrain, Terrain):
        raise ConfigError(f"terrain must be a monoforce.Terrain, got {type(terrain).__name__}")
    dt = check_dt(dt)
    substeps = check_substeps(substeps)
    safety = check_safety(safety)
    check_terrain_ranges(terrain)
    c = as_real_tensor("controls", controls)
    check_finite("controls", c.detach())
    if flippers is not None:
        check_finite("flippers", as_real_tensor("flippers", flippers).detach())
    if state is not None:
        check_state(state)
    return dt, substeps, safety


def as_tensor(x, dtype, device):
    """``x`` as a tensor of ``dtype`` on ``device`` (tensors keep their autograd history)."""
    return x.to(dtype=dtype, device=device) if isinstance(x, torch.Tensor) else torch.as_tensor(x, dtype=dtype, device=device)


def broadcast_state(state: State, lead: tuple, dtype, device, num_points: int | None = None) -> State:
    """``state`` as the rollout shape ``lead`` in ``dtype`` on ``device``; its bristles (if any) must be
    ``[..., num_points, 3]`` with the state's batch shape (checked when ``num_points`` is given)."""
    st = State(*(as_tensor(getattr(state, n), dtype, device) for n in ("x", "R", "v", "omega")))
    bs = tuple(st.x.shape[:-1])
    if st.R.shape[:-2] != st.x.shape[:-1] or st.v.shape != st.x.shape or st.omega.shape != st.x.shape:
        raise ShapeError(f"state fields must share a batch shape: x {list(st.x.shape)}, R {list(st.R.shape)}, "
                         f"v {list(st.v.shape)}, omega {list(st.omega.shape)}")
    if st.x.shape[-1] != 3 or st.R.shape[-2:] != (3, 3):
        raise ShapeError(f"state.x must be [..., 3] and state.R [..., 3, 3], got {list(st.x.shape)}, {list(st.R.shape)}")
    for n in ("x", "R", "v", "omega"):
        check_finite(f"state.{n}", getattr(st, n))
    z = getattr(state, "bristle", None)
    if z is not None:  # the friction's memory: carried between calls, never differentiated across them
        z = as_tensor(z, dtype, device).detach()
        n = z.shape[-2] if z.dim() >= 2 else -1
        if z.dim() < 2 or tuple(z.shape[:-2]) != bs or z.shape[-1] != 3 or (num_points is not None and n != num_points):
            raise ShapeError(f"state.bristle must be [{', '.join(map(str, bs + (num_points or 'N',)))}, 3] (the "
                             f"state's batch shape, one row per robot point), got {list(z.shape)}")
        check_finite("state.bristle", z)
        st = State(st.x, st.R, st.v, st.omega, z)
    if bs == lead:
        return st
    if len(bs) < len(lead) and lead[: len(bs)] == bs:  # [B] state for [B, K] controls
        extra = (1,) * (len(lead) - len(bs))
        st = State(st.x.reshape(*bs, *extra, 3), st.R.reshape(*bs, *extra, 3, 3), st.v.reshape(*bs, *extra, 3),
                   st.omega.reshape(*bs, *extra, 3), None if z is None else z.reshape(*bs, *extra, *z.shape[-2:]))
    try:
        return st.expand(*lead)
    except RuntimeError:
        raise ShapeError(f"state batch shape {list(bs)} does not broadcast to the rollout shape {list(lead)}") from None


def initial_bristles(st0: State, n_rollouts: int, num_points: int, dtype, device) -> torch.Tensor:
    """The bristles ``[R, N, 3]`` m a static-friction rollout starts with: the state's, or relaxed (zeros)."""
    if st0.bristle is None:
        return torch.zeros(n_rollouts, num_points, 3, dtype=dtype, device=device)
    return st0.bristle.reshape(n_rollouts, num_points, 3).contiguous()


def flipper_schedule(robot: Robot, flippers, lead, T, dtype, device):
    """-> None, constant ``[R, N, 3]`` body points, or a callable k -> ``[R, N, 3]``."""
    if flippers is None or robot.num_flippers == 0:
        if flippers is not None and robot.num_flippers == 0:
            raise ShapeError(f"flippers given but robot {robot.name!r} has no flippers")
        return None, None
    F = robot.num_flippers
    fl = as_tensor(flippers, dtype, device)
    check_finite("flippers", fl)
    if fl.shape[-1] != F:
        raise ShapeError(f"flippers must have shape [..., {F}] for robot {robot.name!r}, got {list(fl.shape)}")
    R_ = int(torch.Size(lead).numel())
    if fl.dim() == len(lead) + 2:  # time-varying [..., T, F]
        if fl.shape[-2] != T:
            raise ShapeError(f"flippers [..., T, F] must have T = {T} like the controls, got {list(fl.shape)}")
        try:
            fl = fl.expand(*lead, T, F).reshape(R_, T, F)
        except RuntimeError:
            raise ShapeError(f"flippers {list(fl.shape)} do not broadcast to [{', '.join(map(str, lead))}, {T}, {F}]") from None
        return "time", fl
    try:
        if fl.dim() < len(lead) + 1 and fl.dim() > 1:
            fl = fl.reshape(*fl.shape[:-1], *([1] * (len(lead) + 1 - fl.dim())), F)
        fl = fl.expand(*lead, F).reshape(R_, F)
    except RuntimeError:
        raise ShapeError(f"flippers {list(fl.shape)} do not broadcast to [{', '.join(map(str, lead))}, {F}]") from None
    return "const", fl


def rollout_shape(robot: Robot, terrain: Terrain, controls, control_mode: str):
    """Checked controls and the rollout layout: ``controls`` as a terrain-typed tensor ``[B, T, C]`` or
    ``[B, K, T, C]``, ``lead`` (``(B,)`` or ``(B, K)``), ``T``, ``B``, ``K``, ``Rn = B K``, ``C``.

    Raises ConfigError (control mode), ShapeError (controls, terrain batch), NonFiniteError."""
    if control_mode not in ("twist", "tracks"):
        raise ConfigError(f"control_mode must be 'twist' or 'tracks', got {control_mode!r}")
    controls = as_tensor(controls, terrain.dtype, terrain.device)
    C = 2 if control_mode == "twist" else robot.num_parts
    if controls.dim() not in (3, 4) or controls.shape[-1] != C or controls.shape[-2] < 1:
        want = f"[B, T, {C}] or [B, K, T, {C}]"
        raise ShapeError(f"controls must have shape {want} (control_mode={control_mode!r}), got {list(controls.shape)}")
    check_finite("controls", controls)
    lead = tuple(controls.shape[:-2])
    T = int(controls.shape[-2])
    B = lead[0]
    K = lead[1] if len(lead) == 2 else 1
    if terrain.batch_size not in (1, B):
        raise ShapeError(f"terrain batch {terrain.batch_size} must be 1 or equal the controls batch B = {B} "
                         f"(controls {list(controls.shape)})")
    return controls, lead, T, B, K, B * K, C
