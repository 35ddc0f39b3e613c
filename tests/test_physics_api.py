"""Public API of the physics engine: names, shapes, dtypes, gradients reach every input."""
import pytest
import torch

import monoforce as mf
from monoforce.physics import State, initial_state, PROPERTY_RANGES


@pytest.mark.parametrize("name", ["marv", "tradr", "husky"])
def test_presets_have_expected_size_and_mass(name):
    r = mf.Robot.preset(name)
    ext = r.points.max(0).values - r.points.min(0).values
    spec = {"marv": (1.0, 0.6, 60.0), "tradr": (1.2, 0.6, 40.0), "husky": (0.99, 0.67, 50.0)}[name]
    assert abs(float(ext[0]) - spec[0]) < 0.1 and abs(float(ext[1]) - spec[1]) < 0.08
    assert abs(float(r.mass) - spec[2]) < 1e-3
    assert 170 <= r.num_points <= 200
    assert torch.allclose(r.point_masses.sum(), r.mass)
    # points cover the front face and the sides, not only the footprint
    front = r.points[:, 0] > r.points[:, 0].max() - 0.25
    assert float(r.points[front, 2].max() - r.points[front, 2].min()) > 0.15
    # inertia about the CoG is symmetric positive definite
    assert torch.allclose(r.inertia, r.inertia.T)
    assert bool((torch.linalg.eigvalsh(r.inertia) > 0).all())
    r64 = r.to(torch.float64)
    assert r64.points.dtype == torch.float64 and r64.part.dtype == torch.long


def test_simulate_shapes_batched_and_k_sequences():
    r = mf.Robot.preset("tradr")
    terr = mf.Terrain.flat(batch=2, size=64)
    c = torch.zeros(2, 3, 20, 2)
    tr = mf.simulate(r, terr, c)
    assert tr.x.shape == (2, 3, 20, 3) and tr.R.shape == (2, 3, 20, 3, 3)
    assert tr.v.shape == (2, 3, 20, 3) and tr.omega.shape == (2, 3, 20, 3) and tr.left_map.shape == (2, 3, 20)
    assert torch.allclose(tr.t, torch.arange(1, 21) * 0.01)
    assert tr.initial.x.shape == (2, 3, 3)
    tr2 = mf.simulate(r, terr, c[:, 0], return_contacts=True)
    assert tr2.contact_forces.shape == (2, 20, r.num_points, 3)
    x, R = tr2.interpolate(torch.tensor([0.0, 0.055, 0.2]))
    assert x.shape == (2, 3, 3) and R.shape == (2, 3, 3, 3)
    assert torch.allclose(x[:, 0], tr2.initial.x)
    assert torch.allclose(x[:, 2], tr2.x[:, 19])
    assert torch.allclose(x[:, 1], 0.5 * (tr2.x[:, 4] + tr2.x[:, 5]), atol=1e-6)


def test_gradients_reach_every_input():
    r = mf.Robot.preset("tradr").to(torch.float64)
    S = 48
    h = torch.zeros(1, S, S, dtype=torch.float64, requires_grad=True)
    k = torch.full((1, S, S), 3000.0, dtype=torch.float64, requires_grad=True)
    d = torch.full((1, S, S), 50.0, dtype=torch.float64, requires_grad=True)
    mu = torch.full((1, S, S), 0.8, dtype=torch.float64, requires_grad=True)
    terr = mf.Terrain(h, stiffness=k, damping=d, friction=mu)
    c = torch.tensor([[[1.0, 0.3]]], dtype=torch.float64).repeat(1, 40, 1).requires_grad_(True)
    mass = torch.tensor(40.0, dtype=torch.float64, requires_grad=True)
    cog = r.cog.clone().requires_grad_(True)
    J = r.inertia.clone().requires_grad_(True)
    st = initial_state(r, terr.replace(height=h.detach()), settle=False)
    x0 = st.x.detach().clone().requires_grad_(True)
    tr = mf.simulate(r.replace(mass=mass, cog=cog, inertia=J), terr, c,
                     state=State(x0, st.R, st.v, st.omega))
    loss = tr.x[:, -1].sum() + tr.R[:, -1, 0, 1].sum() + tr.x[:, :, 2].sum()
    loss.backward()
    for name, t in [("height", h), ("stiffness", k), ("damping", d), ("friction", mu), ("controls", c),
                    ("mass", mass), ("cog", cog), ("inertia", J), ("state", x0)]:
        assert t.grad is not None and torch.isfinite(t.grad).all(), name
        assert float(t.grad.abs().sum()) > 0, name


def test_property_ranges_are_stable_at_default_dt():
    r = mf.Robot.preset("marv")
    hi = {k: v[1] for k, v in PROPERTY_RANGES.items()}
    terr = mf.Terrain.flat(size=32, stiffness=hi["stiffness"], damping=hi["damping"], friction=hi["friction"])
    tr = mf.simulate(r, terr, torch.zeros(1, 100, 2))
    assert torch.isfinite(tr.x).all()


def test_float32_and_float64_agree():
    r = mf.Robot.preset("husky")
    c = torch.tensor([[[0.8, 0.4]]]).repeat(1, 100, 1)
    tr32 = mf.simulate(r, mf.Terrain.flat(size=64), c)
    tr64 = mf.simulate(r, mf.Terrain.flat(size=64, dtype=torch.float64), c.double())
    assert tr64.x.dtype == torch.float64
    assert torch.allclose(tr32.x.double(), tr64.x, atol=1e-3)
