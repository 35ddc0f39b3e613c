"""The fused Euler rollout (monoforce.physics.fused) reproduces engine.simulate: trajectories and gradients."""
import functools

import pytest
import torch
from torch.autograd import gradcheck

import monoforce as mf
from monoforce.geometry import GridSpec, rpy_to_matrix
from monoforce.physics import State, place_on_terrain
from monoforce.physics import engine as engine_mod
from monoforce.physics.fused import simulate_fused
from physics_cases import assert_gradients_close, bumpy


@pytest.fixture(autouse=True)
def _no_silent_fallback(request, monkeypatch):
    """Unless a test is about the fallback, the fused path must run (not engine.simulate behind it)."""
    if "fallback" not in request.node.name:
        def refuse(*a, **k):
            raise AssertionError("simulate_fused fell back to engine.simulate")

        monkeypatch.setattr(engine_mod, "simulate", refuse)
    yield


def small_robot(dtype):
    """A 12-point box robot, 0.6 x 0.4 x 0.2 m, with two 'tracks' along the bottom edges."""
    pts, part = [], []
    for side, y in ((0, 0.2), (1, -0.2)):
        for x in (-0.3, 0.0, 0.3):
            pts += [[x, y, -0.1], [x, y, 0.1]]
            part += [side, -1]
    return mf.Robot.from_points(torch.tensor(pts, dtype=dtype), torch.tensor(10.0, dtype=dtype), part=part,
                                part_names=["left_track", "right_track"], part_side=[1.0, -1.0], track_width=0.4,
                                dtype=dtype)


def moving_state(robot, terrain, B, dtype):
    """Placed on the terrain, then dropped 1 cm, tilted and moving (contacts start and end)."""
    st = place_on_terrain(robot, terrain)
    dR = rpy_to_matrix(torch.tensor(0.03, dtype=dtype), torch.tensor(-0.04, dtype=dtype), torch.tensor(0.1, dtype=dtype))
    v = torch.tensor([0.4, 0.05, -0.1], dtype=dtype).expand(B, 3)
    w = torch.tensor([0.1, -0.2, 0.3], dtype=dtype).expand(B, 3)
    return State(st.x + torch.tensor([0.0, 0.0, 0.01], dtype=dtype), st.R @ dR, v.clone(), w.clone())


def controls(B, T, dtype, K=None, seed=1):
    g = torch.Generator().manual_seed(seed)
    shape = (B, T, 2) if K is None else (B, K, T, 2)
    c = torch.rand(*shape, generator=g, dtype=dtype)
    return c * torch.tensor([1.0, 1.0], dtype=dtype) + torch.tensor([0.2, -0.5], dtype=dtype)


def both(robot, maps, ctrl, st, fn_kwargs=None):
    """Run engine.simulate and simulate_fused on leaf copies of every input; -> outputs and gradients."""
    out = []
    for fused in (False, True):
        leaves = [m.clone().requires_grad_(True) for m in maps]
        c = ctrl.clone().requires_grad_(True)
        sx, sR, sv, sw = (t.clone().requires_grad_(True) for t in (st.x, st.R, st.v, st.omega))
        mass = robot.mass.clone().requires_grad_(True)
        cog = robot.cog.clone().requires_grad_(True)
        J = robot.inertia.clone().requires_grad_(True)
        rb = robot.replace(mass=mass, cog=cog, inertia=J)
        terr = mf.Terrain(*leaves)
        kw = dict(fn_kwargs or {}) if fused else dict(fn_kwargs or {}, backend="torch")  # the op-for-op reference
        sim = simulate_fused if fused else mf.simulate
        tr = sim(rb, terr, c, state=State(sx, sR, sv, sw), **kw)
        # a loss touching every output at every step
        w = torch.linspace(0.5, 1.5, tr.x.shape[-2], dtype=tr.x.dtype)
        loss = ((tr.x * w[:, None]).sum() + (tr.R[..., 0, 2] * w).sum() + tr.v.square().sum()
                + (tr.omega * w[:, None]).sum() + tr.x[..., -1, :2].sum())
        loss.backward()
        grads = [t.grad for t in leaves] + [c.grad, sx.grad, sR.grad, sv.grad, sw.grad, mass.grad, cog.grad, J.grad]
        out.append((tr, grads))
    return out


NAMES = ["height", "stiffness", "damping", "friction", "controls", "x0", "R0", "v0", "omega0", "mass", "cog", "inertia"]


def assert_same(ref, got, rtol):
    (tr_e, g_e), (tr_f, g_f) = ref, got
    for name in ("x", "R", "v", "omega", "left_map"):
        a, b = getattr(tr_e, name), getattr(tr_f, name)
        assert a.shape == b.shape, name
        if a.dtype == torch.bool:
            assert torch.equal(a, b)
        else:
            torch.testing.assert_close(b, a, rtol=rtol, atol=rtol * 1e-2, msg=name)
    torch.testing.assert_close(tr_f.t, tr_e.t)
    assert_gradients_close(NAMES, g_e, g_f, rtol)


@pytest.mark.parametrize("dtype,rtol", [(torch.float64, 1e-9), (torch.float32, 2e-4)])
def test_matches_engine_small_robot(dtype, rtol):
    B, S, T = 2, 16, 25
    robot = small_robot(dtype)
    maps = bumpy(B, S, dtype)
    st = moving_state(robot, mf.Terrain(maps[0]), B, dtype)
    ref, got = both(robot, maps, controls(B, T, dtype), st)
    assert bool((got[0].x[..., 2] > 0).all())  # it stays on (not under) the terrain
    assert_same(ref, got, rtol)


def test_matches_engine_with_cliff_faces():
    """interpolation="cliff": the fused rollout reads the same ramp-width channels as the engine, and the map
    gradient flows through them (a 0.25 m step ahead of the robot's front and a 0.2 m ledge beside it)."""
    dtype = torch.float64
    B, S, T = 2, 16, 200
    robot = small_robot(dtype)
    maps = bumpy(B, S, dtype, amplitude=0.02)
    X, Y = GridSpec(0.1, S).meshgrid(dtype=dtype)
    maps[0] = maps[0] + 0.25 * (X > 0.35) + 0.2 * (Y < -0.35)
    terrain = mf.Terrain(maps[0])
    assert bool((mf.physics.contact.cliff_widths(maps[0], 0.1) < 1).any())
    st = moving_state(robot, terrain, B, dtype)
    # faces of slope 10 are stiff along x: a step without sub-steps (which the fused rollout has none of)
    ref, got = both(robot, maps, controls(B, T, dtype), st, fn_kwargs=dict(interpolation="cliff", dt=0.0015))
    assert float(got[0].x[..., 0].max().detach()) > 0.05  # the front (0.3 m ahead) reaches the face
    assert_same(ref, got, 1e-9)


@pytest.mark.parametrize("friction_model", ["stick", "regularized"])
def test_matches_engine_with_either_friction_law(friction_model):
    """Static friction's bristles are carried through the fused rollout's forward and reverse loops: parked on a
    15 deg slope (mu 0.6) after a drop, then driven, the trajectory and every gradient equal the engine's, and
    the parked phase holds under "stick" where the regularized law creeps."""
    dtype = torch.float64
    B, S, T = 2, 16, 120
    robot = small_robot(dtype)
    h, k, d, mu = bumpy(B, S, dtype, amplitude=0.005)
    X, _ = GridSpec(0.1, S).meshgrid(dtype=dtype)
    h = h + 0.27 * X  # 15 deg
    mu = torch.full_like(mu, 0.6)
    st = place_on_terrain(robot, mf.Terrain(h[0]))
    ctrl = torch.zeros(B, T, 2, dtype=dtype)
    ctrl[1, 60:, 0] = 0.3  # the second rollout drives off uphill halfway
    ref, got = both(robot, (h, k, d, mu), ctrl, st, fn_kwargs=dict(friction_model=friction_model, dt=0.005))
    assert_same(ref, got, 1e-9)
    parked = got[0]
    creep = float((parked.x[0, -1, :2] - parked.x[0, 20, :2]).detach().norm())  # after the first 0.1 s of settling
    assert (creep < 1e-3) if friction_model == "stick" else (creep > 3e-3), creep
    assert float((parked.x[1, -1, 0] - parked.x[1, 60, 0]).detach()) > 0.05  # it drove uphill


def test_matches_engine_marv_float32():
    """The benchmark robot (192 points) on a 32 x 32 bumpy map, float32, 30 steps."""
    dtype = torch.float32
    B, S, T = 2, 32, 30
    robot = mf.Robot.preset("marv")
    maps = bumpy(B, S, dtype, seed=3)
    st = place_on_terrain(robot, mf.Terrain(maps[0]))
    ref, got = both(robot, maps, controls(B, T, dtype), st)
    assert_same(ref, got, 3e-4)


def test_K_sequences_shared_terrain_and_default_state():
    """[B, K, T, 2] controls on a batch-1 terrain, state=None (placed by the engine's function)."""
    dtype = torch.float64
    robot = small_robot(dtype)
    h, k, d, mu = bumpy(1, 16, dtype)
    ctrl = controls(2, 12, dtype, K=3)
    hs = [h.clone().requires_grad_(True) for _ in range(2)]
    cs = [ctrl.clone().requires_grad_(True) for _ in range(2)]
    trs = []
    for fn, hh, cc in zip((functools.partial(mf.simulate, backend="torch"), simulate_fused), hs, cs):
        tr = fn(robot, mf.Terrain(hh, k, d, mu), cc)
        (tr.x.sum() + tr.R[..., 0, 1].sum()).backward()
        trs.append(tr)
    assert trs[1].x.shape == (2, 3, 12, 3)
    torch.testing.assert_close(trs[1].x, trs[0].x, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(hs[1].grad, hs[0].grad, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(cs[1].grad, cs[0].grad, rtol=1e-8, atol=1e-10)


def test_gradcheck_float64_tiny():
    dtype = torch.float64
    robot = small_robot(dtype)
    h, k, d, mu = bumpy(1, 8, dtype)
    st = moving_state(robot, mf.Terrain(h), 1, dtype)
    ctrl = controls(1, 6, dtype)

    def f(height, friction, c, x0, v0):
        tr = simulate_fused(robot, mf.Terrain(height, k, d, friction), c, state=State(x0, st.R, v0, st.omega))
        return tr.x, tr.R, tr.omega

    inputs = tuple(t.clone().requires_grad_(True) for t in (h, mu, ctrl, st.x, st.v))
    assert gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_fallback_settings_use_engine():
    """Settings the fused rollout does not implement run engine.simulate (same result, contacts included)."""
    dtype = torch.float64
    robot = small_robot(dtype)
    maps = bumpy(1, 16, dtype)
    ctrl = controls(1, 8, dtype)
    terr = mf.Terrain(*maps)
    ref = mf.simulate(robot, terr, ctrl, return_contacts=True, normal_model="vertical")
    got = simulate_fused(robot, terr, ctrl, return_contacts=True, normal_model="vertical")
    torch.testing.assert_close(got.x, ref.x)
    assert got.contact_forces is not None
    with pytest.raises(mf.errors.ShapeError):
        simulate_fused(robot, terr, torch.zeros(1, 8, 3, dtype=dtype))
    with pytest.raises(mf.errors.ShapeError):  # flippers for a robot without flippers: the engine's error
        simulate_fused(robot, terr, ctrl, flippers=[0.1])
    with pytest.raises(mf.errors.UnstableTimeStepError):
        simulate_fused(robot, terr, ctrl, dt=0.1, substeps=1)  # "auto" (the default) sub-steps instead


def test_no_grad_and_partial_grad():
    """Works under no_grad, and when only the controls need a gradient (no map buffer)."""
    dtype = torch.float32
    robot = small_robot(dtype)
    maps = bumpy(1, 16, dtype)
    ctrl = controls(1, 10, dtype)
    with torch.no_grad():
        a = simulate_fused(robot, mf.Terrain(*maps), ctrl)
    c = ctrl.clone().requires_grad_(True)
    b = simulate_fused(robot, mf.Terrain(*maps), c)
    b.x[:, -1].sum().backward()
    torch.testing.assert_close(a.x, b.x.detach())
    assert c.grad is not None and bool(torch.isfinite(c.grad).all()) and float(c.grad.abs().max()) > 0


@pytest.mark.slow
def test_compiled_matches_engine():
    """compile=True (Inductor; cold compile tens of seconds on CPU) gives the engine's trajectory and gradients."""
    dtype = torch.float32
    B, S, T = 2, 32, 20
    robot = mf.Robot.preset("marv")
    maps = bumpy(B, S, dtype, seed=5)
    st = place_on_terrain(robot, mf.Terrain(maps[0]))
    ref, got = both(robot, maps, controls(B, T, dtype), st, {"compile": True})
    assert_same(ref, got, 3e-4)


def test_simulate_method_fused_is_wired():
    import torch

    from monoforce import Robot, Terrain, simulate

    robot = Robot.preset("husky")
    terrain = Terrain.flat(batch=1, size=32)
    c = torch.tensor([0.5, 0.2]).expand(1, 20, 2)
    a = simulate(robot, terrain, c, method="euler", backend="torch")
    b = simulate(robot, terrain, c, method="fused")
    assert torch.allclose(a.x, b.x, atol=1e-4)
