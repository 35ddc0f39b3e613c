"""Using the model: traversability maps, path search, MPPI and gradient control (see docs/planning.md).

All planners use :class:`PhysicsModel` (batched ``monoforce.simulate`` on one terrain map) as
their dynamics; controls are (v m/s, omega rad/s) knots held for ``control_dt`` s.
"""
from .costs import CostConfig, StepCosts, step_costs, soft_traversability_penalty, tilt_angle
from .model import PhysicsModel, Rollout, reduced_robot
from .traversability import (
    CostMap, CostMapAccumulator, MapConfig, PathResult, SearchConfig, control_fan, control_lattice,
    plan_path, traversability_map,
)
from .mppi import MPPI, MPPIConfig, MPPIResult, rollout_costs
from .gradient import GradientConfig, RefineResult, refine_controls
from .closed_loop import (
    ClosedLoopResult, GradientController, MPPIController, MPPIGradientController, StraightLineController,
    run_closed_loop,
)
from .scenes import SCENES, PlanScene, make_scene, scene_from_world

__all__ = [
    "CostConfig", "StepCosts", "step_costs", "soft_traversability_penalty", "tilt_angle",
    "PhysicsModel", "Rollout", "reduced_robot",
    "CostMap", "CostMapAccumulator", "MapConfig", "PathResult", "SearchConfig", "control_fan", "control_lattice",
    "plan_path", "traversability_map",
    "MPPI", "MPPIConfig", "MPPIResult", "rollout_costs",
    "GradientConfig", "RefineResult", "refine_controls",
    "ClosedLoopResult", "GradientController", "MPPIController", "MPPIGradientController", "StraightLineController",
    "run_closed_loop", "SCENES", "PlanScene", "make_scene", "scene_from_world",
]
