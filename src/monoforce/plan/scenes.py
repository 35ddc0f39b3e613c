"""Small built-in planning scenes (terrain + start + goal), for the CLI, tests and benchmarks.

Each scene is a single-map :class:`monoforce.Terrain` (support height and
properties) plus, for vegetation, the *visible* height (vegetation tops,
what a geometric heightmap would report) and a drag force that the true
simulation applies inside the vegetation (the planner's model does not have
it). Heights in m, map frame, ``GridSpec`` convention (first index along +x).

Scenes: ``flat``, ``wall_gap`` (a 0.6 m high, 0.4 m thick wall across the
route with a 1.6 m gap off the straight line), ``rocks`` (boulders on and
around the straight line), ``ridge`` (a 0.8 m ridge with 30 deg flanks on the
straight line, flat detour), ``high_step`` (a 0.35 m step up across the whole
map), ``vegetation`` (a 0.5 m tall soft patch across the route: support at
ground level, visible height 0.5 m, viscous drag), ``rocks_vegetation``
(both). :func:`scene_from_world` cuts a problem out of the synthetic world
(``monoforce.world.make_world``).

The names differ from those of ``monoforce simulate``'s scenes
(:mod:`monoforce.physics.scenes`: ``slope`` a 15 deg ramp, ``step`` a 0.1 m
step, ``wall`` a 0.6 m ledge): one name, one terrain. ``flat`` is flat in both.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..errors import ConfigError
from ..geometry.grid import GridSpec

SCENES = ("flat", "wall_gap", "rocks", "ridge", "high_step", "vegetation", "rocks_vegetation")
#: shortest side of a built-in scene, m
MIN_SCENE_LENGTH = 4.0
#: former names of planning scenes, which ``monoforce simulate`` uses for other terrains
RENAMED = {"wall": "wall_gap", "slope": "ridge", "step": "high_step"}


@dataclass
class PlanScene:
    """A planning problem.

    Attributes:
        name: scene name.
        terrain: the true support terrain (batch 1).
        visible_height: ``[H, W]`` m, what a geometric map sees (= support except in vegetation).
        vegetation: ``[H, W]`` bool mask.
        start: (x m, y m, yaw rad).
        goal: (x m, y m).
        drag: vegetation drag coefficient, s^-1 per kg of point mass (force ``-drag m_i v_i`` on points inside).
    """

    name: str
    terrain: object
    visible_height: torch.Tensor
    vegetation: torch.Tensor
    start: tuple
    goal: tuple
    drag: float = 0.0
    extras: dict = field(default_factory=dict)
    world: object = None  # the monoforce.world.World this scene was cut from, if any

    @property
    def grid(self) -> GridSpec:
        return self.terrain.grid

    def visible_terrain(self):
        """The terrain a planner sees from geometry alone (vegetation tops as rigid support)."""
        return self.terrain.replace(height=self.visible_height[None].to(self.terrain.height))

    def external_force(self, robot):
        """Vegetation forces for ``simulate(external_force=...)`` on ``robot``: for world scenes
        ``monoforce.world.vegetation_force``; for the built-in ones ``-drag m_i v_i`` on points inside
        the vegetation (below the visible height). ``None`` when the scene has no vegetation."""
        if self.world is not None:
            from ..world import vegetation_force

            return vegetation_force(self.world, robot, dtype=self.terrain.dtype)
        point_masses = robot.point_masses
        if self.drag <= 0 or not bool(self.vegetation.any()):
            return None
        grid, veg, vis = self.grid, self.vegetation, self.visible_height
        drag = self.drag

        def force(q, qd, t):
            i, j = grid.xy_to_cell(q[..., 0].detach(), q[..., 1].detach())
            ok = (i >= 0) & (i < grid.size) & (j >= 0) & (j < grid.size)
            ii, jj = i.clamp(0, grid.size - 1), j.clamp(0, grid.size - 1)
            inside = ok & veg.to(q.device)[ii, jj] & (q[..., 2] < vis.to(q)[ii, jj])
            m = point_masses.to(q)
            return -drag * m[..., None] * qd * inside[..., None].to(q.dtype)

        return force


def scene_from_world(scene: str = "rigid", seed: int = 0, size: int = 96, difficulty: float = 0.5,
                     resolution: float = 0.1) -> PlanScene:
    """A planning problem on ``monoforce.world.make_world(scene, seed)`` (support, visible height, materials).

    Start and goal are placed near ``x = -/+ (L/2 - 1.2)`` at the ``y`` (within +-1.5 m) where the
    support is flattest, so neither sits on a rock; the route between them crosses whatever the
    world put there.
    """
    from ..physics import Terrain
    from ..world import make_world

    w = make_world(scene, seed=seed, difficulty=difficulty, size=size, resolution=resolution)
    grid = w.grid
    h = w.support_height
    gx = torch.zeros_like(h)
    gx[1:-1] = (h[2:] - h[:-2]).abs()
    gx[:, 1:-1] = torch.maximum(gx[:, 1:-1], (h[:, 2:] - h[:, :-2]).abs())
    L = grid.half_length

    def flattest(x):
        ys = torch.linspace(-1.5, 1.5, 13)
        i, _ = grid.xy_to_cell(torch.tensor(x), torch.tensor(0.0))
        best, by = None, 0.0
        for y in ys.tolist():
            _, j = grid.xy_to_cell(torch.tensor(x), torch.tensor(y))
            r = 6
            patch = gx[max(0, int(i) - r):int(i) + r, max(0, int(j) - r):int(j) + r]
            rough = float(patch.max()) + 0.02 * abs(y) + float(((w.visible_height - h)[int(i), int(j)]).clamp_min(0))
            if best is None or rough < best:
                best, by = rough, y
        return by

    sx, gxg = -L + 1.2, L - 1.2
    start = (sx, flattest(sx), 0.0)
    goal = (gxg, flattest(gxg))
    terrain = Terrain(h[None], w.stiffness[None], w.damping[None], w.friction[None], resolution)
    veg = (w.visible_height - h) > 0.02
    return PlanScene(f"world-{scene}-{seed}", terrain, w.visible_height.clone(), veg, start, goal, 0.0, world=w)


def make_scene(name: str = "wall_gap", size: int = 96, resolution: float = 0.1, dtype=torch.float32, seed: int = 0) -> PlanScene:
    """Build a built-in scene on a ``size x size`` grid (default 9.6 m), start at the origin's left."""
    from ..physics import Terrain

    if name in RENAMED:
        raise ConfigError(f"planning scene {name!r} is now {RENAMED[name]!r} ({name!r} names another terrain in "
                          f"`monoforce simulate`); expected one of {list(SCENES)}")
    if name not in SCENES:
        raise ConfigError(f"unknown scene {name!r}; expected one of {list(SCENES)}")
    grid = GridSpec(resolution, size)
    X, Y = grid.meshgrid(dtype=dtype)
    L = grid.half_length
    if 2 * L < MIN_SCENE_LENGTH:
        raise ConfigError(f"a built-in planning scene needs at least {MIN_SCENE_LENGTH:g} m per side (start and goal "
                          f"1.2 m inside the edges, obstacles between them), got {size} cells x {resolution} m = "
                          f"{2 * L:g} m")
    h = torch.zeros(size, size, dtype=dtype)
    stiff = torch.full_like(h, 3000.0)
    damp = torch.full_like(h, 50.0)
    fric = torch.full_like(h, 0.8)
    veg = torch.zeros(size, size, dtype=torch.bool)
    start = (-L + 1.2, 0.0, 0.0)
    goal = (L - 1.2, 0.0)
    drag = 0.0
    gen = torch.Generator().manual_seed(seed)
    if name == "wall_gap":
        # wall across x = 0 from y = -L to y = +0.4 and from y = 2.0 to L: the gap is at y in (0.4, 2.0)
        wall = (X.abs() < 0.2) & ((Y < 0.4) | (Y > 2.0))
        h = torch.where(wall, torch.full_like(h, 0.6), h)
    elif name == "ridge":
        # a ridge on the straight line: 30 deg flanks, 0.8 m high; flat detour beyond |y| > 2
        ridge = torch.relu(0.8 - (X.abs() * math.tan(math.radians(30.0))))
        h = torch.where(Y.abs() < 1.6, ridge, h)
    elif name == "high_step":
        h = torch.where(X > 0.0, torch.full_like(h, 0.35), h)
    if name in ("rocks", "rocks_vegetation"):
        centres = [(-0.8, 0.0, 0.45), (0.6, -0.5, 0.4), (0.4, 0.7, 0.35), (1.6, 0.1, 0.4)]
        for _ in range(4 if L > 2.5 else 0):  # extra random rocks where the map leaves room
            cx = float(torch.empty(()).uniform_(-L + 2.5, L - 2.5, generator=gen))
            cy = float(torch.empty(()).uniform_(-L + 1.0, L - 1.0, generator=gen))
            if abs(cx - start[0]) + abs(cy) > 1.5:
                centres.append((cx, cy, 0.35))
        for cx, cy, r in centres:
            d2 = (X - cx) ** 2 + (Y - cy) ** 2
            rock = r * torch.sqrt(torch.relu(1.0 - d2 / r**2)) * 1.6
            h = torch.maximum(h, rock)
    visible = h.clone()
    if name in ("vegetation", "rocks_vegetation"):
        x0 = -0.5 if name == "vegetation" else -2.3
        veg = (X > x0) & (X < x0 + 1.2) & (Y.abs() < 3.0)
        visible = torch.where(veg, h + 0.5, visible)
        stiff = torch.where(veg, torch.full_like(h, 1500.0), stiff)
        fric = torch.where(veg, torch.full_like(h, 0.6), fric)
        drag = 2.0
    terrain = Terrain(h[None], stiff[None], damp[None], fric[None], resolution)
    return PlanScene(name, terrain, visible, veg, start, goal, drag)
