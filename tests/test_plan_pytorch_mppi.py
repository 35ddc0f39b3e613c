"""The adapter with the real pytorch_mppi (``pip install monoforce[mppi]``); skipped when it is not installed.

test_plan_control.py checks the adapter against an imitation of pytorch_mppi's calls; this drives the
real ``pytorch_mppi.MPPI`` with it, so a change of the library's calling convention shows here.
"""
import pytest
import torch

mppi = pytest.importorskip("pytorch_mppi", reason="pytorch_mppi not installed (pip install 'monoforce[mppi]')")

from monoforce.physics import Robot, Terrain  # noqa: E402
from monoforce.plan import PhysicsModel, reduced_robot  # noqa: E402
from monoforce.plan.adapters import PhysicsDynamics, TraversabilityRunningCost, flat_to_state  # noqa: E402


@pytest.mark.parametrize("layout", ["quat", "rotmat"])
def test_real_pytorch_mppi_drives_the_physics_towards_the_goal(layout):
    torch.manual_seed(0)
    model = PhysicsModel(reduced_robot(Robot.preset("tradr"), 32), Terrain.flat(size=64))
    dyn = PhysicsDynamics(model, action_dt=0.1, layout=layout)
    goal = (1.5, 0.5)
    cost = TraversabilityRunningCost(goal=goal, half_length=model.half_length, layout=layout)
    ctrl = mppi.MPPI(dyn, cost, nx=dyn.nx, noise_sigma=torch.diag(torch.tensor([0.3, 0.5])), num_samples=48,
                     horizon=8, lambda_=0.1, u_min=torch.tensor([-0.5, -1.0]), u_max=torch.tensor([1.0, 1.0]))
    state = dyn.initial(model.states_at(torch.tensor([[-0.5, 0.0]]), torch.tensor([0.0])))
    start = float(torch.linalg.vector_norm(state[:2] - torch.tensor(goal)))
    for _ in range(15):
        action = ctrl.command(state)
        assert action.shape == (2,) and torch.isfinite(action).all()
        state = dyn(state[None], action[None])[0]
    st = flat_to_state(state[None], layout)
    end = float(torch.linalg.vector_norm(st.x[0, :2] - torch.tensor(goal)))
    assert torch.isfinite(state).all()
    assert end < start - 0.5, (start, end)  # 1.5 s of driving at most 1 m/s closes the gap
    assert float(st.R[0, 2, 2]) > 0.95  # still upright on flat ground
