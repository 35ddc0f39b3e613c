"""Geometry shared by every layer: the map grid convention, rotations, cameras.

This package depends on nothing else in monoforce.
"""
from .grid import GridSpec
from .rotation import (
    cross,
    skew,
    exp_so3,
    log_so3,
    rotation_angle,
    rotation_error,
    rpy_to_matrix,
    matrix_to_rpy,
    yaw_matrix,
    orthonormalize,
    matrix_to_quaternion,
    quaternion_to_matrix,
    quaternion_to_xyzw,
    quaternion_from_xyzw,
)
from .camera import (
    transform_points,
    invert_transform,
    project_points,
    distort_normalized,
    undistort_normalized,
    pixel_rays,
    resize_matrix,
    scale_intrinsics,
)

__all__ = [
    "GridSpec", "cross", "skew", "exp_so3", "log_so3", "rotation_angle", "rotation_error", "rpy_to_matrix",
    "matrix_to_rpy", "yaw_matrix", "orthonormalize",
    "matrix_to_quaternion", "quaternion_to_matrix", "quaternion_to_xyzw", "quaternion_from_xyzw", "transform_points", "invert_transform",
    "project_points", "distort_normalized", "undistort_normalized", "pixel_rays",
    "resize_matrix", "scale_intrinsics",
]
