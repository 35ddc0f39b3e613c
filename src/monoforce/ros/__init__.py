"""ROS 1 / ROS 2 interop without a ROS install (pure-Python ``rosbags``).

* :func:`gridmap_message` / :func:`gridmap_to_arrays`: terrain maps <-> ``grid_map_msgs/GridMap``
  (column-major layers, index (0, 0) at the map's (+x, +y) corner; see ``docs/ros.md``).
* :func:`path_message` / :func:`path_to_arrays`: trajectories <-> ``nav_msgs/Path``.
* :func:`write_bag`, :class:`BagWriter`, :func:`read_bag`: ROS 2 (sqlite3 / mcap) and ROS 1 bags.
* :func:`import_bag`: ROS 1 / ROS 2 recordings -> monoforce sequence folder (ROUGH layout);
  :func:`sequence_to_bag` the other way.
"""
from .types import typestore
from .messages import (
    LAYERS, LAYER_ALIASES, gridmap_message, gridmap_to_arrays, gridmap_header, path_message, path_to_arrays,
    image_message, compressed_image_message, image_to_array, camera_info_message, camera_info_to_arrays,
    pointcloud2_message, pointcloud2_to_array, odometry_message, tf_message, twist_message,
    pose_message, pose_to_matrix, transform_to_matrix, terrain_gridmap_message, trajectory_path_message,
    map_frame_tf_message, DEFAULT_MAP_FRAME,
)
from .bag import BagWriter, write_bag, read_bag, METADATA_VERSIONS, DEFAULT_METADATA_VERSION
from .export import sequence_to_bag, sequence_bag_config, SEQUENCE_TOPIC

__all__ = [
    "typestore", "LAYERS", "LAYER_ALIASES", "gridmap_message", "gridmap_to_arrays", "gridmap_header",
    "path_message", "path_to_arrays", "image_message", "compressed_image_message", "image_to_array",
    "camera_info_message", "camera_info_to_arrays", "pointcloud2_message", "pointcloud2_to_array",
    "odometry_message", "tf_message", "twist_message", "pose_message", "pose_to_matrix",
    "transform_to_matrix", "terrain_gridmap_message", "trajectory_path_message", "map_frame_tf_message",
    "DEFAULT_MAP_FRAME", "BagWriter", "write_bag", "read_bag", "sequence_to_bag", "sequence_bag_config", "import_bag", "ImportConfig",
    "load_import_config", "DEFAULT_IMPORT_CONFIG", "bag_import_config", "METADATA_VERSIONS",
    "DEFAULT_METADATA_VERSION", "SEQUENCE_TOPIC",
]


def __getattr__(name):  # the importer pulls in monoforce.data lazily
    if name in ("import_bag", "ImportConfig", "load_import_config", "DEFAULT_IMPORT_CONFIG", "bag_import_config"):
        from . import importer

        return getattr(importer, name)
    raise AttributeError(name)
