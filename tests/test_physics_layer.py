"""The penetrable layer (vegetation) as an external force: its physics, and the C kernel applying it
exactly as the torch engine does (so drives through vegetation run at kernel speed)."""
import math

import pytest
import torch

import monoforce as mf
from monoforce.errors import ConfigError, ShapeError
from monoforce.physics import GRAVITY, place_on_terrain
from monoforce.physics.layer import PenetrableLayer


def _layer(robot, support, top, stiffness=20.0, drag=2.0, max_lift=2.94, res=0.1):
    return PenetrableLayer(top, support, torch.full_like(support, stiffness), torch.full_like(support, drag),
                           robot.point_masses.to(support.dtype), res, max_lift)


def _rough(B=2, S=64, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    h = torch.randn(B, S, S, generator=g, dtype=dtype) * 0.03
    return h, h + torch.rand(B, S, S, generator=g, dtype=dtype) * 0.6  # patches thinner than 2 cm are no layer


@pytest.mark.parametrize("robot_name", ["marv", "husky"])
def test_kernel_applies_the_layer_like_the_torch_engine(robot_name):
    """float64, two worlds x three rollouts each, turning through patchy vegetation: the kernel and the torch
    engine agree to 1e-9 m, and the layer changes the trajectory by centimetres (it is really applied)."""
    r = mf.Robot.preset(robot_name, dtype=torch.float64)
    h, top = _rough()
    terrain = mf.Terrain(h)
    lay = _layer(r, h, top)
    ctrl = torch.zeros(2, 3, 200, 2, dtype=torch.float64)
    ctrl[..., 0] = 0.8
    ctrl[..., 1] = torch.linspace(-0.5, 0.5, 3, dtype=torch.float64)[:, None]
    ref = mf.simulate(r, terrain, ctrl, external_force=lay, backend="torch")
    ker = mf.simulate(r, terrain, ctrl, external_force=lay, backend="kernel")
    bare = mf.simulate(r, terrain, ctrl, backend="kernel")
    for name in ("x", "v", "omega", "R"):
        assert float((getattr(ref, name) - getattr(ker, name)).abs().max()) < 1e-9, name
    assert float((ker.x - bare.x).abs().max()) > 0.02


def test_one_layer_map_shared_by_every_world():
    r = mf.Robot.preset("tradr", dtype=torch.float64)
    h, top = _rough(B=1)
    terrain = mf.Terrain(h.expand(3, -1, -1).contiguous())
    lay = _layer(r, h, top)
    ctrl = torch.full((3, 100, 2), 0.5, dtype=torch.float64)
    a = mf.simulate(r, terrain, ctrl, external_force=lay, backend="torch")
    b = mf.simulate(r, terrain, ctrl, external_force=lay, backend="kernel")
    assert float((a.x - b.x).abs().max()) < 1e-9


def test_drag_slows_a_frictionless_coasting_robot_exponentially():
    """All points inside a deep layer with no lift, no friction, no drive: the horizontal speed decays as
    v0 exp(-d t) (the drag is the only horizontal force)."""
    r = mf.Robot.preset("husky", dtype=torch.float64)
    terrain = mf.Terrain.flat(size=128, friction=0.0, dtype=torch.float64)
    h = terrain.height
    drag = 0.8
    lay = _layer(r, h, h + 2.0, stiffness=0.0, drag=drag)
    st = place_on_terrain(r, terrain)
    st = mf.State(st.x, st.R, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64), st.omega)
    tr = mf.simulate(r, terrain, torch.zeros(1, 200, 2, dtype=torch.float64), state=st, external_force=lay)
    t = torch.arange(1, 201, dtype=torch.float64) * 0.01
    assert torch.allclose(tr.v[0, :, 0], torch.exp(-drag * t), atol=0.01)


def test_lift_is_capped_so_the_layer_never_carries_the_robot():
    """A stiff 1 m layer: with the lift capped at 0.3 g the robot still rests on the support (it sinks by
    its static sinkage under 0.7 of its weight), it does not float on the vegetation."""
    r = mf.Robot.preset("tradr", dtype=torch.float64)
    terrain = mf.Terrain.flat(size=64, dtype=torch.float64)
    h = terrain.height
    lay = _layer(r, h, h + 1.0, stiffness=1000.0, drag=2.0, max_lift=0.3 * GRAVITY)
    st = place_on_terrain(r, terrain)
    tr = mf.simulate(r, terrain, torch.zeros(1, 300, 2, dtype=torch.float64), state=st, external_force=lay)
    bare = mf.simulate(r, terrain, torch.zeros(1, 300, 2, dtype=torch.float64), state=st)
    z_bare, z_layer = float(bare.x[0, -1, 2]), float(tr.x[0, -1, 2])
    assert z_bare < z_layer < float(st.x[0, 2]) + 1e-6  # less sinkage, still on the ground
    # static sinkage scales with the load: (1 - 0.3) of the bare sinkage below the placement height
    assert math.isclose(float(st.x[0, 2]) - z_layer, 0.7 * (float(st.x[0, 2]) - z_bare), rel_tol=0.05)


def test_a_gradient_through_the_layer_runs_the_torch_engine():
    """The kernel has no reverse pass through the layer: with a gradient required ``backend="auto"`` uses the
    torch engine (gradient = finite differences), and ``backend="kernel"`` says why it cannot."""
    r = mf.Robot.preset("husky", dtype=torch.float64)
    h, top = _rough(B=1, S=48)
    lay = _layer(r, h, top)
    ctrl = torch.full((1, 60, 2), 0.6, dtype=torch.float64)
    height = h.clone().requires_grad_(True)
    tr = mf.simulate(r, mf.Terrain(height), ctrl, external_force=lay)
    g = torch.autograd.grad(tr.x[0, -1, 0], height)[0]
    _, i, j = torch.nonzero(g.abs() == g.abs().max())[0].tolist()
    eps = 1e-6
    hp, hm = h.clone(), h.clone()
    hp[0, i, j] += eps
    hm[0, i, j] -= eps
    fd = (mf.simulate(r, mf.Terrain(hp), ctrl, external_force=lay).x[0, -1, 0]
          - mf.simulate(r, mf.Terrain(hm), ctrl, external_force=lay).x[0, -1, 0]) / (2 * eps)
    assert math.isclose(float(g[0, i, j]), float(fd), rel_tol=1e-4, abs_tol=1e-9)
    with pytest.raises(ConfigError, match="PenetrableLayer"):
        mf.simulate(r, mf.Terrain(height), ctrl, external_force=lay, backend="kernel")


def test_a_layer_on_another_grid_is_applied_by_the_torch_engine():
    r = mf.Robot.preset("husky", dtype=torch.float64)
    h, top = _rough(B=1, S=64)
    lay = _layer(r, h, top, res=0.05)  # a 3.2 m layer map on a 6.4 m terrain
    ctrl = torch.full((1, 50, 2), 0.5, dtype=torch.float64)
    with pytest.raises(ConfigError, match="grid"):
        mf.simulate(r, mf.Terrain(h), ctrl, external_force=lay, backend="kernel")
    a = mf.simulate(r, mf.Terrain(h), ctrl, external_force=lay)
    b = mf.simulate(r, mf.Terrain(h), ctrl, external_force=lay, backend="torch")
    assert torch.equal(a.x, b.x)


def test_bad_layer_maps_are_rejected():
    r = mf.Robot.preset("husky")
    h = torch.zeros(1, 32, 32)
    with pytest.raises(ShapeError, match="differ in shape"):
        PenetrableLayer(h, torch.zeros(1, 16, 16), h, h, r.point_masses, 0.1, 3.0)
    with pytest.raises(ShapeError, match="square"):
        PenetrableLayer(torch.zeros(1, 32, 16), torch.zeros(1, 32, 16), torch.zeros(1, 32, 16),
                        torch.zeros(1, 32, 16), r.point_masses, 0.1, 3.0)
    with pytest.raises(Exception, match="NaN|finite"):
        PenetrableLayer(torch.full((1, 8, 8), float("nan")), h[:, :8, :8], h[:, :8, :8], h[:, :8, :8],
                        r.point_masses, 0.1, 3.0)
