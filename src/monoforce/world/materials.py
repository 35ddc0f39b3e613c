"""Material classes of the synthetic world: physical properties and appearance.

Stiffness ``k`` and damping ``d`` are **per unit point mass** (s^-2, s^-1; see
DESIGN.md): the support contact pushes a point of mass ``m`` with
``m (k δ − d v_n)``. Static sinkage on flat ground is ``g / (f k)`` with ``f``
the mass fraction in contact (about 0.3–0.5 for a tracked robot), so
``k = 2000 s^-2`` sinks about 1–1.5 cm and mud's ``k = 250 s^-2`` about 8–12 cm.

The **vegetation layer** (grass, bush) is *not* part of the support contact:
the support below it is soil. Its own effect is a weak upward spring
(``vegetation_stiffness`` s^-2, per unit mass, on the depth of a point below
the visible top, capped at ``VEGETATION_MAX_LIFT`` per unit mass so vegetation never carries the
robot) plus a velocity drag (``vegetation_drag`` s^-1), applied by
:mod:`monoforce.world.drive` through ``simulate(external_force=...)``. The
learned model has neither.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Material:
    """One material class.

    Attributes:
        name: class name (index in :data:`MATERIAL_NAMES` is the class id).
        stiffness: support-contact stiffness per unit mass, s^-2.
        damping: support-contact damping per unit mass, s^-1.
        friction: Coulomb friction coefficient μ of the support.
        vegetation_stiffness: upward spring of the vegetation layer, s^-2 (0 if none).
        vegetation_drag: velocity drag inside the vegetation layer, s^-1 (0 if none).
        lidar_pass: probability that a lidar beam passes the visible top and returns
            from inside the layer or the support below (0 for solid materials).
        reflectivity: lidar intensity scale, 0..1.
        color: base RGB, 0..1.
        color_alt: second RGB the procedural texture blends towards, 0..1.
        deformable: whether the visible surface is above a firmer support.
        rigid_obstacle: rock/log/wall — the robot cannot push through it.
    """

    name: str
    stiffness: float
    damping: float
    friction: float
    vegetation_stiffness: float
    vegetation_drag: float
    lidar_pass: float
    reflectivity: float
    color: tuple
    color_alt: tuple
    deformable: bool = False
    rigid_obstacle: bool = False


# [choice] values: rigid materials near the top of a tracked robot's plausible range (1-2 cm
# sinkage), damping ~ 0.7 of critical for a point carrying a third of the weight; mud soft and
# slippery. Stable with dt = 0.01 s (dt^2 k + 2 dt d <= 1.0 for the stiffest).
MATERIALS: tuple[Material, ...] = (
    Material("soil", 2000.0, 60.0, 0.8, 0.0, 0.0, 0.0, 0.45, (0.45, 0.37, 0.26), (0.33, 0.30, 0.18)),
    Material("grass", 1500.0, 50.0, 0.7, 4.0, 1.0, 0.55, 0.65, (0.36, 0.55, 0.16), (0.62, 0.66, 0.25),
             deformable=True),
    Material("bush", 1500.0, 50.0, 0.7, 6.0, 2.0, 0.35, 0.60, (0.13, 0.32, 0.10), (0.28, 0.45, 0.12),
             deformable=True),
    Material("mud", 250.0, 25.0, 0.35, 0.0, 0.0, 0.0, 0.15, (0.26, 0.20, 0.14), (0.16, 0.13, 0.10)),
    Material("rock", 4000.0, 80.0, 0.9, 0.0, 0.0, 0.0, 0.55, (0.50, 0.49, 0.47), (0.30, 0.29, 0.28),
             rigid_obstacle=True),
    Material("log", 3500.0, 75.0, 0.6, 0.0, 0.0, 0.0, 0.40, (0.40, 0.27, 0.15), (0.22, 0.14, 0.08),
             rigid_obstacle=True),
    Material("wall", 4000.0, 80.0, 0.6, 0.0, 0.0, 0.0, 0.70, (0.66, 0.64, 0.60), (0.50, 0.48, 0.45),
             rigid_obstacle=True),
)

#: m/s^2: the vegetation spring's upward force per unit point mass saturates here (0.3 g) [choice]:
#: an uncapped spring of a 1 m bush lifted the robot onto it.
VEGETATION_MAX_LIFT = 3.0

MATERIAL_NAMES: tuple[str, ...] = tuple(m.name for m in MATERIALS)
SOIL, GRASS, BUSH, MUD, ROCK, LOG, WALL = range(len(MATERIALS))


def material_table(field: str, device=None, dtype=torch.float32) -> torch.Tensor:
    """Per-class property as a tensor ``[M]`` (or ``[M, 3]`` for colours), for lookups by class id."""
    vals = [getattr(m, field) for m in MATERIALS]
    if isinstance(vals[0], bool):
        return torch.tensor(vals, device=device, dtype=torch.bool)
    return torch.tensor(vals, device=device, dtype=dtype)


def apply_property_ranges() -> dict:
    """The physics engine's ``PROPERTY_RANGES`` (used to clip the world's maps into them)."""
    from monoforce.physics.terrain import PROPERTY_RANGES

    return dict(PROPERTY_RANGES)
