"""``interpolation="cliff"``: bilinear on smooth ground, a steep jump between neighbouring nodes as a
near-vertical face (docs/physics.md, "Cliffs").

Checked: the ramp width law (continuous, 1 below the start, the face slope it promises); a face is a jump
that its neighbouring edges do not continue (an even ramp stays a ramp); smooth ground is
the bilinear surface bit for bit; the surface is continuous across cell edges (so the contact potential
is); the kernel equals the torch engine (trajectories and every gradient) with faces present; gradcheck
of the surface; coasting into a face creates no energy; the stability
check sub-steps for the narrowed faces; a wall one cell thick stops what the bilinear ramp lets climb."""
from __future__ import annotations

import pytest
import torch
from torch.autograd import gradcheck

import monoforce as mf
from monoforce.physics import State, kernel, place_on_terrain
from monoforce.physics.constants import CLIFF_FACE_SLOPE, CLIFF_SLOPE_FULL, CLIFF_SLOPE_START
from monoforce.physics.contact import cliff_width, cliff_widths
from monoforce.physics.stability import max_stable_dt

needs_kernel = pytest.mark.skipif(not kernel.available(), reason="kernel unavailable")
CLIFF = dict(interpolation="cliff")


def _step_map(S=48, res=0.1, heights=(0.4,), dtype=torch.float64, noise=0.0, seed=0):
    """``[B, S, S]``: flat, a step of each height along x at x > 0.5 m, a ledge in the y direction and, with
    ``noise``, a little roughness (jumps far below the cliff start)."""
    X, Y = mf.Terrain.flat(size=S, resolution=res).grid.meshgrid(dtype=dtype)
    g = torch.Generator().manual_seed(seed)
    maps = []
    for H in heights:
        h = H * (X > 0.5).to(dtype) + 0.5 * H * ((Y > 0.8) & (X < 0.0)).to(dtype)
        maps.append(h + noise * torch.rand(S, S, generator=g, dtype=dtype))
    return torch.stack(maps)


def test_ramp_width_law():
    j = torch.linspace(0.0, 15.0, 3001, dtype=torch.float64)
    w = cliff_width(j)
    assert bool((w[j <= CLIFF_SLOPE_START] == 1.0).all())
    assert bool((w > 0).all()) and bool((w <= 1).all())
    assert float((w[1:] - w[:-1]).abs().max()) < 1e-2  # continuous (no jump at either threshold)
    # beyond the full jump the face keeps the promised slope until the bilinear ramp is that steep itself
    beyond = (j >= CLIFF_SLOPE_FULL) & (j <= CLIFF_FACE_SLOPE)
    torch.testing.assert_close(j[beyond] / w[beyond], torch.full_like(j[beyond], CLIFF_FACE_SLOPE))
    assert bool((w[j >= CLIFF_FACE_SLOPE] == 1.0).all())
    # between the thresholds the face steepens monotonically
    band = (j > CLIFF_SLOPE_START) & (j < CLIFF_SLOPE_FULL)
    slope = j[band] / w[band]
    assert bool((slope[1:] > slope[:-1]).all())


def _profile_widths(nodes, res=0.1):
    """The x ramp widths ``[n - 1]`` of a height profile along x (nodes ``[n]`` m, constant along y)."""
    h = torch.as_tensor(nodes, dtype=torch.float64)[None, :, None].expand(1, len(nodes), 4)
    return cliff_widths(h, res)[0, 0, :-1, 0]


def test_a_face_is_a_jump_its_neighbours_do_not_continue():
    """A step and a one-cell wall become faces; an even ramp, however steep, stays the bilinear ramp over its
    whole length, ends included (the synthetic world's bevelled obstacles are such ramps); a step on a slope
    keeps the part of its jump that the slope does not explain."""
    step = _profile_widths([0, 0, 0, 0.4, 0.4, 0.4])
    assert float(step[2]) == pytest.approx(0.4 / (0.1 * CLIFF_FACE_SLOPE)) and bool((step[[0, 1, 3, 4]] == 1).all())
    wall = _profile_widths([0, 0, 0.4, 0, 0])
    assert bool((wall[1:3] < 1).all()) and torch.equal(wall[1], wall[2]) and bool((wall[[0, 3]] == 1).all())
    assert bool((_profile_widths([0, 0, 0.33, 0.66, 1.0, 1.0, 1.0]) == 1).all())  # 73 deg over 3 cells
    assert bool((_profile_widths([1.0, 1.0, 0.67, 0.33, 0, 0]) == 1).all())  # the same, downhill
    on_slope = _profile_widths([0, 0.02, 0.04, 0.44, 0.46, 0.48])
    assert float(on_slope[2]) == pytest.approx(0.38 / (0.1 * CLIFF_FACE_SLOPE))
    # continuous in the heights: a ramp turning into a step narrows gradually, never by a jump
    tops = torch.linspace(0.0, 0.4, 4001, dtype=torch.float64)
    w = torch.stack([_profile_widths([0, 0, 0.4 - t, 0.4, 0.4])[2] for t in tops])
    assert float((w[1:] - w[:-1]).abs().max()) < 0.002  # the law's slope, 0.75 per cell's worth, x (2 x 1e-4 m) / res


def test_smooth_ground_is_the_bilinear_surface_bit_for_bit():
    """Jumps below the start (a face elsewhere on the map): the cliff lookup returns the bilinear heights and
    slopes exactly."""
    g = torch.Generator().manual_seed(3)
    h = 0.1 * CLIFF_SLOPE_START * 0.5 * torch.rand(1, 32, 32, generator=g, dtype=torch.float64)  # |jump| < start
    X, _ = mf.Terrain.flat(size=32).grid.meshgrid(dtype=torch.float64)
    terrain = mf.Terrain(h + 0.4 * (X > 1.0))
    assert mf.physics.contact.face_widths(terrain, "cliff") is not None
    robot = mf.Robot.preset("tradr").to(torch.float64)
    x = 2.0 * torch.rand(1, 500, generator=g, dtype=torch.float64) - 1.5  # x < 0.5 m, away from the face
    y = 3.0 * torch.rand(1, 500, generator=g, dtype=torch.float64) - 1.5
    off = torch.zeros(1, 1, dtype=torch.long)
    looks = [mf.physics.contact.ContactModel(robot, terrain, interpolation=i, accumulate=False).lookup(x, y, off)
             for i in ("bilinear", "cliff")]
    for name in ("h", "hx", "hy"):
        assert torch.equal(getattr(looks[0], name), getattr(looks[1], name)), name


def test_surface_is_continuous_and_its_slopes_are_its_derivative():
    """Across a face: heights on both sides of every cell edge agree (the potential 1/2 m k phi^2 is
    continuous, hence conservative), the face is CLIFF_FACE_SLOPE steep, and hx is dh/dx."""
    res = 0.1
    terrain = mf.Terrain(_step_map(heights=(0.3,), res=res))
    model = mf.physics.contact.ContactModel(mf.Robot.preset("tradr").to(torch.float64), terrain, interpolation="cliff",
                                            accumulate=False)
    x = torch.linspace(0.2, 0.8, 6001, dtype=torch.float64)[None]
    look = model.lookup(x, torch.zeros_like(x), torch.zeros(1, 1, dtype=torch.long))
    h, hx = look.h[0], look.hx[0]
    dx = float(x[0, 1] - x[0, 0])
    assert float((h[1:] - h[:-1]).abs().max()) <= CLIFF_FACE_SLOPE * dx * 1.01  # no jump anywhere
    assert float(hx.max()) == pytest.approx(CLIFF_FACE_SLOPE, rel=1e-9)  # 0.3 m over a cell: a face of slope 10
    assert float(h.min()) == pytest.approx(0.0, abs=1e-12) and float(h.max()) == pytest.approx(0.3, abs=1e-12)
    mid = 0.5 * (hx[1:] + hx[:-1])
    smooth = (hx[1:] - hx[:-1]).abs() < 1e-9  # away from the ramp's kinks
    torch.testing.assert_close(((h[1:] - h[:-1]) / dx)[smooth], mid[smooth], atol=1e-6, rtol=1e-6)


@needs_kernel
@pytest.mark.parametrize("friction_model", ["regularized", "stick"])
def test_kernel_equals_the_torch_engine_with_faces(friction_model):
    """Trajectories and every gradient (the ramp widths' included; a straight wall ties its two edges) on
    faces in the narrowing band and beyond it. The uniform stiffness map also checks the stiffness
    gradient of penetrating points that do not push (the -1/2 m phi^2 grad k term)."""
    from test_physics_kernel import assert_same, controls, run

    dtype = torch.float64
    robot = mf.Robot.preset("husky").to(dtype)
    # steps in the narrowing band (0.2 m: 2 cells' worth) and beyond it (0.4 m), on rough ground
    h = _step_map(heights=(0.2, 0.4), noise=0.02)
    maps = (h, torch.full_like(h, 3000.0), torch.full_like(h, 50.0), torch.full_like(h, 0.8))
    st0 = place_on_terrain(robot, mf.Terrain(h), x=0.1)
    st = State(st0.x, st0.R, torch.tensor([[1.0, 0.1, 0.0]] * 2, dtype=dtype), torch.zeros(2, 3, dtype=dtype))
    ctrl = controls((2,), 80, dtype)
    ref = run("torch", robot, maps, ctrl, st, interpolation="cliff", friction_model=friction_model)
    got = run("kernel", robot, maps, ctrl, st, interpolation="cliff", friction_model=friction_model)
    assert float(ref[0].x[..., -1, 0].min().detach()) > 0.1  # both robots' fronts (0.5 m ahead of base_link) reach the faces
    assert_same(ref, got, 1e-9)


@needs_kernel
def test_kernel_equals_the_torch_engine_with_faces_on_a_shared_map():
    """One map (batch 1) shared by 2 x 3 rollouts, with the faces' sub-steps: the kernel reads the one width table for
    every rollout and sums their width gradients into it."""
    from test_physics_kernel import assert_same, controls, run

    dtype = torch.float64
    robot = mf.Robot.preset("tradr").to(dtype)
    h = _step_map(heights=(0.35,), noise=0.02)
    maps = (h, torch.full_like(h, 3000.0), torch.full_like(h, 50.0), torch.full_like(h, 0.8))
    st0 = place_on_terrain(robot, mf.Terrain(h), x=0.0)
    v = torch.tensor([1.0, 0.0, 0.0], dtype=dtype).expand(2, 3, 3)
    st = State(st0.x[:, None].expand(2, 3, 3), st0.R[:, None].expand(2, 3, 3, 3), v, torch.zeros_like(v))
    ctrl = controls((2, 3), 60, dtype)
    ref = run("torch", robot, maps, ctrl, st)  # auto: 7 sub-steps for the faces' stiffness
    got = run("kernel", robot, maps, ctrl, st)
    assert float(ref[0].x[..., 0].max().detach()) > 0.1  # the fronts (0.5 m ahead of base_link) reach the face
    assert_same(ref, got, 1e-9)


def test_gradcheck_of_the_cliff_surface():
    """Finite differences of h, hx, hy w.r.t. the map's heights (through the ramp widths, faces in the
    narrowing band and beyond it, a step on a slope) and the points' coordinates, points on the faces and
    on the flats. (The kernel's reverse pass is checked against this autograd by the parity test above.)"""
    dtype = torch.float64
    g = torch.Generator().manual_seed(5)
    S = 8
    X, _ = mf.Terrain.flat(size=S).grid.meshgrid(dtype=dtype)
    h = (0.2 * (X > 0.0) + 0.25 * (X > 0.15) + 0.02 * X + 0.01 * torch.rand(S, S, generator=g, dtype=dtype))[None]
    robot = mf.Robot.preset("tradr").to(dtype)
    # cells' x offsets spread over the faces (u in 0.3-0.7) and the flats; y anywhere
    a = torch.cat([0.5 + 0.4 * (torch.rand(12, generator=g, dtype=dtype) - 0.5),
                   torch.rand(12, generator=g, dtype=dtype)])
    i = torch.randint(1, S - 2, (24,), generator=g)
    qx = ((i.to(dtype) + a) - (0.5 * S - 0.5)) * 0.1
    qy = (torch.rand(24, generator=g, dtype=dtype) - 0.5) * 0.5
    off = torch.zeros(1, 1, dtype=torch.long)

    def surface(height, x, y):
        model = mf.physics.contact.ContactModel(robot, mf.Terrain(height), interpolation="cliff", accumulate=False)
        look = model.lookup(x[None], y[None], off)
        return look.h, look.hx, look.hy

    # no point on a shoulder's kink (where the surface is C1 but its slope is not differentiable)
    model = mf.physics.contact.ContactModel(robot, mf.Terrain(h), interpolation="cliff", accumulate=False)
    assert bool((model.lookup(qx[None], qy[None], off).hx.abs() > 0).any())
    assert gradcheck(surface, (h.clone().requires_grad_(), qx.clone().requires_grad_(), qy.clone().requires_grad_()),
                     eps=1e-7, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("robot_name", ["tradr", "husky"])
def test_coasting_into_a_face_creates_no_energy(robot_name):
    """friction 0, no drive, 1 m/s into a 0.6 m step: mechanical energy stays at its start (+ 5 % of the
    kinetic energy for the integrator) and the robot does not flip."""
    from test_physics_contact import energy_history

    dtype = torch.float64
    robot = mf.Robot.preset(robot_name).to(dtype)
    X, _ = mf.Terrain.flat(size=96).grid.meshgrid(dtype=dtype)
    terrain = mf.Terrain(torch.where(X > 1.0, 0.6, 0.0).to(dtype)[None], friction=0.0)
    st = place_on_terrain(robot, terrain, x=-1.0)
    st = State(st.x, st.R, torch.tensor([[1.0, 0.0, 0.0]], dtype=dtype), torch.zeros(1, 3, dtype=dtype))
    tr = mf.simulate(robot, terrain, torch.zeros(1, 300, 2, dtype=dtype), state=st, **CLIFF)
    E0, E = energy_history(robot, tr)
    R = tr.R[0]
    assert float(E.max()) <= float(E0.max()) + 0.05 * 0.5 * float(robot.mass)
    assert float(R[:, 2, 2].min()) > 0.9
    assert float(tr.x[0, :, 0].max()) < 1.0  # it never got onto the step


def test_placement_and_settling_use_the_cliff_surface():
    """simulate(state=None) and initial_state put the robot on the surface the rollout uses: no point
    below the cliff surface after placement, and settling on it ends at rest."""
    robot = mf.Robot.preset("husky")
    terrain = mf.Terrain(_step_map(heights=(0.3,), dtype=torch.float32))
    for x in (0.25, 0.5, 0.6):  # straddling the face at x = 0.55 m
        st = place_on_terrain(robot, terrain, x=x, interpolation="cliff")
        model = mf.physics.contact.ContactModel(robot, terrain, interpolation="cliff", accumulate=False)
        q = st.x[:, None] + robot.points @ st.R[0].T
        h = model.lookup(q[..., 0], q[..., 1], torch.zeros(1, 1, dtype=torch.long)).h
        assert float((h - q[..., 2]).max()) == pytest.approx(0.0, abs=1e-5)  # touching, not penetrating
    settled = mf.physics.initial_state(robot, terrain, x=0.6, interpolation="cliff")
    tr = mf.simulate(robot, terrain, torch.zeros(1, 100, 2), state=settled, **CLIFF)
    # at rest with its front wheels on the 0.3 m step: tilted by about atan(0.3 / 0.51) = 30 deg, not flipped
    assert float(tr.v[0, -1].norm()) < 0.05 and float(tr.R[0, -1, 2, 2]) > 0.7
    default = mf.simulate(robot, terrain, torch.zeros(1, 1, 2), **CLIFF).initial
    assert torch.allclose(default.x, place_on_terrain(robot, terrain, interpolation="cliff").x)


def test_the_stability_check_sub_steps_for_the_narrowed_faces():
    robot = mf.Robot.preset("tradr")
    smooth = mf.Terrain(_step_map(heights=(0.1,), dtype=torch.float32))  # 1 cell's worth: bilinear
    wall = mf.Terrain(_step_map(heights=(0.5,), dtype=torch.float32))
    bilinear = dict(interpolation="bilinear")
    assert max_stable_dt(robot, smooth, interpolation="cliff") == max_stable_dt(robot, smooth, **bilinear)
    # a 0.5 m jump: slope 5 bilinear, CLIFF_FACE_SLOPE as a face; the normal mode's stiffness grows with L^2
    assert max_stable_dt(robot, wall, interpolation="cliff") < 0.7 * max_stable_dt(robot, wall, **bilinear)
    tr = mf.simulate(robot, wall, torch.full((1, 200, 2), 1.0), **CLIFF)  # auto sub-steps: stays finite
    assert bool(torch.isfinite(tr.x).all())


def test_a_wall_one_cell_thick_stops_what_the_bilinear_ramp_lets_climb():
    """marv at 1 m/s into a 0.3 m wall one cell thick (above its flat running gear, 0.18 m): over the
    bilinear 72 deg tent it climbs, against the cliff face it is stopped, upright."""
    from test_physics_contact import obstacle, start_at_obstacle, world_points

    robot = mf.Robot.preset("marv")
    terrain = mf.Terrain(obstacle(0.3, 1)[None], stiffness=5000.0, damping=20.0)
    st = start_at_obstacle(robot, terrain, torch.tensor([1.0]), gap=0.2)
    ctrl = torch.zeros(1, 300, 2)
    ctrl[..., 0] = 1.0
    front = {}
    for interp in ("bilinear", "cliff"):
        tr = mf.simulate(robot, terrain, ctrl, state=st, interpolation=interp)
        front[interp] = float(world_points(robot, tr.x, tr.R)[..., 0].max())
        if interp == "cliff":
            assert float(tr.R[0, :, 2, 2].min()) > 0.7
    assert front["bilinear"] > 0.15 and front["cliff"] < 0.15, front
