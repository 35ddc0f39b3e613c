"""Fig. 6 machinery: the true physics is blocked by the wall; a model that predicts flat ground is not."""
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
