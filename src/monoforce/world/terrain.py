"""Procedural off-road world: support and visible heights, properties and material per cell.

World frame: z up, centred on the origin; maps ``[S, S]`` follow
:class:`monoforce.geometry.GridSpec` (first index i along +x, second j along +y,
cell centres ``x_i = (i + 0.5) res − L/2``).

* ``support_height`` — where the support contact starts (rigid ground, rocks,
  logs, walls, the mud surface, the soil under vegetation).
* ``visible_height`` — what cameras and lidar see (top of grass and bushes,
  otherwise equal to the support).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
import torch.nn.functional as F

from ..errors import ConfigError, DataFormatError
from ..geometry import GridSpec
from ..data.heightmap import interpolate_holes
from .materials import (BUSH, GRASS, LOG, MATERIAL_NAMES, MUD, ROCK, SOIL, WALL, apply_property_ranges,
                        material_table)

SCENES = ("rigid", "vegetation", "mixed")


@dataclass(frozen=True)
class SceneConfig:
    """How much of each feature a scene has (at difficulty 0.5; densities per 100 m^2).

    Attributes:
        grass_cover: fraction of the area under grass, 0..1.
        bush_density: bushes per 100 m^2.
        mud_cover: fraction of the area that is mud.
        rock_density, log_density, wall_density: obstacles per 100 m^2.
        hill_amplitude: std of the rolling ground, m.
        ditches: number of ditches.
        grass_height: (min, max) visible height of grass above the support, m.
        slope: max planar slope of the whole world (rise over run) at difficulty 0.5.
        step_density: terraces (raised plateaus of firm ground with a step edge) per 100 m^2.
        step_height: (min, max) terrace step height, m, at difficulty 0.5.
        hidden_obstacles: rocks and logs lower than the grass they stand in stay under it (the grass
            top bulges over them; cameras see the bulge, lidar partly passes to the obstacle);
            False: every obstacle replaces the vegetation on its footprint.
    """

    grass_cover: float
    bush_density: float
    mud_cover: float
    rock_density: float
    log_density: float
    wall_density: float
    hill_amplitude: float
    ditches: int
    grass_height: tuple = (0.15, 0.6)
    slope: float = 0.06
    step_density: float = 0.0
    step_height: tuple = (0.1, 0.3)
    hidden_obstacles: bool = False


SCENE_CONFIGS = {
    # RELLIS-like: mostly rigid ground and obstacles, few flexible ones; steps, rocks and slopes
    # that a flat-ground assumption gets wrong.
    "rigid": SceneConfig(grass_cover=0.06, bush_density=0.1, mud_cover=0.03, rock_density=1.5,
                         log_density=0.2, wall_density=0.05, hill_amplitude=0.6, ditches=4,
                         grass_height=(0.1, 0.3), slope=0.15, step_density=0.5, step_height=(0.1, 0.3)),
    # RobinGas-like: much tall grass and bushes over firm soil — with relief under the vegetation
    # (slopes, ditches, rocks and logs hidden in the grass, soft mud).
    "vegetation": SceneConfig(grass_cover=0.55, bush_density=2.0, mud_cover=0.08, rock_density=1.0,
                              log_density=0.4, wall_density=0.01, hill_amplitude=1.0, ditches=8,
                              grass_height=(0.2, 0.8), slope=0.2, step_density=0.3, step_height=(0.1, 0.25),
                              hidden_obstacles=True),
    "mixed": SceneConfig(grass_cover=0.30, bush_density=1.0, mud_cover=0.07, rock_density=1.0,
                         log_density=0.15, wall_density=0.03, hill_amplitude=0.6, ditches=3,
                         grass_height=(0.15, 0.65), slope=0.10, step_density=0.2, step_height=(0.1, 0.25),
                         hidden_obstacles=True),
}


@dataclass
class World:
    """A generated world. All maps ``[S, S]`` torch tensors in the world frame (see module doc).

    Attributes:
        grid: the map grid (``GridSpec(resolution, size)``), centred on the world origin.
        support_height: m. visible_height: m (``>= support_height``).
        stiffness: s^-2, damping: s^-1 (per unit point mass), friction: μ — of the support contact.
        material: long class ids into ``material_names``.
        vegetation_stiffness: s^-2, vegetation_drag: s^-1 — the vegetation layer's own forces
            (not part of the support contact, not in the learned model).
        obstacles: list of dicts ``{"type", "x", "y", "size"}`` (steps, ditches, rocks, logs, walls,
            bushes; drives may aim at them).
    """

    grid: GridSpec
    support_height: torch.Tensor
    visible_height: torch.Tensor
    stiffness: torch.Tensor
    damping: torch.Tensor
    friction: torch.Tensor
    material: torch.Tensor
    vegetation_stiffness: torch.Tensor
    vegetation_drag: torch.Tensor
    scene: str = "mixed"
    seed: int = 0
    difficulty: float = 0.5
    obstacles: list = field(default_factory=list)
    material_names: tuple = MATERIAL_NAMES

    @property
    def resolution(self) -> float:
        return self.grid.resolution

    @property
    def size(self) -> int:
        return self.grid.size

    def maps(self) -> dict:
        """The six truth maps as numpy ``float32`` (material ``int64``), for ``write_truth``."""
        return {
            "support_height": self.support_height.numpy().astype("float32"),
            "visible_height": self.visible_height.numpy().astype("float32"),
            "stiffness": self.stiffness.numpy().astype("float32"),
            "damping": self.damping.numpy().astype("float32"),
            "friction": self.friction.numpy().astype("float32"),
            "material": self.material.numpy().astype("int64"),
        }

    def crop(self, size: int) -> "World":
        """The centred ``size x size`` cells of the world (same resolution, still origin-centred)."""
        if size > self.size or (self.size - size) % 2:
            raise ConfigError(f"crop size must be <= {self.size} with even margin, got {size}")
        a = (self.size - size) // 2
        sl = (slice(a, a + size), slice(a, a + size))
        kw = {n: getattr(self, n)[sl] for n in ("support_height", "visible_height", "stiffness", "damping",
                                                  "friction", "material", "vegetation_stiffness",
                                                  "vegetation_drag")}
        return replace(self, grid=GridSpec(self.resolution, size), **kw)

    def to_terrain(self, dtype=torch.float32, device=None):
        """A physics ``Terrain [1, S, S]`` of the **true support** (height, stiffness, damping, friction)."""
        from ..physics import Terrain

        f = lambda t: t.to(device=device, dtype=dtype)[None]  # noqa: E731
        return Terrain(f(self.support_height), stiffness=f(self.stiffness), damping=f(self.damping),
                       friction=f(self.friction), resolution=self.resolution)

    def lookup(self, name: str, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Bilinear value of map ``name`` at world ``x, y`` (m, any shape); edge-clamped."""
        return bilinear(getattr(self, name), self.grid, x, y)

    def cell_value(self, name: str, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Value of map ``name`` in the cell containing ``x, y`` (nearest, edge-clamped)."""
        i, j = self.grid.xy_to_cell(x, y)
        m = getattr(self, name)
        return m[i.clamp(0, self.size - 1), j.clamp(0, self.size - 1)]


# --------------------------------------------------------------------------------------------
# helpers

def bilinear(m: torch.Tensor, grid: GridSpec, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Bilinear interpolation of ``m [S, S]`` at ``x, y`` m (same shape), cell centres as nodes, clamped."""
    S = m.shape[-1]
    fi, fj = grid.xy_to_ij(x, y)
    fi = fi.clamp(0, S - 1)
    fj = fj.clamp(0, S - 1)
    i0 = fi.floor().clamp(max=S - 2)
    j0 = fj.floor().clamp(max=S - 2)
    a = (fi - i0).to(m.dtype)
    b = (fj - j0).to(m.dtype)
    idx = i0.long() * S + j0.long()
    flat = m.reshape(-1)
    h00 = flat[idx]
    h01 = flat[idx + 1]
    h10 = flat[idx + S]
    h11 = flat[idx + S + 1]
    return (h00 * (1 - b) + h01 * b) * (1 - a) + (h10 * (1 - b) + h11 * b) * a


def bevel(h: torch.Tensor) -> torch.Tensor:
    """3x3 mean of an obstacle height map ``[S, S]`` (edges rounded over one cell on each side)."""
    return F.avg_pool2d(F.pad(h[None, None], (1, 1, 1, 1), mode="replicate"), 3, 1)[0, 0]


def _dilate_labels(lab: torch.Tensor) -> torch.Tensor:
    """Each cell takes the largest label of its 3x3 neighbourhood (labels >= 0; -1 = none)."""
    return (F.max_pool2d(lab[None, None].float() + 1, 3, 1, 1)[0, 0] - 1).long()


def smooth_noise(gen: torch.Generator, size: int, cells: int) -> torch.Tensor:
    """Band-limited Gaussian noise ``[size, size]`` with about ``cells`` features per side, std ~1."""
    cells = max(int(cells), 1)
    coarse = torch.randn(1, 1, cells + 3, cells + 3, generator=gen)
    up = F.interpolate(coarse, scale_factor=size / cells, mode="bicubic", align_corners=False)[0, 0]
    off = int(round(1.5 * size / cells))
    out = up[off:off + size, off:off + size]
    if out.shape[0] < size:  # rounding of scale_factor
        out = F.pad(out[None, None], (0, size - out.shape[1], 0, size - out.shape[0]), mode="replicate")[0, 0]
    return out / out.std().clamp_min(1e-6)


def fractal_noise(gen: torch.Generator, size: int, cells: int, octaves: int = 4, gain: float = 0.5) -> torch.Tensor:
    """Sum of ``octaves`` :func:`smooth_noise` layers, each twice as fine and ``gain`` as strong; std ~1."""
    out = torch.zeros(size, size)
    amp = 1.0
    for o in range(octaves):
        c = cells * 2**o
        if c > size // 2:
            break
        out += amp * smooth_noise(gen, size, c)
        amp *= gain
    return out / out.std().clamp_min(1e-6)


def _uniform(gen, lo, hi, n=None):
    if n is None:
        return float(lo + (hi - lo) * torch.rand((), generator=gen))
    return lo + (hi - lo) * torch.rand(n, generator=gen)


def rasterize_mesh(path, grid: GridSpec) -> torch.Tensor:
    """Rasterise a triangle mesh (Wavefront OBJ, z up) to the top surface height at cell centres ``[S, S]`` m.

    The mesh is centred horizontally on the origin (its bounding-box centre) and shifted so the
    height at the origin is 0. Cells the mesh does not cover are filled from their neighbours.
    """
    import numpy as np

    from ..geometry.mesh import read_obj

    V, Fc = read_obj(path, what="support_mesh")
    centre = 0.5 * (V[:, :2].min(0) + V[:, :2].max(0))
    V[:, :2] -= centre
    S, res, L2 = grid.size, grid.resolution, grid.half_length
    tri = V[Fc]  # [T, 3, 3]
    hm = np.full(S * S, -np.inf)
    # candidate cells: each triangle's bounding box in cell indices, padded to the largest box
    lo = np.floor((tri[:, :, :2].min(1) + L2) / res - 0.5).astype(np.int64)
    hi = np.ceil((tri[:, :, :2].max(1) + L2) / res - 0.5).astype(np.int64)
    span = int(max((hi - lo).max() + 1, 1))
    oi, oj = np.meshgrid(np.arange(span), np.arange(span), indexing="ij")
    for s in range(0, len(tri), 4096):
        t = tri[s:s + 4096]
        ci = lo[s:s + 4096, 0, None] + oi.reshape(1, -1)
        cj = lo[s:s + 4096, 1, None] + oj.reshape(1, -1)
        px = (ci + 0.5) * res - L2
        py = (cj + 0.5) * res - L2
        (x0, y0, z0), (x1, y1, z1), (x2, y2, z2) = (t[:, k, :].T[:, :, None] for k in range(3))
        det = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
        ok_det = np.abs(det) > 1e-12
        det = np.where(ok_det, det, 1.0)
        l0 = ((y1 - y2) * (px - x2) + (x2 - x1) * (py - y2)) / det
        l1 = ((y2 - y0) * (px - x2) + (x0 - x2) * (py - y2)) / det
        l2 = 1 - l0 - l1
        inside = ok_det & (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9) & (ci >= 0) & (ci < S) & (cj >= 0) & (cj < S)
        z = l0 * z0 + l1 * z1 + l2 * z2
        np.maximum.at(hm, (ci * S + cj)[inside], z[inside])
    hm = torch.from_numpy(hm.reshape(S, S)).float()
    known = torch.isfinite(hm)
    if not bool(known.any()):
        raise DataFormatError(f"support_mesh: {path} does not overlap the {grid.length:.1f} m world")
    hm = interpolate_holes(hm, known)
    c = S // 2
    return hm - hm[c - 1:c + 1, c - 1:c + 1].mean()


# --------------------------------------------------------------------------------------------
# the generator

def make_world(scene: str = "mixed", seed: int = 0, difficulty: float = 0.5, size: int = 512,
               resolution: float = 0.1, support_mesh=None, config: SceneConfig | None = None,
               clear_radius: float = 0.0, threads: int | None = 1) -> World:
    """Generate a reproducible world (same arguments, same world).

    Args:
        scene: ``"rigid"`` (RELLIS-like, few flexible obstacles), ``"vegetation"`` (RobinGas-like:
            much tall grass and bushes) or ``"mixed"``.
        seed: random seed (a ``torch.Generator`` is seeded with it; nothing global is touched).
        difficulty: 0..1; scales hill amplitude, ditch depth, obstacle density and height, grass height.
        size: cells per side; resolution: m per cell (default 512 x 0.1 m = 51.2 m).
        support_mesh: optional path to an OBJ mesh (e.g. ``terrain-mesh/terrain.obj`` of the data sample)
            rasterised as the rigid ground shape instead of the procedural hills.
        config: override the scene's :class:`SceneConfig`.
        clear_radius: m; no rigid obstacle within this distance of the origin.
        threads: torch intra-op threads while generating (1 is fastest on a shared machine).
    """
    old = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        return _make_world(scene, seed, difficulty, size, resolution, support_mesh, config, clear_radius)
    finally:
        torch.set_num_threads(old)


@dataclass(frozen=True)
class _Recipe:
    """What every step of the world recipe reads: the scene, the grid and the one random stream.

    The steps draw from ``gen`` in recipe order, so the same seed gives the same world only while
    the steps keep their order and their draws.
    """

    cfg: SceneConfig
    grid: GridSpec
    gen: torch.Generator
    difficulty: float
    clear_radius: float
    X: torch.Tensor  # [S, S] m, cell-centre x
    Y: torch.Tensor  # [S, S] m, cell-centre y

    @property
    def S(self) -> int:
        return self.grid.size

    @property
    def L(self) -> float:
        return self.grid.length

    @property
    def dscale(self) -> float:
        """0.5 .. 1.5, 1 at the default difficulty: scales amplitudes, depths and densities."""
        return 0.5 + self.difficulty

    def feat(self, metres: float) -> int:
        """Features per side for a length scale of ``metres``."""
        return max(int(self.L / metres), 1)

    def uniform(self, lo, hi) -> float:
        return _uniform(self.gen, lo, hi)

    def count(self, n_per_100: float) -> int:
        """A Poisson number of features at ``n_per_100`` per 100 m^2 (scaled by the difficulty)."""
        return int(torch.poisson(torch.tensor(n_per_100 * self.dscale * (self.L * self.L / 100.0)), generator=self.gen))

    def place(self, n_per_100: float, min_r: float) -> list:
        """Random centres ``(x, y)`` m of a Poisson number of features; those closer than
        ``clear_radius + min_r`` to the origin are dropped (after drawing them)."""
        L, out = self.L, []
        for _ in range(self.count(n_per_100)):
            x, y = self.uniform(-L / 2, L / 2), self.uniform(-L / 2, L / 2)
            if math.hypot(x, y) >= self.clear_radius + min_r:
                out.append((x, y))
        return out

    def local_frame(self, cx: float, cy: float, a: float):
        """Cell coordinates ``u`` (along heading ``a``) and ``v`` (across) about ``(cx, cy)``, ``[S, S]`` m."""
        X, Y = self.X, self.Y
        return (X - cx) * math.cos(a) + (Y - cy) * math.sin(a), -(X - cx) * math.sin(a) + (Y - cy) * math.cos(a)


def _make_world(scene, seed, difficulty, size, resolution, support_mesh, config, clear_radius) -> World:
    """The world recipe, top to bottom (each step draws from the one generator, in this order)."""
    if scene not in SCENE_CONFIGS and config is None:
        raise ConfigError(f"scene must be one of {SCENES}, got {scene!r}")
    if not (0.0 <= difficulty <= 1.0):
        raise ConfigError(f"difficulty must be in [0, 1], got {difficulty}")
    grid = GridSpec(resolution, size)
    X, Y = grid.meshgrid()
    r = _Recipe(config or SCENE_CONFIGS[scene], grid, torch.Generator().manual_seed(int(seed)),
                difficulty, clear_radius, X, Y)
    obstacles = []  # dicts {"type", "x", "y", "size", ...}, appended by the steps
    # rigid ground: hills and a slope (or a mesh), roughness, terraces, ditches; origin at z ~ 0
    ground = _ground_shape(r, support_mesh)
    ground = _add_terraces(r, ground, obstacles)
    ground, ditch_mask = _add_ditches(r, ground, obstacles)
    ground = ground - ground[size // 2 - 1:size // 2 + 1, size // 2 - 1:size // 2 + 1].mean()
    # surface materials and vegetation
    material = torch.full((size, size), SOIL, dtype=torch.long)
    material[_mud(r, ground, ditch_mask)] = MUD
    grass_h = _grass(r, material)
    visible = _add_bushes(r, ground, ground + grass_h, material, obstacles)
    # rigid obstacles, then the layers the contact and the sensors meet
    obst_h, obst_m = _rigid_obstacles(r, obstacles)
    support, visible, material, support_material = _stack_layers(r, ground, visible, material, grass_h,
                                                                 obst_h, obst_m)
    props = _properties(r, support_material, material)
    return World(grid=grid, support_height=support.contiguous(), visible_height=visible.contiguous(),
                 material=material.contiguous(), scene=scene, seed=int(seed), difficulty=float(difficulty),
                 obstacles=obstacles, **props)


def _ground_shape(r: _Recipe, support_mesh) -> torch.Tensor:
    """Rolling hills and a planar slope (or the rasterised ``support_mesh``) plus small roughness ``[S, S]`` m."""
    if support_mesh is not None:
        ground = rasterize_mesh(support_mesh, r.grid)
    else:
        ground = r.cfg.hill_amplitude * r.dscale * fractal_noise(r.gen, r.S, r.feat(16.0), octaves=4, gain=0.45)
        ang = r.uniform(0, 2 * math.pi)
        slope = r.uniform(0.0, r.cfg.slope) * r.dscale
        ground = ground + slope * (math.cos(ang) * r.X + math.sin(ang) * r.Y)
    return ground + 0.015 * fractal_noise(r.gen, r.S, r.feat(0.8), octaves=2)


def _add_terraces(r: _Recipe, ground, obstacles) -> torch.Tensor:
    """Raised plateaus of firm ground whose edge is a step (about 10 cm wide transition)."""
    L = r.L
    for _ in range(r.count(r.cfg.step_density) if r.cfg.step_density > 0 else 0):
        cx, cy = r.uniform(-L / 2, L / 2), r.uniform(-L / 2, L / 2)
        a = r.uniform(0, math.pi)
        length, depth = r.uniform(4.0, 12.0), r.uniform(3.0, 8.0)
        h = r.uniform(*r.cfg.step_height) * r.dscale
        u, v = r.local_frame(cx, cy, a)
        ground = ground + h * torch.sigmoid((length / 2 - u.abs()) / 0.03) * torch.sigmoid((depth / 2 - v.abs()) / 0.03)
        if math.hypot(cx, cy) >= r.clear_radius + depth / 2:
            obstacles.append({"type": "step", "x": cx, "y": cy, "size": depth / 2, "height": h, "angle": a})
    return ground


def _add_ditches(r: _Recipe, ground, obstacles):
    """Long Gaussian-profile ditches; returns the ground and the ditch mask ``[S, S]`` 0..1."""
    L = r.L
    ditch_mask = torch.zeros(r.S, r.S)
    for _ in range(int(round(r.cfg.ditches * r.dscale))):
        cx, cy = r.uniform(-L / 2.5, L / 2.5), r.uniform(-L / 2.5, L / 2.5)
        a = r.uniform(0, math.pi)
        length, width = r.uniform(8.0, 20.0), r.uniform(0.6, 1.4)
        depth = r.uniform(0.25, 0.5) * r.dscale
        u, v = r.local_frame(cx, cy, a)
        prof = torch.exp(-(v / width) ** 2) * torch.sigmoid((length / 2 - u.abs()) / 0.8)
        ground = ground - depth * prof
        ditch_mask = torch.maximum(ditch_mask, prof)
        obstacles.append({"type": "ditch", "x": cx, "y": cy, "size": width, "height": -depth, "angle": a})
    return ground, ditch_mask


def _mud(r: _Recipe, ground, ditch_mask) -> torch.Tensor:
    """Soft patches ``[S, S] bool``, preferably in ditches and hollows (below the 4 m local mean)."""
    local = F.avg_pool2d(F.pad(ground[None, None], (20, 20, 20, 20), mode="replicate"), 41, 1)[0, 0]
    mud_score = smooth_noise(r.gen, r.S, r.feat(6.0)) + 1.5 * ditch_mask - 2.0 * (ground - local)
    return mud_score > torch.quantile(mud_score.flatten()[::7], 1 - min(r.cfg.mud_cover * r.dscale, 0.5))


def _grass(r: _Recipe, material) -> torch.Tensor:
    """Large grass patches off the mud: height above the support ``[S, S]`` m (smooth variation times
    per-cell blades); marks ``material`` GRASS where it is over 3 cm."""
    g_lo, g_hi = r.cfg.grass_height
    g_hi = g_lo + (g_hi - g_lo) * (0.6 + 0.8 * r.difficulty)
    grass_score = fractal_noise(r.gen, r.S, r.feat(10.0), octaves=3)
    thr = torch.quantile(grass_score.flatten()[::7], 1 - min(r.cfg.grass_cover, 0.95))
    edge = ((grass_score - thr) / 0.4).clamp(0, 1)  # ramps up from the patch border
    grass = (edge > 0) & (material != MUD)
    hvar = torch.sigmoid(1.5 * smooth_noise(r.gen, r.S, r.feat(3.0)))
    blades = torch.rand(r.S, r.S, generator=r.gen)
    grass_h = (g_lo + (g_hi - g_lo) * hvar) * (0.3 + 0.7 * edge) * (0.8 + 0.4 * blades)
    grass_h = torch.where(grass, grass_h, torch.zeros_like(grass_h))
    material[grass & (grass_h > 0.03)] = GRASS
    return grass_h


def _add_bushes(r: _Recipe, ground, visible, material, obstacles) -> torch.Tensor:
    """Lumpy domes of vegetation over the ground: the new visible height; marks ``material`` BUSH."""
    lumps = smooth_noise(r.gen, r.S, r.feat(0.6))
    for x, y in r.place(r.cfg.bush_density, 0.0):
        R = r.uniform(0.4, 1.4)
        h = r.uniform(0.5, 1.2) * (0.8 + 0.4 * r.difficulty)
        r2 = ((r.X - x) ** 2 + (r.Y - y) ** 2) / R**2
        dome = h * torch.sqrt((1 - r2).clamp_min(0)) * (1 + 0.15 * lumps)
        top = ground + dome
        m = (dome > 0.1) & (top > visible)
        visible = torch.where(m, top, visible)
        material[m] = BUSH
        obstacles.append({"type": "bush", "x": x, "y": y, "size": R})
    return visible


def _rigid_obstacles(r: _Recipe, obstacles):
    """Rocks, logs and walls: their height above the ground ``[S, S]`` m (the tallest where they overlap)
    and material ``[S, S] long`` (-1 = none), edges bevelled."""
    obst_h = torch.zeros(r.S, r.S)
    obst_m = torch.full((r.S, r.S), -1, dtype=torch.long)

    def add(prof, mat):
        nonlocal obst_h
        m = prof > obst_h
        obst_h = torch.where(m, prof, obst_h)
        obst_m[m & (prof > 0.03)] = mat

    rough = fractal_noise(r.gen, r.S, r.feat(0.5), octaves=2)
    for x, y in r.place(r.cfg.rock_density, 1.0):
        add(_rock(r, x, y, rough, obstacles), ROCK)
    for x, y in r.place(r.cfg.log_density, 2.0):
        add(_log(r, x, y, obstacles), LOG)
    for x, y in r.place(r.cfg.wall_density, 3.0):
        add(_wall(r, x, y, obstacles), WALL)
    # [choice] bevel obstacle edges over one cell (3x3 mean): a 1 m cliff within one 0.1 m bilinear
    # cell lets a point at 1 m/s pass the face before the contact stops it and get launched by the
    # top's full-depth penetration; with a 0.3 m ramp the robot rears up and stops as a real one does.
    obst_h = bevel(obst_h)
    return obst_h, torch.where((obst_m < 0) & (obst_h > 0.03), _dilate_labels(obst_m), obst_m)


def _rock(r: _Recipe, x, y, rough, obstacles) -> torch.Tensor:
    """A rough elliptic dome ``[S, S]`` m."""
    rx, ry = r.uniform(0.25, 0.9), r.uniform(0.25, 0.9)
    h = r.uniform(0.15, 0.7) * r.dscale
    u, v = r.local_frame(x, y, r.uniform(0, math.pi))
    r2 = (u / rx) ** 2 + (v / ry) ** 2
    obstacles.append({"type": "rock", "x": x, "y": y, "size": max(rx, ry), "height": h})
    return (h * torch.sqrt((1 - r2).clamp_min(0)) ** 0.7 * (1 + 0.12 * rough)).clamp_min(0)


def _log(r: _Recipe, x, y, obstacles) -> torch.Tensor:
    """A lying cylinder ``[S, S]`` m (top of the circle of radius r over the ground)."""
    length, rad = r.uniform(2.0, 6.0), r.uniform(0.12, 0.3) * (0.7 + 0.6 * r.difficulty)
    a = r.uniform(0, math.pi)
    u, v = r.local_frame(x, y, a)
    prof = torch.where(u.abs() < length / 2, rad + torch.sqrt((rad * rad - v * v).clamp_min(0)), torch.zeros_like(u))
    obstacles.append({"type": "log", "x": x, "y": y, "size": length / 2, "height": 2 * rad, "angle": a})
    return torch.where(v.abs() < rad, prof, torch.zeros_like(prof))


def _wall(r: _Recipe, x, y, obstacles) -> torch.Tensor:
    """A box wall ``[S, S]`` m."""
    length, thick = r.uniform(3.0, 10.0), r.uniform(0.4, 0.6)
    h = r.uniform(0.8, 2.0)
    a = r.uniform(0, math.pi)
    u, v = r.local_frame(x, y, a)
    obstacles.append({"type": "wall", "x": x, "y": y, "size": length / 2, "height": h, "angle": a})
    return torch.where((u.abs() < length / 2) & (v.abs() < thick / 2), torch.full_like(u, h), torch.zeros_like(u))


def _stack_layers(r: _Recipe, ground, visible, material, grass_h, obst_h, obst_m):
    """Put the obstacles on the ground: support height, visible height, visible material and the
    material the support contact meets (``support_material``), all ``[S, S]``."""
    solid = obst_m >= 0
    support = ground + obst_h
    hidden = torch.zeros_like(solid)
    if r.cfg.hidden_obstacles:
        # a rock or log lower than the grass it stands in stays under it: the support is the obstacle
        # (rigid, its own properties), the grass grows over it thinner (the top bulges by half the
        # obstacle's height), so the camera sees a bump in the grass and the lidar partly reaches the
        # obstacle; taller obstacles stick out as before
        hidden = solid & (material == GRASS) & (obst_h + 0.05 < grass_h) & ((obst_m == ROCK) | (obst_m == LOG))
        visible = torch.where(hidden, torch.maximum(visible + 0.5 * obst_h, support + 0.05), visible)
    # obstacles override vegetation on their footprint (visible = support there), unless hidden
    visible = torch.where(solid & ~hidden, support, torch.maximum(visible, support))
    support_material = torch.where(solid, obst_m, material)  # what the robot's contact meets
    material = torch.where(solid & ~hidden, obst_m, material)
    veg = (material == GRASS) | (material == BUSH)
    visible = torch.where(veg, visible, support)  # only vegetation is above the support
    return support, visible, material, support_material


def _properties(r: _Recipe, support_material, material) -> dict:
    """Physical properties per cell from the material tables, with mild spatial variation, clipped into
    the physics ranges: the World's stiffness, damping, friction and vegetation fields."""
    var = 1.0 + 0.1 * smooth_noise(r.gen, r.S, r.feat(4.0)).clamp(-2, 2)
    k = material_table("stiffness")[support_material] * var
    d = material_table("damping")[support_material] * var.sqrt()
    mu = (material_table("friction")[support_material] + 0.04 * smooth_noise(r.gen, r.S, r.feat(5.0)).clamp(-2, 2))
    ranges = apply_property_ranges()
    for name, t in (("stiffness", k), ("damping", d), ("friction", mu)):
        if name in ranges:
            lo, hi = ranges[name]
            t.clamp_(float(lo), float(hi))
    mu.clamp_(min=0.05)  # a world's ground is never frictionless (the upper bound is the range's)
    return dict(stiffness=k.contiguous(), damping=d.contiguous(), friction=mu.contiguous(),
                vegetation_stiffness=material_table("vegetation_stiffness")[material],
                vegetation_drag=material_table("vegetation_drag")[material])


def uniform_world(material: int = SOIL, size: int = 128, resolution: float = 0.1, vegetation_height: float = 0.5,
                  height: float = 0.0, seed: int = 0) -> World:
    """A flat world of one material (for tests and demos). Grass/bush get ``vegetation_height`` m
    (with +-20% per-cell blade jitter) above the flat support."""
    grid = GridSpec(resolution, size)
    gen = torch.Generator().manual_seed(int(seed))
    sup = torch.full((size, size), float(height))
    mat = torch.full((size, size), int(material), dtype=torch.long)
    vis = sup.clone()
    if material in (GRASS, BUSH):
        vis = sup + vegetation_height * (0.8 + 0.4 * torch.rand(size, size, generator=gen))
    f = lambda name: material_table(name)[mat].contiguous()  # noqa: E731
    return World(grid, sup, vis, f("stiffness"), f("damping"), f("friction"), mat, f("vegetation_stiffness"),
                 f("vegetation_drag"), scene="uniform", seed=int(seed), difficulty=0.0)


def add_box(world: World, x0: float, x1: float, y0: float, y1: float, height: float, material: int = WALL) -> World:
    """A copy of ``world`` with a rigid box (wall, rock block) of ``height`` m above the ground on [x0,x1]x[y0,y1] m
    (edges bevelled over one cell, see :func:`bevel`)."""
    X, Y = world.grid.meshgrid()
    box = ((X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)).float() * height
    box = bevel(box)  # same one-cell bevel as make_world's obstacles
    inside = box > 0.03
    sup = world.support_height + box
    mat = torch.where(inside, torch.full_like(world.material, material), world.material)
    tab = lambda name, old: torch.where(inside, material_table(name)[material], old)  # noqa: E731
    return replace(world, support_height=sup, visible_height=torch.where(inside, sup, world.visible_height), material=mat,
                   stiffness=tab("stiffness", world.stiffness), damping=tab("damping", world.damping),
                   friction=tab("friction", world.friction),
                   vegetation_stiffness=tab("vegetation_stiffness", world.vegetation_stiffness),
                   vegetation_drag=tab("vegetation_drag", world.vegetation_drag),
                   obstacles=list(world.obstacles) + [{"type": "box", "x": 0.5 * (x0 + x1), "y": 0.5 * (y0 + y1),
                                                       "size": 0.5 * max(x1 - x0, y1 - y0), "height": height}])
