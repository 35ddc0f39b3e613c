"""The degraded-truth maps of ``benchmarks/map_fidelity.py`` are what they say they are."""
import importlib.util
from pathlib import Path

import torch

from monoforce.evaluate.run import flat_ground_height
from monoforce.geometry import GridSpec
from monoforce.physics import Robot

_spec = importlib.util.spec_from_file_location(
    "map_fidelity", Path(__file__).resolve().parents[1] / "benchmarks" / "map_fidelity.py")
mf_bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mf_bench)

GRID = GridSpec(0.1, 32)


def _batch(support, visible, material):
    B = support.shape[0]
    return {"truth": {"support_height": support, "visible_height": visible, "material": material,
                      "stiffness": torch.full_like(support, 2000.0), "damping": torch.full_like(support, 60.0),
                      "friction": torch.full_like(support, 0.8)},
            "traj_x": torch.tensor([[[0.0, 0.0, 0.4]]]).expand(B, 1, 3), "traj_R": torch.eye(3).expand(B, 1, 3, 3)}


def test_blur_keeps_planes_and_mass_and_spreads_a_step_over_its_width():
    plane = torch.linspace(-1, 1, 32)[None, :, None].expand(2, 32, 32).contiguous()
    inner = (slice(None), slice(10, -10), slice(10, -10))  # beyond the kernel's 3-sigma reach of the edges
    torch.testing.assert_close(mf_bench.gaussian_blur(plane, 0.3, 0.1)[inner], plane[inner])
    assert torch.equal(mf_bench.gaussian_blur(plane, 0.0, 0.1), plane)
    spike = torch.zeros(1, 32, 32)
    spike[0, 16, 16] = 1.0
    out = mf_bench.gaussian_blur(spike, 0.2, 0.1)
    assert abs(float(out.sum()) - 1.0) < 1e-6 and float(out.max()) < 0.1
    step = (torch.arange(32) >= 16).float()[None, :, None].expand(1, 32, 32)
    edge = mf_bench.gaussian_blur(step, 0.2, 0.1)[0, :, 16]
    assert 0.4 < float(edge[15:17].mean()) < 0.6 and float(edge[10]) < 0.01 and float(edge[22]) > 0.99


def test_shrink_scales_the_relief_about_flat_ground_and_keeps_the_truths_properties():
    robot = Robot.preset("marv")
    g = torch.Generator().manual_seed(0)
    support = 0.3 * torch.rand(2, 32, 32, generator=g)
    batch = _batch(support, support.clone(), torch.zeros(2, 32, 32, dtype=torch.long))
    flat = flat_ground_height(robot, batch)[:, None, None]
    for alpha in (0.0, 0.5, 1.0):
        terrain = mf_bench.degraded_truth(robot, GRID, alpha=alpha)(batch)
        torch.testing.assert_close(terrain.height, flat + alpha * (support - flat))
        torch.testing.assert_close(terrain.stiffness.expand(2, 32, 32), torch.full((2, 32, 32), 2000.0))


def test_seen_minus_grass_subtracts_one_median_height_per_vegetation_class():
    from monoforce.world.materials import BUSH, GRASS, SOIL

    support = torch.zeros(1, 32, 32)
    visible = support.clone()
    material = torch.full((1, 32, 32), SOIL, dtype=torch.long)
    visible[0, :10] = torch.linspace(0.2, 0.6, 10)[:, None]  # grass, heights varying inside the patch
    material[0, :10] = GRASS
    visible[0, 20:24] = 1.0  # a bush
    material[0, 20:24] = BUSH
    h = mf_bench.seen_minus_grass(GRID)(_batch(support, visible, material)).height[0]
    grass_median = visible[0, :10, 0].median()
    torch.testing.assert_close(h[:10], visible[0, :10] - grass_median)
    torch.testing.assert_close(h[20:24], torch.zeros(4, 32))  # one class, one height: the bush is removed exactly
    assert torch.equal(h[10:20], torch.zeros(10, 32))  # bare ground is the seen surface
