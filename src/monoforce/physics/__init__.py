"""Differentiable physics: mass-point robots on terrain grids (see docs/physics.md)."""
from .robot import Robot, PRESETS, point_inertia
from .terrain import Terrain, PROPERTY_RANGES
from .engine import (State, Trajectory, simulate, initial_state, place_on_terrain, max_stable_dt, GRAVITY)

__all__ = ["Robot", "Terrain", "State", "Trajectory", "simulate", "initial_state", "place_on_terrain",
           "max_stable_dt", "PROPERTY_RANGES", "PRESETS", "GRAVITY", "point_inertia"]
