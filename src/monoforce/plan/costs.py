"""Cost terms on simulated rollouts, shared by the traversability map, MPPI and gradient control.

Every term is computed per time step of a batch of rollouts ``[K, T]`` so that
it can be (a) binned into map cells (traversability map), (b) summed along a
rollout (MPPI, search) and (c) differentiated (gradient refinement: the soft
terms are built from ``relu``/squares, never from hard comparisons).

Definitions (map frame, z up):

* roll, pitch: Z-Y-X Euler angles of ``R`` (``geometry.matrix_to_rpy``), rad.
* tilt: angle between the body z axis and world z, ``acos(R[2, 2])``, rad.
* flipped: tilt beyond ``flip_angle`` (default 70 deg, the threshold used by
  ``monoforce.evaluate.metrics``) -- this includes upside-down (tilt > 90 deg).
  Once flipped a rollout stays flipped (``cummax`` along time).
* force ratio: magnitude of the total contact force divided by the robot's
  weight ``M g``; about 1 when resting, peaks on impacts (driving into a rock
  or a wall, dropping off a step).
* danger (per step, dimensionless, 1 = "at the limit"):
  ``w_tilt max(|roll|/roll_limit, |pitch|/pitch_limit)^2 + w_force relu(ratio - 1)/(force_limit - 1)``.
  A step is *untraversable* when ``|roll| > roll_limit`` or
  ``|pitch| > pitch_limit`` or ``ratio > force_limit`` or flipped.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..geometry.rotation import matrix_to_rpy
from ..physics.constants import GRAVITY


@dataclass
class CostConfig:
    """Weights and limits of the traversability terms (angles in rad, forces relative to weight).

    Attributes:
        roll_limit: |roll| beyond which a pose counts as untraversable, rad.
        pitch_limit: |pitch| beyond which a pose counts as untraversable, rad.
        flip_angle: body-z tilt beyond which the robot counts as flipped, rad.
        force_limit: total contact force / weight counted as a damaging impact.
        w_tilt: weight of the (normalised, squared) roll/pitch term.
        w_force: weight of the (normalised) contact-force excess term.
        flip_cost: cost added for each step after a flip-over (MPPI/search), and once to a flipped rollout.
        left_map_cost: cost added for each step the CoG is outside the map.
        soft_margin: fraction of the limits where the smooth (gradient) penalty starts.
    """

    roll_limit: float = math.radians(25.0)
    pitch_limit: float = math.radians(30.0)
    flip_angle: float = math.radians(70.0)
    force_limit: float = 3.0
    w_tilt: float = 1.0
    w_force: float = 0.5
    flip_cost: float = 100.0
    left_map_cost: float = 20.0
    soft_margin: float = 0.5


@dataclass
class StepCosts:
    """Per-step terms of ``K`` rollouts of ``T`` steps (all ``[K, T]``)."""

    roll: torch.Tensor  # rad
    pitch: torch.Tensor  # rad
    tilt: torch.Tensor  # rad, angle of body z from world z
    force_ratio: torch.Tensor | None  # total contact force / (M g); None if forces were not simulated
    flipped: torch.Tensor  # bool, flipped at or before this step
    left_map: torch.Tensor  # bool
    danger: torch.Tensor  # dimensionless, >= 0 (1 = at a limit)
    untraversable: torch.Tensor  # bool

    def rollout_cost(self, cfg: CostConfig) -> torch.Tensor:
        """Worst-case cost of each rollout ``[K]``: max danger + flip/left-map penalties."""
        cost = self.danger.max(dim=1).values
        cost = cost + cfg.flip_cost * self.flipped.any(dim=1).to(cost.dtype)
        cost = cost + cfg.left_map_cost * self.left_map.any(dim=1).to(cost.dtype)
        return cost


def tilt_angle(R: torch.Tensor) -> torch.Tensor:
    """``R [..., 3, 3] -> [...]`` rad: angle between body z and world z (0 upright, pi upside down)."""
    return torch.acos(R[..., 2, 2].clamp(-1.0, 1.0))


def force_ratio(contact_forces: torch.Tensor, mass: torch.Tensor | float) -> torch.Tensor:
    """Total contact force magnitude over weight: ``[K, T, N, 3] N -> [K, T]``."""
    total = contact_forces.sum(dim=-2)
    return torch.linalg.vector_norm(total, dim=-1) / (torch.as_tensor(mass, dtype=total.dtype) * GRAVITY)


def step_costs(
    R: torch.Tensor,
    left_map: torch.Tensor,
    cfg: CostConfig,
    ratio: torch.Tensor | None = None,
) -> StepCosts:
    """Traversability terms of rollouts.

    Args:
        R: ``[K, T, 3, 3]`` body -> map rotations.
        left_map: ``[K, T]`` bool, CoG outside the map.
        cfg: limits and weights.
        ratio: optional ``[K, T]`` total contact force / weight (see :func:`force_ratio`).
    """
    rpy = matrix_to_rpy(R)
    roll, pitch = rpy[..., 0], rpy[..., 1]
    tilt = tilt_angle(R)
    flipped = torch.cummax((tilt > cfg.flip_angle).to(torch.uint8), dim=1).values.bool()
    # After a flip roll/pitch are meaningless; saturate them at the limits so the
    # danger stays finite and the flip penalty carries the information.
    tilt_term = torch.maximum(roll.abs() / cfg.roll_limit, pitch.abs() / cfg.pitch_limit)
    untrav = (roll.abs() > cfg.roll_limit) | (pitch.abs() > cfg.pitch_limit) | flipped
    danger = cfg.w_tilt * torch.where(flipped, torch.full_like(tilt_term, 4.0), tilt_term.clamp(max=2.0) ** 2)
    if ratio is not None:
        danger = danger + cfg.w_force * torch.relu(ratio - 1.0).clamp(max=3.0 * cfg.force_limit) / (cfg.force_limit - 1.0)
        untrav = untrav | (ratio > cfg.force_limit)
    return StepCosts(roll, pitch, tilt, ratio, flipped, left_map.bool(), danger, untrav)


def soft_traversability_penalty(R: torch.Tensor, cfg: CostConfig) -> torch.Tensor:
    """Smooth roll/pitch/tilt penalty ``[K, T]`` for gradient-based control (zero on gentle terrain).

    ``relu(|roll|/roll_limit - m)^2 + relu(|pitch|/pitch_limit - m)^2`` with
    ``m = soft_margin``, plus a steep term on the tilt approaching ``flip_angle``.
    Uses ``R`` entries directly (no ``atan2`` at gimbal lock) to stay differentiable.
    """
    # sin(pitch) = -R20, sin(roll) cos(pitch) = R21: use asin-free proxies
    sin_pitch = (-R[..., 2, 0]).clamp(-1.0, 1.0)
    sin_roll = R[..., 2, 1].clamp(-1.0, 1.0)
    m = cfg.soft_margin
    pen = torch.relu(sin_roll.abs() / math.sin(cfg.roll_limit) - m) ** 2
    pen = pen + torch.relu(sin_pitch.abs() / math.sin(cfg.pitch_limit) - m) ** 2
    cos_tilt = R[..., 2, 2]
    pen = pen + 10.0 * torch.relu(math.cos(cfg.flip_angle) + 0.2 - cos_tilt) ** 2
    return pen


def outside_map_distance(xy: torch.Tensor, half_length: float) -> torch.Tensor:
    """Distance (m) of points ``[..., 2]`` outside the square ``[-L/2, L/2]^2``; 0 inside. ``-> [...]``."""
    excess = torch.relu(xy.abs() - half_length)
    return torch.linalg.vector_norm(excess, dim=-1)


def goal_distance(xy: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Planar distance ``[..., 2]`` m to ``goal [2]`` m -> ``[...]`` m (smooth at 0 for gradients)."""
    d2 = ((xy - goal.to(xy)) ** 2).sum(-1)
    return torch.sqrt(d2 + 1e-6)
