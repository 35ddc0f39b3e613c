"""Terrain fitting (H_t*) and the footprint mask W_t.

The physics tests use a known-truth case (``synthetic_case``): the recording is simulated on a true
support surface while the lidar map shows vegetation tops 0.3 m higher; the fit must find the
support inside W_t from the trajectory alone.
"""
from __future__ import annotations

import importlib
import math

import numpy as np
import pytest
import torch

from monoforce.geometry import GridSpec, yaw_matrix
from monoforce.learn import FitBatch, FitConfig, fit_terrain, footprint_mask

ft = importlib.import_module("monoforce.learn.fit_terrain")


# ----------------------------------------------------------------------------- W_t
def test_footprint_straight_drive_covers_the_swept_box_only():
    grid = GridSpec(0.1, 64)
    T = 11
    x = torch.zeros(T, 3)
    x[:, 0] = torch.linspace(0.0, 1.0, T)  # 1 m along +x
    R = torch.eye(3).expand(T, 3, 3)
    m = footprint_mask(x, R, grid, box=(-0.5, 0.5, -0.3, 0.3))
    cx, cy = grid.meshgrid()
    expected = (cx >= -0.5) & (cx <= 1.5) & (cy.abs() <= 0.3)
    assert torch.equal(m, expected)
    # the first index is x: the mask is longer along i than along j
    assert int(m.any(1).sum()) == 20 and int(m.any(0).sum()) == 6


def test_footprint_rotates_with_heading_and_skips_bad_poses():
    grid = GridSpec(0.1, 64)
    x = torch.zeros(3, 3)
    R = yaw_matrix(torch.tensor([math.pi / 2] * 3))
    x[2] = float("nan")  # a missing pose is skipped, not rasterised at NaN
    m = footprint_mask(x, R, grid, box=(-0.5, 0.5, -0.2, 0.2))
    cx, cy = grid.meshgrid()
    assert torch.equal(m, (cx.abs() <= 0.2) & (cy.abs() <= 0.5))


def test_footprint_from_robot_and_batched():
    from monoforce import Robot

    robot = Robot.preset("marv")
    grid = GridSpec(0.1, 48)
    x = torch.zeros(2, 4, 3)
    x[1, :, 1] = 1.0
    R = torch.eye(3).expand(2, 4, 3, 3)
    valid = torch.tensor([[True] * 4, [False] * 4])
    m = footprint_mask(x, R, grid, robot=robot, valid=valid)
    assert m.shape == (2, 48, 48) and not m[1].any()
    box = ft.footprint_box(robot.points, robot.part)
    area = (box[1] - box[0]) * (box[3] - box[2])
    assert abs(int(m[0].sum()) * 0.01 - area) < 0.25 * area


# ----------------------------------------------------------------------------- helpers
def test_resample_controls_is_a_zero_order_hold():
    ct = torch.tensor([[-0.05, 0.1, 0.2]], dtype=torch.float64)
    c = torch.tensor([[[1.0, 0.0], [2.0, 0.1], [3.0, 0.2]]], dtype=torch.float64)
    out = ft.resample_controls(ct, c, torch.ones(1, 3, dtype=torch.bool), torch.tensor([[0.0, 0.15]], dtype=torch.float64), 10, 0.02)
    # rollout 0 starts at 0 s: command of -0.05 s until 0.1 s, then the 0.1 s one
    assert out[0, 0, :5, 0].tolist() == [1.0] * 5 and out[0, 0, 5:, 0].tolist() == [2.0] * 5
    # rollout 1 starts at 0.15 s: 0.1 s command until 0.2 s (2.5 steps -> steps 0..2), then the last
    assert out[0, 1, :3, 0].tolist() == [2.0] * 3 and out[0, 1, 3:, 0].tolist() == [3.0] * 7


def test_interpolate_poses_between_steps():
    dt = 0.01
    S = 5
    sx = torch.zeros(1, 1, S + 1, 3)
    sx[..., 0] = torch.arange(S + 1) * 0.1  # 10 m/s along x
    sR = yaw_matrix(torch.arange(S + 1) * 0.02)[None, None]
    x, R = ft.interpolate_poses(sx, sR, dt, torch.tensor([[[0.025, 0.04]]]))
    assert torch.allclose(x[0, 0, :, 0], torch.tensor([0.25, 0.4]), atol=1e-6)
    yaw = torch.atan2(R[0, 0, :, 1, 0], R[0, 0, :, 0, 0])
    assert torch.allclose(yaw, torch.tensor([0.05, 0.08]), atol=1e-6)


def test_finite_difference_velocity_recovers_speed_and_yaw_rate():
    t = (torch.arange(11) * 0.1)[None]
    yaw = 0.3 * t
    x = torch.stack([torch.cos(yaw[0]), torch.sin(yaw[0]), torch.zeros(11)], -1)[None] * 2.0
    R = yaw_matrix(yaw)
    v, w = ft.finite_difference_velocity(t, x, R, torch.ones(1, 11, dtype=torch.bool), torch.tensor([[0, 5, 10]]))
    assert torch.allclose(w[0, :, 2], torch.full((3,), 0.3), atol=1e-5)
    assert torch.allclose(v[0].norm(dim=-1), torch.full((3,), 0.6), rtol=2e-2)


def test_fill_holes_keeps_measured_cells_and_fills_the_rest():
    hm = torch.arange(16.0).reshape(1, 4, 4)
    mask = torch.ones(1, 4, 4, dtype=torch.bool)
    mask[0, 1, 1] = False
    hm[0, 1, 1] = float("nan")
    out = ft.fill_holes(hm, mask)
    assert torch.isfinite(out).all() and torch.equal(out[mask], hm[mask])
    assert abs(float(out[0, 1, 1]) - 5.0) < 1e-5  # mean of the 4 neighbours 1, 4, 6, 9
    empty = ft.fill_holes(torch.full((1, 3, 3), float("nan")), torch.zeros(1, 3, 3, dtype=torch.bool), fallback=-0.2)
    assert torch.allclose(empty, torch.full((1, 3, 3), -0.2))


def test_config_errors_name_the_option():
    from monoforce.errors import ConfigError

    with pytest.raises(ConfigError, match="strategy"):
        FitConfig(strategy="forever")
    with pytest.raises(ConfigError, match="bogus"):
        FitConfig.from_dict({"bogus": 1})
    with pytest.raises(ConfigError, match="interpolation"):
        FitConfig(interpolation="nearest")


# ----------------------------------------------------------------------------- the fit (physics)
@pytest.fixture(scope="module")
def vegetation_case():
    torch.manual_seed(0)
    return ft.synthetic_case(batch=1, grid=GridSpec(0.1, 40), duration=1.0, seed=1)


def test_fit_finds_the_support_under_vegetation(vegetation_case):
    """Inside W_t the fitted support is close to the truth and far closer than the lidar map; the fitted
    terrain reproduces the recorded trajectory better than the lidar map does."""
    batch, robot = vegetation_case
    res = fit_terrain(batch, robot, FitConfig(iterations=8))
    r = res.report[0]
    assert r["status"] in ("ok", "not_converged"), r
    m, truth, lidar = res.mask[0], batch.truth_height[0], res.start_height.new_tensor(0) + ft.fill_holes(
        batch.hm_geom, batch.hm_geom_mask)[0]
    grass = m & (lidar - truth > 0.15)
    assert int(grass.sum()) > 20  # the drive crosses the vegetation patch
    lidar_err = float((lidar - truth)[grass].abs().median())
    fit_err = float((res.height[0] - truth)[grass].abs().median())
    assert lidar_err > 0.25  # the lidar sees the grass tops, 0.3 m above the support
    assert fit_err < 0.05, (fit_err, r)  # within 5 cm of the true support under the grass
    assert float((res.height[0] - truth)[m].abs().median()) < 0.05, r
    # the fitted terrain reproduces the recorded trajectory better than the lidar map does
    assert r["dx_after"] < r["dx_before"] and r["dR_after_deg"] < r["dR_before_deg"], r
    assert r["dx_after"] < 0.05, r
    # only cells near W_t change; outside, the label is the start map
    far = ~torch.nn.functional.max_pool2d(res.mask[:, None].float(), 5, 1, 2)[:, 0].bool()
    assert torch.equal(res.height[far], res.start_height[far])
    lab = res.label(0)
    assert lab["height"].shape == (40, 40) and lab["height"].dtype == np.float32
    assert set(["mask", "stiffness", "damping", "friction", "grid_resolution", "grid_size", "dx_before",
                "dx_after", "dR_before_deg", "dR_after_deg", "iterations", "converged", "seconds", "status"]) <= set(lab)


def test_bad_samples_get_a_status_and_do_not_stop_the_batch(vegetation_case):
    batch, robot = vegetation_case
    B = 4

    def rep(a):
        return a.repeat(B, *([1] * (a.dim() - 1)))

    fb = FitBatch(rep(batch.hm_geom), rep(batch.hm_geom_mask), rep(batch.traj_t), rep(batch.traj_x),
                  rep(batch.traj_R), rep(batch.traj_valid), rep(batch.control_t), rep(batch.controls),
                  rep(batch.control_valid), batch.grid, rep(batch.truth_height))
    fb.traj_x[1, 5] = float("nan")  # NaN pose
    fb.traj_valid[2, 1:] = False  # no trajectory beyond t = 0
    flip = yaw_matrix(torch.tensor(0.0)).double()
    flip[1:, 1:] = torch.tensor([[-1.0, 0.0], [0.0, -1.0]], dtype=torch.float64)  # rolled 180 deg
    fb.traj_R[3, 8:] = flip
    res = fit_terrain(fb, robot, FitConfig(iterations=1))
    st = [r["status"] for r in res.report]
    assert st[0] in ("ok", "not_converged")
    assert st[1:] == ["bad_input", "no_trajectory", "flipped"]
    for b in (1, 2, 3):
        assert torch.equal(res.height[b], res.start_height[b]) and not res.mask[b].any()
        assert math.isnan(res.report[b]["dx_after"])
    assert torch.isfinite(res.height).all()


# Measured over seeds 2-6 with either friction law (BENCHMARKS.md, "Static friction by default"): in W_t's grass
# cells, where the lidar map is 30 cm off (the grass tops), the fit is 1.4-4.9 cm from the support (curriculum,
# the weakest strategy, docs/terrain_fitting.md: 2.4-5.9 cm), and over the whole of W_t 1.3-3.3 cm (2.7-5.1 cm).
# The lidar map's W_t median is no yardstick: about 45 % of W_t is grass, so its median jumps between the noise
# (1 cm) and the grass (30 cm) with the footprint (2.3 cm under static friction, 7.9 cm under the regularized law,
# on the same drive).
@pytest.mark.parametrize("strategy,grass_ratio,cm", [("chunks", 0.15, 3.0), ("single", 0.15, 3.0),
                                                     ("multiple_shooting", 0.15, 3.0), ("curriculum", 0.25, 5.0)])
def test_strategies_on_a_longer_drive(strategy, grass_ratio, cm):
    """The labels see through the grass: on W_t's grass cells the fitted support is a small fraction of the lidar
    map's error away from the truth, and over W_t within a few cm."""
    batch, robot = ft.synthetic_case(batch=1, grid=GridSpec(0.1, 64), duration=4.0, seed=2)
    res = fit_terrain(batch, robot, FitConfig(strategy=strategy, iterations=30))
    r = res.report[0]
    truth = batch.truth_height[0]
    grass = res.mask[0] & ((batch.hm_geom[0] - truth) > 0.15)  # the lidar sees the grass tops here
    assert int(grass.sum()) > 40, "the drive's W_t should cross the vegetation patch"
    fit_err = (res.height[0] - truth)[grass].abs().median()
    lidar_err = (batch.hm_geom[0] - truth)[grass].abs().median()
    assert float(fit_err) < grass_ratio * float(lidar_err), (float(fit_err), float(lidar_err), r)
    assert r["truth_err_fit_cm"] < cm, r
    assert r["dx_after"] <= r["dx_before"], r
