"""Fig. 6 machinery: the true physics is blocked by the wall; a model that predicts flat ground is not."""
import math

import pytest
import torch

from monoforce import Robot, Terrain
from monoforce.evaluate.ood import add_wall, wall_case
from monoforce.geometry import GridSpec


class FlatModel:
    """Stand-in for a model trained without geometry: it sees no wall."""

    grid = GridSpec()

    def predict_terrain(self, batch):
        z = torch.zeros(1, 128, 128)
        return {"height_geom": z, "height_diff": z, "height_terrain": z - 0.25, "stiffness": z + 2000,
                "damping": z + 60, "friction": z + 0.8}

    def terrain(self, m):
        return Terrain(m["height_terrain"], stiffness=m["stiffness"], damping=m["damping"], friction=m["friction"])


def test_add_wall_is_rigid_and_visible():
    from monoforce.world.terrain import make_world

    base = make_world("vegetation", seed=3, size=128)
    w = add_wall(base, 2.0, 0.0, height=1.0)
    i, j = w.grid.xy_to_cell(torch.tensor(2.0), torch.tensor(0.0))
    assert torch.isclose(w.support_height[i, j], w.visible_height[i, j])
    assert w.support_height[i, j] > base.support_height[i, j] + 0.8  # 1 m above the ground it stands on
    assert torch.equal(w.support_height[i - 10, j], base.support_height[i - 10, j])  # nothing else changes
    assert w.vegetation_drag[i, j] == 0


def test_wall_blocks_the_truth_but_not_a_flat_prediction(tmp_path):
    res = wall_case({"flat": FlatModel()}, Robot.preset("marv"), tmp_path / "ood.png", (48, 80), seconds=6.0)
    assert res["truth"]["blocked"]
    assert not res["flat"]["blocked"]
    assert (tmp_path / "ood.png").exists()


def test_the_wall_height_each_source_predicts_is_measured_over_the_walls_cells(tmp_path):
    """``wall_height_m``: the truth's map stands the wall's 1.2 m above the ground over its cells; a flat
    prediction 0.25 m below the base stands near the ground, so it does not predict the wall."""
    res = wall_case({"flat": FlatModel()}, Robot.preset("marv"), tmp_path / "ood.png", (48, 80), seconds=2.0)
    assert res["truth"]["wall_height_m"] == pytest.approx(1.2, abs=0.05) and res["truth"]["wall_seen"]
    assert abs(res["flat"]["wall_height_m"]) < 0.3 and not res["flat"]["wall_seen"]


def test_wall_height_above_ground_reads_the_map_in_the_world_frame():
    from monoforce.evaluate.ood import wall_height_above_ground

    grid, world_grid = GridSpec(0.1, 64), GridSpec(0.1, 200)
    X, Y = grid.meshgrid()
    map_to_world = torch.eye(4)
    map_to_world[:3, 3] = torch.tensor([1.0, -0.5, 2.0])  # the base stands 2 m up, at world (1, -0.5)
    ground = torch.full((200, 200), 1.5)  # true ground at z = 1.5 m
    wall = dict(x=3.0, y=0.0, length=2.0, thickness=0.6)
    # a map with a 0.8 m block where the wall is (map x = 2, y = 0.5) on ground 0.5 m below the base
    height = torch.where(((X - 2.0).abs() < 0.3) & ((Y - 0.5).abs() < 1.0), torch.tensor(0.3), torch.tensor(-0.5))
    assert wall_height_above_ground(height, grid, map_to_world, ground, world_grid, **wall) == pytest.approx(0.8)
    # a wall outside the map: NaN, not a number from no cells
    far = dict(wall, x=30.0)
    assert math.isnan(wall_height_above_ground(height, grid, map_to_world, ground, world_grid, **far))
