"""The paper's evaluation: metrics, terrain sources (baselines), tables, figures."""
from .metrics import TrajectoryErrors, trajectory_errors, flipped_over, inside_map

__all__ = ["TrajectoryErrors", "trajectory_errors", "flipped_over", "inside_map"]
