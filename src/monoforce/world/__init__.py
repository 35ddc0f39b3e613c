"""Synthetic off-road world: terrain with a deformable vegetation layer, calibrated sensors, drives.

See docs/world.md. Main entry points:

* :func:`make_world` -> :class:`World` (support/visible height, stiffness, damping, friction, material)
* :func:`default_rig`, :func:`render_cameras`, :func:`lidar_scan`
* :func:`drive` (robot driven through the world with effects the learned model lacks)
* :func:`generate_dataset` (sequences in the ROUGH layout through ``monoforce.data.format.SequenceWriter``)
"""
from .materials import MATERIALS, MATERIAL_NAMES, Material, material_table
from .terrain import SCENES, SCENE_CONFIGS, SceneConfig, World, make_world, rasterize_mesh
from .sensors import (Camera, CameraRig, LidarConfig, RenderConfig, default_rig, lidar_scan, load_rig, raycast,
                      render_cameras)


def __getattr__(name):  # drive/dataset import the physics and data layers: load them lazily
    if name in ("drive", "Drive", "DriveConfig", "vegetation_force"):
        from . import drive as _d

        return getattr(_d, name if name != "drive" else "drive")
    if name in ("generate_dataset", "generate_sequence"):
        from . import dataset as _ds

        return getattr(_ds, name)
    raise AttributeError(name)


__all__ = ["MATERIALS", "MATERIAL_NAMES", "Material", "material_table", "SCENES", "SCENE_CONFIGS", "SceneConfig",
           "World", "make_world", "rasterize_mesh", "Camera", "CameraRig", "LidarConfig", "RenderConfig",
           "default_rig", "lidar_scan", "load_rig", "raycast", "render_cameras", "drive", "Drive", "DriveConfig",
           "vegetation_force", "generate_dataset", "generate_sequence"]
