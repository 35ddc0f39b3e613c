"""Losses: masked means, H_d penalty, L, control hold, trajectory chunking, rollout interpolation."""
from __future__ import annotations

import math

import pytest
import torch

from monoforce.errors import ShapeError
from monoforce.geometry import exp_so3, rotation_angle, yaw_matrix
from monoforce.learn.losses import (geometric_loss, hold_controls, interpolate_rollout, make_trajectory_chunks,
                                    masked_mse, model_selection_loss, rotation_distance_sq, terrain_loss,
                                    trajectory_loss_terms)


def test_masked_mse_is_the_mean_over_measured_cells_and_ignores_nan():
    pred = torch.zeros(2, 4, 4)
    target = torch.full((2, 4, 4), float("nan"))
    mask = torch.zeros(2, 4, 4, dtype=torch.bool)
    target[0, 0, 0], mask[0, 0, 0] = 2.0, True   # error 2 -> 4
    target[1, 3, 2], mask[1, 3, 2] = -1.0, True  # error 1 -> 1
    assert float(masked_mse(pred, target, mask)) == pytest.approx(2.5)
    pred.requires_grad_(True)
    loss = geometric_loss(pred, target, mask)
    loss.backward()
    assert torch.isfinite(pred.grad).all()
    assert int((pred.grad != 0).sum()) == 2  # only measured cells get a gradient
    # nothing measured -> exactly 0, still differentiable
    z = masked_mse(pred, target, torch.zeros_like(mask))
    assert float(z.detach()) == 0.0 and z.requires_grad
    with pytest.raises(ShapeError, match="mask"):
        masked_mse(pred, target, mask[:, :2])


def test_terrain_loss_adds_the_height_decrease_penalty_and_L_combines():
    ht = torch.ones(1, 3, 3)
    hd = torch.full((1, 3, 3), 0.5)
    label = torch.zeros(1, 3, 3)
    mask = torch.ones(1, 3, 3, dtype=torch.bool)
    lt = terrain_loss(ht, hd, label, mask, lambda_d=0.1)
    assert float(lt) == pytest.approx(1.0 + 0.1 * 0.25)
    assert float(terrain_loss(ht, hd, None, None, lambda_d=0.1)) == pytest.approx(0.025)
    assert float(model_selection_loss(lt, torch.tensor(2.0), lambda_g=0.5)) == pytest.approx(1.025 + 1.0)
    # weights are weights: half-weight cells count half
    w = torch.tensor([[[1.0, 0.5, 0.0]] * 3])
    assert float(masked_mse(ht, label, w)) == pytest.approx(1.0)


def test_rotation_distance_is_theta_squared_and_smooth_at_zero():
    for theta in (1e-3, 0.1, 0.5):
        R = exp_so3(torch.tensor([0.0, 0.0, theta], dtype=torch.float64))
        assert float(rotation_distance_sq(R, torch.eye(3, dtype=torch.float64))) == pytest.approx(
            2 * (1 - math.cos(theta)))
    phi = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    d = rotation_distance_sq(exp_so3(phi), torch.eye(3, dtype=torch.float64))
    (g,) = torch.autograd.grad(d, phi)
    assert torch.isfinite(g).all() and float(g.abs().max()) == 0.0


def test_hold_controls_is_zero_order_hold():
    ct = torch.tensor([0.0, 0.5, 1.0])
    cu = torch.tensor([[1.0, 0.0], [2.0, 0.1], [3.0, 0.2]])
    out = hold_controls(ct, cu, torch.tensor([0.0, 0.2, 0.5, 0.7, 1.0, 1.5]))
    assert out[:, 0].tolist() == [1.0, 1.0, 2.0, 2.0, 3.0, 3.0]


def _batch(T=21, speed=0.5, yaw_rate=0.2):
    t = torch.linspace(0.0, 2.0, T)
    x = torch.stack([speed * t, torch.zeros_like(t), torch.zeros_like(t)], -1)
    R = yaw_matrix(yaw_rate * t)
    ct = torch.linspace(0.0, 2.0, 41)
    cu = torch.stack([torch.full_like(ct, speed), torch.full_like(ct, yaw_rate)], -1)
    return {"traj_t": t[None], "traj_x": x[None], "traj_R": R[None], "traj_valid": torch.ones(1, T, dtype=torch.bool),
            "controls": cu[None], "control_t": ct[None], "control_valid": torch.ones(1, 41, dtype=torch.bool),
            "has_trajectory": torch.tensor([True]), "has_controls": torch.tensor([True])}


def test_trajectory_chunks_start_from_recorded_states():
    b = _batch()
    ch = make_trajectory_chunks(b, chunk=1.0, dt=0.01, max_chunks=3)
    assert len(ch) == 1 + 1  # [0,1] s and [1,2] s; a third would start at the last stamp
    assert ch.controls.shape == (2, 100, 2)
    assert torch.allclose(ch.x0[1], torch.tensor([0.5, 0.0, 0.0]), atol=1e-6)
    assert torch.allclose(ch.v0[0], torch.tensor([0.5, 0.0, 0.0]), atol=1e-5)  # finite differences
    assert float(ch.omega0[1, 2]) == pytest.approx(0.2, rel=1e-4)
    assert ch.mask.sum(1).tolist() == [10, 10]
    assert float(ch.times[0, ch.mask[0]].max()) == pytest.approx(1.0, abs=1e-6)
    # padding is masked: drop the last 5 stamps of the sample -> the second chunk is shorter
    b["traj_valid"][0, -5:] = False
    ch = make_trajectory_chunks(b, chunk=1.0, dt=0.01, max_chunks=3)
    assert ch.mask.sum(1).tolist() == [10, 5]
    # no controls recorded at the start -> no chunk (never fabricate commands)
    b2 = _batch()
    b2["control_t"] = b2["control_t"] + 1.5
    assert make_trajectory_chunks(b2, chunk=1.0, dt=0.01, max_chunks=1) is None
    b3 = _batch()
    b3["has_trajectory"] = torch.tensor([False])
    assert make_trajectory_chunks(b3) is None


def test_interpolate_rollout_matches_linear_motion_and_rotation():
    N, S, dt = 2, 10, 0.1
    t = dt * torch.arange(1, S + 1, dtype=torch.float64)
    x = torch.stack([t, 2 * t, 0 * t], -1).expand(N, S, 3)
    R = yaw_matrix(0.3 * t).expand(N, S, 3, 3)
    times = torch.tensor([[0.0, 0.05, 0.55], [0.99, 1.0, 2.0]], dtype=torch.float64)
    xi, Ri = interpolate_rollout(torch.zeros(N, 3, dtype=torch.float64), torch.eye(3, dtype=torch.float64).expand(N, 3, 3),
                                 x, R, dt, times)
    tc = times.clamp(max=1.0)
    assert torch.allclose(xi[..., 0], tc) and torch.allclose(xi[..., 1], 2 * tc)
    assert torch.allclose(rotation_angle(Ri), 0.3 * tc, atol=1e-9)
    trans, rot = trajectory_loss_terms(xi, Ri, xi + torch.tensor([0.1, 0.0, 0.0], dtype=torch.float64), Ri,
                                       torch.tensor([[True, True, False], [True, False, False]]))
    assert float(trans) == pytest.approx(0.01) and float(rot) == pytest.approx(0.0, abs=1e-12)


def test_footprint_targets_are_the_track_bottoms_at_the_recorded_pose():
    from monoforce import Robot
    from monoforce.geometry import GridSpec, exp_so3
    from monoforce.learn.losses import FOOTPRINT_BAND_M, footprint_loss, footprint_targets

    robot = Robot.preset("marv")
    grid = GridSpec(0.1, 64)
    x0 = torch.tensor([[0.0, 0.0, 0.3], [0.0, 0.0, 0.3], [1.0, 0.5, 0.0]])
    R0 = exp_so3(torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 0.0]]))
    h, m = footprint_targets(robot, x0, R0, grid, valid=torch.tensor([True, True, False]))
    zmin = float(robot.points[:, 2].min())
    assert m[0].sum() > 20 and m[2].sum() == 0  # no pose, no cells
    assert torch.allclose(h[0][m[0]], torch.tensor(zmin + 0.3), atol=FOOTPRINT_BAND_M + 1e-6)
    assert float(h[0][m[0]].min()) == pytest.approx(zmin + 0.3, abs=1e-6)
    # only the lowest points (track and body bottoms), inside the robot's outline
    X, Y = grid.meshgrid()
    low = robot.points[robot.points[:, 2] <= zmin + FOOTPRINT_BAND_M]
    assert bool((X[m[0]].abs() <= float(low[:, 0].abs().max()) + 0.1).all())
    assert bool((Y[m[0]].abs() <= float(low[:, 1].abs().max()) + 0.1).all())
    ij = {tuple(int(v) for v in grid.xy_to_cell(q[0], q[1])) for q in low}
    assert int(m[0].sum()) == len(ij)
    # pitched nose-down (positive rotation about y): the front contacts are lower than the rear ones
    front, rear = m[1] & (X > 0.2), m[1] & (X < -0.2)
    assert float(h[1][front].mean()) < float(h[1][rear].mean()) - 0.05
    # the loss: zero on target, gradient only in the contact cells
    hg = h.clone().requires_grad_(True)
    maps = {"height_geom": hg, "height_terrain": hg - 0.0}
    assert float(footprint_loss(maps, h, m).detach()) == 0.0
    off = {"height_geom": (h + 0.1).requires_grad_(True), "height_terrain": h + 0.0}
    loss = footprint_loss(off, h, m)
    assert float(loss.detach()) == pytest.approx(0.01, rel=1e-5)
    loss.backward()
    g = off["height_geom"].grad
    assert bool((g[~m] == 0).all()) and bool((g[m] > 0).all())


def test_lidar_depth_targets_put_the_nearest_point_in_its_feature_cell_and_bin():
    from monoforce.learn.losses import depth_loss, lidar_depth_targets

    K = torch.tensor([[[[50.0, 0, 31.5], [0, 50.0, 15.5], [0, 0, 1]]]])  # [1, 1, 3, 3], 64 x 32 px image
    cam_to_base = torch.eye(4)[None, None].clone()
    cam_to_base[0, 0, :3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # optical z -> base x
    eye3 = torch.eye(3)[None, None]
    # three points straight ahead (image centre): 4.0 m and 6.1 m on one ray -> the nearer wins; one behind
    cloud = [torch.tensor([[4.0, 0.0, 0.0], [6.1, 0.0, 0.0], [-3.0, 0.0, 0.0], [5.0, 2.0, 0.0]])]
    t = lidar_depth_targets(cloud, K, None, cam_to_base, eye3, torch.zeros(1, 1, 3), (2, 4), 16, 1.0, 0.5, 18)
    assert t.shape == (1, 1, 2, 4)
    # u = 31.5 + 50 * 0 -> column floor(32 / 16) = 2; v = 15.5 -> row 1
    assert int(t[0, 0, 1, 2]) == 6  # 4.0 m = 1.0 + 6 * 0.5
    # the point 2 m to the left: u = 31.5 - 50 * 2 / 5 = 11.5 -> column 0, bin (5 - 1) / 0.5 = 8
    assert int(t[0, 0, 1, 0]) == 8
    assert int((t >= 0).sum()) == 2
    # a shifted augmentation moves the target with the pixels
    t2 = lidar_depth_targets(cloud, K, None, cam_to_base, eye3, torch.tensor([[[16.0, 0.0, 0.0]]]), (2, 4), 16, 1.0,
                             0.5, 18)
    assert int(t2[0, 0, 1, 3]) == 6 and int(t2[0, 0, 1, 1]) == 8
    # the loss: low for distributions peaked at the targets, log(18) for uniform ones
    uniform = torch.full((1, 1, 18, 2, 4), 1 / 18)
    assert float(depth_loss(uniform, t)) == pytest.approx(math.log(18), rel=1e-5)
    peaked = torch.full((1, 1, 18, 2, 4), 1e-4)
    peaked[0, 0, 6, 1, 2] = peaked[0, 0, 8, 1, 0] = 1.0
    assert float(depth_loss(peaked, t)) < 1e-3
    assert float(depth_loss(uniform, torch.full_like(t, -1))) == 0.0


def test_smoothness_loss_is_total_variation_so_a_wall_costs_its_height_not_its_steepness():
    from monoforce.learn.losses import smoothness_loss

    S = 32
    flat = torch.zeros(1, S, S)
    assert float(smoothness_loss({"height_geom": flat, "height_terrain": flat})) == 0.0
    step = torch.zeros(1, S, S)
    step[:, S // 2:] = 1.0  # a 1 m wall face across the map, one cell wide
    ramp = torch.zeros(1, S, S)
    ramp[:, S // 2:] = 1.0
    ramp[:, S // 2 - 5:S // 2] = torch.linspace(0.2, 1.0, 5)[None, :, None] - 0.2  # the same rise over 5 cells
    one = lambda h: float(smoothness_loss({"height_geom": h, "height_terrain": torch.zeros_like(h)}))  # noqa: E731
    # the row differences sum to the rise (1 m) in every one of the S columns: mean 1 / (S - 1)
    assert math.isclose(one(step), 1.0 / (S - 1), rel_tol=1e-5)
    assert math.isclose(one(ramp), one(step), rel_tol=1e-5)  # edge-preserving: a ramp is not cheaper
    noise = torch.randn(1, S, S, generator=torch.Generator().manual_seed(0)) * 0.05
    assert one(step + noise) > one(step) + 0.02  # cell-to-cell noise is what it charges
    h = step.clone().requires_grad_(True)
    smoothness_loss({"height_geom": h, "height_terrain": h}).backward()
    assert torch.isfinite(h.grad).all() and float(h.grad.abs().sum()) > 0
