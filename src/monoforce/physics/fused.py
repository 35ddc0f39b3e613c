"""``simulate_fused``: the fused Euler rollout (:mod:`.fused_rollout`, one autograd Function) as a function
of its own, with the arguments of :func:`monoforce.simulate`. Settings the fused rollout does not implement
run :func:`.engine.simulate` (``method="euler"``) instead."""
from __future__ import annotations

import math

from ..errors import ConfigError
from . import engine
from .constants import DEFAULT_SAFETY, FRICTION_MODEL, INTERPOLATION
from .fused_rollout import fused_rollout, fused_stable, fused_supported
from .robot import Robot
from .state import State, Trajectory
from .terrain import Terrain

__all__ = ["simulate_fused", "fused_supported"]


def simulate_fused(robot: Robot, terrain: Terrain, controls, dt: float = 0.01, state: State | None = None,
                   compile: bool = False, **kwargs) -> Trajectory:
    """:func:`monoforce.simulate` (``method="euler"``) as one fused autograd function.

    Args and result as :func:`engine.simulate`: ``controls [B, T, C]`` or ``[B, K, T, C]``, ``dt`` s,
    ``state`` initial :class:`State` or None (placed on the terrain). ``compile``: run the forward and
    backward step through ``torch.compile`` (much faster per step; cold compile tens of seconds on CPU).
    ``kwargs`` (``flippers``, ``control_mode``, ``external_force``, ``return_contacts``, ``substeps``,
    ``interpolation``, ``normal_model``, ``safety``) are those of ``engine.simulate``; settings this
    rollout does not support (see :func:`fused_supported`) or a ``dt`` needing sub-steps run
    ``engine.simulate`` instead (same result, slower backward).

    Returns:
        :class:`Trajectory` with rollout shape ``[B]`` or ``[B, K]`` (no contact forces).
    """
    opts = {k: kwargs[k] for k in ("flippers", "control_mode", "external_force", "return_contacts", "substeps",
                                   "interpolation", "normal_model", "friction_model") if k in kwargs}
    unknown = set(kwargs) - set(opts) - {"safety"}
    if unknown:
        raise ConfigError(f"simulate_fused got unknown arguments {sorted(unknown)}")
    if kwargs.get("method", "euler") != "euler":
        raise ConfigError("simulate_fused is the 'euler' method")
    if not isinstance(robot, Robot):
        raise ConfigError(f"robot must be a monoforce.Robot, got {type(robot).__name__}")
    if not isinstance(terrain, Terrain):
        raise ConfigError(f"terrain must be a monoforce.Terrain, got {type(terrain).__name__}")
    if fused_supported(robot, terrain, **opts):
        dtype, device = terrain.dtype, terrain.device
        robot = robot.to(device=device, dtype=dtype) if (robot.dtype != dtype or robot.device != device) else robot
        dt = float(dt)
        if not (dt > 0) or not math.isfinite(dt):
            raise ConfigError(f"dt must be a positive number of seconds, got {dt}")
        interpolation = opts.get("interpolation", INTERPOLATION)
        if fused_stable(robot, terrain, dt, kwargs.get("safety", DEFAULT_SAFETY), interpolation):
            return fused_rollout(robot, terrain, controls, dt, state, opts.get("control_mode", "twist"), compile,
                                 interpolation, opts.get("friction_model", FRICTION_MODEL))
    # the general path: unsupported settings, or sub-steps needed ("auto") / an UnstableTimeStepError to raise
    return engine.simulate(robot, terrain, controls, dt=dt, state=state, method="euler", compile=compile, **kwargs)
