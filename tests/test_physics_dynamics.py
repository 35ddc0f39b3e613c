"""Physical behaviour of the engine: free fall, rest, driving, turning, slopes, steps, walls, energy."""
import math

import pytest
import torch

import monoforce as mf
from monoforce.geometry import GridSpec, rotation_angle
from monoforce.physics import GRAVITY, State, initial_state, place_on_terrain

# every test runs on the C rollout kernel and on the torch engine (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("physics_backend")

torch.manual_seed(0)


def plane(slope_x=0.0, slope_y=0.0, size=64, res=0.1, offset=0.0, dtype=torch.float32):
    X, Y = GridSpec(res, size).meshgrid(dtype=dtype)
    return (slope_x * X + slope_y * Y + offset)[None]


def test_free_fall_matches_semi_implicit_euler_exactly():
    r = mf.Robot.preset("husky").to(torch.float64)
    terr = mf.Terrain.flat(size=32, dtype=torch.float64)
    st = State.at_rest(torch.tensor([[0.0, 0.0, 5.0]], dtype=torch.float64))
    T = 50
    tr = mf.simulate(r, terr, torch.zeros(1, T, 2, dtype=torch.float64), state=st)
    k = torch.arange(1, T + 1, dtype=torch.float64)
    dt = 0.01
    z_expected = 5.0 - GRAVITY * dt * dt * k * (k + 1) / 2  # v_k = -g k dt, z_k = z_{k-1} + dt v_k
    assert torch.allclose(tr.x[0, :, 2], z_expected, atol=1e-9)
    assert torch.allclose(tr.v[0, :, 2], -GRAVITY * dt * k, atol=1e-9)
    assert torch.allclose(tr.x[0, :, :2], torch.zeros(T, 2, dtype=torch.float64))
    # continuous-time check: z(t) = z0 - g t^2 / 2 up to the O(dt) discretisation error
    assert abs(float(tr.x[0, -1, 2]) - (5.0 - 0.5 * GRAVITY * 0.5 ** 2)) < GRAVITY * dt * 0.5


def test_rest_on_flat_ground_no_drift_over_10_s():
    r = mf.Robot.preset("marv")
    terr = mf.Terrain.flat(size=32)
    st = initial_state(r, terr, settle=True)
    tr = mf.simulate(r, terr, torch.zeros(1, 1000, 2), state=st, return_contacts=True)
    drift = (tr.x[0, :, :2] - st.x[0, :2]).norm(dim=-1).max()
    assert float(drift) < 1e-3
    assert float(rotation_angle(st.R[0].T @ tr.R[0, -1])) < 1e-3
    assert float((tr.x[0, :, 2] - st.x[0, 2]).abs().max()) < 2e-3
    # at rest the terrain carries the weight: sum of vertical contact forces = M g
    fz = tr.contact_forces[0, -100:, :, 2].sum(-1)
    assert torch.allclose(fz, torch.full_like(fz, float(r.mass) * GRAVITY), rtol=1e-3)
    # static sinkage g / (f k) with f the mass fraction of the points in contact (DESIGN)
    pen = (-tr.points[0, -1, :, 2]).clamp_min(0)
    f = float(r.point_masses[pen > 0].sum() / r.mass)
    k = float(terr.stiffness.max())
    mean_pen = float((r.point_masses * pen).sum() / r.point_masses[pen > 0].sum())
    assert abs(mean_pen - GRAVITY / (f * k)) < 0.1 * GRAVITY / (f * k)


@pytest.mark.parametrize("name", ["marv", "tradr", "husky"])
def test_steady_speed_equals_commanded_track_speed(name):
    r = mf.Robot.preset(name)
    terr = mf.Terrain.flat(size=128)
    st = initial_state(r, terr, settle=True)
    c = torch.zeros(2, 250, 2)
    c[0, :, 0] = 0.5
    c[1, :, 0] = -1.0
    tr = mf.simulate(r, terr, c, state=st)
    vx = tr.v[:, -50:, 0].mean(-1)
    assert torch.allclose(vx, torch.tensor([0.5, -1.0]), rtol=0.02)
    assert float(tr.x[:, -1, 1].abs().max()) < 1e-3  # straight line


def test_turning_in_commanded_direction():
    r = mf.Robot.preset("tradr")
    terr = mf.Terrain.flat(size=128)
    st = initial_state(r, terr, settle=True)
    c = torch.tensor([[0.8, 0.5], [0.8, -0.5], [0.0, 0.6]]).unsqueeze(1).repeat(1, 300, 1)
    tr = mf.simulate(r, terr, c, state=st.expand(3))
    yaw = torch.atan2(tr.R[:, -1, 1, 0], tr.R[:, -1, 0, 0])
    assert float(yaw[0]) > 0.5 and float(yaw[1]) < -0.5 and float(yaw[2]) > 0.5  # positive ω turns left
    assert float(tr.x[0, -1, 1]) > 0.3 and float(tr.x[1, -1, 1]) < -0.3
    assert float(tr.x[2, -1, :2].norm()) < 0.05  # turning in place stays in place
    # the yaw rate approaches the command (skid-steer: long tracks slip sideways, so it is smaller)
    assert 0.1 < float(tr.omega[2, -50:, 2].mean()) <= 0.61


def test_slides_on_steep_slope_and_holds_on_gentle_one():
    r = mf.Robot.preset("tradr")
    res = {}
    for name, theta, mu in [("steep", math.radians(35), 0.5), ("gentle", math.radians(10), 0.8)]:
        terr = mf.Terrain(plane(math.tan(theta), size=96), friction=mu)
        st = place_on_terrain(r, terr)
        tr = mf.simulate(r, terr, torch.zeros(1, 300, 2), state=st)
        res[name] = (tr, theta, mu)
    tr, theta, mu = res["steep"]
    speed = tr.v[0, -1].norm()
    assert float(speed) > 1.0 and float(tr.v[0, -1, 0]) < 0  # slides downhill (-x)
    # on a slope steeper than atan(mu) the acceleration approaches g (sin θ - μ cos θ)
    acc = (tr.v[0, 150].norm() - tr.v[0, 50].norm()) / 1.0  # along the slope, before leaving the map
    assert abs(float(acc) - GRAVITY * (math.sin(theta) - mu * math.cos(theta))) < 0.25
    tr, theta, mu = res["gentle"]
    # regularized Coulomb friction: a parked robot creeps at |s| = 2 v_s atanh(tan θ / μ) (docs/physics.md)
    creep = 2 * r.slip_scale * math.atanh(math.tan(theta) / mu)
    v_late = tr.v[0, -100:, :2].norm(dim=-1).mean()
    assert float(v_late) < 1.3 * creep and float(v_late) < 0.05
    assert float(tr.x[0, -1, :2].norm()) < 0.1


def _tradr_towards(height, T=450, speed=1.0):
    r = mf.Robot.preset("tradr")
    terr = mf.Terrain(height)
    st = place_on_terrain(r, terr, x=-2.0)
    c = torch.zeros(1, T, 2)
    c[..., 0] = speed
    return r, mf.simulate(r, terr, c, state=st, return_contacts=True)


def test_climbs_low_step_but_is_stopped_by_wall():
    X, _ = GridSpec(0.1, 96).meshgrid()
    step = torch.where(X > 0.0, 0.08, 0.0)[None]
    _, tr = _tradr_towards(step)
    assert float(tr.x[0, -1, 0]) > 1.5  # drove on past the step
    assert abs(float(tr.x[0, -1, 2]) - (0.08 + float(tr.x[0, 0, 2]))) < 0.03  # and is on top of it
    # a 0.5 m wall (taller than the tracks) stops it; see docs/physics.md for the limits of walls
    # represented in a heightmap (a one-cell-thick 1 m cliff hit at 1 m/s can throw a robot up)
    wall = torch.where(X > 0.0, 0.5, 0.0)[None]
    _, tr = _tradr_towards(wall, speed=0.5)
    front = tr.points[0, :, :, 0].max(-1).values
    assert float(front.max()) < 0.15  # no point went (much) into the wall
    assert float(tr.x[0, -1, 0]) < -0.4 and float(tr.x[0, -1, 2]) < 0.5  # stopped in front, not on top
    assert torch.isfinite(tr.x).all()
    # stopped upright, at the wall: a robot flipped over (body-up z < cos 60 deg) or thrown back also
    # ends "in front, not on top"
    assert float(tr.R[0, :, 2, 2].min()) > math.cos(math.radians(60.0))
    assert float(tr.x[0, -1, 0]) > float(tr.x[0, :, 0].max()) - 0.2


def test_sinks_through_soft_layer_to_support_below():
    """Soft vegetation/mud layer as an external spring force above a rigid support 0.3 m lower."""
    r = mf.Robot.preset("tradr")
    terr = mf.Terrain(plane(size=48, offset=-0.3))
    visible = 0.0
    m = r.point_masses

    def layer(k_soft):
        def force(q, qd, t):
            depth = (visible - q[..., 2]).clamp_min(0)
            fz = m * (k_soft * depth - 5.0 * qd[..., 2]) * (depth > 0)
            return torch.stack([torch.zeros_like(fz), torch.zeros_like(fz), fz.clamp_min(0)], -1)
        return force

    st0 = place_on_terrain(r, mf.Terrain(plane(size=48)))  # resting on the visible surface
    soft = mf.simulate(r, terr, torch.zeros(1, 300, 2), state=st0, external_force=layer(5.0))
    firm = mf.simulate(r, terr, torch.zeros(1, 300, 2), state=st0, external_force=layer(3000.0))
    rest_height = float(st0.x[0, 2])
    assert abs(float(soft.x[0, -1, 2]) - (rest_height - 0.3)) < 0.04  # sank onto the support
    assert abs(float(firm.x[0, -1, 2]) - rest_height) < 0.04  # a firm layer holds it up


def _energy(r, tr, k):
    """Kinetic + gravitational + spring energy of the CoG state (flat ground at z = 0), J."""
    Rm = tr.R[0]
    rc = (Rm @ r.cog.to(Rm.dtype)).squeeze(-1) if False else torch.einsum("tij,j->ti", Rm, r.cog.to(Rm.dtype))
    w = tr.omega[0]
    vc = tr.v[0] + torch.linalg.cross(w, rc)
    zc = tr.x[0, :, 2] + rc[:, 2]
    Jw = Rm @ r.inertia.to(Rm.dtype) @ Rm.transpose(-1, -2)
    kin = 0.5 * float(r.mass) * (vc * vc).sum(-1) + 0.5 * torch.einsum("ti,tij,tj->t", w, Jw, w)
    pot = float(r.mass) * GRAVITY * zc
    pen = (-tr.points[0, :, :, 2]).clamp_min(0)
    spring = 0.5 * k * (r.point_masses.to(Rm.dtype) * pen * pen).sum(-1)
    return kin + pot + spring


def test_energy_never_grows_without_drive():
    r = mf.Robot.preset("marv").to(torch.float64)
    terr = mf.Terrain.flat(size=32, dtype=torch.float64)
    from monoforce.geometry import rpy_to_matrix
    R0 = rpy_to_matrix(torch.tensor(0.2), torch.tensor(-0.15), torch.tensor(0.3)).double()[None]
    st = State(torch.tensor([[0.0, 0.0, 0.4]], dtype=torch.float64), R0,
               torch.tensor([[0.3, -0.2, 0.0]], dtype=torch.float64), torch.tensor([[0.5, 0.2, -0.4]], dtype=torch.float64))
    tr = mf.simulate(r, terr, torch.zeros(1, 300, 2, dtype=torch.float64), state=st, return_contacts=True)
    E = _energy(r, tr, float(terr.stiffness.max()))
    drop = float(r.mass) * GRAVITY * 0.4
    assert float((E - E[0]).max()) < 0.01 * drop
    # and it is monotone up to the O(dt) oscillation of the semi-implicit integrator
    assert float((E[1:] - torch.cummin(E, 0).values[:-1]).max()) < 0.01 * drop
    assert float(E[-1]) < float(E[0]) - 0.5 * drop  # the contact damping dissipated most of the drop


def test_rotation_stays_orthonormal_on_long_runs():
    r = mf.Robot.preset("marv")
    X, Y = GridSpec(0.1, 128).meshgrid()
    bumps = (0.08 * torch.sin(1.7 * X) * torch.cos(1.3 * Y))[None]
    terr = mf.Terrain(bumps)
    c = torch.tensor([0.7, 0.45]).repeat(1, 1200, 1)
    tr = mf.simulate(r, terr, c)
    R = tr.R[0]
    err = (R.transpose(-1, -2) @ R - torch.eye(3)).abs().amax((-1, -2))
    assert float(err.max()) < 2e-5
    assert torch.allclose(torch.linalg.det(R), torch.ones(R.shape[0]), atol=2e-5)


def test_batched_equals_one_by_one():
    r = mf.Robot.preset("husky")
    X, Y = GridSpec(0.1, 64).meshgrid()
    heights = torch.stack([0.1 * torch.sin(X), 0.05 * X, 0.1 * torch.cos(Y + X)])
    fr = torch.stack([torch.full_like(X, 0.5), torch.full_like(X, 0.9), 0.6 + 0.2 * torch.sin(Y)])
    terr = mf.Terrain(heights, friction=fr)
    c = torch.randn(3, 2, 80, 2) * torch.tensor([0.5, 0.4])
    tr = mf.simulate(r, terr, c)
    for b in range(3):
        for k in range(2):
            one = mf.simulate(r, terr.select(b), c[b:b + 1, k])
            assert torch.allclose(tr.x[b, k], one.x[0], atol=1e-5), (b, k)
            assert torch.allclose(tr.R[b, k], one.R[0], atol=1e-5), (b, k)


def test_flippers_move_points_kinematically_and_lift_the_body():
    r = mf.Robot.preset("marv")
    on_front = (r.point_flipper == 0)
    up = r.points_at(torch.tensor([0.5, 0.5, 0.5, 0.5]))
    tip = r.points[on_front, 0].argmax()
    assert float(up[on_front][tip, 2]) > 0.1  # positive angle raises the tip
    joint = r.flipper_joints[0]
    d0 = (r.points[on_front] - joint).norm(dim=-1)
    d1 = (up[on_front] - joint).norm(dim=-1)
    assert torch.allclose(d0, d1, atol=1e-6)  # rigid rotation about the joint
    body = r.point_flipper < 0
    assert torch.equal(up[body], r.points[body])
    terr = mf.Terrain.flat(size=32)
    st = place_on_terrain(r, terr)
    T = 200
    angles = torch.zeros(1, T, 4)
    angles[0, :, :] = torch.linspace(0, -0.7, T)[:, None]  # push all flippers down: body is lifted
    tr = mf.simulate(r, terr, torch.zeros(1, T, 2), state=st, flippers=angles, return_contacts=True)
    assert float(tr.x[0, -1, 2] - tr.x[0, 0, 2]) > 0.05
    # the simulated points (at the start of the last step) are the kinematically rotated ones
    expect = r.points_at(angles[0, -1]) - r.cog
    got = (tr.points[0, -1] - (tr.x[0, -2] + tr.R[0, -2] @ r.cog)) @ tr.R[0, -2]
    assert torch.allclose(got, expect, atol=1e-4)


def test_leaving_the_map_is_flagged_and_edge_replicated():
    r = mf.Robot.preset("tradr")
    terr = mf.Terrain.flat(size=32)  # 3.2 m map
    c = torch.zeros(1, 400, 2)
    c[..., 0] = 1.0
    tr = mf.simulate(r, terr, c)
    assert torch.isfinite(tr.x).all()
    assert not bool(tr.left_map[0, 0]) and bool(tr.left_map[0, -1])
    assert float(tr.v[0, -1, 0]) > 0.95  # keeps driving on the replicated edge
    first = int(torch.nonzero(tr.left_map[0])[0])
    assert abs(float(tr.x[0, first, 0] + r.cog[0]) - 1.6) < 0.02


def test_adjoint_method_agrees_with_euler():
    r = mf.Robot.preset("tradr").to(torch.float64)
    h = (0.05 * plane(0.2, size=32, dtype=torch.float64)).requires_grad_(True)
    terr = mf.Terrain(h)
    st = place_on_terrain(r, mf.Terrain(h.detach()))
    c = torch.tensor([[0.6, 0.2]], dtype=torch.float64).repeat(1, 40, 1)
    out = {}
    for m in ("euler", "adjoint"):
        tr = mf.simulate(r, terr, c, state=st, method=m)
        g, = torch.autograd.grad(tr.x[0, -1, 0] + tr.x[0, :, 2].sum(), [h])
        out[m] = (tr.x, g)
    assert float((out["euler"][0] - out["adjoint"][0]).detach().abs().max()) < 0.02
    cos = torch.nn.functional.cosine_similarity(out["euler"][1].flatten(), out["adjoint"][1].flatten(), 0)
    assert float(cos) > 0.9
