"""World generation: reproducibility, layer consistency, property ranges, mesh rasterisation."""
import numpy as np
import pytest
import torch

from monoforce.world import MATERIAL_NAMES, make_world, rasterize_mesh, uniform_world
from monoforce.world.materials import BUSH, GRASS, LOG, MUD, ROCK, SOIL, WALL, material_table
from monoforce.geometry import GridSpec
from monoforce.errors import ConfigError

MAPS = ("support_height", "visible_height", "stiffness", "damping", "friction", "material")


@pytest.fixture(scope="module")
def worlds():
    return {s: make_world(s, seed=7, size=192) for s in ("rigid", "vegetation", "mixed")}


def test_same_seed_same_world_different_seed_different():
    a = make_world("mixed", seed=3, size=128)
    b = make_world("mixed", seed=3, size=128)
    c = make_world("mixed", seed=4, size=128)
    for name in MAPS:
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert not torch.equal(a.support_height, c.support_height)
    assert not torch.equal(a.material, c.material)


def test_support_below_visible_and_vegetation_above_support(worlds):
    for scene, w in worlds.items():
        gap = w.visible_height - w.support_height
        assert bool((gap >= 0).all()), scene
        veg = (w.material == GRASS) | (w.material == BUSH)
        assert bool((gap[veg] > 0).all()), scene
        assert float(gap[~veg].abs().max()) == 0.0, scene  # only vegetation stands above the support
        for name in MAPS:
            assert bool(torch.isfinite(getattr(w, name).float()).all())


def test_scenes_differ_in_vegetation_and_obstacles(worlds):
    frac = {s: {m: float((w.material == m).float().mean()) for m in range(len(MATERIAL_NAMES))} for s, w in worlds.items()}
    veg = {s: frac[s][GRASS] + frac[s][BUSH] for s in frac}
    rigid = {s: frac[s][ROCK] + frac[s][LOG] + frac[s][WALL] for s in frac}
    assert veg["vegetation"] > veg["mixed"] > veg["rigid"]
    assert rigid["rigid"] > rigid["vegetation"]
    assert frac["vegetation"][GRASS] > 0.3
    assert all(frac[s][SOIL] > 0 for s in frac)
    assert any(frac[s][MUD] > 0 for s in frac)


def test_properties_follow_materials_and_physics_ranges(worlds):
    from monoforce.physics import PROPERTY_RANGES

    w = worlds["mixed"]
    for name in ("stiffness", "damping", "friction"):
        lo, hi = PROPERTY_RANGES[name]
        m = getattr(w, name)
        assert float(m.min()) >= lo and float(m.max()) <= hi, name
    mud, rock = w.material == MUD, w.material == ROCK
    assert float(w.stiffness[mud].mean()) < 0.3 * float(w.stiffness[rock].mean())
    assert float(w.friction[mud].mean()) < float(w.friction[w.material == SOIL].mean())
    veg = (w.material == GRASS) | (w.material == BUSH)
    assert bool((w.vegetation_stiffness[veg] > 0).all()) and bool((w.vegetation_stiffness[~veg] == 0).all())


def test_difficulty_makes_rougher_terrain():
    easy = make_world("rigid", seed=1, size=192, difficulty=0.0)
    hard = make_world("rigid", seed=1, size=192, difficulty=1.0)
    assert float(hard.support_height.std()) > float(easy.support_height.std())
    assert int((hard.material == ROCK).sum()) > int((easy.material == ROCK).sum())


def test_bad_scene_and_difficulty_raise():
    with pytest.raises(ConfigError, match="scene"):
        make_world("forest")
    with pytest.raises(ConfigError, match="difficulty"):
        make_world("mixed", difficulty=2.0)


def test_mesh_rasterisation_of_a_tilted_plane(tmp_path):
    # a 10 m square plane z = 0.1 x + 0.2 y + 1, as two triangles; cell centres must be exact
    p = tmp_path / "plane.obj"
    z = lambda x, y: 0.1 * x + 0.2 * y + 1  # noqa: E731
    corners = [(-5, -5), (5, -5), (5, 5), (-5, 5)]
    p.write_text("".join(f"v {x} {y} {z(x, y)}\n" for x, y in corners) + "f 1 2 3\nf 1 3 4\n")
    grid = GridSpec(0.1, 64)
    h = rasterize_mesh(p, grid)
    X, Y = grid.meshgrid()
    want = 0.1 * X + 0.2 * Y
    want = want - want[31:33, 31:33].mean()
    assert torch.allclose(h, want, atol=1e-4)
    w = make_world("mixed", seed=0, size=64, support_mesh=p)
    assert float(w.support_height.std()) > 0.1


def test_uniform_world_helper():
    g = uniform_world(GRASS, size=32, vegetation_height=0.4)
    assert float((g.visible_height - g.support_height).min()) > 0.3
    s = uniform_world(SOIL, size=32)
    assert torch.equal(s.visible_height, s.support_height)


def test_terraces_are_firm_steps_along_the_ground():
    import math

    w = make_world("rigid", seed=7, size=320)
    steps = [o for o in w.obstacles if o["type"] == "step"]
    checked = 0
    for o in steps:
        a, d = o["angle"], o["size"]  # d: half the plateau depth, i.e. its long edge
        nx, ny = -math.sin(a), math.cos(a)  # across the edge
        pts = torch.tensor([[o["x"] + (d - 0.3) * nx, o["y"] + (d - 0.3) * ny],
                            [o["x"] + (d + 0.3) * nx, o["y"] + (d + 0.3) * ny]])
        if not bool(w.grid.contains(pts[:, 0], pts[:, 1]).all()):
            continue
        h = w.lookup("support_height", pts[:, 0], pts[:, 1])
        # across the edge the support rises by the step height (hills and slope change it a little over 0.6 m)
        assert float(h[0] - h[1]) > 0.6 * o["height"] - 0.05, o
        checked += 1
    assert checked >= 1, steps


def test_hidden_obstacles_support_the_robot_under_non_supporting_grass():
    w = make_world("vegetation", seed=3, size=256)
    k_rock = float(material_table("stiffness")[ROCK])
    hidden = (w.material == GRASS) & (w.stiffness > 0.8 * k_rock)  # grass on top, rock's contact below
    assert int(hidden.sum()) > 0, "some rocks/logs are hidden in the grass"
    gap = (w.visible_height - w.support_height)[hidden]
    assert float(gap.min()) > 0.0  # the grass still stands above them (vegetation layer, not support)
    assert bool((w.vegetation_stiffness[hidden] > 0).all())
    # without hidden obstacles every rock replaces the grass
    from dataclasses import replace

    from monoforce.world.terrain import SCENE_CONFIGS

    plain = make_world("vegetation", seed=3, size=256, config=replace(SCENE_CONFIGS["vegetation"], hidden_obstacles=False))
    assert int(((plain.material == GRASS) & (plain.stiffness > 0.8 * k_rock)).sum()) == 0
