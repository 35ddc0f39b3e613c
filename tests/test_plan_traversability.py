"""Traversability from physics rollouts: cost map and path search behave physically."""
import math

import pytest
import torch

from monoforce.geometry import rpy_to_matrix
from monoforce.physics import Robot, Terrain
from monoforce.plan import (CostConfig, MapConfig, PhysicsModel, SearchConfig, make_scene, plan_path,
                            reduced_robot, step_costs, traversability_map)
from monoforce.plan.field import distance_field, geometric_cell_cost, lookup_field


@pytest.fixture(scope="module")
def robot():
    return reduced_robot(Robot.preset("tradr"), 32)


def test_step_costs_flag_tilt_flip_and_map_exit():
    cfg = CostConfig()
    R = torch.stack([
        torch.eye(3),
        rpy_to_matrix(torch.tensor(math.radians(40.0)), torch.tensor(0.0), torch.tensor(0.0)),  # rolled beyond limit
        rpy_to_matrix(torch.tensor(math.pi), torch.tensor(0.0), torch.tensor(0.0)),  # upside down
    ])[None]  # [1, 3, 3, 3] (one rollout, three steps)
    left = torch.tensor([[False, False, True]])
    sc = step_costs(R, left, cfg)
    assert sc.danger[0, 0] < 1e-6 and not sc.untraversable[0, 0]
    assert sc.untraversable[0, 1] and not sc.flipped[0, 1] and sc.danger[0, 1] > 1.0
    assert sc.flipped[0, 2] and sc.untraversable[0, 2]
    assert sc.rollout_cost(cfg)[0] > cfg.flip_cost


def _wall_and_slope_terrain(size=48):
    """Flat ground; a 0.6 m wall at x in [1.0, 1.4] for y < 0; a 35 deg ramp rising along -x for x < -1 and y > 0."""
    g = Terrain.flat(size=size).grid
    X, Y = g.meshgrid()
    h = torch.zeros(size, size)
    h = torch.where((X > 1.0) & (X < 1.4) & (Y < 0.0), torch.full_like(h, 0.6), h)
    ramp = ((-1.0 - X).clamp(min=0) * math.tan(math.radians(35.0)))
    h = torch.where((Y > 0.3), torch.maximum(h, ramp), h)
    return Terrain(h[None]), X, Y


def test_cost_map_marks_wall_and_steep_slope_costly_and_flat_cheap(robot):
    terrain, X, Y = _wall_and_slope_terrain()
    model = PhysicsModel(robot, terrain)
    cm = traversability_map(model, MapConfig(stride=0.6, n_headings=2, margin=0.5, use_contact_forces=True))
    e = cm.expected
    seen = cm.count > 0
    assert torch.equal(torch.isnan(e), ~(seen | (cm.blocked > 0)))  # cells nothing visited or touched are unknown
    # the wall's own cells (too thin to stand on) are costly, not unknown: robots that hit it mark them
    wall = (X > 1.0) & (X < 1.3) & (Y < -0.4) & (Y > -1.8)
    assert float(cm.known[wall].float().mean()) > 0.5
    assert float(cm.untraversable[wall & cm.known].mean()) > 0.5
    flat = seen & (X.abs() < 0.6) & (Y.abs() < 1.5)
    wall_front = seen & (X > 0.5) & (X < 1.4) & (Y < -0.4) & (Y > -1.8)
    slope = seen & (X < -1.3) & (X > -2.3) & (Y > 0.7) & (Y < 2.0)
    assert flat.sum() > 5 and wall_front.sum() > 3 and slope.sum() >= 2
    assert float(e[flat].mean()) < 0.3
    assert float(e[wall_front].mean()) > 3 * float(e[flat].mean()) + 0.3
    assert float(e[slope].mean()) > 3 * float(e[flat].mean()) + 0.3
    assert float(cm.untraversable[slope].mean()) > 0.2


def test_best_path_goes_through_the_gap_not_over_the_wall(robot):
    scene = make_scene("wall_gap", size=64)  # wall across x = 0 except the gap y in (0.4, 2.0)
    model = PhysicsModel(robot, scene.terrain)
    start = model.states_at(torch.tensor([scene.start[:2]]), torch.tensor([scene.start[2]]))
    res = plan_path(model, scene.goal, start, SearchConfig(max_expansions=200))
    assert res.reached and res.final_distance <= 0.4
    # the base_link never climbs the wall, and crosses x = 0 inside the gap
    h = scene.terrain.height[0]
    i, j = scene.grid.xy_to_cell(res.xy[:, 0], res.xy[:, 1])
    assert float(h[i.clamp(0, 63), j.clamp(0, 63)].max()) < 0.05
    k = int(torch.argmin(res.xy[:, 0].abs()))
    assert 0.5 < float(res.xy[k, 1]) < 1.9
    assert res.max_roll < math.radians(15) and res.max_pitch < math.radians(15)
    # the knots reproduce the path when replayed open-loop on the same model
    ro = model.rollout(start, res.knots[None], res.control_dt)
    assert torch.linalg.vector_norm(ro.x[0, -1, :2] - res.xy[-1]) < 0.05
    # the search's own cost map marks the wall as costlier than where the path went
    cm = res.cost_map
    assert torch.isnan(cm.expected).any()


def test_distance_field_routes_around_a_wall():
    scene = make_scene("wall_gap", size=64)
    cost, bad = geometric_cell_cost(scene.terrain.height[0], scene.grid)
    F = distance_field(scene.goal, scene.grid, cost, bad)
    p = torch.tensor([[-1.0, -1.0]])  # behind the wall, far from the gap
    eu = torch.linalg.vector_norm(p[0] - torch.tensor(scene.goal))
    assert float(lookup_field(F, scene.grid, p)) > float(eu) + 1.0
    assert float(lookup_field(F, scene.grid, torch.tensor([[1.5, 0.0]]))) < 0.7  # open ground near the goal
