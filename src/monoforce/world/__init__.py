"""Synthetic off-road world: terrain with a deformable vegetation layer, calibrated sensors, drives.

See docs/world.md. Main entry points:

* :func:`make_world` -> :class:`World` (support/visible height, stiffness, damping, friction, material)
* :func:`default_rig`, :func:`render_cameras`, :func:`lidar_scan`
* :func:`drive` (robot driven through the world with effects the learned model lacks)
* :func:`generate_dataset` (sequences in the ROUGH layout through ``monoforce.data.format.SequenceWriter``)
"""
from .materials import MATERIALS, MATERIAL_NAMES, Material, material_table
from .terrain import SCENES, SCENE_CONFIGS, SceneConfig, World, add_box, make_world, rasterize_mesh, uniform_world
from .sensors import (Camera, CameraRig, LidarConfig, RenderConfig, default_rig, lidar_scan, load_rig, raycast,
                      render_cameras)


from .driving import Drive, DriveConfig, drive, slam_noise, vegetation_force
from .dataset import generate_dataset, generate_sequence


__all__ = ["MATERIALS", "MATERIAL_NAMES", "Material", "material_table", "SCENES", "SCENE_CONFIGS", "SceneConfig",
           "World", "make_world", "rasterize_mesh", "uniform_world", "add_box", "Camera", "CameraRig", "LidarConfig", "RenderConfig",
           "default_rig", "lidar_scan", "load_rig", "raycast", "render_cameras", "drive", "Drive", "DriveConfig",
           "vegetation_force", "slam_noise", "generate_dataset", "generate_sequence"]
