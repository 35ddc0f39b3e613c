"""Gradient-based refinement of control sequences through the differentiable physics.

The control knots ``U [K, Tk, 2]`` (v m/s, omega rad/s; ``K`` independent
candidates refined in one batched rollout) are optimised with Adam on

    J(U) = w_goal_mean * mean_t d_t + w_goal_final * d_T          (d: planar goal distance, m)
         + w_traversability * sum_t soft_penalty(R_t) dt          (costs.soft_traversability_penalty)
         + w_map * sum_t outside_map_distance(x_t)^2 dt
         + w_smooth * sum_k |U_{k+1} - U_k|^2 + w_effort * mean |U|^2

by back-propagating through ``monoforce.simulate`` (gradients flow from the
trajectory into the controls). After each Adam step the knots are projected
onto the control limits (projected gradient). The best iterate (lowest J) is
returned, so refinement never returns something worse than its start.

Gradients through contact are local: refinement polishes a sequence (shorter
time to goal, smaller roll/pitch on the way) but cannot jump over a wall the
way sampling can; hence the MPPI + gradient combination.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from ..errors import ShapeError
from .costs import CostConfig, goal_distance, outside_map_distance, soft_traversability_penalty
from .field import lookup_field
from .model import PhysicsModel, Rollout


@dataclass
class GradientConfig:
    """Settings of :func:`refine_controls` (weights as in the module docstring)."""

    iterations: int = 20
    lr: float = 0.05
    control_dt: float = 0.25
    v_limits: tuple[float, float] = (-0.5, 1.0)
    w_limits: tuple[float, float] = (-1.0, 1.0)
    w_goal_mean: float = 1.0
    w_goal_final: float = 1.0
    w_traversability: float = 5.0
    w_map: float = 5.0
    w_smooth: float = 0.05
    w_effort: float = 0.0
    goal_tolerance: float = 0.3
    costs: CostConfig = field(default_factory=CostConfig)


@dataclass
class RefineResult:
    """Attributes:
        knots: ``[K, Tk, 2]`` refined knots (best iterate per candidate).
        cost: ``[K]`` cost of the returned knots.
        history: ``[iterations + 1]`` mean cost over candidates per iteration (index 0 = initial).
        rollout: rollout of the returned knots (no grad).
        latency: wall time, s.
    """

    knots: torch.Tensor
    cost: torch.Tensor
    history: list
    rollout: Rollout | None
    latency: float


def differentiable_cost(rollout: Rollout, knots: torch.Tensor, goal: torch.Tensor, cfg: GradientConfig, half_length: float,
                        cost_to_go: torch.Tensor | None = None, grid=None) -> torch.Tensor:
    """``J`` per candidate ``[K]`` (see module docstring); differentiable w.r.t. knots through the rollout.

    ``cost_to_go [H, W]`` (optional, ``plan.field``) replaces the Euclidean goal distance."""
    xy = rollout.x[..., :2]
    d = goal_distance(xy, goal)
    if cost_to_go is not None:
        d = torch.where(d <= cfg.goal_tolerance, d, lookup_field(cost_to_go, grid, xy))
    # Smooth "distance beyond tolerance": softplus keeps a gradient close to the goal.
    d = torch.nn.functional.softplus(d - cfg.goal_tolerance, beta=10.0)
    J = cfg.w_goal_mean * d.mean(1) + cfg.w_goal_final * d[:, -1]
    J = J + cfg.w_traversability * soft_traversability_penalty(rollout.R, cfg.costs).sum(1) * rollout.dt
    J = J + cfg.w_map * outside_map_distance(xy, half_length).pow(2).sum(1) * rollout.dt
    J = J + cfg.w_smooth * (knots[:, 1:] - knots[:, :-1]).pow(2).sum((1, 2))
    if cfg.w_effort:
        J = J + cfg.w_effort * knots.pow(2).mean((1, 2))
    return J


def refine_controls(model: PhysicsModel, state, knots: torch.Tensor, goal, cfg: GradientConfig | None = None,
                    cost_to_go: torch.Tensor | None = None) -> RefineResult:
    """Refine control knots by Adam through the physics.

    Args:
        model: dynamics (robot, terrain, sim_dt).
        state: physics State of one robot (the rollouts' start).
        knots: ``[Tk, 2]`` or ``[K, Tk, 2]`` initial control knots (v m/s, omega rad/s).
        goal: ``[2]`` m, map frame.
        cfg: weights, learning rate, iterations.
        cost_to_go: optional ``[H, W]`` geodesic distance field replacing the Euclidean goal distance.
    Returns:
        :class:`RefineResult` (knots keep the input's rank).
    """
    t0 = time.perf_counter()
    cfg = cfg or GradientConfig()
    single = knots.dim() == 2
    if single:
        knots = knots[None]
    if knots.dim() != 3 or knots.shape[-1] != 2:
        raise ShapeError(f"knots must have shape [Tk, 2] or [K, Tk, 2], got {list(knots.shape)}")
    goal = torch.as_tensor(goal, dtype=model.dtype, device=model.device)
    lo = torch.tensor([cfg.v_limits[0], cfg.w_limits[0]], dtype=model.dtype, device=model.device)
    hi = torch.tensor([cfg.v_limits[1], cfg.w_limits[1]], dtype=model.dtype, device=model.device)
    U = torch.maximum(torch.minimum(knots.detach().to(model.device, model.dtype), hi), lo).clone().requires_grad_(True)
    opt = torch.optim.Adam([U], lr=cfg.lr)
    best_U = U.detach().clone()
    best_J = torch.full((U.shape[0],), float("inf"), dtype=model.dtype, device=model.device)
    history = []
    half = model.half_length
    for it in range(cfg.iterations + 1):
        opt.zero_grad(set_to_none=True)
        rollout = model.rollout(state, U, cfg.control_dt, requires_grad=True)
        J = differentiable_cost(rollout, U, goal, cfg, half, cost_to_go, model.grid)
        Jd = torch.nan_to_num(J.detach(), nan=float("inf"))
        better = Jd < best_J
        best_J = torch.where(better, Jd, best_J)
        best_U[better] = U.detach()[better]
        history.append(float(Jd[torch.isfinite(Jd)].mean()) if torch.isfinite(Jd).any() else float("nan"))
        if it == cfg.iterations:
            break
        J.sum().backward()
        if U.grad is not None:
            U.grad.nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0)
        opt.step()
        with torch.no_grad():
            U.copy_(torch.maximum(torch.minimum(U, hi), lo))
    with torch.no_grad():
        final = model.rollout(state, best_U, cfg.control_dt)
    out = best_U[0] if single else best_U
    return RefineResult(out, best_J, history, final, time.perf_counter() - t0)
