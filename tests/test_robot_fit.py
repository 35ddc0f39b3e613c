"""Robot parameter fitting recovers known mass / CoG / inertia from synthetic drives."""
import pytest
import torch

from monoforce.errors import ConfigError, ShapeError
from monoforce.physics import Robot, Terrain, simulate
from monoforce.plan import reduced_robot
from monoforce.learn.robot_fit import RobotFitConfig, fit_robot_parameters


def _problem(duration=2.0, dt=0.01):
    robot = reduced_robot(Robot.preset("tradr"), 32)
    g = Terrain.flat(size=48).grid
    X, Y = g.meshgrid()
    terrain = Terrain((0.12 * torch.sin(2.0 * X) * torch.cos(1.5 * Y) + 0.05 * X)[None])  # bumps + a gentle slope
    T = int(round(duration / dt))
    t = torch.arange(T) * dt
    c = torch.zeros(2, T, 2)  # informative drives: speed and turn-rate steps, reversing
    c[0, :, 0] = torch.where(t < 0.5 * duration, 0.8, -0.4)
    c[0, :, 1] = torch.where((t > 0.25 * duration) & (t < 0.75 * duration), 1.0, -0.5)
    c[1, :, 0] = 0.6 * torch.sign(torch.sin(3 * t))
    c[1, :, 1] = torch.where(t < 0.5 * duration, -1.0, 1.0)
    truth = robot.replace(mass=robot.mass * 1.25, cog=robot.cog + torch.tensor([0.05, -0.03, -0.03]),
                          inertia=torch.diag(torch.diagonal(robot.inertia) * torch.tensor([1.5, 0.8, 1.3])))
    with torch.no_grad():
        rec = simulate(truth, terrain, c, dt=dt)
    # poses "recorded" at 10 Hz, as from SLAM
    k = torch.arange(9, T, 10)
    return robot, truth, terrain, c, rec.t[k], rec.x[:, k], rec.R[:, k]


def test_fit_recovers_mass_and_cog():
    robot, truth, terrain, c, times, x, R = _problem(duration=1.5)
    res = fit_robot_parameters(robot, terrain, c, times, x, R, fit=("mass", "cog"),
                               cfg=RobotFitConfig(iterations=14, lr=0.06, lr_cog=0.012))
    m_true, m0, m_fit = float(truth.mass), float(robot.mass), float(res.mass)
    assert abs(m_fit - m_true) / m_true < 0.10  # nominal is 20 % off
    e0 = float(torch.linalg.vector_norm(robot.cog - truth.cog))
    e1 = float(torch.linalg.vector_norm(res.cog - truth.cog))
    assert e1 < 0.5 * e0
    assert res.history[-1] < 0.2 * res.history[0]
    assert res.rmse_history[-1] < 0.5 * res.rmse_history[0]
    assert abs(m_fit - m_true) < abs(m0 - m_true) / 2


def test_fit_recovers_mass_cog_and_inertia():
    robot, truth, terrain, c, times, x, R = _problem(duration=2.0)
    # 80 iterations: through static friction (the default) the fit converges more slowly than through the
    # regularized law (loss 10.1 -> 0.84 after 40 iterations, against 7.7 -> 0.03; BENCHMARKS.md)
    res = fit_robot_parameters(robot, terrain, c, times, x, R, cfg=RobotFitConfig(iterations=80, lr=0.05))
    assert abs(float(res.mass) - float(truth.mass)) / float(truth.mass) < 0.10
    assert float(torch.linalg.vector_norm(res.cog - truth.cog)) < 0.5 * float(torch.linalg.vector_norm(robot.cog - truth.cog))
    # principal moments are what the drives identify (the principal axes only weakly, see docs/planning.md)
    moments = lambda J: torch.linalg.eigvalsh(J)  # noqa: E731
    m0 = float(torch.linalg.vector_norm(moments(robot.inertia) - moments(truth.inertia)))
    m1 = float(torch.linalg.vector_norm(moments(res.inertia) - moments(truth.inertia)))
    assert m1 < 0.5 * m0
    e0 = float(torch.linalg.matrix_norm(robot.inertia - truth.inertia))
    e1 = float(torch.linalg.matrix_norm(res.inertia - truth.inertia))
    assert e1 < e0
    assert bool((torch.linalg.eigvalsh(res.inertia) > 0).all())  # positive-definite by construction


def test_fit_input_checks():
    robot, truth, terrain, c, times, x, R = _problem(duration=0.2)
    with pytest.raises(ConfigError, match="fit"):
        fit_robot_parameters(robot, terrain, c, times, x, R, fit=("wheel_radius",))
    with pytest.raises(ShapeError, match="R must"):
        fit_robot_parameters(robot, terrain, c, times, x, R[:, :, :2], fit=("mass",))


def test_fit_rejects_nan_poses_and_stamps_past_the_controls():
    """NaN recorded poses used to end in 'cannot unpack NoneType'; stamps past the horizon were silently clamped."""
    from monoforce.errors import NonFiniteError

    robot, truth, terrain, c, times, x, R = _problem(duration=0.2)
    cfg = RobotFitConfig(iterations=0)
    x_nan = x.clone()
    x_nan[0, 1, 2] = float("nan")
    with pytest.raises(NonFiniteError, match=r"x contains 1 NaN/inf value\(s\); first at index \[0, 1, 2\]"):
        fit_robot_parameters(robot, terrain, c, times, x_nan, R, fit=("mass",), cfg=cfg)
    with pytest.raises(ConfigError, match=r"times must lie in \[0, 0.2\] s"):
        fit_robot_parameters(robot, terrain, c, times + 1.0, x, R, fit=("mass",), cfg=cfg)
    res = fit_robot_parameters(robot, terrain, c, times, x, R, fit=("mass",), cfg=cfg)  # the valid call still works
    assert torch.isfinite(res.mass)
