"""A penetrable layer above the support (vegetation): the external force both backends apply.

The contact model sees only the support (what carries the robot). Tall grass and bushes are a layer
between the support and the visible top that the robot drives *through*; :class:`PenetrableLayer`
is its force on each robot point (per unit point mass ``m_i``; docs/physics.md, "Penetrable layer"):

    inside_i = (z_i < h_top) and (z_i > h_support - floor) and (h_top - h_support > min_thickness)
    f_i = inside_i m_i ( -d v_i + (0, 0, min(k (h_top - z_i), max_lift)) )

with ``h_top, h_support, k`` (s^-2), ``d`` (s^-1) bilinear at the point (edge-clamped, the terrain's
node convention). The lift is a weak, capped spring towards the top (the layer never carries the
robot), the drag a velocity damper: the layer stores at most ``max_lift`` times the depth per unit
mass and dissipates otherwise.

It is a callable ``f(points [R, N, 3] m, velocities [R, N, 3] m/s, t s) -> [R, N, 3] N``, so it can be
passed as ``simulate(external_force=...)`` to every backend; the C kernel applies it itself (in the
forward pass only: when a gradient is required the torch engine runs it), which makes drives through
vegetation as fast as drives without it.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .lookup import corner_table
from .validate import _finite, as_real_tensor, real_number
from ..errors import ShapeError

#: m: points this far below the support still feel the layer (a point pressed into soft soil keeps its drag)
LAYER_FLOOR = 0.05
#: m: a layer thinner than this is no layer (bare ground between plants)
LAYER_MIN_THICKNESS = 0.02


@dataclass(frozen=True)
class PenetrableLayer:
    """Maps ``[B, S, S]`` (B = 1 or the terrain batch; rollout ``r`` on world ``r // K``) on a grid of
    ``resolution`` m cells centred on the map origin, and the robot's ``point_masses [N]`` kg.

    Attributes:
        top: m, the layer's visible top. support: m, the ground under it (the terrain's height).
        stiffness: s^-2, lift per unit mass and metre of depth below the top. drag: s^-1.
        max_lift: m/s^2, the lift per unit mass saturates here.
    """

    top: torch.Tensor
    support: torch.Tensor
    stiffness: torch.Tensor
    drag: torch.Tensor
    point_masses: torch.Tensor
    resolution: float
    max_lift: float
    floor: float = LAYER_FLOOR
    min_thickness: float = LAYER_MIN_THICKNESS

    def __post_init__(self):
        maps = {}
        for name in ("top", "support", "stiffness", "drag"):
            t = as_real_tensor(f"PenetrableLayer.{name}", getattr(self, name))
            if t.dim() == 2:
                t = t[None]
            if t.dim() != 3 or t.shape[-1] != t.shape[-2]:
                raise ShapeError(f"PenetrableLayer.{name} must be [B, S, S] (square maps), got {tuple(t.shape)}")
            _finite(f"PenetrableLayer.{name}", t)
            maps[name] = t
        shapes = {tuple(t.shape) for t in maps.values()}
        if len(shapes) != 1:
            raise ShapeError(f"PenetrableLayer maps differ in shape: { {k: tuple(v.shape) for k, v in maps.items()} }")
        for name, t in maps.items():
            object.__setattr__(self, name, t)
        # [B, 4, S, S] top, support, stiffness, drag: stacked once, not at every sub-step of a rollout
        object.__setattr__(self, "_stacked", torch.stack([maps["top"], maps["support"], maps["stiffness"],
                                                          maps["drag"]], 1))
        m = as_real_tensor("PenetrableLayer.point_masses", self.point_masses)
        if m.dim() != 1:
            raise ShapeError(f"PenetrableLayer.point_masses must be [N], got {tuple(m.shape)}")
        object.__setattr__(self, "point_masses", m)
        for name in ("resolution", "max_lift", "floor", "min_thickness"):
            object.__setattr__(self, name, real_number(f"PenetrableLayer.{name}", getattr(self, name)))
        if self.resolution <= 0 or self.max_lift < 0:
            raise ValueError(f"PenetrableLayer: resolution must be > 0 and max_lift >= 0, got {self.resolution}, "
                             f"{self.max_lift}")

    @property
    def batch_size(self) -> int:
        return self.top.shape[0]

    @property
    def size(self) -> int:
        return self.top.shape[-1]

    def node_table(self, dtype) -> torch.Tensor:
        """``[B S S, 4]`` node rows ``(top, support, stiffness, drag)`` (the kernel's layout, lookup.py)."""
        return corner_table(self._stacked.to(dtype))

    def __call__(self, q: torch.Tensor, qd: torch.Tensor, t: float = 0.0) -> torch.Tensor:
        """Force ``[R, N, 3]`` N on points ``q [R, N, 3]`` m moving at ``qd [R, N, 3]`` m/s."""
        R, N, _ = q.shape
        B = self.batch_size
        if R % B:
            raise ShapeError(f"PenetrableLayer has {B} maps, which does not divide the {R} rollouts")
        half = 0.5 * self.size * self.resolution
        # grid_sample's (x, y) = (column, row) = (map y, map x); align_corners=False puts nodes at cell centres
        g = torch.stack([q[..., 1], q[..., 0]], -1).reshape(B, 1, (R // B) * N, 2) / half
        top, sup, k, d = F.grid_sample(self._stacked.to(q.dtype), g, mode="bilinear", padding_mode="border",
                                       align_corners=False)[:, :, 0].permute(1, 0, 2).reshape(4, R, N)
        z = q[..., 2]
        inside = ((z < top) & (z > sup - self.floor) & ((top - sup) > self.min_thickness)).to(q.dtype)
        m = self.point_masses.to(q.dtype) * inside
        lift = m * (k * (top - z).clamp_min(0)).clamp(max=self.max_lift)
        f = -(d * m)[..., None] * qd
        return f + torch.stack([torch.zeros_like(z), torch.zeros_like(z), lift], -1)
