"""Terrain lookup: bilinear exactness, normals, grid orientation, nearest mode, outside the map."""
import math

import pytest
import torch

import monoforce as mf
from monoforce.geometry import GridSpec
from monoforce.physics import place_on_terrain
from monoforce.physics.engine import _Model


def _lookup(terr, x, y, interpolation="bilinear", normal_model="normal", stiffness_slopes=False):
    """h, k, d, mu, hx, hy (and kx, ky with ``stiffness_slopes``) at points ``x, y [N]``."""
    m = _Model(mf.Robot.preset("husky").to(terr.dtype), terr, "twist", interpolation, normal_model, accumulate=False)
    off = torch.zeros(1, 1, dtype=torch.long)
    out = m.lookup(x[None], y[None], off)
    return out if stiffness_slopes else out[:6]


def test_stiffness_slopes_are_the_gradient_of_the_interpolated_stiffness():
    """The contact potential's -½ m φ² ∇k force needs ∇k of the same bilinear interpolant."""
    g = torch.Generator().manual_seed(3)
    terr = mf.Terrain(torch.zeros(1, 12, 12, dtype=torch.float64),
                      stiffness=500 + 4000 * torch.rand(1, 12, 12, generator=g, dtype=torch.float64))
    x = (torch.rand(40, generator=g, dtype=torch.float64) - 0.5) * 1.0
    y = (torch.rand(40, generator=g, dtype=torch.float64) - 0.5) * 1.0
    kx, ky = _lookup(terr, x, y, stiffness_slopes=True)[6:]
    eps = 1e-6
    fdx = (_lookup(terr, x + eps, y)[1] - _lookup(terr, x - eps, y)[1]) / (2 * eps)
    fdy = (_lookup(terr, x, y + eps)[1] - _lookup(terr, x, y - eps)[1]) / (2 * eps)
    assert torch.allclose(kx, fdx, rtol=1e-6, atol=1e-3) and torch.allclose(ky, fdy, rtol=1e-6, atol=1e-3)


def test_bilinear_is_exact_for_a_tilted_plane_between_nodes_and_normals_match():
    grid = GridSpec(0.1, 40)
    X, Y = grid.meshgrid(dtype=torch.float64)
    a, b, c = 0.3, -0.7, 0.25
    terr = mf.Terrain((a * X + b * Y + c)[None], stiffness=(100 + 10 * X)[None], resolution=0.1)
    g = torch.Generator().manual_seed(1)
    lim = grid.half_length - grid.resolution / 2  # inside the outermost cell centres
    x = (torch.rand(500, generator=g, dtype=torch.float64) * 2 - 1) * lim
    y = (torch.rand(500, generator=g, dtype=torch.float64) * 2 - 1) * lim
    h, k, d, mu, hx, hy = _lookup(terr, x, y)
    assert torch.allclose(h[0], a * x + b * y + c, atol=1e-12)
    assert torch.allclose(k[0], 100 + 10 * x, atol=1e-10)
    assert torch.allclose(hx[0], torch.full_like(x, a), atol=1e-12)
    assert torch.allclose(hy[0], torch.full_like(x, b), atol=1e-12)


def test_normals_are_the_gradient_of_the_interpolated_height():
    grid = GridSpec(0.1, 32)
    g = torch.Generator().manual_seed(2)
    terr = mf.Terrain(torch.rand(1, 32, 32, generator=g, dtype=torch.float64) * 0.3)
    x = ((torch.rand(200, generator=g, dtype=torch.float64) * 2 - 1) * 1.4)
    y = ((torch.rand(200, generator=g, dtype=torch.float64) * 2 - 1) * 1.4)
    h, _, _, _, hx, hy = _lookup(terr, x, y)
    eps = 1e-6
    fdx = (_lookup(terr, x + eps, y)[0] - _lookup(terr, x - eps, y)[0]) / (2 * eps)
    fdy = (_lookup(terr, x, y + eps)[0] - _lookup(terr, x, y - eps)[0]) / (2 * eps)
    assert torch.allclose(hx, fdx, atol=1e-6) and torch.allclose(hy, fdy, atol=1e-6)
    # nodes reproduce the map exactly (cell centres x_i = (i + 0.5) res - L/2)
    xi, yj = grid.ij_to_xy(torch.tensor([3.0, 10.0, 20.0], dtype=torch.float64), torch.tensor([7.0, 0.0, 31.0], dtype=torch.float64))
    hn = _lookup(terr, xi, yj)[0][0]
    assert torch.allclose(hn, terr.height[0, [3, 10, 20], [7, 0, 31]], atol=1e-12)


def test_grid_orientation_with_an_asymmetric_ramp():
    """A ramp rising along +x only (first index): the robot facing +x pitches nose-up."""
    X, Y = GridSpec(0.1, 64).meshgrid()
    terr = mf.Terrain((0.2 * X)[None])
    h = _lookup(terr, torch.tensor([1.0, 0.0, -1.0]), torch.tensor([0.0, 1.0, 0.0]))[0][0]
    assert torch.allclose(h, torch.tensor([0.2, 0.0, -0.2]), atol=1e-6)
    assert float(terr.height[0, 40, 5]) > float(terr.height[0, 20, 5])  # i indexes x
    r = mf.Robot.preset("tradr")
    st = place_on_terrain(r, terr)
    assert abs(float(st.R[0, 2, 0]) - math.sin(math.atan(0.2))) < 1e-3  # forward axis points up the ramp
    assert abs(float(st.R[0, 2, 1])) < 1e-4  # no roll
    # driving +x climbs
    tr = mf.simulate(r, terr, torch.tensor([[[0.5, 0.0]]]).repeat(1, 200, 1), state=st)
    assert float(tr.x[0, -1, 2] - tr.x[0, 0, 2]) > 0.15


def test_piecewise_constant_lookup_and_vertical_model():
    grid = GridSpec(0.1, 16)
    g = torch.Generator().manual_seed(3)
    H = torch.rand(1, 16, 16, generator=g)
    terr = mf.Terrain(H)
    x = torch.tensor([-0.33, 0.01, 0.52])
    y = torch.tensor([0.12, -0.61, 0.3])
    h, _, _, _, hx, hy = _lookup(terr, x, y, interpolation="nearest")
    i, j = grid.xy_to_cell(x, y)
    assert torch.allclose(h[0], H[0, i, j]) and hx is None
    # vertical model on a frictionless slope: the normal force has no horizontal part, so no sliding
    X, _ = GridSpec(0.1, 48).meshgrid()
    slope = mf.Terrain((0.3 * X)[None], friction=0.0)
    r = mf.Robot.preset("husky")
    st = place_on_terrain(r, slope)
    vert = mf.simulate(r, slope, torch.zeros(1, 100, 2), state=st, normal_model="vertical")
    norm = mf.simulate(r, slope, torch.zeros(1, 100, 2), state=st)
    cog_x = vert.x[0, :, 0] + (vert.R[0] @ r.cog)[:, 0]
    assert float((cog_x - cog_x[0]).abs().max()) < 1e-5  # no horizontal force on the CoG
    assert float(norm.x[0, -1, 0]) < -0.1  # the normal model slides downhill
    near = mf.simulate(r, slope, torch.zeros(1, 50, 2), state=st, interpolation="nearest")
    assert torch.isfinite(near.x).all()


def test_outside_the_map_is_edge_replicated():
    X, Y = GridSpec(0.1, 16).meshgrid()
    terr = mf.Terrain((0.1 * X + 0.05 * Y)[None])
    x = torch.tensor([100.0, -100.0, 0.0, 0.7])
    y = torch.tensor([0.0, 0.0, 100.0, -50.0])
    h, k, d, mu, hx, hy = _lookup(terr, x, y)
    H = terr.height[0]
    assert torch.allclose(h[0], torch.stack([H[-1, 7:9].mean(), H[0, 7:9].mean(), H[7:9, -1].mean(), h[0, 3]]), atol=1e-6)
    assert float(hx[0, 0]) == 0.0 and float(hx[0, 1]) == 0.0  # flat continuation beyond the edge
    assert float(hy[0, 2]) == 0.0 and float(hy[0, 3]) == 0.0
    assert abs(float(hx[0, 3]) - 0.1) < 1e-5 and float(hy[0, 0]) == pytest.approx(0.05, abs=1e-5)
