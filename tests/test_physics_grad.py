"""torch.autograd.gradcheck (float64) through simulate, with contacts starting and ending."""
import pytest
import torch
from torch.autograd import gradcheck

import monoforce as mf
from monoforce.geometry import GridSpec
from monoforce.physics import State

# every test runs on the C rollout kernel and on the torch engine (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("physics_backend")


S = 12
DT = torch.float64


def small_robot():
    """A 12-point box robot, 0.6 x 0.4 x 0.2 m, with two 'tracks' along the bottom edges."""
    xs = torch.tensor([-0.3, 0.0, 0.3], dtype=DT)
    pts, part = [], []
    for side, y in ((0, 0.2), (1, -0.2)):
        for x in xs:
            pts.append([float(x), y, -0.1])
            part.append(side)
            pts.append([float(x), y, 0.1])
            part.append(-1)
    return mf.Robot.from_points(torch.tensor(pts, dtype=DT), torch.tensor(10.0, dtype=DT), part=part,
                                part_names=["left_track", "right_track"], part_side=[1.0, -1.0], track_width=0.4,
                                dtype=DT)


ROBOT = small_robot()
X, Y = GridSpec(0.1, S).meshgrid(dtype=DT)
BUMP = (0.04 * torch.exp(-((X - 0.15) ** 2 + Y ** 2) / 0.02))[None]  # contacts start and end over it
T = 25


def state0():
    # starts 1 cm in the air, tilted a little and moving: points touch down at different steps
    from monoforce.geometry import rpy_to_matrix
    R = rpy_to_matrix(torch.tensor(0.03, dtype=DT), torch.tensor(-0.04, dtype=DT), torch.tensor(0.1, dtype=DT))[None]
    return State(torch.tensor([[-0.1, 0.0, 0.115]], dtype=DT), R, torch.tensor([[0.4, 0.05, -0.1]], dtype=DT),
                 torch.tensor([[0.1, -0.2, 0.3]], dtype=DT))


def controls():
    c = torch.zeros(1, T, 2, dtype=DT)
    c[..., 0] = 0.5
    c[..., 1] = 0.4
    return c


def run(height=None, friction=None, stiffness=None, ctrl=None, mass=None, damping=None):
    terr = mf.Terrain(BUMP if height is None else height,
                      stiffness=2000.0 if stiffness is None else stiffness,
                      damping=20.0 if damping is None else damping,
                      friction=0.7 if friction is None else friction, resolution=0.1)
    robot = ROBOT if mass is None else ROBOT.replace(mass=mass)
    tr = mf.simulate(robot, terr, controls() if ctrl is None else ctrl, state=state0())
    return torch.cat([tr.x[0, -1], tr.R[0, -1].flatten(), tr.x[0, :, 2].mean()[None], tr.v[0, -1]])


def test_contacts_start_and_end_in_the_gradcheck_rollout():
    terr = mf.Terrain(BUMP, stiffness=2000.0, damping=20.0, friction=0.7)
    tr = mf.simulate(ROBOT, terr, controls(), state=state0(), return_contacts=True)
    in_contact = tr.contact_forces[0].norm(dim=-1) > 0  # [T, N]
    starts = (in_contact[1:] & ~in_contact[:-1]).sum()
    ends = (~in_contact[1:] & in_contact[:-1]).sum()
    assert int(starts) >= 2 and int(ends) >= 1


@pytest.mark.parametrize("what", ["height", "friction", "stiffness", "damping"])
def test_gradcheck_terrain_properties(what):
    base = {"height": BUMP, "friction": torch.full_like(BUMP, 0.7), "stiffness": torch.full_like(BUMP, 2000.0),
            "damping": torch.full_like(BUMP, 20.0)}[what]
    g = torch.Generator().manual_seed(0)
    scale = {"height": 0.005, "friction": 0.1, "stiffness": 100.0, "damping": 2.0}[what]
    x = (base + scale * torch.rand(base.shape, generator=g, dtype=DT)).requires_grad_(True)
    assert gradcheck(lambda t: run(**{what: t}), (x,), eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=True)


def test_gradcheck_controls_and_mass():
    c = controls().requires_grad_(True)
    assert gradcheck(lambda t: run(ctrl=t), (c,), eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=True)
    m = torch.tensor(10.0, dtype=DT, requires_grad=True)
    assert gradcheck(lambda t: run(mass=t), (m,), eps=1e-6, atol=1e-5, rtol=1e-3)


def test_terrain_gradient_equals_the_plain_autograd_gradient():
    """The accumulated-buffer lookup gives the same map gradient as ordinary autograd."""
    import monoforce.physics.lookup as L

    h = BUMP.clone().requires_grad_(True)
    out = run(height=h)
    g1, = torch.autograd.grad(out.sum(), [h])
    orig = L.CornerTable.__init__

    def plain(self, table, accumulate=True):
        orig(self, table, accumulate=False)

    L.CornerTable.__init__ = plain
    try:
        out2 = run(height=h)
        g2, = torch.autograd.grad(out2.sum(), [h])
    finally:
        L.CornerTable.__init__ = orig
    assert torch.allclose(g1, g2, atol=1e-12)
    # a second backward through a retained graph starts from zero (no stale accumulation)
    out3 = run(height=h)
    ga, = torch.autograd.grad(out3.sum(), [h], retain_graph=True)
    gb, = torch.autograd.grad(out3.sum(), [h])
    assert torch.allclose(ga, gb, atol=1e-12)
