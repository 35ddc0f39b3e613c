"""MonoForce: self-supervised, physics-informed prediction of robot-terrain interaction from cameras.

Main entry points: :class:`Robot`, :class:`Terrain`, :func:`simulate` (-> :class:`Trajectory`),
:class:`State`; the rest lives in the sub-packages (``monoforce.physics``, ``monoforce.data``, ...).
"""
try:
    from importlib.metadata import version as _version

    __version__ = _version("monoforce")
except Exception:  # pragma: no cover - not installed
    __version__ = "0.1.0"

from .physics import Robot, Terrain, State, Trajectory, simulate  # noqa: E402

__all__ = ["Robot", "Terrain", "State", "Trajectory", "simulate", "__version__"]
