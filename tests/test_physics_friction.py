"""Static friction (``simulate(..., friction_model="stick")``): a parked robot stays parked below the friction
angle, slides above it, drives and turns like the default law, creates no energy, and stays differentiable.

The regularized Coulomb law creeps on slopes; this law is its fix, on both backends, in the fused rollout and
in the adjoint method."""
from __future__ import annotations

import math

import pytest
import torch
from torch.autograd import gradcheck

import monoforce as mf
from monoforce.physics import State, place_on_terrain

STICK = dict(friction_model="stick")


def _slope(deg: float, size: int = 96, res: float = 0.1, dtype=torch.float32):
    X, _ = mf.Terrain.flat(size=size, resolution=res).grid.meshgrid()
    return (X * math.tan(math.radians(deg))).to(dtype)[None]


def _parked(robot, terrain, settle_steps=100, steps=1000, **kw):
    """Place, let the robot settle with zero controls, then return how far it moves in ``steps`` more."""
    st = place_on_terrain(robot, terrain)
    first = mf.simulate(robot, terrain, torch.zeros(1, settle_steps, 2), state=st, **kw).final
    tr = mf.simulate(robot, terrain, torch.zeros(1, steps, 2), state=first, **kw)
    return float((tr.x[0, -1] - first.x[0]).norm()), tr


def test_parked_at_half_the_friction_angle_stays_put():
    mu = 0.6
    deg = 0.5 * math.degrees(math.atan(mu))  # 15.5 deg
    moved, tr = _parked(mf.Robot.preset("tradr"), mf.Terrain(_slope(deg), friction=mu), **STICK)
    assert moved < 0.01  # < 1 cm in 10 s (the regularized law creeps ~0.5 m here)
    assert float(tr.v[0, -1].norm()) < 1e-3


@pytest.mark.parametrize("robot_name", ["tradr", "husky"])
def test_the_hold_slide_threshold_is_the_friction_angle(robot_name):
    mu = 0.6
    robot = mf.Robot.preset(robot_name)
    _, below = _parked(robot, mf.Terrain(_slope(math.degrees(math.atan(mu)) - 1.0), friction=mu), steps=300, **STICK)
    _, above = _parked(robot, mf.Terrain(_slope(math.degrees(math.atan(mu)) + 1.0), friction=mu), steps=300, **STICK)
    # 1 deg below atan mu it holds: after a few cm (the unevenly loaded contacts near the limit re-share the
    # load; each simulate call starts with relaxed bristles) it stands still
    assert float((below.x[0, -1] - below.x[0, -100]).norm()) < 1e-3 and float(below.v[0, -1].norm()) < 1e-3
    # 1 deg above it slides, accelerating at about g (sin - mu cos) = 0.14 m/s^2
    assert float(above.v[0, -1].norm()) > 0.5 and float(above.v[0, -1].norm()) > float(above.v[0, 0].norm())


def test_drives_at_track_speed_and_turns_like_the_regularized_law():
    robot, terrain = mf.Robot.preset("marv"), mf.Terrain.flat(size=128)
    straight = mf.simulate(robot, terrain, torch.tensor([0.6, 0.0]).expand(1, 400, 2), **STICK)
    assert float(straight.v[0, -50:, 0].mean()) == pytest.approx(0.6, abs=0.01)
    turns = [float(mf.simulate(robot, terrain, torch.tensor([0.4, 0.5]).expand(1, 400, 2), friction_model=fm)
                   .omega[0, -50:, 2].mean()) for fm in ("stick", "regularized")]
    assert 0.0 < turns[0] < 0.5 and turns[0] == pytest.approx(turns[1], rel=0.2)  # skid-steer: slower than 0.5


def test_coasting_into_a_step_never_gains_energy():
    dt64 = torch.float64
    robot = mf.Robot.preset("tradr").to(dt64)
    X, _ = mf.Terrain.flat(size=96).grid.meshgrid()
    terrain = mf.Terrain(torch.where(X > 1.0, 0.6, 0.0).to(dt64)[None], friction=0.8)
    st = place_on_terrain(robot, terrain, x=-1.0)
    st = State(st.x, st.R, torch.tensor([[1.0, 0.0, 0.0]], dtype=dt64), torch.zeros(1, 3, dtype=dt64))
    tr = mf.simulate(robot, terrain, torch.zeros(1, 300, 2, dtype=dt64), state=st, **STICK)
    M, J, cog = float(robot.mass), robot.inertia, robot.cog
    R = tr.R[0]
    xc = tr.x[0] + R @ cog
    vc = tr.v[0] + torch.linalg.cross(tr.omega[0], R @ cog)
    wb = (R.transpose(-1, -2) @ tr.omega[0].unsqueeze(-1)).squeeze(-1)
    E = 0.5 * M * (vc ** 2).sum(-1) + 0.5 * (wb * (wb @ J.T)).sum(-1) + M * 9.81 * xc[:, 2]
    E0 = 0.5 * M * 1.0 + M * 9.81 * float((st.x[0] + st.R[0] @ cog)[2])
    assert float(E.max()) <= E0 + 0.05 * 0.5 * M  # within 5 % of the start's kinetic energy (integrator)
    assert float(R[:, 2, 2].min()) > 0.9  # not flipped


@pytest.mark.parametrize("what", ["height", "friction"])
def test_gradients_match_finite_differences(what):
    dt64 = torch.float64
    robot = mf.Robot.preset("husky").to(dt64)
    g = torch.Generator().manual_seed(0)
    bump = 0.03 * torch.randn(1, 24, 24, generator=g, dtype=dt64)
    ctrl = torch.zeros(1, 40, 2, dtype=dt64)
    ctrl[..., 0], ctrl[..., 1] = 0.5, 0.6  # driving and turning: sticking and sliding points
    st = place_on_terrain(robot, mf.Terrain(bump))
    st = State(st.x - torch.tensor([[0, 0, 0.01]], dtype=dt64), st.R, torch.tensor([[0.3, 0, 0]], dtype=dt64),
               torch.zeros(1, 3, dtype=dt64))

    def run(v):
        terrain = mf.Terrain(v if what == "height" else bump, friction=v if what == "friction" else 0.7)
        tr = mf.simulate(robot, terrain, ctrl, state=st, **STICK)
        return torch.cat([tr.x[0, -1], tr.R[0, -1].flatten(), tr.v[0, -1]])

    base = bump + 0.002 * torch.rand(bump.shape, generator=g, dtype=dt64) if what == "height" else \
        0.7 + 0.05 * torch.rand(bump.shape, generator=g, dtype=dt64)
    assert gradcheck(run, (base.requires_grad_(True),), eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=True)


def test_kernel_equals_the_torch_engine_with_static_friction():
    """The C kernel's forward and hand-derived reverse pass implement the same bristles (float64, 1e-9):
    sub-steps, flippers, a batch of worlds, gradients to heights, friction and controls."""
    dt64 = torch.float64
    for name, nsub, flippers in (("husky", 3, None), ("marv", 2, [0.3, 0.3, -0.2, -0.2])):
        robot = mf.Robot.preset(name).to(dt64)
        g = torch.Generator().manual_seed(1)
        base = torch.nn.functional.interpolate(torch.randn(2, 1, 8, 8, generator=g, dtype=dt64), size=(32, 32),
                                               mode="bilinear")[:, 0]
        h = (0.05 * base).requires_grad_(True)
        mu = (0.5 + 0.3 * torch.rand(2, 32, 32, generator=g, dtype=dt64)).requires_grad_(True)
        ctrl = torch.zeros(2, 100, 2, dtype=dt64)
        ctrl[0, :, 0], ctrl[0, :, 1], ctrl[1, 50:, 0] = 0.6, 0.5, 0.4
        ctrl.requires_grad_(True)
        kw = {} if flippers is None else {"flippers": torch.tensor(flippers, dtype=dt64)}
        st = place_on_terrain(robot, mf.Terrain(h.detach()), flippers=kw.get("flippers"))
        # start 1 cm sunk: no point grazes the surface at phi ~ 0, where the two implementations' rounding could
        # decide differently whether a bristle starts (the model is continuous there, but it has memory)
        st = State(st.x - torch.tensor([0.0, 0.0, 0.01], dtype=dt64), st.R, st.v, st.omega)
        out = {}
        for backend in ("torch", "kernel"):
            tr = mf.simulate(robot, mf.Terrain(h, friction=mu), ctrl, state=st, backend=backend, substeps=nsub,
                             **STICK, **kw)
            loss = tr.x[:, -1, :2].sum() + tr.x[..., 2].mean() + tr.R[:, -1].sum()
            out[backend] = (tr.x.detach(),) + torch.autograd.grad(loss, (h, mu, ctrl))
        for a, b in zip(out["torch"], out["kernel"]):
            assert float((a - b).abs().max()) <= 1e-9 * (1.0 + float(a.abs().max()))


def test_gradcheck_through_the_kernel():
    dt64 = torch.float64
    robot = mf.Robot.preset("husky").to(dt64)
    g = torch.Generator().manual_seed(0)
    bump = 0.03 * torch.randn(1, 24, 24, generator=g, dtype=dt64)
    ctrl = torch.zeros(1, 30, 2, dtype=dt64)
    ctrl[..., 0], ctrl[..., 1] = 0.5, 0.6
    st = place_on_terrain(robot, mf.Terrain(bump))
    st = State(st.x - torch.tensor([[0, 0, 0.01]], dtype=dt64), st.R, torch.tensor([[0.3, 0, 0]], dtype=dt64),
               torch.zeros(1, 3, dtype=dt64))

    def run(mu):
        tr = mf.simulate(robot, mf.Terrain(bump, friction=mu), ctrl, state=st, backend="kernel", **STICK)
        return torch.cat([tr.x[0, -1], tr.v[0, -1]])

    mu = (0.7 + 0.05 * torch.rand(bump.shape, generator=g, dtype=dt64)).requires_grad_(True)
    assert gradcheck(run, (mu,), eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=True)


def test_options_and_backends():
    robot, terrain = mf.Robot.preset("husky"), mf.Terrain(_slope(10.0, size=32))
    ctrl = torch.zeros(1, 20, 2)
    auto = mf.simulate(robot, terrain, ctrl, **STICK)  # the kernel
    torch.testing.assert_close(auto.x, mf.simulate(robot, terrain, ctrl, backend="torch", **STICK).x)
    from monoforce.physics.fused import simulate_fused  # the fused rollout carries the bristles itself

    torch.testing.assert_close(auto.x, simulate_fused(robot, terrain, ctrl, **STICK).x)
    with pytest.raises(mf.errors.ConfigError, match="friction_model"):
        mf.simulate(robot, terrain, ctrl, friction_model="static")


def test_the_adjoint_method_integrates_the_bristles():
    """method="adjoint": the bristles are ODE state whose Euler step is the stick law, so the robot parked at
    half the friction angle holds there too, and the trajectory follows method="euler"'s (the adjoint's explicit
    position update differs from the engine's semi-implicit one by O(dt))."""
    mu = 0.6
    robot = mf.Robot.preset("tradr").to(torch.float64)
    terrain = mf.Terrain(_slope(0.5 * math.degrees(math.atan(mu)), size=48, dtype=torch.float64), friction=mu)
    st = place_on_terrain(robot, terrain)
    ctrl = torch.zeros(1, 300, 2, dtype=torch.float64)
    out = {fm: {m: mf.simulate(robot, terrain, ctrl, state=st, method=m, friction_model=fm).x[0]
                for m in ("euler", "adjoint")} for fm in ("stick", "regularized")}
    creep = {fm: float((x["adjoint"][-1, :2] - x["adjoint"][100, :2]).norm()) for fm, x in out.items()}
    assert creep["stick"] < 1e-3 < 0.02 < creep["regularized"], creep
    assert float((out["stick"]["adjoint"] - out["stick"]["euler"]).abs().max()) < 0.01


def test_both_backends_agree_from_a_grazing_start():
    """husky placed by place_on_terrain (its lowest rim points exactly on the surface, phi = 0 up to rounding)
    and driven over rough ground: which points count as touching at the first step differs by rounding between
    the backends, and a bristle that yields at vanishing load relaxes, so the trajectories still agree (float64).
    (With the yield rule z = (f / m - d s) / k they differed by 7e-4 m after 2 s.)"""
    dt64 = torch.float64
    r = mf.Robot.preset("husky", dtype=dt64)
    g = torch.Generator().manual_seed(0)
    terrain = mf.Terrain(0.03 * torch.randn(2, 64, 64, generator=g, dtype=dt64))
    ctrl = torch.zeros(2, 3, 200, 2, dtype=dt64)
    ctrl[..., 0] = 0.8
    ctrl[..., 1] = torch.linspace(-0.5, 0.5, 3, dtype=dt64)[:, None]
    ref = mf.simulate(r, terrain, ctrl, backend="torch", **STICK)
    ker = mf.simulate(r, terrain, ctrl, backend="kernel", **STICK)
    assert float((ref.x - ker.x).abs().max()) < 1e-9
    assert float(ker.x[..., -1, 0].min()) > 0.5  # it drove


@pytest.mark.parametrize("how", [dict(backend="kernel"), dict(backend="torch"), dict(method="fused"),
                                 dict(method="adjoint")])
def test_a_rollout_continued_from_its_final_state_continues_its_contacts(how):
    """The bristles are part of the state: simulating 1.2 s and then 0.8 s from ``trajectory.final`` is the same
    as 2 s in one call (every path; the adjoint's time grid rounds differently), while a restart with relaxed
    friction (the pose and velocities only) is millimetres off. ``initial_state`` settles them on a slope."""
    dt64 = torch.float64
    robot = mf.Robot.preset("tradr").to(dt64)
    g = torch.Generator().manual_seed(0)
    rough = torch.nn.functional.interpolate(torch.randn(1, 1, 8, 8, generator=g, dtype=dt64), size=(48, 48),
                                            mode="bilinear")[:, 0]
    terrain = mf.Terrain(0.08 * rough + _slope(11.0, size=48, dtype=dt64), friction=0.7)
    st = mf.physics.initial_state(robot, terrain, **STICK)
    assert st.bristle is not None and st.bristle.shape == (1, robot.num_points, 3)
    assert float(st.bristle.abs().max()) > 1e-3  # loaded: the friction carries the weight along the slope
    ctrl = torch.zeros(1, 200, 2, dtype=dt64)
    ctrl[:, 50:, 0], ctrl[:, 50:, 1] = 0.5, 0.4  # parked, then driving and turning
    full = mf.simulate(robot, terrain, ctrl, state=st, **how, **STICK)
    first = mf.simulate(robot, terrain, ctrl[:, :120], state=st, **how, **STICK)
    assert first.final.bristle is not None and not first.final.bristle.requires_grad
    rest = mf.simulate(robot, terrain, ctrl[:, 120:], state=first.final, **how, **STICK)
    tol = 1e-5 if how.get("method") == "adjoint" else 1e-12
    assert float((rest.x[:, -1] - full.x[:, -1]).abs().max()) < tol
    fin = first.final
    relaxed = mf.simulate(robot, terrain, ctrl[:, 120:], state=State(fin.x, fin.R, fin.v, fin.omega), **how, **STICK)
    assert float((relaxed.x[:, -1] - full.x[:, -1]).abs().max()) > 1e-3
    assert first.state(50).bristle is None  # only the last step's are kept


def test_a_state_with_bristles_of_the_wrong_shape_is_refused():
    robot, terrain = mf.Robot.preset("husky"), mf.Terrain.flat(size=32)
    st = place_on_terrain(robot, terrain)
    bad = State(st.x, st.R, st.v, st.omega, torch.zeros(1, robot.num_points + 1, 3))
    with pytest.raises(mf.errors.ShapeError, match="state.bristle"):
        mf.simulate(robot, terrain, torch.zeros(1, 5, 2), state=bad, **STICK)
    nan = State(st.x, st.R, st.v, st.omega, torch.full((1, robot.num_points, 3), float("nan")))
    with pytest.raises(mf.errors.NonFiniteError, match="state.bristle"):
        mf.simulate(robot, terrain, torch.zeros(1, 5, 2), state=nan, **STICK)


def test_the_kernel_reuses_a_freed_graphs_bristle_memory_never_a_live_one():
    """The saved bristles' buffer of a rollout whose graph is gone is reused by the next one (no fresh page faults),
    and a graph still alive keeps its own: its second backward gives the same gradient as its first."""
    import gc

    from monoforce.physics.kernel import _BRISTLES

    robot = mf.Robot.preset("husky")
    g = torch.Generator().manual_seed(0)
    base = 0.03 * torch.randn(1, 32, 32, generator=g)
    ctrl = torch.zeros(1, 60, 2)
    ctrl[..., 0], ctrl[..., 1] = 0.5, 0.4

    def run():
        h = base.clone().requires_grad_(True)
        tr = mf.simulate(robot, mf.Terrain(h), ctrl, backend="kernel", **STICK)
        return h, tr.x[:, -1].sum() + tr.x[..., 2].mean()

    gc.collect()  # earlier tests' graphs give their buffers back now, not in the middle of this test
    _BRISTLES.free = []
    h1, loss1 = run()
    first, = torch.autograd.grad(loss1, h1, retain_graph=True)
    h2, loss2 = run()  # graph 1 alive: its buffer is not handed out
    again, = torch.autograd.grad(loss1, h1)
    torch.testing.assert_close(again, first, rtol=0, atol=0)
    del h1, loss1
    gc.collect()
    torch.autograd.grad(loss2, h2)
    del h2, loss2
    gc.collect()
    before = {b.data_ptr() for b in _BRISTLES.free}  # both graphs gone: their buffers are free
    assert len(before) == 2
    h3, loss3 = run()
    after = {b.data_ptr() for b in _BRISTLES.free}
    assert len(after) == 1 and after < before  # it took one of them instead of allocating
    third, = torch.autograd.grad(loss3, h3)
    torch.testing.assert_close(third, first, rtol=0, atol=0)
