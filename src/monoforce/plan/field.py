"""Cost-to-go fields: geodesic distance to the goal around costly cells (grid Dijkstra).

Sampling (MPPI) and gradient controllers with a 3 s horizon see only a few
metres ahead; with plain Euclidean goal distance a wall across the route is a
local minimum they cannot escape. The usual remedy, used here, is a global
cost-to-go: Dijkstra on the 8-connected map grid from the goal cell, with
step cost ``length * (1 + w_cost * cell_cost)`` and ``length * blocked_weight``
through cells marked untraversable. Controllers then use ``field(x, y)`` (bilinear lookup,
differentiable in x, y) in place of ``|xy - goal|``.

``cell_cost`` comes from the physics traversability map
(:func:`monoforce.plan.traversability.traversability_map`: expected danger,
untraversable fraction) or, without rollouts, from
:func:`geometric_cell_cost` (slope and step height of the heightmap).
"""
from __future__ import annotations

import heapq
import math

import torch

from ..geometry.grid import GridSpec


def geometric_cell_cost(height: torch.Tensor, grid: GridSpec, max_slope: float = math.radians(25.0),
                        max_step: float = 0.2, inflate: float = 0.3):
    """Slope/step cost of a heightmap ``[H, W]`` m -> (cost ``[H, W]`` >= 0, untraversable ``[H, W]`` bool).

    cost = (slope / max_slope)^2; untraversable where the slope exceeds ``max_slope`` or the
    height changes by more than ``max_step`` between neighbouring cells, dilated by ``inflate`` m
    (about half the robot's width) so the CoG keeps the body off the obstacle.
    """
    h = height.detach().double()
    gx = torch.zeros_like(h)
    gy = torch.zeros_like(h)
    gx[1:-1] = (h[2:] - h[:-2]) / (2 * grid.resolution)
    gy[:, 1:-1] = (h[:, 2:] - h[:, :-2]) / (2 * grid.resolution)
    slope = torch.atan(torch.sqrt(gx**2 + gy**2))
    step = torch.zeros_like(h)
    step[1:] = torch.maximum(step[1:], (h[1:] - h[:-1]).abs())
    step[:-1] = torch.maximum(step[:-1], (h[1:] - h[:-1]).abs())
    step[:, 1:] = torch.maximum(step[:, 1:], (h[:, 1:] - h[:, :-1]).abs())
    step[:, :-1] = torch.maximum(step[:, :-1], (h[:, 1:] - h[:, :-1]).abs())
    bad = (slope > max_slope) | (step > max_step)
    r = int(math.ceil(inflate / grid.resolution))
    if r > 0:
        k = 2 * r + 1
        bad = torch.nn.functional.max_pool2d(bad[None, None].double(), k, stride=1, padding=r)[0, 0] > 0
    return (slope / max_slope).pow(2).to(height.dtype), bad


def distance_field(goal, grid: GridSpec, cell_cost: torch.Tensor | None = None, untraversable: torch.Tensor | None = None,
                   w_cost: float = 2.0, unknown_cost: float = 0.5, blocked_weight: float = 30.0) -> torch.Tensor:
    """Geodesic cost-to-go ``[H, W]`` (m-equivalent) from every cell to ``goal (x, y)`` m.

    Args:
        cell_cost: ``[H, W]`` >= 0 (NaN = unknown, counted as ``unknown_cost``); None = all 0.
        untraversable: ``[H, W]`` bool cells; crossing them costs ``blocked_weight`` times their length
            (not infinite: the field stays finite and continuous, so a sampled or differentiated
            trajectory that grazes an inflated obstacle border gets a proportionate, not a cliff-like, cost).
        w_cost: extra path length per unit cell cost.
    """
    n = grid.size
    c = torch.zeros(n, n, dtype=torch.float64) if cell_cost is None else cell_cost.detach().double().cpu().clone()
    c = torch.where(torch.isnan(c), torch.full_like(c, unknown_cost), c)
    bad = torch.zeros(n, n, dtype=torch.bool) if untraversable is None else untraversable.detach().cpu().bool().clone()
    gi, gj = grid.xy_to_cell(torch.tensor(float(goal[0])), torch.tensor(float(goal[1])))
    gi, gj = int(gi.clamp(0, n - 1)), int(gj.clamp(0, n - 1))
    bad[gi, gj] = False
    step_w = torch.where(bad, torch.full_like(c, blocked_weight), 1.0 + w_cost * c).tolist()
    dist = [[math.inf] * n for _ in range(n)]
    dist[gi][gj] = 0.0
    heap = [(0.0, gi, gj)]
    res = grid.resolution
    nbrs = [(di, dj, res * math.hypot(di, dj)) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]
    while heap:
        d, i, j = heapq.heappop(heap)
        if d > dist[i][j]:
            continue
        wi = step_w[i][j]
        for di, dj, L in nbrs:
            a, b = i + di, j + dj
            if 0 <= a < n and 0 <= b < n:
                nd = d + L * 0.5 * (wi + step_w[a][b])
                if nd < dist[a][b]:
                    dist[a][b] = nd
                    heapq.heappush(heap, (nd, a, b))
    D = torch.tensor(dist, dtype=torch.float64)
    return D.to(cell_cost.dtype if cell_cost is not None else torch.float32)


def lookup_field(field: torch.Tensor, grid: GridSpec, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of ``field [H, W]`` at ``xy [..., 2]`` m -> ``[...]`` (edge-clamped; differentiable in xy)."""
    n = grid.size
    fi, fj = grid.xy_to_ij(xy[..., 0], xy[..., 1])
    fi = fi.clamp(0.0, n - 1.0)
    fj = fj.clamp(0.0, n - 1.0)
    i0 = torch.floor(fi.detach()).clamp(max=n - 2).long()
    j0 = torch.floor(fj.detach()).clamp(max=n - 2).long()
    a = fi - i0.to(fi.dtype)
    b = fj - j0.to(fj.dtype)
    f = field.to(xy)
    f00, f10 = f[i0, j0], f[i0 + 1, j0]
    f01, f11 = f[i0, j0 + 1], f[i0 + 1, j0 + 1]
    return f00 * (1 - a) * (1 - b) + f10 * a * (1 - b) + f01 * (1 - a) * b + f11 * a * b
