"""Lidar heightmap H_g*, mask W_g, and hole interpolation."""
from __future__ import annotations

import time

import pytest
import torch

from monoforce.data import interpolate_holes, lidar_heightmap
from monoforce.errors import ShapeError
from monoforce.geometry import GridSpec


def dense_surface(fn, lo=-6.4, hi=6.4, step=0.025):
    c = torch.arange(lo + step / 2, hi, step)
    x, y = torch.meshgrid(c, c, indexing="ij")
    x, y = x.reshape(-1), y.reshape(-1)
    return torch.stack([x, y, fn(x, y)], -1)


def test_ramp_along_x_only_lands_in_the_right_cells():
    grid = GridSpec()
    pts = dense_surface(lambda x, y: torch.where(x > 0, 0.5 * x, torch.zeros_like(x)))
    h, m = lidar_heightmap(pts, grid, statistic="mean", robot_box=None, height_limits=(-10, 10))
    assert bool(m.all())
    x, y = grid.meshgrid()
    want = torch.where(x > 0, 0.5 * x, torch.zeros_like(x))
    kink = x.abs() < 0.1
    assert (h - want)[~kink].abs().max() < 1e-4
    # first index is x: the map varies along dim 0 and is constant along dim 1
    assert (h - h[:, :1]).abs().max() < 1e-5
    assert h[-1, 0] > 3.0 and h[0, 0] == 0.0
    # a single point goes to the cell GridSpec.xy_to_cell names
    h1, m1 = lidar_heightmap(torch.tensor([[1.23, -2.47, 0.3]]), grid, robot_box=None)
    i, j = grid.xy_to_cell(torch.tensor(1.23), torch.tensor(-2.47))
    assert (int(i), int(j)) == (76, 39) and bool(m1[76, 39]) and int(m1.sum()) == 1 and abs(h1[76, 39] - 0.3) < 1e-7


def test_statistics_per_cell():
    z = torch.tensor([0.0, 0.1, 0.5, 0.2])
    pts = torch.stack([torch.full_like(z, 2.05), torch.full_like(z, -1.05), z], -1)
    i, j = GridSpec().xy_to_cell(torch.tensor(2.05), torch.tensor(-1.05))
    got = {s: lidar_heightmap(pts, statistic=s, robot_box=None)[0][i, j].item() for s in ("max", "min", "mean", "median")}
    assert got == pytest.approx({"max": 0.5, "min": 0.0, "mean": 0.2, "median": 0.1})  # lower median of 4
    # two cells at once, median of 3 and of 1
    pts2 = torch.cat([pts[:3], torch.tensor([[-3.0, 3.0, -0.7]])])
    h, m = lidar_heightmap(pts2, statistic="median", robot_box=None)
    k = GridSpec().xy_to_cell(torch.tensor(-3.0), torch.tensor(3.0))
    assert h[i, j].item() == pytest.approx(0.1) and h[k[0], k[1]].item() == pytest.approx(-0.7) and int(m.sum()) == 2
    with pytest.raises(ValueError):
        lidar_heightmap(pts, statistic="mode")
    with pytest.raises(ShapeError):
        lidar_heightmap(torch.zeros(5, 2))


def test_robot_points_and_overhangs_are_removed():
    ground = dense_surface(lambda x, y: torch.zeros_like(x), step=0.05)
    robot = torch.tensor([[0.3, 0.1, 0.4], [-0.5, -0.3, 0.2], [0.7, 0.0, 0.05]])  # tracks, mast inside the box
    branch_over_ground = torch.tensor([[3.05, 1.05, 1.3]])  # 1.3 m above measured ground: overhang
    branch_alone = torch.tensor([[-4.05, -4.05, 2.6]])  # above the robot-relative cap (1.5 m)
    nan = torch.tensor([[float("nan"), 0.0, 0.0]])
    bush = torch.tensor([[2.05, -2.05, 0.6]])  # vegetation top: kept
    pts = torch.cat([ground, robot, branch_over_ground, branch_alone, nan, bush])
    h, m = lidar_heightmap(pts)
    g = GridSpec()
    cell = lambda x, y: tuple(int(v) for v in g.xy_to_cell(torch.tensor(x), torch.tensor(y)))
    assert not bool(m[cell(0.3, 0.1)]) and not bool(m[cell(0.0, 0.0)])  # robot box
    assert h[cell(3.05, 1.05)].item() == 0.0 and bool(m[cell(3.05, 1.05)])
    assert h[cell(-4.05, -4.05)].item() == 0.0
    assert h[cell(2.05, -2.05)].item() == pytest.approx(0.6)
    # without the ground under it, a branch only 1.3 m up (inside the limits) is all the lidar saw
    h2, m2 = lidar_heightmap(torch.tensor([[3.05, 1.05, 1.3]]))
    assert bool(m2[cell(3.05, 1.05)])
    # robot box is tested in base_link when base_to_map is given (robot pitched by 0.3 rad)
    c, s = torch.cos(torch.tensor(0.3)), torch.sin(torch.tensor(0.3))
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    p_base = torch.tensor([[0.75, 0.0, 0.7]])  # front top corner of the robot, inside the box
    p_map = p_base @ T[:3, :3].T
    assert int(lidar_heightmap(p_map, base_to_map=T)[1].sum()) == 0
    assert int(lidar_heightmap(p_map)[1].sum()) == 1  # tested in the map frame it would survive


def test_interpolate_holes_is_a_real_interpolation():
    g = GridSpec(0.1, 64)
    x, y = g.meshgrid(dtype=torch.float64)
    plane = 0.3 * x - 0.2 * y + 0.1
    mask = torch.ones_like(plane, dtype=torch.bool)
    mask[20:40, 25:35] = False  # interior hole 2 m x 1 m
    mask[:, :3] = False  # unmeasured border strip
    h = torch.where(mask, plane, torch.full_like(plane, 99.0))
    f = interpolate_holes(h, mask, smooth_iterations=400)
    assert torch.equal(f[mask], plane[mask])
    # a plane is harmonic: Laplace interpolation reproduces it inside the hole
    assert (f - plane)[20:40, 25:35].abs().max() < 2e-3
    # not a nearest-neighbour copy: the hole takes many distinct values
    assert f[20:40, 25:35].unique().numel() > 150
    # the open border strip (zero-flux boundary there) stays close: at most ~ slope x strip width x 2
    assert (f - plane)[:, :3].abs().max() < 0.15
    # batched, and a map with no measurement is NaN (nothing to interpolate), not zeros
    hb = torch.stack([h, h])
    mb = torch.stack([mask, torch.zeros_like(mask)])
    fb = interpolate_holes(hb, mb)
    assert torch.isfinite(fb[0]).all() and torch.isnan(fb[1]).all()


@pytest.mark.slow  # timing on a shared 2-core machine is too noisy for the default run
def test_heightmap_is_fast_on_a_lidar_sized_cloud():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(131072, 3, generator=g) * torch.tensor([40.0, 40.0, 4.0]) - torch.tensor([20.0, 20.0, 2.0])
    lidar_heightmap(pts)  # warm-up
    best = min(_timed(lambda: lidar_heightmap(pts, statistic=s)) for s in ("max", "median") for _ in range(3))
    h, m = lidar_heightmap(pts)
    t_interp = min(_timed(lambda: interpolate_holes(h, m)) for _ in range(3))
    # generous bounds: the machine is shared (typical: ~10 ms and ~20 ms)
    assert best < 1.0 and t_interp < 2.0


def _timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t
