"""Terrain contact: grid lookup of the four maps, bilinear interpolation and slopes, and the contact
forces per point (the passive spring-damper normal force and the friction-circle traction;
docs/physics.md)."""
from __future__ import annotations

from typing import NamedTuple, Optional

import torch

from .constants import (CLIFF_EDGE_ROUNDING, CLIFF_FACE_SLOPE, CLIFF_SLOPE_FULL, CLIFF_SLOPE_START, CORNERS,
                        INTERPOLATION, SLIP_EPS)
from .lookup import CornerTable, corner_table
from .robot import Robot
from .terrain import Terrain


class Lookup(NamedTuple):
    """Terrain properties at the points (each ``[R, N]``): height ``h`` m, stiffness ``k`` s^-2, damping ``d``
    s^-1, friction ``mu``, and the slopes ``hx, hy`` of the bilinear height and ``kx, ky`` of the bilinear
    stiffness (None with the nearest/vertical options)."""

    h: torch.Tensor
    k: torch.Tensor
    d: torch.Tensor
    mu: torch.Tensor
    hx: Optional[torch.Tensor]
    hy: Optional[torch.Tensor]
    kx: Optional[torch.Tensor]
    ky: Optional[torch.Tensor]


def corner_offsets(S: int) -> tuple:
    """Node-row offsets ``di S + dj`` of a cell's four corners from its (0, 0) corner, in the order of
    ``constants.CORNERS`` (on a map of ``S x S`` nodes: ``0, S, 1, S + 1``)."""
    return tuple(di * S + dj for di, dj in CORNERS)


def corner_rows(cell: torch.Tensor, world_off: torch.Tensor, S: int) -> torch.Tensor:
    """Node rows ``[..., 4]`` of the four corners of each cell, in the order of ``constants.CORNERS``
    (00, 10, 01, 11): ``cell [R, N]`` node index ``i S + j`` of the (i, j) corner, ``world_off [R, 1]`` the
    first row of each rollout's map in the stacked ``[B S S, 4]`` table."""
    n00 = world_off + cell
    return torch.stack([n00 + o if o else n00 for o in corner_offsets(S)], -1)


def face_widths(terrain: Terrain, interpolation: str):
    """The ramp widths ``[B, 2, S, S]`` (:func:`cliff_widths`) of ``interpolation="cliff"`` on ``terrain``, or None
    for any other surface or where no cell of the batch narrows: there the cliff surface is the bilinear one,
    values and gradients (the width law is flat below its start), and the lookup skips the remap."""
    if interpolation != "cliff" or not may_have_faces(terrain.height, terrain.resolution):
        return None
    widths = cliff_widths(terrain.height, terrain.resolution)
    return widths if bool((widths.detach() < 1.0).any()) else None


def may_have_faces(height: torch.Tensor, res: float) -> bool:
    """Whether any edge of the heights ``[B, S, S]`` m jumps by more than ``CLIFF_SLOPE_START`` cells' worth (a face
    needs one; most maps have none, and this is cheaper than :func:`cliff_widths`)."""
    with torch.no_grad():
        lim = CLIFF_SLOPE_START * res
        return bool(((height[:, 1:] - height[:, :-1]).abs() > lim).any()
                    or ((height[:, :, 1:] - height[:, :, :-1]).abs() > lim).any())


def node_table(terrain: Terrain, widths=None) -> torch.Tensor:
    """The torch engine's node table ``[B S S, C]`` of ``terrain`` (:func:`.lookup.corner_table`): C = 4 (height,
    stiffness, damping, friction), or with ramp ``widths`` (:func:`face_widths`) 6, each cell's riding along as
    channels 4-5 of its 00 node. Differentiable w.r.t. the maps."""
    maps = terrain.stacked()  # [B, 4, S, S]
    if widths is not None:
        maps = torch.cat([maps, widths], 1)
    return corner_table(maps)


class ContactModel:
    """A robot's contact with a batch of terrains: the corner table of the maps and the per-point forces.

    ``accumulate``: gather through the accumulating autograd function (one map-gradient buffer for the
    whole rollout, :mod:`monoforce.physics.lookup`) rather than plain indexing.
    """

    def __init__(self, robot: Robot, terrain: Terrain, interpolation: str = INTERPOLATION, normal_model: str = "normal",
                 accumulate: bool = True):
        dtype = terrain.dtype
        self.dtype = dtype
        self.robot = robot
        self.S = terrain.size
        self.res = terrain.resolution
        self.half = 0.5 * self.S * self.res
        self.m_pts = robot.point_masses.to(dtype)
        self.vs = float(robot.slip_scale)
        self.interpolation = interpolation
        self.normal_model = normal_model
        widths = face_widths(terrain, interpolation)
        self.cliff = widths is not None  # faces to remap (else the surface is bilinear)
        self.table = CornerTable(node_table(terrain, widths), accumulate=accumulate)

    @property
    def nearest(self) -> bool:
        return self.interpolation == "nearest"

    @property
    def vertical(self) -> bool:
        return self.normal_model == "vertical"

    def lookup(self, qx, qy, world_off):
        """Properties at points ``qx, qy [R, N]`` m -> a :class:`Lookup` (h, k, d, mu, hx, hy, kx, ky, each
        ``[R, N]``; the slopes are None for the nearest/vertical options)."""
        cell, a, b, inx, iny = grid_coords(qx, qy, self.S, self.res)
        vals = self.gather_corners(cell, world_off)
        return interpolate(vals, a, b, inx, iny, self.res, self.nearest, self.vertical, self.cliff)

    def gather_corners(self, cell, world_off):
        """Node rows of the 4 corners of each point's cell -> ``[R, N, C channels, 4 corners]`` (C = 4, or 6
        with the cliff option's ramp widths)."""
        idx = corner_rows(cell, world_off, self.S)
        return self.table.gather(idx.reshape(-1)).view(*cell.shape, 4, -1).transpose(-1, -2)

    def point_forces(self, q, qd, u, ex, world_off, bristle=None, dt: float = 0.0):
        """Terrain forces ``[R, N, 3]`` N on points ``q [R, N, 3]`` m moving at ``qd`` m/s, track speed
        ``u [R, N]`` m/s, drive directions ``ex [R, N, 3]`` (map frame); also returns the penetration
        ``[R, N]`` m and, under static friction (``bristle [R, N, 3]`` m, step ``dt`` s), the bristles after the
        step (else None), as :func:`terrain_forces`."""
        return terrain_forces(self.lookup(q[..., 0], q[..., 1], world_off), q, qd, u, ex, self.m_pts, self.vs,
                              bristle, dt)


def grid_coords(qx, qy, S: int, res: float):
    """Node index ``[R, N]`` long of each cell's (i, j) corner (``i S + j``), fractional offsets a, b and
    inside-the-nodes masks for points ``qx, qy [R, N]`` m (edge-replicated outside)."""
    s = 0.5 * S - 0.5
    fi_raw = qx / res + s
    fj_raw = qy / res + s
    fi = fi_raw.clamp(0.0, S - 1.0)
    fj = fj_raw.clamp(0.0, S - 1.0)
    i0 = torch.floor(fi.detach()).clamp(max=S - 2)
    j0 = torch.floor(fj.detach()).clamp(max=S - 2)
    a = fi - i0
    b = fj - j0
    cell = (i0 * S + j0).long()
    inx = (fi_raw >= 0) & (fi_raw <= S - 1)
    iny = (fj_raw >= 0) & (fj_raw <= S - 1)
    return cell, a, b, inx, iny


def interpolate(vals, a, b, inx, iny, res: float, nearest: bool, vertical: bool, cliff: bool = False):
    """Bilinear (or nearest-node) properties from gathered corners ``vals [R, N, C ch, 4 corners]``.

    Returns a :class:`Lookup` ``h, k, d, mu, hx, hy, kx, ky`` (each ``[R, N]``): the properties, the slopes ``hx, hy`` of the
    bilinear height and ``kx, ky`` of the bilinear stiffness (s^-2 / m; all four zero outside the nodes,
    where the lookup is edge-replicated), or None for the slopes with the nearest/vertical options.
    ``cliff``: the height (only) is interpolated at the cliff coordinates of :func:`cliff_coords`, with the
    ramp widths of the cell in channels 4-5 of its 00 corner (:func:`cliff_widths`)."""
    if nearest:
        a = (a.detach() >= 0.5).to(a.dtype)
        b = (b.detach() >= 0.5).to(b.dtype)
    a1, b1 = 1 - a, 1 - b
    w = torch.stack([a1 * b1, a * b1, a1 * b, a * b], -1)  # [R, N, 4]
    props = (vals[..., :4, :] * w.unsqueeze(-2)).sum(-1)  # [R, N, 4]
    h, k, d, mu = props.unbind(-1)
    sx = inx.to(a.dtype) / res
    sy = iny.to(a.dtype) / res
    if cliff and not (nearest or vertical):
        A, B, sA, sB = cliff_coords(vals[..., 4:6, 0], a, b, res)
        A1, B1 = 1 - A, 1 - B
        h = (vals[..., 0, :] * torch.stack([A1 * B1, A * B1, A1 * B, A * B], -1)).sum(-1)
        hx, hy = bilinear_slopes(vals[..., 0, :], A, B, A1, B1, sx * sA, sy * sB)
    if nearest or vertical:
        return Lookup(h, k, d, mu, None, None, None, None)
    if not cliff:
        hx, hy = bilinear_slopes(vals[..., 0, :], a, b, a1, b1, sx, sy)
    kx, ky = bilinear_slopes(vals[..., 1, :], a, b, a1, b1, sx, sy)
    return Lookup(h, k, d, mu, hx, hy, kx, ky)


def cliff_width(jump: torch.Tensor) -> torch.Tensor:
    """Width (fraction of a cell, ``(0, 1]``) of the ramp of a cell edge whose heights differ by ``jump``
    cells' worth (``|Δh| / res``): 1 (bilinear) up to ``CLIFF_SLOPE_START``, narrowing linearly to
    ``CLIFF_SLOPE_FULL / CLIFF_FACE_SLOPE`` at ``CLIFF_SLOPE_FULL``, then ``jump / CLIFF_FACE_SLOPE`` (a face
    of slope ``CLIFF_FACE_SLOPE``) up to 1 again (docs/physics.md, "Cliffs")."""
    narrow = CLIFF_SLOPE_FULL / CLIFF_FACE_SLOPE
    ramp = 1.0 - (jump - CLIFF_SLOPE_START) * ((1.0 - narrow) / (CLIFF_SLOPE_FULL - CLIFF_SLOPE_START))
    return torch.where(jump <= CLIFF_SLOPE_START, torch.ones_like(jump),
                       torch.where(jump <= CLIFF_SLOPE_FULL, ramp, (jump / CLIFF_FACE_SLOPE).clamp(max=1.0)))


def face_jump(edges: torch.Tensor, dim: int) -> torch.Tensor:
    """The part of each cell edge's height change ``edges [...]`` m (node to node along ``dim``) that is a face:
    its ``|Δh|`` less what a neighbouring edge on the same line continues in the same direction,
    ``relu(|Δh| - max(0, sign(Δh) Δh_prev, sign(Δh) Δh_next))`` (no edge beyond the map: the lookup is
    edge-replicated there, flat). A step or a one-cell wall keeps its whole jump; an even ramp, however steep,
    has none inside it nor at its ends, so it stays the bilinear ramp it is (docs/physics.md, "Cliffs")."""
    n = edges.shape[dim]
    pad = [0, 0] * (edges.dim() - 1 - dim)  # F.pad lists the last dimension first
    prev = torch.nn.functional.pad(edges.narrow(dim, 0, n - 1), pad + [1, 0])
    nxt = torch.nn.functional.pad(edges.narrow(dim, 1, n - 1), pad + [0, 1])
    sign = torch.sign(edges.detach())
    carried = torch.maximum(sign * prev, sign * nxt).clamp_min(0.0)
    return torch.relu(edges.abs() - carried)


def cliff_widths(height: torch.Tensor, res: float) -> torch.Tensor:
    """Ramp widths ``[B, 2, S, S]`` (fractions of a cell: ``w_x, w_y``, laid out like ``Terrain.stacked()``) of
    ``interpolation="cliff"`` for heights ``[B, S, S]`` m: cell (i, j) (its 00 corner node (i, j)) narrows along x
    to the :func:`cliff_width` of the larger :func:`face_jump` of its two x-edges, likewise along y (at a tie the
    gradient splits between them).
    Row and column ``S - 1`` are no cell's and hold 1. Differentiable w.r.t. the heights; both backends read
    this table, so a face is one function of the map, computed once per call."""
    jx = face_jump(height[:, 1:, :] - height[:, :-1, :], 1)  # [B, S-1, S] on each x-edge
    jy = face_jump(height[:, :, 1:] - height[:, :, :-1], 2)  # [B, S, S-1]
    wx = cliff_width(torch.maximum(jx[:, :, :-1], jx[:, :, 1:]) / res)  # [B, S-1, S-1]
    wy = cliff_width(torch.maximum(jy[:, :-1, :], jy[:, 1:, :]) / res)
    return torch.nn.functional.pad(torch.stack([wx, wy], 1), (0, 1, 0, 1), value=1.0)


def cliff_coords(widths, a, b, res: float):
    """The cell coordinates at which ``interpolation="cliff"`` interpolates the height.

    ``widths [..., 2]`` the point's cell's ramp widths ``w_x, w_y`` (:func:`cliff_widths`), ``a, b [...]`` the
    point's offsets in its cell. Returns ``A``, the :func:`rounded_clamp` of ``u = (a - ½) / w_x + ½``
    (shoulders of :func:`cliff_rounding`), ``B`` likewise from ``b`` and ``w_y``, and ``dA/da``, ``dB/db``
    (``1 / w`` on the face, falling to 0 over the shoulders, 0 on the flats beside it). Where ``w = 1`` the
    coordinate is ``a`` (``b``) itself, so smooth ground is bilinear exactly."""
    wx, wy = widths.unbind(-1)

    def remap(t, wd):
        sharp = wd < 1.0
        wd = torch.where(sharp, wd, torch.full_like(wd, 0.5))  # no 0/0 in the unused branch
        T, dT = rounded_clamp((t - 0.5) / wd + 0.5, cliff_rounding(wd, res))
        return torch.where(sharp, T, t), torch.where(sharp, dT / wd, torch.ones_like(t))

    A, sA = remap(a, wx)
    B, sB = remap(b, wy)
    return A, B, sA, sB


def cliff_rounding(w: torch.Tensor, res: float) -> torch.Tensor:
    """Half-width ``ε`` (in units of the face's own coordinate u) of the rounded shoulders at both ends of a
    face of width ``w < 1`` cells: ``CLIFF_EDGE_ROUNDING`` m, less where the cell has no room for it (the
    rounded face stays inside its cell: ``w (1 + 2ε) <= 1``)."""
    return torch.minimum(torch.full_like(w, CLIFF_EDGE_ROUNDING / res), 0.5 * (1.0 - w)) / w


def rounded_clamp(u: torch.Tensor, eps: torch.Tensor):
    """``clamp(u, 0, 1)`` with its two corners replaced by parabolas over ``u ∈ ±ε`` and ``1 ± ε``
    (continuous slope: a step's edges are rounded, docs/physics.md "Cliffs") -> value and ``d/du``."""
    p = (u + eps) / (2 * eps)  # the lower shoulder's parameter, 0 ... 1
    q = (1 + eps - u) / (2 * eps)  # the upper one's
    zero, one = torch.zeros_like(u), torch.ones_like(u)
    T = torch.where(u <= -eps, zero, torch.where(u < eps, eps * p * p, torch.where(
        u <= 1 - eps, u, torch.where(u < 1 + eps, 1 - eps * q * q, one))))
    dT = torch.where(u <= -eps, zero, torch.where(u < eps, p, torch.where(
        u <= 1 - eps, one, torch.where(u < 1 + eps, q, zero))))
    return T, dT


def bilinear_slopes(corners, a, b, a1, b1, sx, sy):
    """Analytic x and y derivatives of the bilinear interpolant of ``corners [..., 4]`` (order 00, 10, 01,
    11), scaled by ``sx, sy`` (1/res inside the nodes, 0 where the lookup is clamped)."""
    c00, c10, c01, c11 = corners.unbind(-1)
    return ((c10 - c00) * b1 + (c11 - c01) * b) * sx, ((c01 - c00) * a1 + (c11 - c10) * a) * sy


def terrain_forces(props: Lookup, q, qd, u, ex, m_pts, vs: float, bristle=None, dt: float = 0.0):
    """Passive spring-damper contact + friction-circle traction per point (docs/physics.md): the terrain
    ``props`` at the points ``q [R, N, 3]`` m moving at ``qd`` m/s, track speeds ``u [R, N]`` m/s along the
    drive directions ``ex [R, N, 3]`` (map frame), point masses ``m_pts [N]`` kg, slip scale ``vs`` m/s.

    The spring force is minus the gradient of the contact potential ``U_i = ½ m_i k φ_i²`` with
    ``φ = h(x, y) - q_z`` the vertical penetration of the bilinear surface (continuous, so the field is
    conservative even where the surface is steep); damping acts along the unit normal, and the normal
    load is clamped at zero (no adhesion), which only ever removes energy.

    Friction: the regularized Coulomb law (``bristle=None``), or, with ``bristle [R, N, 3]`` m (each
    point's tangential deflection, map frame) and the step ``dt`` s, static friction
    (:func:`stick_friction`).

    Returns ``f [R, N, 3]`` N, the penetration ``φ [R, N]`` m and the new bristle deflections (or None)."""
    h, k, d, mu, hx, hy, kx, ky = props
    phi = h - q[..., 2]
    inside = (phi > 0).to(q.dtype)
    if hx is None:  # vertical normal: the paper's simpler model (not passive on slopes, docs/physics.md)
        n = torch.zeros_like(q)
        n[..., 2] = 1.0
        stretch = torch.ones_like(phi)
    else:
        stretch = torch.sqrt(1.0 + hx * hx + hy * hy)  # |∇φ| = 1 / n_z
        n = torch.stack([-hx, -hy, torch.ones_like(hx)], -1) / stretch.unsqueeze(-1)
    vn = (qd * n).sum(-1)
    # spring k φ L and damping d L v_n along n: the damping scales with the stiffness along ∇φ (k L²) so
    # that a steep face is as well damped as flat ground (same damping ratio), not an elastic wall
    Nmag = m_pts * stretch * torch.relu(k * phi - d * vn) * inside  # [R, N] N, load along n
    # track surface velocity: u times the forward axis projected on the tangent plane (not
    # re-normalised: a face perpendicular to the forward axis, e.g. a wall, gets no drive along it)
    tv = ex - (ex * n).sum(-1, keepdim=True) * n
    slip = u.unsqueeze(-1) * tv - (qd - vn.unsqueeze(-1) * n)
    if bristle is None:
        smag = torch.sqrt((slip * slip).sum(-1) + SLIP_EPS * SLIP_EPS)
        ft_scale = mu * Nmag * torch.tanh(smag * (0.5 / vs)) / smag  # 2σ(x)-1 = tanh(x/2)
        ft = ft_scale.unsqueeze(-1) * slip
    else:
        ft, bristle = stick_friction(bristle, n, slip, k, d, mu, Nmag, m_pts, dt)
    f = Nmag.unsqueeze(-1) * n + ft
    if kx is not None:  # -∂U/∂(x, y) from the stiffness varying along the ground: -½ m φ² ∇k
        g = -0.5 * m_pts * phi * phi * inside
        f = f + torch.stack([g * kx, g * ky, torch.zeros_like(g)], -1)
    return f, phi, bristle


def stick_friction(bristle, n, slip, k, d, mu, Nmag, m_pts, dt: float):
    """Static (stick-slip) friction: a tangential spring-damper per contact point, capped at ``μ N``.

    Each point in contact carries a deflection ``z [R, N, 3]`` m of a bristle anchored on the ground
    (``friction_model="stick"``, docs/physics.md): kept in the current tangent plane, stretched by the slip
    ``s`` (m/s) over the step, it pulls with ``m (k z + d s)`` — the contact's own stiffness and damping per
    unit mass — while that is inside the friction circle (the point sticks: no creep); beyond it the force
    is ``μ N`` along it and the bristle yields to the elastic deflection of that force, ``μ N / (m k)`` along
    it, or less if it was stretched less. A point that leaves contact releases its bristle.

    Returns the friction force ``[R, N, 3]`` N and the new deflections ``[R, N, 3]`` m."""
    z = bristle - (bristle * n).sum(-1, keepdim=True) * n
    z = z + dt * slip
    m, kk, dd = m_pts.unsqueeze(-1), k.unsqueeze(-1), d.unsqueeze(-1)
    trial = m * (kk * z + dd * slip)
    size = torch.sqrt((trial * trial).sum(-1) + 1e-24)
    cap = mu * Nmag
    slide = (size > cap).unsqueeze(-1)
    ft = torch.where(slide, (cap / size).unsqueeze(-1) * trial, trial)
    # a sliding bristle keeps the elastic deflection of the friction force, |f| / (m k) along it, but never more
    # than it was stretched to (yielding stores no energy; at vanishing load it relaxes, as out of contact)
    stretched = torch.sqrt((z * z).sum(-1, keepdim=True) + 1e-30)
    kept = torch.minimum((cap / (m_pts * k)).unsqueeze(-1), stretched)
    z = torch.where(slide, (kept / size.unsqueeze(-1)) * trial, z)
    pushing = (Nmag > 0).unsqueeze(-1)
    return torch.where(pushing, ft, torch.zeros_like(ft)), torch.where(pushing, z, torch.zeros_like(z))
