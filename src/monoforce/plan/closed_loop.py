"""Controllers with one interface, and a receding-horizon closed-loop runner.

A controller has ``control_dt`` (s per knot), ``reset()``, and
``plan(state, goal) -> knots [Tk, 2]`` (v m/s, omega rad/s) given the current
physics State; after the runner has executed ``n`` knots it calls
``shift(n)`` (warm start).

Controllers:

* :class:`MPPIController` -- :class:`monoforce.plan.mppi.MPPI`.
* :class:`GradientController` -- Adam through the physics
  (:func:`monoforce.plan.gradient.refine_controls`) on a few starts at once
  (its previous plan, that plan turning left/right, the straight-line plan),
  keeping the best refined one.
* :class:`MPPIGradientController` -- MPPI, then a few gradient iterations on
  MPPI's mean; keeps whichever of the two has the lower (MPPI) cost.
* :class:`StraightLineController` -- terrain-blind baseline: turn towards the
  goal (proportional on heading error), drive at ``speed`` scaled by
  ``cos(heading error)``.

:func:`run_closed_loop` executes the first ``execute_knots`` knots of each
plan on a separate "true" simulation (its own terrain, time step and optional
``external_force``, e.g. vegetation drag), then replans from the state reached.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch

from .costs import CostConfig, tilt_angle
from .gradient import GradientConfig, refine_controls
from .model import PhysicsModel
from .mppi import MPPI, MPPIConfig, rollout_costs


class StraightLineController:
    """Terrain-blind baseline: head for the goal in a straight line."""

    def __init__(self, model: PhysicsModel | None = None, speed: float = 0.8, k_heading: float = 1.5,
                 w_max: float = 1.0, horizon: float = 3.0, control_dt: float = 0.25):
        self.model, self.speed, self.k, self.w_max = model, speed, k_heading, w_max
        self.control_dt = control_dt
        self.num_knots = max(1, int(round(horizon / control_dt)))

    def reset(self):
        pass

    def shift(self, n: int = 1):
        pass

    def knots_from_pose(self, xy: torch.Tensor, yaw: float, goal, dtype=torch.float32) -> torch.Tensor:
        """``[Tk, 2]`` knots from planar pose ``xy [2]`` m, ``yaw`` rad (constant over the horizon)."""
        gx, gy = float(goal[0]), float(goal[1])
        err = math.atan2(gy - float(xy[1]), gx - float(xy[0])) - yaw
        err = (err + math.pi) % (2 * math.pi) - math.pi
        w = max(-self.w_max, min(self.w_max, self.k * err))
        v = self.speed * max(0.0, math.cos(err))
        return torch.tensor([[v, w]], dtype=dtype).expand(self.num_knots, 2).clone()

    def plan(self, state, goal) -> torch.Tensor:
        xy, yaw = PhysicsModel.planar_pose(state)
        return self.knots_from_pose(xy[0], float(yaw[0]), goal, xy.dtype)


class MPPIController:
    """Receding-horizon MPPI (see :mod:`monoforce.plan.mppi`)."""

    def __init__(self, model: PhysicsModel, cfg: MPPIConfig | None = None, cost_to_go: torch.Tensor | None = None):
        self.mppi = MPPI(model, cfg, cost_to_go=cost_to_go)
        self.control_dt = self.mppi.control_dt
        self.last = None

    def reset(self):
        self.mppi.reset()

    def shift(self, n: int = 1):
        self.mppi.shift(n)

    def plan(self, state, goal) -> torch.Tensor:
        self.last = self.mppi.plan(state, goal)
        return self.last.knots


class GradientController:
    """Receding-horizon gradient refinement through the physics (warm-started)."""

    def __init__(self, model: PhysicsModel, cfg: GradientConfig | None = None, horizon: float = 3.0,
                 first_iterations: int | None = None, cost_to_go: torch.Tensor | None = None,
                 candidates: int = 4, turn_offset: float = 0.6):
        self.model = model
        self.cost_to_go = cost_to_go
        self.candidates = candidates
        self.turn_offset = turn_offset
        self.cfg = cfg or GradientConfig()
        self.control_dt = self.cfg.control_dt
        self.num_knots = max(1, int(round(horizon / self.control_dt)))
        self.first_iterations = first_iterations
        self.knots = None
        self.last = None

    def reset(self):
        self.knots = None

    def shift(self, n: int = 1):
        if self.knots is not None and n > 0:
            n = min(n, self.knots.shape[0])
            self.knots = torch.cat([self.knots[n:], self.knots[-1:].expand(n, 2)], 0)

    def _candidates(self, state, goal) -> torch.Tensor:
        """``[C, Tk, 2]``: the warm start, it with +-turn_offset on omega, and the straight-line plan."""
        base = StraightLineController(horizon=self.num_knots * self.control_dt, control_dt=self.control_dt)
        straight = base.plan(state, goal).to(self.model.dtype)
        warm = straight if self.knots is None else self.knots
        off = torch.tensor([0.0, self.turn_offset], dtype=warm.dtype)
        cands = [warm, warm + off, warm - off, straight]
        return torch.stack(cands[: max(1, self.candidates)], 0)

    def plan(self, state, goal) -> torch.Tensor:
        cfg = self.cfg
        if self.knots is None and self.first_iterations is not None:
            cfg = GradientConfig(**{**cfg.__dict__, "iterations": self.first_iterations})
        # several starts refined in one batched rollout: gradients alone stay in their local basin
        self.last = refine_controls(self.model, state, self._candidates(state, goal), goal, cfg, self.cost_to_go)
        best = int(torch.argmin(self.last.cost))
        self.knots = self.last.knots[best].detach()
        return self.knots


class MPPIGradientController(MPPIController):
    """MPPI for the global choice, gradient refinement of its mean for the local polish."""

    def __init__(self, model: PhysicsModel, mppi_cfg: MPPIConfig | None = None, grad_cfg: GradientConfig | None = None,
                 cost_to_go: torch.Tensor | None = None):
        super().__init__(model, mppi_cfg, cost_to_go=cost_to_go)
        self.cost_to_go = cost_to_go
        self.model = model
        g = grad_cfg or GradientConfig(iterations=5)
        g.control_dt = self.mppi.control_dt
        self.grad_cfg = g

    def plan(self, state, goal) -> torch.Tensor:
        res = self.mppi.plan(state, goal)
        ref = refine_controls(self.model, state, res.knots, goal, self.grad_cfg, self.cost_to_go)
        # accept the refined sequence only if the sampling cost agrees it is better
        goal_t = torch.as_tensor(goal, dtype=self.model.dtype, device=self.model.device)
        with torch.no_grad():
            both = torch.stack([res.knots, ref.knots.to(res.knots)], 0)
            ro = self.model.rollout(state, both, self.control_dt)
            c = rollout_costs(ro, both, goal_t, self.mppi.cfg, self.cost_to_go, self.model.grid)["total"]
        chosen = both[int(torch.argmin(c))]
        self.mppi.mean = chosen.clone()
        self.last = (res, ref, c)
        return chosen


@dataclass
class ClosedLoopResult:
    """Outcome of :func:`run_closed_loop`.

    Attributes:
        t: ``[T]`` s, times of the executed states (``t[0] = 0``).
        x: ``[T, 3]`` m base_link positions; ``R [T, 3, 3]``.
        knots: ``[C, 2]`` executed knots (v, omega), one per ``control_dt``.
        reached: goal within tolerance at some time.
        time_to_goal: s (NaN if not reached).
        flipped: tilt beyond the flip angle at some time.
        left_map: CoG outside the true map at some time.
        latencies: ``[cycles]`` s of ``controller.plan``.
        final_distance: m at the end.
    """

    t: torch.Tensor
    x: torch.Tensor
    R: torch.Tensor
    knots: torch.Tensor
    reached: bool
    time_to_goal: float
    flipped: bool
    left_map: bool
    latencies: list
    final_distance: float
    max_roll: float = math.nan
    max_pitch: float = math.nan
    extras: dict = field(default_factory=dict)


def run_closed_loop(
    controller,
    true_model: PhysicsModel,
    goal,
    start_state=None,
    max_time: float = 20.0,
    execute_knots: int = 1,
    goal_tolerance: float = 0.4,
    costs: CostConfig | None = None,
    callback=None,
) -> ClosedLoopResult:
    """Receding-horizon loop: plan, execute ``execute_knots`` knots on ``true_model``, replan.

    ``true_model`` is the "real world" (its terrain may differ from the planner's,
    e.g. the support height under vegetation; its ``external_force`` models drag
    the planner does not know). Planning time does not advance the simulated
    clock (the robot is assumed to wait, so latency is reported separately).
    """
    costs = costs or CostConfig()
    goal_t = torch.as_tensor(goal, dtype=true_model.dtype)
    state = start_state if start_state is not None else true_model.states_at(
        torch.zeros(1, 2, dtype=true_model.dtype), torch.zeros(1, dtype=true_model.dtype))
    controller.reset()
    x0, R0 = true_model.pose(state)
    xs, Rs, ts, executed, lat = [x0.cpu()], [R0.cpu()], [torch.zeros(1, dtype=true_model.dtype)], [], []
    t_now, reached_t, flipped, left = 0.0, math.nan, False, False
    dt_c = controller.control_dt
    while t_now < max_time - 1e-9:
        t0 = time.perf_counter()
        knots = controller.plan(state, goal)
        lat.append(time.perf_counter() - t0)
        run = knots[:execute_knots].detach().to(true_model.device, true_model.dtype)
        with torch.no_grad():
            ro = true_model.rollout(state, run[None], dt_c)
        state = true_model.final_states(ro)
        xs.append(ro.x[0].cpu())
        Rs.append(ro.R[0].cpu())
        ts.append(t_now + ro.t.cpu())
        executed.append(run.cpu())
        controller.shift(execute_knots)
        t_now += execute_knots * dt_c
        d = torch.linalg.vector_norm(ro.x[0, :, :2].cpu() - goal_t[:2], dim=-1)
        if callback is not None:
            callback(t_now, state, knots)
        if bool((tilt_angle(ro.R[0]) > costs.flip_angle).any()):
            flipped = True
            break
        if bool(ro.left_map[0].any()):
            left = True
        if bool((d <= goal_tolerance).any()):
            k = int(torch.nonzero(d <= goal_tolerance)[0])
            reached_t = float(ts[-1][k])
            break
    x = torch.cat(xs, 0)
    R = torch.cat(Rs, 0)
    from ..geometry.rotation import matrix_to_rpy

    rpy = matrix_to_rpy(R)
    return ClosedLoopResult(
        t=torch.cat(ts, 0), x=x, R=R, knots=torch.cat(executed, 0) if executed else torch.zeros(0, 2),
        reached=not math.isnan(reached_t), time_to_goal=reached_t, flipped=flipped, left_map=left, latencies=lat,
        final_distance=float(torch.linalg.vector_norm(x[-1, :2] - goal_t[:2])),
        max_roll=float(rpy[:, 0].abs().max()), max_pitch=float(rpy[:, 1].abs().max()),
    )
