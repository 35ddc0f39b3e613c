"""Built-in terrain scenes for demos and the ``monoforce simulate`` CLI (map frame, GridSpec grid)."""
from __future__ import annotations

import torch

from ..errors import ConfigError
from ..geometry import GridSpec
from .terrain import DEFAULT_DAMPING, DEFAULT_FRICTION, DEFAULT_STIFFNESS, PROPERTY_RANGES, Terrain

SCENES = ("flat", "slope", "step", "wall", "bumps", "soft")


def scene(name: str, size: int = 128, resolution: float = 0.1, dtype=torch.float32, device=None) -> Terrain:
    """A one-map Terrain ``[1, size, size]``:

    * ``flat``: z = 0.
    * ``slope``: a 15° ramp rising along +x from x = 1 m.
    * ``step``: a 0.1 m step at x = 1.5 m.
    * ``wall``: a 0.6 m wall at x = 2 m.
    * ``bumps``: smooth random-looking bumps (±0.1 m, fixed pattern).
    * ``soft``: a 2 m wide patch from x = 1 m where the support is 0.12 m lower, stiffness 300 s^-2
      and friction 0.5 (mud).
    """
    grid = GridSpec(resolution, size)
    X, Y = grid.meshgrid(device=device, dtype=dtype)
    k = torch.full_like(X, DEFAULT_STIFFNESS)
    mu = torch.full_like(X, DEFAULT_FRICTION)
    if name == "flat":
        h = torch.zeros_like(X)
    elif name == "slope":
        h = torch.tan(torch.tensor(15.0 * torch.pi / 180)) * (X - 1.0).clamp_min(0)
    elif name == "step":
        h = torch.where(X > 1.5, 0.1, 0.0).to(dtype)
    elif name == "wall":
        h = torch.where(X > 2.0, 0.6, 0.0).to(dtype)
    elif name == "bumps":
        h = 0.05 * torch.sin(1.3 * X + 0.4) * torch.cos(1.1 * Y) + 0.05 * torch.sin(0.7 * X * Y + 1.0)
    elif name == "soft":
        patch = (X > 1.0) & (X < 3.0) & (Y.abs() < 1.5)
        h = torch.where(patch, -0.12, 0.0).to(dtype)
        k = torch.where(patch, max(300.0, PROPERTY_RANGES["stiffness"][0]), DEFAULT_STIFFNESS).to(dtype)  # soft, in range
        mu = torch.where(patch, 0.5, DEFAULT_FRICTION).to(dtype)
    else:
        raise ConfigError(f"unknown scene {name!r}; expected one of {list(SCENES)}")
    return Terrain(h[None], stiffness=k[None], damping=DEFAULT_DAMPING, friction=mu[None], resolution=resolution)
