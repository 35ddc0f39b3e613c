"""Type stores for ROS 1 and ROS 2 messages, with grid_map_msgs registered.

``rosbags`` ships the standard message types of each ROS distribution but not
``grid_map_msgs``; we register them from their ``.msg`` definitions. The ROS 2
definition (grid_map ``ros2`` branch, humble..jazzy) moved the header from
``GridMapInfo`` to ``GridMap`` and describes the map centre as a full
``geometry_msgs/Pose``; the ROS 1 definition (noetic) keeps the header inside
``GridMapInfo``. Both are registered under the same type names in their own store.
"""
from __future__ import annotations

import functools

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

# grid_map_msgs: ROS 1 keeps the header in GridMapInfo, ROS 2 in GridMap; the other fields are the same
_GRIDMAP_INFO_FIELDS = """
float64 resolution
float64 length_x
float64 length_y
geometry_msgs/Pose pose
"""
_GRIDMAP_FIELDS = """
grid_map_msgs/GridMapInfo info
string[] layers
string[] basic_layers
std_msgs/Float32MultiArray[] data
uint16 outer_start_index
uint16 inner_start_index
"""

GRIDMAP_MSGS_ROS2 = {
    "grid_map_msgs/msg/GridMapInfo": _GRIDMAP_INFO_FIELDS,
    "grid_map_msgs/msg/GridMap": "\nstd_msgs/Header header" + _GRIDMAP_FIELDS,
}

GRIDMAP_MSGS_ROS1 = {
    "grid_map_msgs/msg/GridMapInfo": "\nHeader header" + _GRIDMAP_INFO_FIELDS,
    "grid_map_msgs/msg/GridMap": _GRIDMAP_FIELDS,
}

#: standard ROS 1 types that rosbags' noetic store lacks (tf2_msgs is not in ros_comm)
EXTRA_MSGS_ROS1 = {
    "tf2_msgs/msg/TFMessage": """
geometry_msgs/TransformStamped[] transforms
""",
}

#: the distribution whose standard types we use for writing (and reading bags without definitions)
ROS2_STORE = Stores.ROS2_HUMBLE
ROS1_STORE = Stores.ROS1_NOETIC


@functools.lru_cache(maxsize=None)
def typestore(ros_version: int = 2):
    """The rosbags ``Typestore`` for ``ros_version`` (1: noetic, 2: humble) incl. grid_map_msgs.

    Cached: every call with the same version returns the same store, so message
    classes built from it can be serialized by any monoforce function.
    """
    if ros_version not in (1, 2):
        from ..errors import ConfigError

        raise ConfigError(f"ros_version must be 1 or 2, got {ros_version!r}")
    store = get_typestore(ROS2_STORE if ros_version == 2 else ROS1_STORE)
    defs = GRIDMAP_MSGS_ROS2 if ros_version == 2 else {**GRIDMAP_MSGS_ROS1, **EXTRA_MSGS_ROS1}
    types = {}
    for name, text in defs.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store

