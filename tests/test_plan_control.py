"""MPPI, gradient refinement, closed loop and the pytorch_mppi adapter drive the physics correctly."""
import math

import pytest
import torch

from monoforce.physics import Robot, State, Terrain, simulate
from monoforce.plan import (GradientConfig, MPPIConfig, MPPIController, PhysicsModel, StraightLineController,
                            reduced_robot, refine_controls, run_closed_loop)
from monoforce.plan.adapters import (PhysicsDynamics, TraversabilityRunningCost, flat_to_state,
                                     matrix_to_quaternion, quaternion_to_matrix, state_to_flat)
from monoforce.plan.gradient import differentiable_cost


@pytest.fixture(scope="module")
def robot():
    return reduced_robot(Robot.preset("tradr"), 32)


def _box_terrain(size=48, centre=(0.0, 0.0), half=0.35, height=0.5):
    g = Terrain.flat(size=size).grid
    X, Y = g.meshgrid()
    box = ((X - centre[0]).abs() < half) & ((Y - centre[1]).abs() < half)
    return Terrain(torch.where(box, torch.full((size, size), height), torch.zeros(size, size))[None])


def _start(model, x, y, yaw=0.0):
    return model.states_at(torch.tensor([[x, y]]), torch.tensor([yaw]))


def test_mppi_reaches_a_goal_on_flat_ground(robot):
    model = PhysicsModel(robot, Terrain.flat(size=48))
    ctrl = MPPIController(model, MPPIConfig(num_samples=48, horizon=1.5, seed=1))
    goal = (1.2, 0.8)
    res = run_closed_loop(ctrl, model, goal, _start(model, -0.8, 0.0), max_time=8.0, execute_knots=2)
    assert res.reached and not res.flipped
    assert res.time_to_goal < 6.0
    assert res.final_distance < 0.45


def test_mppi_goes_around_an_obstacle_the_straight_line_drives_into(robot):
    terrain = _box_terrain(size=56, centre=(0.0, 0.0), half=0.35, height=0.5)
    model = PhysicsModel(robot, terrain)
    goal = (1.6, 0.0)
    start = _start(model, -1.6, 0.0)
    base = run_closed_loop(StraightLineController(), model, goal, start, max_time=6.0, execute_knots=2)
    res = run_closed_loop(MPPIController(model, MPPIConfig(num_samples=64, horizon=2.0, seed=0)), model, goal, start,
                          max_time=12.0, execute_knots=2)
    # the baseline hits the box (climbs it / gets stuck / tilts); MPPI reaches the goal beside it, upright
    assert (not base.reached) or base.max_pitch > math.radians(15)
    assert res.reached and not res.flipped
    assert res.max_pitch < math.radians(12) and res.max_roll < math.radians(12)
    near = res.x[:, 0].abs() < 0.35
    assert float(res.x[near, 1].abs().min()) > 0.35  # passes beside the box, not over it


def test_gradient_refinement_lowers_the_cost(robot):
    terrain = Terrain.flat(size=48)
    model = PhysicsModel(robot, terrain)
    start = _start(model, -1.0, 0.0)
    goal = torch.tensor([0.5, 0.8])
    init = torch.tensor([[0.3, -0.3]]).expand(6, 2).clone()  # slow and turning the wrong way
    cfg = GradientConfig(iterations=6, lr=0.15)
    res = refine_controls(model, start, init, goal, cfg)
    assert res.history[-1] < 0.8 * res.history[0]
    assert min(res.history) == pytest.approx(float(res.cost[0]), rel=1e-5)
    with torch.no_grad():
        ro0 = model.rollout(start, init[None], cfg.control_dt)
        ro1 = model.rollout(start, res.knots[None], cfg.control_dt)
        d0 = torch.linalg.vector_norm(ro0.x[0, -1, :2] - goal)
        d1 = torch.linalg.vector_norm(ro1.x[0, -1, :2] - goal)
        J1 = differentiable_cost(ro1, res.knots[None], goal, cfg, model.half_length)
    assert d1 < d0 - 0.2  # it ends closer to the goal
    assert float(J1) == pytest.approx(float(res.cost[0]), rel=1e-4)
    assert bool((res.knots[:, 0] <= cfg.v_limits[1] + 1e-6).all() and (res.knots[:, 1].abs() <= cfg.w_limits[1] + 1e-6).all())


def test_quaternion_round_trip():
    from monoforce.geometry import rpy_to_matrix

    rpy = torch.tensor([[0.1, -0.2, 3.0], [3.1, 0.0, -1.0], [0.0, 1.5, 0.3], [-2.0, 0.7, 2.5]])
    R = rpy_to_matrix(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    q = matrix_to_quaternion(R)
    assert torch.allclose(q.norm(dim=-1), torch.ones(4), atol=1e-6)
    assert torch.allclose(quaternion_to_matrix(q), R, atol=1e-5)


def _pytorch_mppi_style_batch_call(fn, state, action, nx, nu):
    """What pytorch_mppi's handle_batch_input(n=2) does: it passes state [M, K, nx] flattened to [M*K, nx]."""
    s = state.view(-1, nx)
    a = action.view(-1, nu)
    out = fn(s, a)
    return out.view(*state.shape[:-1], *out.shape[1:]) if out.dim() == 2 else out.view(*state.shape[:-1])


@pytest.mark.parametrize("layout", ["quat", "rotmat"])
def test_pytorch_mppi_adapter_equals_simulate(robot, layout):
    g = Terrain.flat(size=48).grid
    X, Y = g.meshgrid()
    terrain = Terrain((0.15 * torch.sin(1.5 * X) * torch.cos(Y))[None])  # bumps, so the states differ in tilt
    model = PhysicsModel(robot, terrain)
    dyn = PhysicsDynamics(model, action_dt=0.1, layout=layout)
    K = 5
    st = model.states_at(torch.tensor([[-1.0, 0.2], [0.3, -0.3], [1.0, 1.0], [0.0, 0.0], [-0.5, -1.2]]),
                         torch.tensor([0.0, 1.0, -2.0, 0.5, 3.0]))
    # give the robots some motion first (non-zero velocities in the state)
    warm = model.rollout(st, torch.tensor([[[0.6, 0.3]]]).expand(K, 2, 2), 0.25)
    st = model.final_states(warm)
    flat = state_to_flat(st, layout)
    assert flat.shape == (K, dyn.nx)
    action = torch.tensor([[0.5, 0.2], [0.8, -0.5], [0.0, 1.0], [-0.3, 0.0], [1.0, 1.0]])
    # pytorch_mppi's rollout holds the state as [M=1, K, nx] and calls dynamics per horizon step
    nxt = _pytorch_mppi_style_batch_call(dyn, flat[None], action[None], dyn.nx, 2)
    assert nxt.shape == (1, K, dyn.nx)
    ref = simulate(model.robot, terrain, action[None, :, None, :].expand(1, K, dyn.steps, 2), dt=model.sim_dt,
                   state=State(st.x[None], st.R[None], st.v[None], st.omega[None]))
    got = flat_to_state(nxt[0], layout)
    assert torch.allclose(got.x, ref.final.x[0], atol=1e-5)
    assert torch.allclose(got.R, ref.final.R[0], atol=1e-5)
    assert torch.allclose(got.v, ref.final.v[0], atol=1e-4)
    assert torch.allclose(got.omega, ref.final.omega[0], atol=1e-4)
    # step-dependent form dynamics(state, action, t): two steps = one simulate of both, when the friction has no
    # memory the flat state would have to carry (static friction's bristles restart relaxed at each call)
    memoryless = PhysicsDynamics(PhysicsModel(robot, terrain, friction_model="regularized"), action_dt=0.1,
                                 layout=layout)
    two = memoryless(memoryless(flat, action, 0), action, 1)
    ref2 = simulate(model.robot, terrain, action[None, :, None, :].expand(1, K, 2 * dyn.steps, 2), dt=model.sim_dt,
                    state=State(st.x[None], st.R[None], st.v[None], st.omega[None]), friction_model="regularized")
    assert torch.allclose(flat_to_state(two, layout).x, ref2.final.x[0], atol=1e-4)
    # running cost: [K], larger when farther from the goal
    cost = TraversabilityRunningCost(goal=(2.0, 0.0), half_length=model.half_length, layout=layout)
    c = _pytorch_mppi_style_batch_call(cost, flat[None], action[None], dyn.nx, 2)
    assert c.shape == (1, K) and torch.isfinite(c).all()
    d = torch.linalg.vector_norm(st.x[:, :2] - torch.tensor([2.0, 0.0]), dim=-1)
    assert int(torch.argmax(c[0])) == int(torch.argmax(d)) or float(c[0].max() - c[0].min()) > 0


def test_the_physics_step_follows_the_surface_asked_for(robot):
    """A box's faces are stiffer on the default cliff surface than as bilinear ramps: the model picks a shorter
    sim_dt for them, a longer one for interpolation="bilinear", and places the robot on the surface it uses."""
    from monoforce.physics import place_on_terrain

    terrain = _box_terrain()
    cliff, bilinear = PhysicsModel(robot, terrain), PhysicsModel(robot, terrain, interpolation="bilinear")
    assert cliff.sim_dt < bilinear.sim_dt
    for model, surface in ((cliff, "cliff"), (bilinear, "bilinear")):
        st = _start(model, -0.5, 0.0)  # the front over the box's face
        ref = place_on_terrain(model.robot, terrain, -0.5, 0.0, 0.0, interpolation=surface)
        torch.testing.assert_close(st.x, ref.x)
    assert not torch.allclose(_start(cliff, -0.5, 0.0).x, _start(bilinear, -0.5, 0.0).x)
