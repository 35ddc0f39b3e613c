"""Splat: sum depth-weighted pixel features into the BEV voxel grid.

Two implementations that give the same result:

* :func:`splat` (fast, default). The point -> voxel assignment depends only
  on the camera geometry (intrinsics, distortion, extrinsics, augmentation),
  not on the images, so it is computed **once** into a :class:`SplatIndex`
  (:func:`build_splat_index`, sorted by voxel) and every forward pass is a
  gather plus one ``index_add`` -- no sort, no cumulative sum.
* :func:`splat_cumsum` (reference). The LSS "voxel pooling": on every call
  compute the voxel rank of every point, ``argsort`` by rank, cumulative sum
  the features and difference them at rank boundaries (``QuickCumsum`` with
  its custom backward, Philion & Fidler 2020).

Voxel grid: the BEV grid :class:`monoforce.geometry.GridSpec` (cell ``(i, j)``
from :meth:`GridSpec.xy_to_cell`, i along +x, j along +y) times ``z_bins``
equal bins of ``[z_min, z_max)`` m in the map frame. Points outside are dropped.
Output ``[B, z_bins, C, H, W]``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import ShapeError
from ..geometry import GridSpec


@dataclass
class SplatIndex:
    """Precomputed point -> voxel assignment for one camera geometry (a batch of rigs).

    All index tensors are ``[K]`` long (K kept points), sorted by ``voxel_index``.

    Attributes:
        point_index: flat index of the kept point into ``depth [B, N, D, fh, fw]``.
        pixel_index: flat index of its pixel into ``features [B, N, fh, fw]`` (channels last).
        voxel_index: flat index of its voxel into ``[B, z_bins, H, W]``.
        point_z: ``[K]`` m, map-frame height of the point (for the height channels).
        batch, num_cams, depth_bins, feature_size, z_bins, grid_size: shapes it was built for.
    """

    point_index: torch.Tensor
    pixel_index: torch.Tensor
    voxel_index: torch.Tensor
    point_z: torch.Tensor
    batch: int
    num_cams: int
    depth_bins: int
    feature_size: tuple[int, int]
    z_bins: int
    grid_size: int

    @property
    def num_points(self) -> int:
        """K, the number of frustum points that land inside the voxel grid."""
        return int(self.voxel_index.numel())

    @property
    def num_voxels(self) -> int:
        return self.batch * self.z_bins * self.grid_size * self.grid_size

    def to(self, device=None, dtype=None) -> "SplatIndex":
        """Move to ``device``; ``dtype`` applies to ``point_z`` only."""
        return SplatIndex(self.point_index.to(device), self.pixel_index.to(device), self.voxel_index.to(device),
                          self.point_z.to(device=device, dtype=dtype), self.batch, self.num_cams,
                          self.depth_bins, self.feature_size, self.z_bins, self.grid_size)


def concat_splat_indices(indices: list) -> SplatIndex:
    """One :class:`SplatIndex` for a batch from per-sample ones (each built for ``batch == 1``, same
    cameras, depth bins, feature size, z bins and grid) — e.g. indices cached per sample and
    augmentation. Equal to building the index for the stacked geometry at once."""
    if not indices:
        raise ShapeError("concat_splat_indices needs at least one SplatIndex")
    first = indices[0]
    shape = (first.num_cams, first.depth_bins, tuple(first.feature_size), first.z_bins, first.grid_size)
    for k, ix in enumerate(indices):
        if ix.batch != 1 or (ix.num_cams, ix.depth_bins, tuple(ix.feature_size), ix.z_bins, ix.grid_size) != shape:
            raise ShapeError(f"concat_splat_indices: index {k} was built for batch {ix.batch}, (cams, depth bins, "
                             f"feature size, z bins, grid) {(ix.num_cams, ix.depth_bins, tuple(ix.feature_size), ix.z_bins, ix.grid_size)}; "
                             f"expected batch 1 and {shape}")
    N, D, (fh, fw), Z, S = shape
    P = fh * fw
    cat = lambda name, stride: torch.cat([getattr(ix, name) + b * stride for b, ix in enumerate(indices)])  # noqa: E731
    return SplatIndex(point_index=cat("point_index", N * D * P), pixel_index=cat("pixel_index", N * P),
                      voxel_index=cat("voxel_index", Z * S * S),
                      point_z=torch.cat([ix.point_z for ix in indices]), batch=len(indices), num_cams=N,
                      depth_bins=D, feature_size=(fh, fw), z_bins=Z, grid_size=S)


def voxel_coordinates(points_map: torch.Tensor, grid: GridSpec, z_min: float, z_max: float, z_bins: int):
    """Integer voxel coordinates of map-frame points.

    Args:
        points_map: ``[..., 3]`` m.

    Returns:
        ``i, j, k`` (long ``[...]``: cell along x, along y, z bin) and ``inside`` (bool ``[...]``).
    """
    x, y, z = points_map[..., 0], points_map[..., 1], points_map[..., 2]
    i, j = grid.xy_to_cell(x, y)
    k = torch.floor((z - z_min) / ((z_max - z_min) / z_bins)).long()
    inside = (i >= 0) & (i < grid.size) & (j >= 0) & (j < grid.size) & (k >= 0) & (k < z_bins)
    return i, j, k, inside


def _flat_voxel(b, k, i, j, z_bins: int, size: int):
    return ((b * z_bins + k) * size + i) * size + j


def build_splat_index(points_map: torch.Tensor, grid: GridSpec, z_min: float = -2.0, z_max: float = 2.0,
                      z_bins: int = 1) -> SplatIndex:
    """Precompute the splat of frustum points (once per calibration + augmentation).

    Args:
        points_map: ``[B, N, D, fh, fw, 3]`` m, from :func:`monoforce.encoder.frustum_to_map`.
        grid: the BEV grid (the physics grid).
        z_min, z_max: vertical extent of the voxel volume, m (map frame).
        z_bins: number of vertical bins.
    """
    if points_map.dim() != 6 or points_map.shape[-1] != 3:
        raise ShapeError(f"points_map must have shape [B, N, D, fh, fw, 3], got {list(points_map.shape)}")
    B, N, D, fh, fw, _ = points_map.shape
    pts = points_map.detach()
    i, j, k, inside = voxel_coordinates(pts, grid, z_min, z_max, z_bins)
    dev = pts.device
    b = torch.arange(B, device=dev).view(B, 1, 1, 1, 1).expand(B, N, D, fh, fw)
    point_index = torch.nonzero(inside.reshape(-1), as_tuple=True)[0]
    voxel = _flat_voxel(b, k, i, j, z_bins, grid.size).reshape(-1)[point_index]
    # Sorting once by voxel makes index_add write memory in order (and the index reusable by segment ops).
    voxel, order = torch.sort(voxel, stable=True)
    point_index = point_index[order]
    # point (b, n, d, r, c) -> pixel (b, n, r, c)
    P = fh * fw
    bn = point_index // (D * P)
    pixel_index = bn * P + point_index % P
    return SplatIndex(point_index=point_index, pixel_index=pixel_index, voxel_index=voxel,
                      point_z=pts[..., 2].reshape(-1)[point_index], batch=B, num_cams=N, depth_bins=D,
                      feature_size=(fh, fw), z_bins=z_bins, grid_size=grid.size)


def _check_splat_inputs(depth: torch.Tensor, features: torch.Tensor, index: SplatIndex):
    want = (index.batch, index.num_cams, index.depth_bins, *index.feature_size)
    if tuple(depth.shape) != want:
        raise ShapeError(f"depth must have shape {list(want)} (the SplatIndex's), got {list(depth.shape)}")
    fwant = (index.batch, index.num_cams, None, *index.feature_size)
    if features.dim() != 5 or any(w is not None and w != s for w, s in zip(fwant, features.shape)):
        raise ShapeError(f"features must have shape [{index.batch}, {index.num_cams}, C, "
                         f"{index.feature_size[0]}, {index.feature_size[1]}], got {list(features.shape)}")


def splat(depth: torch.Tensor, features: torch.Tensor, index: SplatIndex) -> torch.Tensor:
    """Depth-weighted feature sum per voxel, by precomputed index (fast path).

    ``out[b, k, c, i, j] = sum over points p in voxel (b, k, i, j) of depth[p] * features[pixel(p), c]``.

    Args:
        depth: ``[B, N, D, fh, fw]`` depth probabilities (any weights).
        features: ``[B, N, C, fh, fw]`` pixel features.
        index: from :func:`build_splat_index` for the same geometry.

    Returns:
        ``[B, z_bins, C, H, W]``. Differentiable w.r.t. ``depth`` and ``features``.
    """
    _check_splat_inputs(depth, features, index)
    C = features.shape[2]
    feats = features.permute(0, 1, 3, 4, 2).reshape(-1, C)  # [B*N*fh*fw, C], channels last
    values = depth.reshape(-1)[index.point_index, None] * feats[index.pixel_index]  # [K, C]
    out = values.new_zeros(index.num_voxels, C).index_add(0, index.voxel_index, values)
    S = index.grid_size
    return out.view(index.batch, index.z_bins, S, S, C).permute(0, 1, 4, 2, 3)


def splat_geometry(depth: torch.Tensor, index: SplatIndex) -> torch.Tensor:
    """Depth mass and mass-weighted height per voxel: ``[B, z_bins, 2, H, W]`` (sum p, sum p * z [m]).

    ``sum(p z) / sum(p)`` is the expected map-frame height of the surface the depth
    distribution puts in a cell -- a direct geometric cue for the height heads.
    """
    p = depth.reshape(-1)[index.point_index]
    values = torch.stack([p, p * index.point_z.to(p.dtype)], -1)
    out = values.new_zeros(index.num_voxels, 2).index_add(0, index.voxel_index, values)
    S = index.grid_size
    return out.view(index.batch, index.z_bins, S, S, 2).permute(0, 1, 4, 2, 3)


# --------------------------------------------------------------------------- reference (LSS)
class QuickCumsum(torch.autograd.Function):
    """LSS's cumsum trick: sum rows of ``x`` with equal (sorted) ``ranks``.

    Forward: cumsum, keep the last row of every rank run, difference.
    Backward: every input row gets the gradient of its run's output row.
    """

    @staticmethod
    def forward(ctx, x, ranks):
        x = x.cumsum(0)
        kept = torch.ones(x.shape[0], device=x.device, dtype=torch.bool)
        kept[:-1] = ranks[1:] != ranks[:-1]
        x = x[kept]
        x = torch.cat((x[:1], x[1:] - x[:-1]))
        ctx.save_for_backward(kept)
        ctx.mark_non_differentiable(kept)
        return x, kept

    @staticmethod
    def backward(ctx, grad_x, grad_kept):
        (kept,) = ctx.saved_tensors
        back = torch.cumsum(kept, 0)
        back[kept] -= 1
        return grad_x[back], None


def voxel_pool_cumsum(values: torch.Tensor, points_map: torch.Tensor, grid: GridSpec, z_min: float = -2.0,
                      z_max: float = 2.0, z_bins: int = 1) -> torch.Tensor:
    """LSS voxel pooling: per-point ``values [B, N, D, fh, fw, C]`` summed per voxel by rank-sort + cumsum.

    Returns ``[B, z_bins, C, H, W]``; the geometry ``points_map [B, N, D, fh, fw, 3]`` m is
    re-binned and re-sorted on every call (what the fast path precomputes).
    """
    B, N, D, fh, fw, _ = points_map.shape
    if tuple(values.shape[:5]) != (B, N, D, fh, fw):
        raise ShapeError(f"values must have shape {[B, N, D, fh, fw]} + [C], got {list(values.shape)}")
    C = values.shape[-1]
    x = values.reshape(-1, C)
    i, j, k, inside = voxel_coordinates(points_map.detach(), grid, z_min, z_max, z_bins)
    b = torch.arange(B, device=x.device).view(B, 1, 1, 1, 1).expand(B, N, D, fh, fw)
    kept = inside.reshape(-1)
    x = x[kept]
    ranks = _flat_voxel(b, k, i, j, z_bins, grid.size).reshape(-1)[kept]
    order = ranks.argsort()
    x, ranks = x[order], ranks[order]
    out = x.new_zeros(B * z_bins * grid.size * grid.size, C)
    if x.shape[0] > 0:
        x, run_end = QuickCumsum.apply(x, ranks)
        out = out.index_put((ranks[run_end],), x)  # out-of-place: one write per occupied voxel
    S = grid.size
    return out.view(B, z_bins, S, S, C).permute(0, 1, 4, 2, 3)


def splat_cumsum(depth: torch.Tensor, features: torch.Tensor, points_map: torch.Tensor, grid: GridSpec,
                 z_min: float = -2.0, z_max: float = 2.0, z_bins: int = 1) -> torch.Tensor:
    """Reference splat as in LSS: outer product, rank, sort and cumsum on every call.

    Same arguments and result as :func:`splat` but takes the geometry
    ``points_map [B, N, D, fh, fw, 3]`` m instead of a precomputed index.
    """
    if depth.dim() != 5 or features.dim() != 5:
        raise ShapeError(f"depth [B, N, D, fh, fw] and features [B, N, C, fh, fw] expected, "
                         f"got {list(depth.shape)} and {list(features.shape)}")
    # LSS lifts the full outer product [B, N, D, fh, fw, C] before pooling.
    x = depth.unsqueeze(-1) * features.permute(0, 1, 3, 4, 2).unsqueeze(2)
    return voxel_pool_cumsum(x, points_map, grid, z_min, z_max, z_bins)


def splat_geometry_cumsum(depth: torch.Tensor, points_map: torch.Tensor, grid: GridSpec, z_min: float = -2.0,
                          z_max: float = 2.0, z_bins: int = 1) -> torch.Tensor:
    """Reference version of :func:`splat_geometry` (``[B, z_bins, 2, H, W]``) by cumsum."""
    z = points_map[..., 2].detach().to(depth.dtype)
    return voxel_pool_cumsum(torch.stack([depth, depth * z], -1), points_map, grid, z_min, z_max, z_bins)


def expected_points(depth: torch.Tensor, points_map: torch.Tensor) -> torch.Tensor:
    """One point per ray at its expected depth: ``depth [B, N, D, fh, fw]`` (probabilities) and the frustum
    ``points_map [B, N, D, fh, fw, 3]`` m -> ``[B, N, fh, fw, 3]`` m.

    A ray's frustum points are collinear and affine in the bin depth, so the probability-weighted mean of
    its points is the point at the expected depth ``sum_k p_k d_k`` — between bin centres, not on them.
    """
    if points_map.shape[:-1] != depth.shape or points_map.shape[-1] != 3:
        raise ShapeError(f"points_map must be depth's shape {list(depth.shape)} + [3], got {list(points_map.shape)}")
    return (depth[..., None] * points_map.to(depth.dtype)).sum(2)


def splat_points_bilinear(points: torch.Tensor, grid: GridSpec, z_min: float = -2.0, z_max: float = 2.0):
    """Scatter points into the BEV grid with bilinear weights: ``points [B, ..., 3]`` m (map frame) ->
    ``count [B, S, S]`` (sum of weights: about one per point) and ``height [B, S, S]`` m (the weighted
    mean z; 0 where ``count < 1e-3``). Points outside the grid or outside ``[z_min, z_max)`` are dropped.
    Differentiable in the points' x, y (through the weights) and z."""
    B = points.shape[0]
    S = grid.size
    p = points.reshape(B, -1, 3)
    fi, fj = grid.xy_to_ij(p[..., 0], p[..., 1])
    i0, j0 = torch.floor(fi.detach()), torch.floor(fj.detach())
    ti, tj = fi - i0, fj - j0
    z = p[..., 2]
    keep_z = (z >= z_min) & (z < z_max)
    b = torch.arange(B, device=p.device)[:, None].expand_as(z)
    count = p.new_zeros(B * S * S)
    zsum = p.new_zeros(B * S * S)
    for di, wi in ((0, 1 - ti), (1, ti)):
        for dj, wj in ((0, 1 - tj), (1, tj)):
            ii, jj = i0.long() + di, j0.long() + dj
            ok = keep_z & (ii >= 0) & (ii < S) & (jj >= 0) & (jj < S)
            w = (wi * wj) * ok.to(p.dtype)
            flat = (b * S + ii.clamp(0, S - 1)) * S + jj.clamp(0, S - 1)
            count = count.index_add(0, flat.reshape(-1), w.reshape(-1))
            zsum = zsum.index_add(0, flat.reshape(-1), (w * torch.where(ok, z, torch.zeros_like(z))).reshape(-1))
    count, zsum = count.view(B, S, S), zsum.view(B, S, S)
    height = zsum / count.clamp_min(1e-3) * (count > 1e-3).to(p.dtype)
    return count, height
