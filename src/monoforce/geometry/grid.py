"""The one map-grid convention of monoforce.

Frames
------
* **Robot (body, base_link) frame**: x forward, y left, z up (ROS REP 103).
* **Map frame** of a sample: origin at the robot's base_link at the sample's
  time, x axis along the robot's heading projected on the horizontal plane,
  z up against gravity. It differs from the robot frame only by the robot's
  roll and pitch. All terrain maps, lidar heightmaps, encoder outputs and
  physics rollouts of one sample live in this frame.

Grid
----
A map is a tensor ``[..., H, W]`` with ``H == W == size``. The **first index
``i`` runs along +x** (forward), the **second index ``j`` along +y** (left).
Cell ``(i, j)`` covers ``x in [x_min + i*res, x_min + (i+1)*res)`` and its
value is the property at the cell *centre*::

    x_i = (i + 0.5) * res - L / 2,      y_j = (j + 0.5) * res - L / 2,
    L = size * res

so the map is centred on the map-frame origin (the robot's start). With the
default 128 cells at 0.1 m the map spans [-6.4, 6.4) m on both axes.
Bilinear interpolation uses the cell centres as nodes.

To draw a map with x to the right and y up use
``plt.imshow(map.T, origin="lower", extent=grid.extent)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class GridSpec:
    """A square map grid centred on the map-frame origin.

    Args:
        resolution: cell edge length, m.
        size: cells per side (H == W == size).
    """

    resolution: float = 0.1
    size: int = 128

    def __post_init__(self):
        if not (self.resolution > 0):
            raise ValueError(f"GridSpec.resolution must be > 0 m, got {self.resolution}")
        if int(self.size) != self.size or self.size < 2:
            raise ValueError(f"GridSpec.size must be an integer >= 2, got {self.size}")

    @property
    def length(self) -> float:
        """Edge length of the map, m."""
        return self.resolution * self.size

    @property
    def half_length(self) -> float:
        return 0.5 * self.length

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the map's outer edges, m (for imshow of ``map.T``)."""
        h = self.half_length
        return (-h, h, -h, h)

    def cell_centers(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """Coordinates of cell centres along one axis, ``[size]`` m (same for x and y)."""
        idx = torch.arange(self.size, device=device, dtype=dtype)
        return (idx + 0.5) * self.resolution - self.half_length

    def meshgrid(self, device=None, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        """Cell-centre coordinates ``x [H, W]``, ``y [H, W]`` in m, ``x[i, j] = x_i``."""
        c = self.cell_centers(device, dtype)
        return torch.meshgrid(c, c, indexing="ij")

    # --- continuous (fractional) indices, for interpolation -----------------
    def xy_to_ij(self, x, y):
        """Metres -> fractional indices: cell centre ``i`` has ``x_to_i(x_i) == i``."""
        s = self.half_length / self.resolution - 0.5
        return x / self.resolution + s, y / self.resolution + s

    def ij_to_xy(self, i, j):
        """Fractional indices -> metres (inverse of :meth:`xy_to_ij`)."""
        return (i + 0.5) * self.resolution - self.half_length, (j + 0.5) * self.resolution - self.half_length

    # --- integer cells, for binning ------------------------------------------
    def xy_to_cell(self, x, y):
        """Metres -> integer cell indices ``(i, j)`` of the cell containing the point.

        Works on tensors and numpy arrays; points outside the map give indices
        outside ``[0, size)`` (check with :meth:`contains`).
        """
        if isinstance(x, torch.Tensor):
            fi = torch.floor((x + self.half_length) / self.resolution).long()
            fj = torch.floor((y + self.half_length) / self.resolution).long()
            return fi, fj
        import numpy as np

        fi = np.floor((np.asarray(x) + self.half_length) / self.resolution).astype(np.int64)
        fj = np.floor((np.asarray(y) + self.half_length) / self.resolution).astype(np.int64)
        return fi, fj

    def contains(self, x, y):
        """True where ``(x, y)`` (m) lies inside the map's outer edges."""
        h = self.half_length
        return (x >= -h) & (x < h) & (y >= -h) & (y < h)
