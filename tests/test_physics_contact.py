"""Contact at obstacles behaves as a physicist expects (walls, steps, slopes).

Written against the public API only (``monoforce.simulate``, ``Robot.preset``, ``Terrain``,
``initial_state`` / ``place_on_terrain``; ``backend="torch"`` + ``return_contacts=True`` where per-point
forces are needed), so it checks whatever contact model is in the tree:

* energy audit: coasting into steps and walls never gains mechanical energy; driving gains at most
  the work the tracks can do;
* no tunnelling: no preset passes through a wall one cell thick, nor is thrown by it;
* climbing from geometry: a wheel does not climb much more than its radius, a track about its front
  arc, marv's raised flippers climb what flat ones cannot;
* parked on a slope below the friction angle the robot stays put; the hold/slide threshold is atan mu;
* no chatter at rest with ``substeps="auto"``;
* gradients at a wall impact are finite, bounded and match finite differences.

The grids here are representative subsets; ``benchmarks/contact.py`` runs the full grid.
"""
import math

import pytest
import torch

import monoforce as mf
from monoforce.geometry import GridSpec
from monoforce.physics import GRAVITY, State, initial_state, place_on_terrain

RES = 0.1  # m, the default map resolution
SIZE = 64  # cells: a 6.4 m map centred on the origin; obstacles start at x = 0
PRESETS = ("marv", "tradr", "husky")
HEIGHTS = (0.3, 0.6, 1.0)  # m
THICKNESS = (1, 2, 3, None)  # cells; None = a full step (a plateau to the map edge)
SPEEDS = (0.5, 1.0, 2.0)  # m/s


# ----------------------------------------------------------------------------- helpers
def obstacle(height, cells, size=SIZE, res=RES, dtype=torch.float32):
    """``[size, size]`` heights: 0 m, and ``height`` m on the cells whose centres lie in
    ``0 < x < cells * res`` (a wall ``cells`` cells thick) or ``x > 0`` (``cells=None``: a step).

    The bilinear surface rises from 0 at x = -res/2 to ``height`` at x = res/2."""
    X, _ = GridSpec(res, size).meshgrid(dtype=dtype)
    inside = X > 0.0 if cells is None else (X > 0.0) & (X < cells * res)
    return torch.where(inside, height, 0.0).to(dtype)


def _rot(R, p):
    """``R [..., 3, 3] @ p [..., 3]`` (broadcast)."""
    return (R @ p.unsqueeze(-1)).squeeze(-1)


def mechanical_energy(robot, x, R, v, omega):
    """``E = 1/2 M |v_c|^2 + 1/2 w^T (R J R^T) w + M g z_c`` J of base_link states (``x, v, omega [..., 3]``,
    ``R [..., 3, 3]``, map frame); the CoG ``x_c = x + R c``, ``v_c = v + w x R c`` (``c = robot.cog``)."""
    M = float(robot.mass)
    rc = _rot(R, robot.cog.to(x.dtype))
    vc = v + torch.linalg.cross(omega, rc, dim=-1)
    Jw = _rot(R @ robot.inertia.to(x.dtype) @ R.transpose(-1, -2), omega)
    return 0.5 * M * (vc * vc).sum(-1) + 0.5 * (omega * Jw).sum(-1) + M * GRAVITY * (x[..., 2] + rc[..., 2])


def energy_history(robot, traj):
    """``E0 [...]`` J at t = 0 and ``E [..., T]`` J after each step."""
    st = traj.initial
    E0 = mechanical_energy(robot, st.x, st.R, st.v, st.omega)
    return E0, mechanical_energy(robot, traj.x, traj.R, traj.v, traj.omega)


def world_points(robot, x, R, flippers=None):
    """The robot's points ``[..., N, 3]`` m in the map frame for base poses ``x [..., 3]``, ``R [..., 3, 3]``."""
    p = robot.points_at(None if flippers is None else torch.as_tensor(flippers, dtype=x.dtype))
    p = p.to(x.dtype)
    return x.unsqueeze(-2) + p @ R.transpose(-1, -2)


def sinkage_energy(robot, state, stiffness):
    """``U_s = sum_i 1/2 m_i k phi_i^2`` J, the contact's elastic energy of ``state`` resting on flat
    ground at z = 0 (phi_i = max(0, -z_i) the penetration): the energy the contact may return."""
    q = world_points(robot, state.x, state.R)
    phi = (-q[..., 2]).clamp_min(0.0)
    return 0.5 * stiffness * (robot.point_masses.to(q.dtype) * phi * phi).sum(-1)


def start_at_obstacle(robot, terrain, speed, gap=0.01, flippers=None):
    """The robot at rest (settled, static sinkage) on the flat ground before an obstacle at x = 0, its
    front point ``gap`` m before the foot of the ramp (x = -res/2), then given a forward velocity
    ``speed [B]`` m/s (base_link, map frame)."""
    pts = robot.points_at(None if flippers is None else torch.as_tensor(flippers, dtype=robot.dtype))
    x0 = -0.5 * terrain.resolution - gap - float(pts[:, 0].max())
    st = initial_state(robot, terrain, x=x0, flippers=flippers)
    v = torch.zeros_like(st.x)
    v[:, 0] = torch.as_tensor(speed, dtype=st.x.dtype)
    return State(st.x, st.R, v, torch.zeros_like(st.x))


def grid(friction=0.8, cases=None, dtype=torch.float32):
    """A batch of obstacle worlds: ``cases`` = list of (height, cells, speed) -> Terrain, speeds [B]."""
    cases = cases or [(H, c, v) for H in HEIGHTS for c in THICKNESS for v in SPEEDS]
    h = torch.stack([obstacle(H, c, dtype=dtype) for H, c, _ in cases])
    fr = torch.as_tensor(friction, dtype=dtype).expand(len(cases)).reshape(-1, 1, 1)
    terrain = mf.Terrain(h, friction=fr)
    return terrain, torch.tensor([v for _, _, v in cases], dtype=dtype), cases


# ----------------------------------------------------------------------------- energy audit
# Tolerance of the audit (J). The terrain force is passive when it derives from a potential
# U = sum_i 1/2 m_i k phi_i^2 plus damping and friction that only dissipate: then the total energy
# E + U never grows, so the mechanical energy can exceed its start by at most the elastic energy
# stored at the start, U_s (the static sinkage, a few J). On top of that, semi-implicit Euler
# conserves a shadow energy that differs from E + U by O(w dt) of the energy in the stiff contact
# mode (w = sqrt(k_eff), w dt <= 1.5 at the stability limit); the impact puts at most the starting
# kinetic energy K_0 into that mode, so the discretisation adds a fraction of K_0 (for symplectic Euler
# up to (w dt / 2) / (1 - w dt / 2) of it, less with damping). Measured with the passive model at the
# default contact (k 3000, d 50, dt 0.01 s, substeps="auto"): E_max - E_0 - U_s <= -0.04 K_0 on this
# grid; on the benchmark's soft, lightly damped contact (k 1000, d 8, w dt = 1.0) up to 0.16 K_0, which
# halving dt removes (BENCHMARKS.md, Contact). The model before issue 11 gained up to 61 K_0 here.
ENERGY_TOL_K0 = 0.1  # fraction of the starting kinetic energy
ENERGY_TOL_ABS = 0.5  # J, rounding of float32 energies of ~200 J robots a few dm above z = 0


def _coasting_case(robot_name, friction):
    robot = mf.Robot.preset(robot_name)
    terrain, speed, cases = grid(friction=friction)
    st = start_at_obstacle(robot, terrain, speed)
    T = 150  # 1.5 s: at 0.5 m/s 0.75 m into the obstacle's place
    tr = mf.simulate(robot, terrain, torch.zeros(len(cases), T, 2), state=st, substeps="auto")
    E0, E = energy_history(robot, tr)
    K0 = 0.5 * float(robot.mass) * speed ** 2
    Us = sinkage_energy(robot, st, float(terrain.stiffness.max()))
    gain = E.max(-1).values - E0
    allowed = ENERGY_TOL_K0 * K0 + Us + ENERGY_TOL_ABS
    return robot, tr, cases, gain, allowed, K0


@pytest.mark.parametrize("friction", [0.0, 0.8])
@pytest.mark.parametrize("robot_name", PRESETS)
def test_coasting_into_obstacles_gains_no_energy(robot_name, friction):
    """No drive: walls 1/2/3 cells thick and full steps 0.3/0.6/1 m high hit at 0.5/1/2 m/s — the
    mechanical energy never exceeds its start (plus the stored sinkage energy and the integrator's
    O(dt) share of the kinetic energy)."""
    robot, tr, cases, gain, allowed, K0 = _coasting_case(robot_name, friction)
    assert torch.isfinite(tr.x).all()
    bad = [(H, c, v, round(float(g), 2), round(float(a), 2), round(float(g / k), 2))
           for (H, c, v), g, a, k in zip(cases, gain, allowed, K0) if not g <= a]
    assert not bad, (f"{robot_name} mu={friction}: energy gain above the bound in {len(bad)}/{len(cases)} cases "
                     f"(height m, cells, speed m/s, gain J, allowed J, gain/K0): {bad[:8]}")


def _drive_bound(robot, tr, controls, mu):
    """Upper bound ``W [..., T]`` J of the work the tracks did up to each step.

    The friction force of point i is tangential, ``|f_t,i| <= mu N_i`` and ``|f_i|^2 = N_i^2 + |f_t,i|^2``,
    so ``|f_t,i| <= mu / sqrt(1 + mu^2) |f_i|``. Its power on the body is ``f_t . v_t = u_i f_t . t_i -
    |f_t| |s_i| <= |u_i| |f_t,i|`` (slip ``s = u t - v_t``, ``|t| <= 1``); the normal force is passive.
    Hence the power of all contact forces is at most ``sum_i |u_i| mu/sqrt(1+mu^2) |f_i|``."""
    u = (controls @ robot.drive_matrix("twist").to(controls.dtype)).abs()  # [B, T, N] m/s
    fmag = tr.contact_forces.norm(dim=-1)  # [B, T, N] N (force during step k)
    power = (u * fmag).sum(-1) * (mu / math.sqrt(1.0 + mu * mu))
    return torch.cumsum(power * tr.dt, -1)


@pytest.mark.parametrize("robot_name", PRESETS)
def test_driving_into_obstacles_gains_at_most_the_track_work(robot_name):
    """Driving at the speed it already has into walls and steps: ``E(t) <= E(0) + W_tracks(t)`` (+ the
    audit tolerance), with ``W_tracks`` bounded from the per-point contact forces (torch engine)."""
    robot = mf.Robot.preset(robot_name)
    cases = [(H, c, v) for H in HEIGHTS for c in (1, None) for v in SPEEDS]
    terrain, speed, cases = grid(friction=0.8, cases=cases)
    st = start_at_obstacle(robot, terrain, speed)
    T = 120
    controls = torch.zeros(len(cases), T, 2)
    controls[..., 0] = speed[:, None]
    tr = mf.simulate(robot, terrain, controls, state=st, substeps="auto", backend="torch", return_contacts=True)
    E0, E = energy_history(robot, tr)
    W = _drive_bound(robot, tr, controls, mu=0.8)
    K0 = 0.5 * float(robot.mass) * speed ** 2
    Us = sinkage_energy(robot, st, float(terrain.stiffness.max()))
    excess = (E - E0[:, None] - W).max(-1).values
    allowed = ENERGY_TOL_K0 * K0 + Us + ENERGY_TOL_ABS
    assert torch.isfinite(tr.x).all()
    bad = [(H, c, v, round(float(e), 2), round(float(a), 2)) for (H, c, v), e, a in zip(cases, excess, allowed)
           if not e <= a]
    assert not bad, (f"{robot_name}: E - E0 - W_tracks above the bound in {len(bad)}/{len(cases)} cases "
                     f"(height m, cells, speed m/s, excess J, allowed J): {bad[:8]}")


# ----------------------------------------------------------------------------- tunnelling
_WALL_RUNS = {}
WALL_CONTACTS = [(3000.0, 50.0), (1000.0, 20.0), (5000.0, 20.0)]  # (stiffness s^-2, damping s^-1): default, soft, stiff


def _one_cell_wall_runs(robot_name):
    """Driving at 0.5/1/2 m/s (starting at that speed, front 0.2 m before the foot) for 3 s against
    walls one cell (0.1 m) thick and 0.3/0.6/1 m high, for each contact in ``WALL_CONTACTS`` (one
    simulate call each, so each picks its own substeps). Cached: two tests read the same rollouts.
    -> list of (stiffness, damping, cases, speeds, start state, trajectory)."""
    if robot_name not in _WALL_RUNS:
        robot = mf.Robot.preset(robot_name)
        runs = []
        for k, d in WALL_CONTACTS:
            cases = [(H, 1, v) for H in HEIGHTS for v in SPEEDS]
            h = torch.stack([obstacle(H, c) for H, c, _ in cases])
            terrain = mf.Terrain(h, stiffness=k, damping=d)
            speed = torch.tensor([v for _, _, v in cases])
            st = start_at_obstacle(robot, terrain, speed, gap=0.2)
            controls = torch.zeros(len(cases), 300, 2)
            controls[..., 0] = speed[:, None]
            runs.append((k, d, cases, speed, st, mf.simulate(robot, terrain, controls, state=st, substeps="auto")))
        _WALL_RUNS[robot_name] = (robot, runs)
    return _WALL_RUNS[robot_name]


WALL_CLIMBED_BY_FRICTION = ("a one-cell wall is a face only 84 deg steep (interpolation='cliff', the default), and the "
                            "kinematic tracks and wheels push along it whatever the load; with static friction (the "
                            "default) a contact on the face holds up to mu N: all at 0.3 m, marv's flat flipper tips get "
                            "onto its top in 4 of 9 cases (2 m/s on every contact, 1 m/s on the soft one), tradr over it "
                            "in 4 (the soft contact at any speed, the stiff one at 2 m/s), husky's front wheels in 6 (the "
                            "default contact at 1-2 m/s, the soft one at any speed, the stiff one at 2 m/s)")


@pytest.mark.parametrize("robot_name", PRESETS)
def test_no_preset_tunnels_through_or_is_thrown_by_a_one_cell_wall(robot_name):
    """No tunnelling: a robot that ends beyond a one-cell wall went over it (its CoG rose by at least
    half the wall's height while above the wall's footprint), never through it; and no robot is thrown
    (CoG below the wall top + 1 m, speed below 2 x command + 1 m/s). Default, soft and stiff contact."""
    robot, runs = _one_cell_wall_runs(robot_name)
    far_foot = 1.5 * RES  # the bilinear wall surface is back at 0 m here
    through, thrown = [], []
    for k, d, cases, speed, st, tr in runs:
        assert torch.isfinite(tr.x).all()
        rc = _rot(tr.R, robot.cog)
        xc, zc = tr.x[..., 0] + rc[..., 0], tr.x[..., 2] + rc[..., 2]
        z0 = float(st.x[0, 2] + _rot(st.R[0], robot.cog)[2])
        for i, (H, _, v) in enumerate(cases):
            above = (xc[i] > -0.5 * RES) & (xc[i] < far_foot)
            rise = float(zc[i][above].max()) - z0 if bool(above.any()) else 0.0
            if float(xc[i, -1]) > far_foot and rise < 0.5 * H:
                through.append((k, d, H, v, round(float(xc[i, -1]), 2), round(rise, 2)))
            vmax = float(tr.v[i].norm(dim=-1).max())
            if float(zc[i].max()) > H + 1.0 or vmax > 2 * v + 1.0:
                thrown.append((k, d, H, v, round(float(zc[i].max()), 2), round(vmax, 2)))
    assert not through, (f"{robot_name} tunnelled through a one-cell wall in {len(through)} cases (stiffness, "
                         f"damping, height m, speed m/s, final CoG x m, CoG rise over the wall m): {through}")
    assert not thrown, (f"{robot_name} thrown by a one-cell wall in {len(thrown)} cases (stiffness, damping, "
                        f"height m, speed m/s, max CoG z m, max speed m/s): {thrown}")


@pytest.mark.xfail(strict=True, reason=WALL_CLIMBED_BY_FRICTION)
@pytest.mark.parametrize("robot_name", PRESETS)
def test_one_cell_wall_taller_than_the_running_gear_stops_every_preset(robot_name):
    """A wall one cell thick and >= 0.3 m high is taller than every preset's tracks, wheels and flat
    flippers (climbing table below): at up to 2 m/s the robot stays in front of it — no point beyond the
    wall's far foot, the front point at most a cell into it at the end."""
    robot, runs = _one_cell_wall_runs(robot_name)
    far_foot = 1.5 * RES
    passed = []
    for k, d, cases, speed, st, tr in runs:
        q = world_points(robot, tr.x, tr.R)  # [B, T, N, 3]
        front_end = q[:, -1, :, 0].max(-1).values
        front_ever = q[..., 0].amax((-1, -2))
        for (H, _, v), fe, fa in zip(cases, front_end, front_ever):
            if float(fa) > far_foot or float(fe) > 1.5 * RES:
                passed.append((k, d, H, v, round(float(fe), 2), round(float(fa), 2)))
    assert not passed, (f"{robot_name} got past a one-cell wall in {len(passed)} cases (stiffness, damping, "
                        f"height m, speed m/s, front x at the end m, front x max m): {passed}")


# ----------------------------------------------------------------------------- climbing from geometry
# Expected step-climbing height from each preset's geometry (m, above the ground the robot stands on),
# driving at 1 m/s, mu = 0.8 (robots/*.yaml):
#   husky  wheels r = 0.165: a driven wheel climbs a step up to about r (contact at the step's edge
#          above the axle gives no upward lever); the body (ground clearance 0.155 m) stops it first on
#          anything taller -> climbs <= ~0.165, never 0.45 (2.7 r).
#   tradr  track loop r = 0.12 around axles 0.12 above the ground: the front arc reaches 0.24 m; the
#          arc below its centre pushes the track onto the edge -> climbs ~0.12-0.24, never 0.6 (above its
#          0.52 m body top).
#   marv   main tracks r = 0.09, flippers (joint r 0.09, tip r 0.04, 0.28 m long) in front: flat
#          (0 rad) the front reaches 0.18 m (joint arc top), the flipper tips 0.13 m; a 0.3 m step hits
#          the body front (0.04-0.29 m above the ground) -> climbs ~0.13-0.18 flat or lowered; front
#          flippers raised 0.8 rad put the tips' tops 0.33 m up, on the step's edge -> climbs ~0.3.
CLIMB_SPEED = 1.0


def _climb(robot_name, heights, flippers=None, T=500, res=RES):
    """Drive at 1 m/s from rest, front point 1 m before full steps of ``heights`` m (a 6.4 m map of ``res`` m
    cells) -> final base x m, rise of the base m [B], trajectory."""
    robot = mf.Robot.preset(robot_name)
    size = int(round(SIZE * RES / res))
    h = torch.stack([obstacle(H, None, size=size, res=res) for H in heights])
    terrain = mf.Terrain(h, resolution=res)
    pts = robot.points_at(None if flippers is None else torch.tensor(flippers))
    st = initial_state(robot, terrain, x=-1.0 - float(pts[:, 0].max()), flippers=flippers)
    controls = torch.zeros(len(heights), T, 2)
    controls[..., 0] = CLIMB_SPEED
    tr = mf.simulate(robot, terrain, controls, state=st, flippers=flippers, substeps="auto")
    assert torch.isfinite(tr.x).all()
    return tr.x[:, -1, 0], tr.x[:, -1, 2] - st.x[:, 2], tr


def _climbed(x, dz, H):
    """On top of the step: base beyond its edge and raised by about its height."""
    return bool(x > 0.3) and abs(float(dz) - H) < 0.1


@pytest.mark.parametrize("robot_name, low, high", [("husky", 0.1, 0.45), ("tradr", 0.1, 0.6)])
def test_climbs_a_low_step_but_not_one_beyond_its_geometry(robot_name, low, high):
    x, dz, _ = _climb(robot_name, [low, high])
    assert _climbed(x[0], dz[0], low), f"{robot_name} did not climb a {low} m step: x {float(x[0]):.2f}, dz {float(dz[0]):.2f}"
    assert not _climbed(x[1], dz[1], high) and float(dz[1]) < 0.5 * high, \
        f"{robot_name} climbed a {high} m step (beyond its geometry): x {float(x[1]):.2f} m, dz {float(dz[1]):.2f} m"
    assert float(x[1]) < 0.3, f"{robot_name} ended {float(x[1]):.2f} m past a {high} m step's edge"


# On a map the step is a ramp one cell wide, at beta = atan(H / res) to the horizontal. A front contact
# pushed into it by the rear axle's traction (P <= mu W_r) lifts at most
#     mu W_r (cos beta + mu sin beta) / (sin beta - mu cos beta)
# (rigid-body statics with Coulomb friction on the face), which at mu = 0.8 exceeds the front load
# W_f = W_r only for beta < 77 deg: at 0.1 m cells every step below 0.43 m is a ramp that friction may
# legitimately carry a robot up, whatever its wheels. At 0.025 m cells a 0.25 m step is an 84 deg face
# (lift <= 0.79 W_r < W_f), so there the running gear must decide.
@pytest.mark.parametrize("robot_name, low, high", [("husky", 0.1, 0.25), ("tradr", 0.1, 0.3)])
def test_on_a_fine_map_a_step_above_the_running_gear_is_not_climbed(robot_name, low, high):
    """0.025 m cells: husky (wheel radius 0.165 m) does not climb 0.25 m = 1.5 r, tradr (front arc top
    0.24 m) does not climb 0.3 m; both climb 0.1 m."""
    x, dz, _ = _climb(robot_name, [low, high], res=0.025)
    assert _climbed(x[0], dz[0], low), f"{robot_name} did not climb a {low} m step: x {float(x[0]):.2f}, dz {float(dz[0]):.2f}"
    assert not _climbed(x[1], dz[1], high) and float(x[1]) < 0.3, \
        f"{robot_name} climbed an 84 deg {high} m step: x {float(x[1]):.2f} m, dz {float(dz[1]):.2f} m"


@pytest.mark.xfail(strict=True, reason=(
    "with its front flippers raised (0.8, and also 1.0 or 1.2 rad) marv's body box (bottom 0.04 m above the "
    "ground, flush with the track fronts) meets the face and stops it 0.31 m before the step; its preset drives "
    "every track and flipper point along the body's forward axis (Robot.drive_dir 'forward'), so a raised "
    "flipper's inclined run does not pull it onto the edge either; with flippers flat the tips get onto the "
    "step's top instead (measured table: BENCHMARKS.md, Contact)"))
def test_marv_climbs_a_0p3_m_step_only_with_its_front_flippers_raised():
    outcome = {}
    for label, fl in [("raised", [0.8, 0.8, 0.0, 0.0]), ("flat", [0.0] * 4), ("lowered", [-0.3] * 4)]:
        x, dz, _ = _climb("marv", [0.3], flippers=fl)
        outcome[label] = (_climbed(x[0], dz[0], 0.3), round(float(x[0]), 2), round(float(dz[0]), 2))
    assert outcome["raised"][0], f"marv with front flippers raised 0.8 rad did not climb 0.3 m: {outcome}"
    assert not outcome["flat"][0] and not outcome["lowered"][0], \
        f"marv climbed 0.3 m with its flippers flat or lowered (front reaches 0.18 m): {outcome}"


# ----------------------------------------------------------------------------- slopes
def _plane(slope, size=96, dtype=torch.float32):
    X, _ = GridSpec(RES, size).meshgrid(dtype=dtype)
    return (slope * X)[None]


def test_parked_at_half_the_friction_angle_stays_put():
    """tradr, zero controls, 10 s on a 15.5 deg slope with mu = 0.6 (friction angle 31 deg): creep < 1 cm."""
    r = mf.Robot.preset("tradr")
    theta = math.radians(15.5)
    terr = mf.Terrain(_plane(math.tan(theta)), friction=0.6)
    st = initial_state(r, terr)
    tr = mf.simulate(r, terr, torch.zeros(1, 1000, 2), state=st, substeps="auto")
    creep = float((tr.x[0, -1, :2] - st.x[0, :2]).norm())
    assert creep < 0.01, f"crept {creep:.3f} m in 10 s at half the friction angle"


MU_THRESHOLD = 0.6


def _on_slope(theta, mu=MU_THRESHOLD, T=400):
    """tradr placed at rest on a plane rising along +x at ``theta`` rad, zero controls, ``T`` steps."""
    r = mf.Robot.preset("tradr")
    terr = mf.Terrain(_plane(math.tan(theta)), friction=mu)
    return mf.simulate(r, terr, torch.zeros(1, T, 2), state=place_on_terrain(r, terr), substeps="auto")


def _slide_speed(theta, mu=MU_THRESHOLD, t=3.5):
    """Speed m/s after ``t`` s of frictional sliding from rest: g (sin θ - μ cos θ) t."""
    return GRAVITY * (math.sin(theta) - mu * math.cos(theta)) * t


def test_slides_one_degree_above_the_friction_angle():
    """mu = 0.6: 1 deg above atan(mu) the robot slides downhill, accelerating at about g (sin - mu cos)
    (mean speed over 3-4 s at least half of the frictional slide's at 3.5 s)."""
    theta = math.atan(MU_THRESHOLD) + math.radians(1.0)
    tr = _on_slope(theta)
    v = float(tr.v[0, -100:].norm(dim=-1).mean())
    assert float(tr.v[0, -1, 0]) < 0 and v > 0.5 * _slide_speed(theta), \
        f"1 deg above atan(mu): speed {v:.3f} m/s, frictional slide {_slide_speed(theta):.3f} m/s"


def test_holds_one_degree_below_the_friction_angle():
    """mu = 0.6: 1 deg below atan(mu) the robot holds: over 3-4 s it moves at less than a tenth of the
    speed it slides at 1 deg above (the hold/slide threshold is atan(mu) within 1 deg)."""
    above = float(_on_slope(math.atan(MU_THRESHOLD) + math.radians(1.0)).v[0, -100:].norm(dim=-1).mean())
    below = float(_on_slope(math.atan(MU_THRESHOLD) - math.radians(1.0)).v[0, -100:].norm(dim=-1).mean())
    assert below < 0.1 * above, f"1 deg below atan(mu) it moves at {below:.3f} m/s vs {above:.3f} m/s 1 deg above"


# ----------------------------------------------------------------------------- chatter
@pytest.mark.parametrize("mu", [0.3, 0.8, 1.5])
@pytest.mark.parametrize("robot_name", ["tradr", "husky"])
def test_no_chatter_at_rest(robot_name, mu):
    """At rest on flat ground with substeps="auto": after 1 s of settling the horizontal speed stays
    below 1 cm/s (the friction's own stiffness is inside the stability check)."""
    r = mf.Robot.preset(robot_name)
    terr = mf.Terrain.flat(size=32, friction=mu)
    st = place_on_terrain(r, terr)
    tr = mf.simulate(r, terr, torch.zeros(1, 300, 2), state=st, substeps="auto")
    v_xy = tr.v[0, 100:, :2].norm(dim=-1).max()
    w = tr.omega[0, 100:].norm(dim=-1).max()
    assert float(v_xy) < 0.01, f"{robot_name} mu={mu}: horizontal speed {float(v_xy):.4f} m/s at rest"
    assert float(w) < 0.05, f"{robot_name} mu={mu}: angular speed {float(w):.4f} rad/s at rest"


# ----------------------------------------------------------------------------- gradients at an impact
def test_gradient_at_a_wall_impact_is_finite_bounded_and_matches_finite_differences():
    """tradr at 1 m/s hits a 0.6 m wall one cell thick (float64): d(final x + z)/d height is finite,
    bounded (a centimetre of wall changes the end pose by centimetres, not metres) and equals central
    finite differences on the wall cells that carry the largest gradient."""
    dtype = torch.float64
    r = mf.Robot.preset("tradr", dtype=dtype)
    size = 48
    h0 = obstacle(0.6, 1, size=size, dtype=dtype)[None]
    terr0 = mf.Terrain(h0)
    st = start_at_obstacle(r, terr0, torch.tensor([1.0], dtype=dtype), gap=0.05)
    T = 60
    controls = torch.zeros(1, T, 2, dtype=dtype)
    controls[..., 0] = 1.0

    def loss(h):
        tr = mf.simulate(r, mf.Terrain(h), controls, state=st, substeps="auto")
        return tr.x[0, -1, 0] + tr.x[0, -1, 2]

    h = h0.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(loss(h), h)
    assert torch.isfinite(g).all()
    gmax = float(g.abs().max())
    assert 0 < gmax < 10.0, f"max |dL/dh| = {gmax:.3g} (m per m of height)"
    eps = 1e-6
    flat_idx = torch.topk(g.abs().flatten(), 4).indices
    for idx in flat_idx.tolist():
        e = torch.zeros_like(h0).flatten()
        e[idx] = eps
        e = e.reshape(h0.shape)
        with torch.no_grad():
            fd = float((loss(h0 + e) - loss(h0 - e)) / (2 * eps))
        got = float(g.flatten()[idx])
        assert abs(fd - got) <= 1e-4 * gmax + 1e-3 * abs(fd), f"cell {idx}: autograd {got:.6g} vs FD {fd:.6g}"
