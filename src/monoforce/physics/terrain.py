"""Terrain: batched grids of support height, stiffness, damping and friction.

Grid convention: :class:`monoforce.geometry.GridSpec` (first index along +x, second along +y,
cell centres ``x_i = (i + 0.5) res - L/2``, map centred on the map-frame origin).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from ..errors import ConfigError
from ..geometry import GridSpec
from .validate import terrain_fields

#: Physical ranges of the terrain properties (used by encoder heads, fitting and validation).
#: ``stiffness`` s^-2 and ``damping`` s^-1 are per kg of point mass (docs/physics.md); every value in
#: these ranges is stable with the default dt = 0.01 s.
PROPERTY_RANGES = {
    "height": (-10.0, 10.0),      # m, relative to the map origin
    "stiffness": (500.0, 5000.0),  # s^-2: below 500 a preset robot sinks > 12 cm into flat ground
    "damping": (20.0, 80.0),      # s^-1: below 20 a robot dropped on stiff ground still rocks after 3 s
    "friction": (0.0, 1.5),       # μ, dimensionless
}

#: terrain properties :func:`simulate` checks against ``PROPERTY_RANGES`` (the height is not bounded)
RANGED_PROPERTIES = ("stiffness", "damping", "friction")

#: Defaults of :meth:`Terrain.flat` and of properties left out: firm ground (static sinkage of a
#: preset robot on flat ground about 1-2 cm), moderately damped contact, dry soil friction.
DEFAULT_STIFFNESS = 3000.0
DEFAULT_DAMPING = 50.0
DEFAULT_FRICTION = 0.8


@dataclass(frozen=True, eq=False)
class Terrain:
    """A batch of terrain maps in the map frame.

    Args:
        height: ``[B, H, W]`` (or ``[H, W]``) m, the support height where contact forces start.
        stiffness: ``[B, H, W]`` or scalar, s^-2 per kg of point mass.
        damping: ``[B, H, W]`` or scalar, s^-1 per kg of point mass.
        friction: ``[B, H, W]`` or scalar, μ.
        resolution: m per cell; the map spans ``size * resolution`` m centred on the origin.

    Tensors keep their autograd history (gradients flow to them through :func:`simulate`).
    """

    height: torch.Tensor
    stiffness: torch.Tensor = DEFAULT_STIFFNESS
    damping: torch.Tensor = DEFAULT_DAMPING
    friction: torch.Tensor = DEFAULT_FRICTION
    resolution: float = 0.1

    def __post_init__(self):
        # one validation layer for the public physics inputs (dtype, device, shape, finiteness, PROPERTY_RANGES)
        for name, value in terrain_fields(self.height, self.stiffness, self.damping, self.friction,
                                          self.resolution).items():
            object.__setattr__(self, name, value)

    @staticmethod
    def flat(batch: int = 1, size: int = 128, resolution: float = 0.1, height: float = 0.0,
             stiffness: float = DEFAULT_STIFFNESS, damping: float = DEFAULT_DAMPING, friction: float = DEFAULT_FRICTION,
             dtype=torch.float32, device=None, requires_grad: bool = False) -> "Terrain":
        """Flat terrain ``[batch, size, size]`` at ``height`` m with constant properties."""
        def full(v):
            t = torch.full((batch, size, size), float(v), dtype=dtype, device=device)
            return t.requires_grad_(requires_grad)

        return Terrain(full(height), full(stiffness), full(damping), full(friction), resolution)

    @staticmethod
    def from_grid(height, grid: GridSpec, **props) -> "Terrain":
        return Terrain(height, resolution=grid.resolution, **props)

    @property
    def batch_size(self) -> int:
        return int(self.height.shape[0])

    @property
    def size(self) -> int:
        return int(self.height.shape[-1])

    @property
    def grid(self) -> GridSpec:
        return GridSpec(resolution=self.resolution, size=self.size)

    @property
    def dtype(self):
        return self.height.dtype

    @property
    def device(self):
        return self.height.device

    def stacked(self) -> torch.Tensor:
        """``[B, 4, H, W]``: height, stiffness, damping, friction."""
        return torch.stack([self.height, self.stiffness, self.damping, self.friction], 1)

    def to(self, *args, **kwargs) -> "Terrain":
        return dataclasses.replace(self, height=self.height.to(*args, **kwargs),
                                   stiffness=self.stiffness.to(*args, **kwargs),
                                   damping=self.damping.to(*args, **kwargs),
                                   friction=self.friction.to(*args, **kwargs))

    def replace(self, **changes) -> "Terrain":
        return dataclasses.replace(self, **changes)

    def select(self, index) -> "Terrain":
        """A sub-batch (``index`` int, slice or long tensor) -- keeps the batch dim."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        return Terrain(self.height[index], self.stiffness[index], self.damping[index], self.friction[index],
                       self.resolution)

    def __repr__(self):
        return f"Terrain(B={self.batch_size}, size={self.size}, resolution={self.resolution} m, dtype={self.dtype})"


# ----------------------------------------------------------------------------- the range check simulate applies
def check_property_range(name: str, t: torch.Tensor, label: str | None = None) -> None:
    """``t`` within ``PROPERTY_RANGES[name]`` (a float-rounding slack allowed); ConfigError naming the
    property, the range and the offending value otherwise."""
    if name not in PROPERTY_RANGES or t.numel() == 0:
        return
    lo, hi = (float(v) for v in PROPERTY_RANGES[name])
    slack = 1e-5 * (hi - lo) + 1e-6 * max(abs(lo), abs(hi))
    v = t.detach()
    vmin, vmax = float(v.min()), float(v.max())
    if vmin < lo - slack or vmax > hi + slack:
        bad = vmin if vmin < lo - slack else vmax
        first = [int(i) for i in torch.nonzero((v < lo - slack) | (v > hi + slack))[0]]
        raise ConfigError(f"{label or name} must lie in PROPERTY_RANGES[{name!r}] = [{lo:g}, {hi:g}], got {bad:g} "
                          f"(first at index {first}; clamp the map into the range)")


def check_terrain_ranges(terrain: Terrain) -> None:
    """Stiffness, damping and friction of a :class:`~monoforce.physics.Terrain` within ``PROPERTY_RANGES``
    (what :func:`~monoforce.physics.simulate` requires); ConfigError naming the property, the range and the
    offending value otherwise."""
    for name in RANGED_PROPERTIES:
        check_property_range(name, getattr(terrain, name), f"terrain {name}")
