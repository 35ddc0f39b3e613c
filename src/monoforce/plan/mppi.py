"""MPPI (model-predictive path integral) control with the batched physics as dynamics.

Method (Williams et al., "Information theoretic MPC", 2017), in the form used here:

1. The plan is a mean control sequence ``U [Tk, 2]`` of (v m/s, omega rad/s)
   *knots*, each held for ``control_dt`` s (piecewise constant; 3 s at 0.25 s
   = 12 knots). Knots keep the sampled sequences smooth and the search space
   small; the physics runs at ``sim_dt`` underneath.
2. ``K`` perturbed sequences ``U + eps_k`` (``eps ~ N(0, diag(noise_std^2))``
   per knot, clamped to the control limits) are simulated **in one batched
   call** of ``monoforce.simulate`` from the current state (controls
   ``[1, K, T, 2]``: the terrain is shared, not copied). Sample 0 is the
   unperturbed mean and sample 1 "stop" (zero controls), so the plan never
   gets worse than keeping the previous mean or standing still; the last 20
   samples are constant-(v, omega) arcs and turns in place (``primitive_samples``).
3. Each rollout gets a cost ``S_k`` (:func:`rollout_costs`): mean and final
   planar distance to the goal (or a geodesic cost-to-go field around obstacles,
   :mod:`monoforce.plan.field`), integrated traversability danger
   (roll/pitch, optional contact-force peaks), flip-over and leaving-the-map
   penalties, and control smoothness, plus MPPI's control-cost term
   ``lambda * sum U^T Sigma^-1 eps``.
4. Weights ``w_k = softmax(-(S_k - min S) / lambda)``; the new mean is
   ``sum_k w_k (U + eps_k)``. ``iterations > 1`` repeats 2-4 within one cycle.
5. Warm start: after executing ``n`` knots, :meth:`MPPI.shift` drops them and
   repeats the last knot at the end.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from ..errors import ShapeError
from .costs import CostConfig, goal_distance, step_costs
from .field import lookup_field
from .model import PhysicsModel, Rollout


@dataclass
class MPPIConfig:
    """MPPI settings; defaults: K = 1,024 samples over a 3 s horizon.

    Attributes:
        num_samples: K rollouts per iteration.
        horizon: planning horizon, s.
        control_dt: duration of one control knot, s.
        temperature: lambda, in cost units (costs are O(1) per metre of goal distance).
        noise_std: (v m/s, omega rad/s) standard deviation of the per-knot perturbation.
        v_limits / w_limits: control bounds (m/s, rad/s).
        iterations: MPPI updates per planning cycle.
        w_goal_mean: weight of the time-averaged goal distance (rewards getting there early), 1/m.
        w_goal_final: weight of the distance at the horizon's end, 1/m.
        w_danger: weight of the time-integrated danger (costs.step_costs), 1/s.
        w_untraversable: weight of the fraction of untraversable steps.
        w_smooth: weight of squared knot-to-knot control changes.
        w_reverse: weight of negative speed (reversing is allowed but discouraged).
        control_cost: multiplier of MPPI's lambda u^T Sigma^-1 eps term (0 disables it).
        primitive_samples: replace the last samples by constant-(v, omega) arcs and turns in place
            (independent per-knot noise rarely produces a sustained turn, which is what gets a
            robot around a wall within a 3 s horizon).
        goal_tolerance: distance at which the goal counts as reached, m (costs ignore distance below it).
        seed: seed of the sampling generator.
    """

    num_samples: int = 1024
    horizon: float = 3.0
    control_dt: float = 0.25
    temperature: float = 0.05
    noise_std: tuple[float, float] = (0.35, 0.6)
    v_limits: tuple[float, float] = (-0.5, 1.0)
    w_limits: tuple[float, float] = (-1.0, 1.0)
    iterations: int = 1
    w_goal_mean: float = 1.0
    w_goal_final: float = 1.0
    w_danger: float = 5.0
    w_untraversable: float = 20.0
    w_smooth: float = 0.05
    w_reverse: float = 0.2
    control_cost: float = 0.0
    goal_tolerance: float = 0.3
    primitive_samples: bool = True
    seed: int = 0
    costs: CostConfig = field(default_factory=CostConfig)

    @property
    def num_knots(self) -> int:
        return max(1, int(round(self.horizon / self.control_dt)))


def rollout_costs(
    rollout: Rollout,
    knots: torch.Tensor,
    goal: torch.Tensor,
    cfg: MPPIConfig,
    cost_to_go: torch.Tensor | None = None,
    grid=None,
) -> dict:
    """Cost of ``K`` rollouts: ``{"total": [K], ...terms [K]}``.

    Args:
        rollout: simulated rollouts (``x [K, T, 3]``, ``R [K, T, 3, 3]``, ...).
        knots: ``[K, Tk, 2]`` the control knots that produced them.
        goal: ``[2]`` m, map frame.
        cost_to_go: optional ``[H, W]`` geodesic distance field to the goal (``plan.field``), used in
            place of the Euclidean distance; ``grid`` its GridSpec.
    """
    xy = rollout.x[..., :2]
    eu = goal_distance(xy, goal)
    d = eu if cost_to_go is None else torch.where(eu <= cfg.goal_tolerance, eu, lookup_field(cost_to_go, grid, xy))
    dist = torch.relu(d - cfg.goal_tolerance)  # [K, T]
    sc = step_costs(rollout.R, rollout.left_map, cfg.costs, rollout.force_ratio)
    dt = rollout.dt
    T = xy.shape[1]
    terms = {
        "goal_mean": cfg.w_goal_mean * dist.mean(1),
        "goal_final": cfg.w_goal_final * dist[:, -1],
        "danger": cfg.w_danger * sc.danger.sum(1) * dt,
        "untraversable": cfg.w_untraversable * sc.untraversable.float().mean(1),
        "flip": cfg.costs.flip_cost * sc.flipped.float().mean(1) + cfg.costs.flip_cost * sc.flipped.any(1).float(),
        "left_map": cfg.costs.left_map_cost * sc.left_map.float().mean(1),
        "smooth": cfg.w_smooth * (knots[:, 1:] - knots[:, :-1]).pow(2).sum((1, 2)),
        "reverse": cfg.w_reverse * torch.relu(-knots[..., 0]).mean(1),
    }
    terms["total"] = sum(terms.values())
    terms["reached"] = (eu <= cfg.goal_tolerance).any(1)
    terms["flipped"] = sc.flipped[:, -1]
    del T
    return terms


@dataclass
class MPPIResult:
    """One planning cycle.

    Attributes:
        knots: ``[Tk, 2]`` new mean control sequence (v m/s, omega rad/s), one knot per ``control_dt``.
        best_knots: ``[Tk, 2]`` lowest-cost sample.
        costs: ``[K]`` total cost of each sample (last iteration).
        weights: ``[K]`` MPPI weights (last iteration).
        best_rollout: rollout of the lowest-cost sample (``x [1, T, 3]``...).
        latency: wall time of the cycle, s.
    """

    knots: torch.Tensor
    best_knots: torch.Tensor
    costs: torch.Tensor
    weights: torch.Tensor
    best_rollout: Rollout
    latency: float
    terms: dict


class MPPI:
    """Sampling-based receding-horizon controller over ``PhysicsModel`` rollouts.

    Usage::

        model = PhysicsModel(robot, terrain, sim_dt=0.02)
        mppi = MPPI(model, MPPIConfig(num_samples=256))
        res = mppi.plan(state, goal=torch.tensor([4.0, 1.0]))
        execute(res.knots[0]) ; mppi.shift(1)
    """

    def __init__(self, model: PhysicsModel, cfg: MPPIConfig | None = None, initial_knots: torch.Tensor | None = None,
                 cost_to_go: torch.Tensor | None = None):
        self.model = model
        self.cost_to_go = cost_to_go  # optional [H, W] field (plan.field.distance_field) replacing |xy - goal|
        self.cfg = cfg or MPPIConfig()
        self.generator = torch.Generator(device="cpu").manual_seed(self.cfg.seed)
        self.dtype = model.dtype
        self.device = model.device
        self.reset(initial_knots)

    @property
    def control_dt(self) -> float:
        return self.cfg.control_dt

    def reset(self, initial_knots: torch.Tensor | None = None) -> None:
        """Forget the warm start (mean = zero controls, or ``initial_knots [Tk, 2]``)."""
        Tk = self.cfg.num_knots
        if initial_knots is None:
            self.mean = torch.zeros(Tk, 2, dtype=self.dtype, device=self.device)
        else:
            if initial_knots.shape != (Tk, 2):
                raise ShapeError(f"initial_knots must have shape [{Tk}, 2], got {list(initial_knots.shape)}")
            self.mean = initial_knots.to(self.device, self.dtype).clone()

    def shift(self, n: int = 1) -> None:
        """Drop the first ``n`` executed knots of the mean; repeat the last knot at the end."""
        if n <= 0:
            return
        n = min(n, self.mean.shape[0])
        self.mean = torch.cat([self.mean[n:], self.mean[-1:].expand(n, 2)], 0)

    def _limits(self):
        lo = torch.tensor([self.cfg.v_limits[0], self.cfg.w_limits[0]], dtype=self.dtype, device=self.device)
        hi = torch.tensor([self.cfg.v_limits[1], self.cfg.w_limits[1]], dtype=self.dtype, device=self.device)
        return lo, hi

    def _primitives(self, Tk: int) -> torch.Tensor:
        lo, hi = self._limits()
        v = torch.tensor([0.5 * hi[0].item(), hi[0].item()], dtype=self.dtype)
        w = torch.linspace(lo[1].item(), hi[1].item(), 9, dtype=self.dtype)
        pairs = torch.cartesian_prod(v, w)
        pairs = torch.cat([pairs, torch.tensor([[0.0, lo[1].item()], [0.0, hi[1].item()]], dtype=self.dtype)], 0)
        return pairs[:, None, :].expand(-1, Tk, -1).to(self.device)

    @torch.no_grad()
    def plan(self, state, goal) -> MPPIResult:
        """Run ``cfg.iterations`` MPPI updates from ``state`` (a physics State of one robot) towards ``goal [2]`` m."""
        t0 = time.perf_counter()
        cfg = self.cfg
        goal = torch.as_tensor(goal, dtype=self.dtype, device=self.device)
        lo, hi = self._limits()
        std = torch.tensor(cfg.noise_std, dtype=self.dtype, device=self.device)
        K, Tk = cfg.num_samples, self.mean.shape[0]
        for _ in range(max(1, cfg.iterations)):
            eps = torch.randn(K, Tk, 2, generator=self.generator, dtype=self.dtype).to(self.device) * std
            eps[0] = 0.0  # the current mean itself
            samples = torch.maximum(torch.minimum(self.mean + eps, hi), lo)
            if K > 1:
                samples[1] = 0.0  # standing still
            if cfg.primitive_samples and K > 32:
                prims = self._primitives(Tk)
                samples[-prims.shape[0]:] = prims
            eps = samples - self.mean  # the perturbation actually applied (after clamping)
            rollout = self.model.rollout(state, samples, self.control_dt)
            terms = rollout_costs(rollout, samples, goal, cfg, self.cost_to_go, self.model.grid)
            S = terms["total"]
            if cfg.control_cost > 0:
                S = S + cfg.control_cost * cfg.temperature * ((self.mean / std**2) * eps).sum((1, 2))
            S = torch.nan_to_num(S, nan=1e9, posinf=1e9)
            w = torch.softmax(-(S - S.min()) / cfg.temperature, dim=0)
            self.mean = (w[:, None, None] * samples).sum(0)
        best = int(torch.argmin(S))
        return MPPIResult(
            knots=self.mean.clone(),
            best_knots=samples[best].clone(),
            costs=S,
            weights=w,
            best_rollout=rollout.select(best),
            latency=time.perf_counter() - t0,
            terms={k: v[best].item() if v.dtype != torch.bool else bool(v[best]) for k, v in terms.items()},
        )
