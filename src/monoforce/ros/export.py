"""Export a monoforce sequence folder as a ROS 1 / ROS 2 bag (replay in RViz, feed ROS nodes).

The inverse of :func:`monoforce.ros.import_bag`: ``import_bag(sequence_to_bag(seq), out)``
gives back the same frames, calibration, poses and controls. The bag carries its own import
config (:func:`sequence_bag_config`, YAML in a ``std_msgs/String`` on :data:`SEQUENCE_TOPIC`),
so the import needs no config file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import yaml

from .bag import DEFAULT_METADATA_VERSION, BagWriter
from .messages import (
    camera_info_message, compressed_image_message, image_message, odometry_message, pointcloud2_message,
    tf_message, twist_message,
)
from .transforms import stamps_to_ns
from .types import typestore

#: topic of the import config that :func:`sequence_to_bag` writes into every bag (``std_msgs/String``, YAML)
SEQUENCE_TOPIC = "/monoforce/sequence"
#: first key of that YAML document, so a reader can tell it from any other String on the topic
SEQUENCE_MARKER = "monoforce_sequence_bag"


def _name_to_ns(name: str) -> int:
    sec, nsec = name.split("_")
    return int(sec) * 1_000_000_000 + int(nsec)


def sequence_bag_config(seq, base_frame: str = "base_link") -> dict:
    """The import config (dict) that reads a bag written by :func:`sequence_to_bag` of ``seq``."""
    return {
        "robot": seq.robot, "base_frame": base_frame, "lidar_frame": seq.lidar_frame,
        "cloud": "/points" if seq.has_clouds else None,
        "cameras": [{"name": c, "image": f"/{c}/image", "info": f"/{c}/camera_info"} for c in seq.camera_names],
        "odometry": "/odom", "tf": None, "tf_static": "/tf_static", "cmd_vel": "/cmd_vel",
        "sync": {"max_image_offset": 0.001},
    }


def sequence_to_bag(seq_path, out, version: int = 2, storage: str = "sqlite3", compressed_images: bool = False,
                    world_frame: str = "odom", base_frame: str = "base_link", overwrite: bool = False,
                    progress: bool = False, metadata_version: int = DEFAULT_METADATA_VERSION) -> Path:
    """Write the sequence at ``seq_path`` into the bag ``out`` (atomically).

    Topics: ``/<camera>/image`` (rgb8 ``Image``, or png ``CompressedImage`` with
    ``compressed_images``) and ``/<camera>/camera_info`` per frame (frame id = camera name),
    ``/points`` (PointCloud2 in the lidar frame), ``/odom`` (``world_frame`` -> ``base_frame``),
    ``/tf_static`` (every ``T_base_link__<frame>`` of the calibration), ``/cmd_vel``
    (``TwistStamped`` on ROS 2, ``Twist`` on ROS 1), and :data:`SEQUENCE_TOPIC`: the import
    config of the bag (:func:`sequence_bag_config`), which :func:`monoforce.ros.import_bag`
    uses when it is given none. Frame stamps are exact (taken from the file names, ns).
    ``out`` must end in ``.bag`` for ``version=1`` and must not for ``version=2``;
    ``metadata_version`` see :class:`monoforce.ros.BagWriter`.
    """
    from ..data import load_sequence

    seq = load_sequence(seq_path)
    v = version
    frames_ns = [_name_to_ns(n) for n in seq.frame_names]
    t0 = min(frames_ns + ([int(stamps_to_ns(seq.pose_stamps[0]))] if seq.pose_stamps is not None and len(seq.pose_stamps) else []))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(seq), desc="frames")
    String = typestore(v).types["std_msgs/msg/String"]
    doc = {SEQUENCE_MARKER: 1, "sequence": seq.path.name, "import_config": sequence_bag_config(seq, base_frame)}
    with BagWriter(out, version=v, storage=storage, overwrite=overwrite, metadata_version=metadata_version) as bag:
        bag.write(SEQUENCE_TOPIC, String(data=yaml.safe_dump(doc, sort_keys=False)), stamp=t0)
        static = [(t0, base_frame, f, T) for f, T in seq.transforms.items()]
        bag.write("/tf_static", tf_message(static, ros_version=v), stamp=t0)
        if seq.pose_stamps is not None:
            for s, T in zip(stamps_to_ns(seq.pose_stamps), seq.T_world_base):
                bag.write("/odom", odometry_message(T, int(s), world_frame, base_frame, ros_version=v))
        if seq.control_stamps is not None:
            for s, (cv, cw) in zip(stamps_to_ns(seq.control_stamps), seq.controls):
                if v == 2:
                    bag.write("/cmd_vel", twist_message(cv, cw, stamp=int(s), frame_id=base_frame, ros_version=v))
                else:
                    bag.write("/cmd_vel", twist_message(cv, cw, ros_version=v), stamp=int(s))
        for k, ns in enumerate(frames_ns):
            if seq.camera_names:
                imgs = seq.load_images(k)
                for c, cam in enumerate(seq.camera_names):
                    cal = seq.cameras[cam]
                    bag.write(f"/{cam}/camera_info",
                              camera_info_message(cal.K, cal.dist, cal.width, cal.height, ns, cam, ros_version=v))
                    if compressed_images:
                        msg = compressed_image_message(imgs[c], ns, cam, fmt="png", ros_version=v)
                    else:
                        msg = image_message(imgs[c], ns, cam, encoding="rgb8", ros_version=v)
                    bag.write(f"/{cam}/image", msg)
            if seq.has_clouds:
                bag.write("/points", pointcloud2_message(seq.load_cloud(k), ns, seq.lidar_frame, ros_version=v))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return Path(out)
