"""Import ROS 1 / ROS 2 recordings into a monoforce sequence folder (ROUGH layout).

``import_bag(bag, out_dir, config)`` reads, with topic names from an
:class:`ImportConfig` (YAML schema: :data:`DEFAULT_IMPORT_CONFIG`, ``docs/ros.md``):

* ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or ``CompressedImage`` per camera,
* ``sensor_msgs/CameraInfo`` per camera (first message; plumb_bob),
* ``sensor_msgs/PointCloud2`` (the lidar, reference clock of the frames),
* ``nav_msgs/Odometry`` or ``tf2_msgs/TFMessage`` (``/tf``) for base_link poses,
* ``tf2_msgs/TFMessage`` on ``/tf_static`` for extrinsics (config ``extrinsics`` override / fill gaps),
* ``geometry_msgs/Twist`` or ``TwistStamped`` for cmd_vel,

and writes them through :class:`monoforce.data.format.SequenceWriter`. A frame is
a lidar scan plus, for every camera, the image whose stamp is nearest to the
scan's within ``sync.max_image_offset``.

The bag is read twice: pass 1 reads everything small (calibration, TF,
odometry, cmd_vel) and only the header stamps of images and clouds (parsed from
the raw bytes); pass 2 decodes just the images and clouds of the chosen frames,
so memory stays bounded by a few frames whatever the bag size.
"""
from __future__ import annotations

import struct
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ..errors import CalibrationError, ConfigError, DataFormatError
from .messages import (
    camera_info_to_arrays, image_to_array, pointcloud2_to_array, pose_to_matrix, transform_to_matrix,
)
from .transforms import interpolate_transforms, invert, make_transform, ns_to_seconds, quat_to_matrix, time_to_ns
from .types import typestore

#: the example / default config, also printed by ``monoforce ros example-config``
DEFAULT_IMPORT_CONFIG = """\
# monoforce ros import-bag configuration (all keys optional except the topics you have).
# Bags written by `monoforce ros export-sequence` carry their own config and need none; this
# file uses their topic names (/<camera>/image, /<camera>/camera_info, /points, /odom, ...).
robot: marv                 # robot preset name stored in meta.yaml
base_frame: base_link       # TF frame of the robot body (x forward, y left, z up)
world_frame: null           # TF fixed frame for poses from /tf (null: root of base_frame's tree)
lidar_frame: null           # dataset name of the lidar frame (null: the cloud's header frame_id)
cloud: /points              # sensor_msgs/PointCloud2; null: frames follow the first camera
cameras:                    # dataset camera name -> topics
  - name: camera_front
    image: /camera_front/image            # sensor_msgs/Image or CompressedImage (drivers: image_color, ...)
    info: /camera_front/camera_info       # sensor_msgs/CameraInfo (or info_file: ROS camera YAML)
    frame: null                           # optical frame (null: CameraInfo header frame_id)
odometry: /odom             # nav_msgs/Odometry for base poses; null: poses from /tf
tf: /tf
tf_static: /tf_static
cmd_vel: /cmd_vel           # geometry_msgs/Twist or TwistStamped; null: none
sync:
  max_image_offset: 0.05    # s, largest |image stamp - scan stamp| accepted
  require_all_cameras: true # drop a frame if a camera has no image within the offset
  min_frame_period: 0.0     # s, keep at most one frame per period (0: every scan)
  use_header_stamps: true   # false: use the bag's receive stamps
start: null                 # s after the bag's first message (null: from the beginning)
end: null                   # s after the bag's first message (null: to the end)
drop_invalid_points: true   # drop NaN and (0, 0, 0) points
extrinsics: {}              # frame -> T_base_frame; overrides TF (also fills frames TF lacks):
                            #   {xyz: [x, y, z], rpy: [r, p, y]} | {xyz, quaternion: [x, y, z, w]} | {matrix: 4x4}
"""


@dataclass
class CameraTopics:
    name: str
    image: str
    info: str | None = None
    info_file: str | None = None
    frame: str | None = None


@dataclass
class SyncConfig:
    max_image_offset: float = 0.05
    require_all_cameras: bool = True
    min_frame_period: float = 0.0
    use_header_stamps: bool = True


@dataclass
class ImportConfig:
    """Topic names and options of :func:`import_bag` (YAML keys = field names, see :data:`DEFAULT_IMPORT_CONFIG`)."""

    robot: str = "marv"
    base_frame: str = "base_link"
    world_frame: str | None = None
    lidar_frame: str | None = None
    cloud: str | None = "/points"
    cameras: list[CameraTopics] = field(default_factory=list)
    odometry: str | None = "/odom"
    tf: str | None = "/tf"
    tf_static: str | None = "/tf_static"
    cmd_vel: str | None = "/cmd_vel"
    sync: SyncConfig = field(default_factory=SyncConfig)
    start: float | None = None
    end: float | None = None
    drop_invalid_points: bool = True
    extrinsics: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict | None) -> "ImportConfig":
        d = dict(d or {})
        known = set(cls.__dataclass_fields__)
        if unknown := sorted(set(d) - known):
            raise ConfigError(f"import config: unknown keys {unknown}; known: {sorted(known)}")
        cams = []
        for k, c in enumerate(d.pop("cameras", None) or []):
            if not isinstance(c, dict) or "name" not in c or "image" not in c:
                raise ConfigError(f"import config: cameras[{k}] must be a mapping with at least name and image, got {c!r}")
            bad = sorted(set(c) - set(CameraTopics.__dataclass_fields__))
            if bad:
                raise ConfigError(f"import config: cameras[{k}] has unknown keys {bad}")
            cams.append(CameraTopics(**c))
        if len({c.name for c in cams}) != len(cams):
            raise ConfigError(f"import config: camera names must be unique, got {[c.name for c in cams]}")
        sync = d.pop("sync", None) or {}
        bad = sorted(set(sync) - set(SyncConfig.__dataclass_fields__))
        if bad:
            raise ConfigError(f"import config: sync has unknown keys {bad}")
        cfg = cls(cameras=cams, sync=SyncConfig(**sync), **d)
        for name, e in cfg.extrinsics.items():
            parse_extrinsic(name, e)  # validate early
        return cfg

    def to_dict(self) -> dict:
        return asdict(self)


def load_import_config(config=None) -> ImportConfig:
    """``ImportConfig`` | dict | YAML path | None (defaults, no cameras) -> :class:`ImportConfig`.

    :func:`import_bag` with ``config=None`` first looks for the config a bag of
    :func:`monoforce.ros.sequence_to_bag` carries (:func:`bag_import_config`).
    """
    if isinstance(config, ImportConfig):
        return config
    if config is None:
        return ImportConfig()
    if isinstance(config, dict):
        return ImportConfig.from_dict(config)
    path = Path(config)
    try:
        d = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"import config file {path} does not exist") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"import config {path}: not valid YAML ({exc})") from None
    if d is not None and not isinstance(d, dict):
        raise ConfigError(f"import config {path}: expected a mapping, got {type(d).__name__}")
    return ImportConfig.from_dict(d)


def bag_import_config(reader) -> ImportConfig | None:
    """The import config stored in a bag written by :func:`monoforce.ros.sequence_to_bag` (topic
    :data:`monoforce.ros.export.SEQUENCE_TOPIC`), or None for any other bag. ``reader``: an open
    rosbags ``AnyReader``."""
    from .export import SEQUENCE_MARKER, SEQUENCE_TOPIC

    conns = [c for c in reader.connections if c.topic == SEQUENCE_TOPIC and c.msgtype == "std_msgs/msg/String"]
    if not conns:  # (rosbags reads every topic for an empty list)
        return None
    for c, _, raw in reader.messages(connections=conns):
        try:
            doc = yaml.safe_load(reader.deserialize(raw, c.msgtype).data)
        except yaml.YAMLError:
            return None
        if isinstance(doc, dict) and doc.get(SEQUENCE_MARKER) and isinstance(doc.get("import_config"), dict):
            return ImportConfig.from_dict(doc["import_config"])
        return None
    return None


def parse_extrinsic(name: str, e) -> np.ndarray:
    """Config extrinsic ``{xyz, rpy}`` / ``{xyz, quaternion}`` / ``{matrix}`` / 4x4 list -> ``T [4, 4]``."""
    try:
        if isinstance(e, dict) and "matrix" in e:
            T = np.asarray(e["matrix"], dtype=np.float64).reshape(4, 4)
        elif isinstance(e, dict):
            if unknown := set(e) - {"xyz", "rpy", "quaternion"}:
                raise ConfigError(f"extrinsics[{name!r}]: unknown keys {sorted(unknown)}")
            t = np.asarray(e.get("xyz", [0, 0, 0]), dtype=np.float64).reshape(3)
            if "quaternion" in e and "rpy" in e:
                raise ConfigError(f"extrinsics[{name!r}]: give rpy or quaternion, not both")
            if "quaternion" in e:
                R = quat_to_matrix(np.asarray(e["quaternion"], dtype=np.float64).reshape(4))
            else:
                r, p, y = np.asarray(e.get("rpy", [0, 0, 0]), dtype=np.float64).reshape(3)
                Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
                Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
                Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
                R = Rz @ Ry @ Rx  # ROS fixed-axis roll, pitch, yaw
            T = make_transform(R, t)
        else:
            T = np.asarray(e, dtype=np.float64).reshape(4, 4)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"extrinsics[{name!r}] must be {{xyz, rpy}}, {{xyz, quaternion}}, {{matrix}} or a 4x4 "
                          f"list, got {e!r:.200} ({exc})") from None
    if not np.all(np.isfinite(T)):
        raise ConfigError(f"extrinsics[{name!r}] contains NaN/inf")
    return T


# --------------------------------------------------------------------------- TF tree
class TFTree:
    """Static and time-stamped transforms ``parent -> child`` (``T_parent_child``), one parent per frame."""

    def __init__(self):
        self.static: dict[str, tuple[str, np.ndarray]] = {}
        self.dynamic: dict[str, tuple[str, list[int], list[np.ndarray]]] = {}

    def add(self, parent: str, child: str, T: np.ndarray, ns: int, static: bool):
        parent, child = parent.lstrip("/"), child.lstrip("/")
        if static:
            self.static[child] = (parent, T)
        else:
            p, stamps, Ts = self.dynamic.setdefault(child, (parent, [], []))
            stamps.append(int(ns))
            Ts.append(T)

    def finalize(self):
        for child, (parent, stamps, Ts) in list(self.dynamic.items()):
            order = np.argsort(np.asarray(stamps), kind="stable")
            s = np.asarray(stamps, dtype=np.int64)[order]
            T = np.stack(Ts)[order]
            keep = np.concatenate([s[1:] != s[:-1], [True]])  # duplicate stamps: keep the last
            self.dynamic[child] = (parent, s[keep], T[keep])

    def parent(self, frame):
        if frame in self.static:
            return self.static[frame][0]
        if frame in self.dynamic:
            return self.dynamic[frame][0]
        return None

    def chain(self, frame) -> list[str]:
        """``[frame, parent, grandparent, ..., root]``."""
        out = [frame]
        while (p := self.parent(out[-1])) is not None:
            if p in out:
                raise DataFormatError(f"TF has a cycle through {p!r}")
            out.append(p)
        return out

    def _to_ancestor(self, frame, ancestor, query_ns):
        """``T_ancestor_frame [M, 4, 4]`` at ``query_ns [M]`` and validity ``[M]``."""
        q = np.atleast_1d(np.asarray(query_ns, dtype=np.int64))
        T = np.tile(np.eye(4), (len(q), 1, 1))
        valid = np.ones(len(q), dtype=bool)
        f = frame
        while f != ancestor:
            if f in self.static:
                p, Te = self.static[f]
                T = Te @ T
            else:
                p, s, Ts = self.dynamic[f]
                Te, ok = interpolate_transforms(s, Ts, q)
                T = Te @ T
                valid &= ok
            f = p
        return T, valid

    def lookup(self, target: str, source: str, query_ns) -> tuple[np.ndarray, np.ndarray] | None:
        """``T_target_source [M, 4, 4]`` (maps source points into target) at ``query_ns``, and
        validity ``[M]`` (False where a dynamic edge had to be extrapolated); None if not connected."""
        target, source = target.lstrip("/"), source.lstrip("/")
        ct, cs = self.chain(target), self.chain(source)
        common = next((f for f in cs if f in ct), None)
        if common is None:
            return None
        T_c_s, v1 = self._to_ancestor(source, common, query_ns)
        T_c_t, v2 = self._to_ancestor(target, common, query_ns)
        return invert(T_c_t) @ T_c_s, v1 & v2

    def is_static_path(self, target, source) -> bool:
        ct, cs = self.chain(target.lstrip("/")), self.chain(source.lstrip("/"))
        common = next((f for f in cs if f in ct), None)
        if common is None:
            return False
        path = cs[: cs.index(common)] + ct[: ct.index(common)]
        return all(f in self.static for f in path)

    def dynamic_stamps(self, target, source) -> np.ndarray:
        """Stamps of the densest dynamic edge between two frames, clipped to where all edges are known."""
        ct, cs = self.chain(target), self.chain(source)
        common = next((f for f in cs if f in ct), None)
        edges = [f for f in cs[: cs.index(common)] + ct[: ct.index(common)] if f in self.dynamic]
        if not edges:
            return np.zeros(0, dtype=np.int64)
        lo = max(self.dynamic[f][1][0] for f in edges)
        hi = min(self.dynamic[f][1][-1] for f in edges)
        s = max((self.dynamic[f][1] for f in edges), key=len)
        return s[(s >= lo) & (s <= hi)]


# --------------------------------------------------------------------------- import
@dataclass
class ImportReport:
    """What :func:`import_bag` wrote (and skipped)."""

    path: Path
    num_frames: int
    num_scans: int
    num_poses: int
    num_controls: int
    cameras: list[str]
    skipped_frames: int
    warnings: list[str]

    def __str__(self):
        lines = [f"wrote {self.path}: {self.num_frames} frames (of {self.num_scans} reference messages, "
                 f"{self.skipped_frames} skipped), {self.num_poses} poses, {self.num_controls} controls, "
                 f"cameras {self.cameras}"]
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def _raw_header_stamp(raw, ros1: bool) -> int:
    """Header stamp (ns) of a serialized message that starts with std_msgs/Header, without deserializing.

    ROS 1: ``uint32 seq, uint32 sec, uint32 nsec``; ROS 2 CDR: 4-byte encapsulation header,
    ``int32 sec, uint32 nanosec``, endianness from the encapsulation id. Either way bytes 4..12.
    """
    b = bytes(raw[:12])
    big = (not ros1) and b[1] == 0  # CDR_BE encapsulation 0x0000; ROS 1 is always little endian
    sec, nsec = struct.unpack(">II" if big else "<II", b[4:12])
    return sec * 1_000_000_000 + nsec


def import_bag(bag_path, out_dir, config=None, overwrite: bool = False, progress: bool = False) -> ImportReport:
    """Convert a ROS 1 (``.bag``) or ROS 2 (folder) recording into one sequence folder.

    Args:
        bag_path: ROS 1 ``.bag`` file or ROS 2 bag folder (sqlite3 or mcap).
        out_dir: sequence folder to write (ROUGH layout, ``docs/data.md``).
        config: :class:`ImportConfig`, dict, YAML path or None: the config stored in a bag of
            :func:`monoforce.ros.sequence_to_bag`, else the defaults (which name no camera,
            so such a bag is refused).
        overwrite: replace an existing complete sequence.
        progress: show a tqdm bar over the frames.
    Returns:
        :class:`ImportReport`.
    Raises:
        ConfigError: no camera is configured, or a configured topic is missing or has the wrong type.
        CalibrationError: camera info or an extrinsic cannot be found.
    """
    from rosbags.highlevel import AnyReader

    from ..data.format import SequenceWriter

    cfg = None if config is None else load_import_config(config)
    bag_path = Path(bag_path)
    if not bag_path.exists():
        raise FileNotFoundError(f"bag {bag_path} does not exist")
    is_ros1 = bag_path.suffix == ".bag"
    with AnyReader([bag_path], default_typestore=typestore(1 if is_ros1 else 2)) as reader:
        imp = _BagImport(reader, bag_path, is_ros1, cfg)
        imp.read_small()                                           # pass 1
        calibs = imp.calibrations()
        ref, frames, skipped = imp.match_frames()
        T_bl, lidar_name, extra = imp.lidar_and_static_frames(ref, calibs)
        pose_stamps, T_wb = imp.in_window(*_base_poses(imp.cfg, imp.tf, imp.odom, imp.base, imp.extrinsic,
                                                       imp.warnings))
        cmd_ns, cmd_arr = imp.controls()
        meta = {"import": {"bag": str(bag_path.resolve()), "ros_version": 1 if is_ros1 else 2,
                           "config": imp.cfg.to_dict(), "base_frame": imp.base,
                           "world_frame": _world_name(imp.cfg, imp.odom, imp.tf, imp.base)}}
        writer = SequenceWriter(out_dir, robot=imp.cfg.robot, source="real", cameras=calibs, T_base_lidar=T_bl,
                                extra_transforms=extra, lidar_frame=lidar_name, meta=meta, overwrite=overwrite)
        imp.write_frames(writer, frames, calibs, progress)         # pass 2
        if len(pose_stamps):
            writer.write_base_poses(ns_to_seconds(pose_stamps), T_wb)
        else:
            imp.warnings.append("no poses written (no odometry and no TF chain world <- base)")
        if len(cmd_ns):
            order = np.argsort(cmd_ns, kind="stable")
            cmd_ns, cmd_arr = cmd_ns[order], cmd_arr[order]
            keep = np.concatenate([cmd_ns[1:] != cmd_ns[:-1], [True]])
            writer.write_controls(ns_to_seconds(cmd_ns[keep]), cmd_arr[keep, 1], cmd_arr[keep, 2])
        writer.close()
    return ImportReport(Path(out_dir), len(frames), len(ref), len(pose_stamps), int(len(cmd_ns)),
                        [c.name for c in calibs], skipped, imp.warnings)


_IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")


def _conn_key(c):
    """A connection's identity across the readers of a multi-file bag."""
    return (id(c.owner), c.id)


class _BagImport:
    """The state of one :func:`import_bag` run on an open ``AnyReader``: the config, which connection plays
    which role, what pass 1 read (TF, calibration, odometry, cmd_vel, sensor stamps) and the warnings."""

    def __init__(self, reader, bag_path: Path, is_ros1: bool, cfg: ImportConfig | None):
        self.reader, self.bag_path, self.is_ros1 = reader, bag_path, is_ros1
        self.warnings: list[str] = []
        self.by_topic: dict[str, list] = {}
        for c in reader.connections:
            self.by_topic.setdefault(c.topic, []).append(c)
        self.cfg = cfg if cfg is not None else (bag_import_config(reader) or ImportConfig())
        if not self.cfg.cameras:
            images = sorted(t for t, cs in self.by_topic.items() if any(c.msgtype in _IMAGE_TYPES for c in cs))
            raise ConfigError(
                "import config names no camera, and a monoforce sequence needs images: list them under "
                "'cameras:' in a config file (`monoforce ros example-config` prints one; image topics in "
                f"{bag_path.name}: {images or 'none'})")
        self.base = self.cfg.base_frame.lstrip("/")
        t0 = reader.start_time
        self.start = None if self.cfg.start is None else t0 + int(self.cfg.start * 1e9)
        self.stop = None if self.cfg.end is None else t0 + int(self.cfg.end * 1e9)
        self._assign_roles()

    def _conns(self, topic, types, what, required=True, warn=True):
        """The connections of ``topic`` (checked to have one of ``types``); a missing topic is an error
        when ``required``, else a warning (``warn``) and no connections."""
        if topic is None:
            return []
        cs = self.by_topic.get(topic, [])
        if not cs:
            if required:
                raise ConfigError(f"import config {what}: topic {topic!r} is not in the bag; "
                                  f"topics: {sorted(self.by_topic)}")
            if warn:
                self.warnings.append(f"{what} topic {topic!r} not in the bag")
            return []
        for c in cs:
            if c.msgtype not in types:
                raise ConfigError(f"import config {what}: topic {topic!r} has type {c.msgtype}, expected one of {types}")
        return cs

    def _assign_roles(self):
        """``self.role[conn key] = (role, camera name or None)`` for every configured topic."""
        cfg = self.cfg
        self.cloud_c = self._conns(cfg.cloud, ("sensor_msgs/msg/PointCloud2",), "cloud")
        cam_c = {cam.name: self._conns(cam.image, _IMAGE_TYPES, f"cameras[{cam.name}].image") for cam in cfg.cameras}
        info_c = {cam.name: self._conns(cam.info, ("sensor_msgs/msg/CameraInfo",), f"cameras[{cam.name}].info")
                  for cam in cfg.cameras if cam.info_file is None}
        odom_c = self._conns(cfg.odometry, ("nav_msgs/msg/Odometry",), "odometry", required=False,
                             warn=False)  # _base_poses says it
        tf_c = self._conns(cfg.tf, ("tf2_msgs/msg/TFMessage",), "tf", required=False, warn=False)
        tfs_c = self._conns(cfg.tf_static, ("tf2_msgs/msg/TFMessage",), "tf_static", required=False, warn=False)
        cmd_c = self._conns(cfg.cmd_vel, ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped"), "cmd_vel",
                            required=False)
        if not self.cloud_c and not cfg.cameras:
            raise ConfigError("import config: neither a cloud topic nor cameras are configured; nothing to import")
        self.camera_slots = list(cam_c)
        roles = [("cloud", None, self.cloud_c)]
        roles += [("image", name, cs) for name, cs in cam_c.items()] + [("info", name, cs) for name, cs in info_c.items()]
        roles += [("odom", None, odom_c), ("tf", None, tf_c), ("tf_static", None, tfs_c), ("cmd", None, cmd_c)]
        self.role = {_conn_key(c): (r, name) for r, name, cs in roles for c in cs}  # a later role wins

    def _in_range(self, ns) -> bool:
        return not ((self.start is not None and ns < self.start) or (self.stop is not None and ns >= self.stop))

    def read_small(self):
        """Pass 1: TF, camera infos, odometry and cmd_vel in full; of images and clouds only the stamps
        (parsed from the raw header) inside ``[start, end)``, plus frame id and size of the first."""
        reader, use_hdr = self.reader, self.cfg.sync.use_header_stamps
        self.tf = TFTree()
        self.infos: dict[str, object] = {}
        self.sensor_stamps: dict[str, list] = {"cloud": []} | {n: [] for n in self.camera_slots}  # (stamp, key, index)
        self.odom, self.cmd = [], []
        self.frame_ids: dict[str, str] = {}
        self.first_sizes: dict[str, tuple[int, int]] = {}
        counters: dict[tuple, int] = {}
        for c, ns, raw in reader.messages(connections=[c for c in reader.connections if _conn_key(c) in self.role]):
            k = _conn_key(c)
            r, name = self.role[k]
            idx = counters.get(k, 0)
            counters[k] = idx + 1
            if r in ("cloud", "image"):
                # static TF and calibration are read over the whole bag; sensors only inside [start, end)
                if self._in_range(ns):
                    self._note_sensor(c, raw, ns, k, idx, "cloud" if r == "cloud" else name)
                continue
            msg = reader.deserialize(raw, c.msgtype)
            if r == "info":
                self.infos.setdefault(name, msg)
            elif r in ("tf", "tf_static"):
                for t in msg.transforms:
                    self.tf.add(t.header.frame_id, t.child_frame_id, transform_to_matrix(t.transform),
                                time_to_ns(t.header.stamp), static=(r == "tf_static"))
            elif r == "odom":
                self.odom.append((time_to_ns(msg.header.stamp) if use_hdr else ns, msg.header.frame_id,
                                  msg.child_frame_id, pose_to_matrix(msg.pose.pose)))
            elif r == "cmd":
                tw = msg.twist if hasattr(msg, "twist") else msg
                st = time_to_ns(msg.header.stamp) if (use_hdr and hasattr(msg, "header")) else ns
                self.cmd.append((st, float(tw.linear.x), float(tw.angular.z)))
        self.tf.finalize()

    def _note_sensor(self, c, raw, ns, k, idx, slot):
        """Record the stamp of one image or cloud; the first of a slot is decoded for its frame id (and an
        image for its size, for CameraInfos that leave width/height 0)."""
        stamp = _raw_header_stamp(raw, self.is_ros1) if self.cfg.sync.use_header_stamps else ns
        self.sensor_stamps[slot].append((stamp, k, idx))
        if slot not in self.frame_ids:
            first = self.reader.deserialize(raw, c.msgtype)
            self.frame_ids[slot] = first.header.frame_id.lstrip("/")
            if slot != "cloud":
                self.first_sizes[slot] = image_to_array(first).shape[:2]

    def extrinsic(self, frame: str, what: str, at_ns: int) -> np.ndarray:
        """T_base_frame: config ``extrinsics`` (override), else /tf_static (or /tf at the first stamp)."""
        frame, base, tf = frame.lstrip("/"), self.base, self.tf
        if frame == base:
            return np.eye(4)
        if frame in self.cfg.extrinsics:
            return parse_extrinsic(frame, self.cfg.extrinsics[frame])
        got = tf.lookup(base, frame, [at_ns])
        if got is not None:
            if not tf.is_static_path(base, frame):
                self.warnings.append(f"{what}: {base} <- {frame} uses /tf (not static); taken at the first frame")
            return got[0][0]
        raise CalibrationError(f"{what}: no transform {base} <- {frame!r} in /tf_static or /tf, and no "
                               f"config extrinsics[{frame!r}]; known frames: "
                               f"{sorted(set(tf.static) | set(tf.dynamic))}")

    def calibrations(self) -> list:
        """One ``CameraCalibration`` per configured camera: intrinsics from CameraInfo (or ``info_file``),
        extrinsics from :meth:`extrinsic` at the camera's first image."""
        from ..data.format import CameraCalibration, read_camera_info

        calibs = []
        for cam in self.cfg.cameras:
            if not self.sensor_stamps[cam.name]:
                raise ConfigError(f"camera {cam.name!r}: no images on {cam.image!r} in the selected time range")
            at = self.sensor_stamps[cam.name][0][0]
            if cam.info_file is not None:
                cal0 = read_camera_info(cam.info_file, name=cam.name)
                K, D, w, h = cal0.K, cal0.dist, cal0.width, cal0.height
                frame = cam.frame or self.frame_ids[cam.name]
            else:
                info = self.infos.get(cam.name)
                if info is None:
                    raise CalibrationError(f"camera {cam.name!r}: no CameraInfo on {cam.info!r}")
                K, D, w, h = camera_info_to_arrays(info)
                if w == 0 or h == 0:  # some drivers leave the size unset
                    h, w = self.first_sizes[cam.name]
                frame = cam.frame or info.header.frame_id or self.frame_ids[cam.name]
            calibs.append(CameraCalibration(cam.name, w, h, K, D, self.extrinsic(frame, f"camera {cam.name!r}", at)))
        return calibs

    def match_frames(self):
        """Frames: the reference stamps (lidar, else the first camera), each with the nearest image of every
        camera within ``sync.max_image_offset``, at most one per ``sync.min_frame_period``.

        Returns ``(ref, frames, skipped)``: the sorted reference ``(stamp, key, index)`` list, the frames
        ``[(stamp, {slot: (key, index)})]`` and how many were dropped for a missing camera."""
        cfg = self.cfg
        self.ref_slot = ref_slot = "cloud" if self.cloud_c else cfg.cameras[0].name
        ref = sorted(self.sensor_stamps[ref_slot])
        if not ref:
            raise ConfigError(f"no messages on the reference topic {cfg.cloud!r} in the selected time range "
                              f"(start={cfg.start}, end={cfg.end})")
        tol = int(cfg.sync.max_image_offset * 1e9)
        cam_sorted = {n: sorted(v) for n, v in self.sensor_stamps.items() if n != "cloud"}
        cam_arrays = {n: np.array([s for s, _, _ in v], dtype=np.int64) for n, v in cam_sorted.items()}
        frames, skipped, last = [], 0, None
        period = int(cfg.sync.min_frame_period * 1e9)
        for stamp, k, idx in ref:
            if last is not None and stamp - last < max(period, 1):
                continue  # period filter; also drops duplicate stamps
            parts = {ref_slot: (k, idx)}
            for cam in cfg.cameras:
                if cam.name == ref_slot:
                    continue
                s = cam_arrays[cam.name]
                j = int(np.searchsorted(s, stamp))
                best = min((jj for jj in (j - 1, j) if 0 <= jj < len(s)), key=lambda jj: abs(s[jj] - stamp), default=None)
                if best is not None and abs(int(s[best]) - stamp) <= tol:
                    parts[cam.name] = cam_sorted[cam.name][best][1:]
            if cfg.sync.require_all_cameras and len(parts) < 1 + len(cfg.cameras) - (ref_slot != "cloud"):
                skipped += 1
                continue
            frames.append((stamp, parts))
            last = stamp
        return ref, frames, skipped

    def lidar_and_static_frames(self, ref, calibs):
        """``(T_base_lidar, lidar frame name, {frame: T_base_frame})``: the lidar mount and every other static
        frame of the robot (as ROUGH's transformations.yaml has)."""
        cfg, tf, base = self.cfg, self.tf, self.base
        if self.cloud_c:
            lidar_src = self.frame_ids["cloud"]
            T_bl = self.extrinsic(lidar_src, "lidar", ref[0][0])
            lidar_name = cfg.lidar_frame or lidar_src
        else:
            T_bl, lidar_name = np.eye(4), cfg.lidar_frame or "os_sensor"
        extra = {}
        for f in tf.static:
            if f in (base, lidar_name) or f in {c.name for c in calibs}:
                continue
            if tf.is_static_path(base, f):
                got = tf.lookup(base, f, [0])
                if got is not None:
                    extra[f] = got[0][0]
        return T_bl, lidar_name, extra

    def in_window(self, stamps, *values):
        """``stamps`` (int ns) and the matching ``values`` restricted to ``[start, end)``."""
        if self.start is None and self.stop is None:
            return (stamps, *values)
        sel = np.ones(len(stamps), bool)
        sel &= True if self.start is None else stamps >= self.start
        sel &= True if self.stop is None else stamps < self.stop
        return (stamps[sel], *(v[sel] for v in values))

    def controls(self):
        """cmd_vel as ``(stamps [N] int ns, [N, 3] (stamp, v, omega))`` inside ``[start, end)``, bag order."""
        cmd_arr = np.array(self.cmd, dtype=np.float64).reshape(-1, 3) if self.cmd else np.zeros((0, 3))
        cmd_ns = np.array([c[0] for c in self.cmd], dtype=np.int64)
        return self.in_window(cmd_ns, cmd_arr)

    def write_frames(self, writer, frames, calibs, progress: bool):
        """Pass 2: decode just the images and clouds of ``frames`` and write each frame, in stamp order, as
        soon as all its parts are read (memory stays bounded by the frames in flight)."""
        reader, role = self.reader, self.role
        need: dict[tuple, list] = {}
        for fk, (_, parts) in enumerate(frames):
            for slot, (k, idx) in parts.items():
                need.setdefault((k, idx), []).append((fk, slot))
        pending: dict[int, dict] = {}
        next_frame = 0
        sizes = {c.name: (c.height, c.width) for c in calibs}
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(frames), desc="frames")
        counters = {}
        sensor_conns = [c for c in reader.connections if role.get(_conn_key(c), ("",))[0] in ("cloud", "image")]
        for c, ns, raw in reader.messages(connections=sensor_conns) if frames else ():
            k = _conn_key(c)
            idx = counters.get(k, 0)
            counters[k] = idx + 1
            targets = need.pop((k, idx), None)
            if targets is None:
                continue
            data = self._decode(c, raw, sizes)
            for fk, slot in targets:
                pending.setdefault(fk, {})[slot] = data
            while next_frame < len(frames) and len(pending.get(next_frame, ())) == len(frames[next_frame][1]):
                parts = pending.pop(next_frame)
                cloud = parts.pop("cloud", None)
                writer.add_frame(ns_to_seconds(frames[next_frame][0]), images=parts, cloud=cloud)
                next_frame += 1
                if bar is not None:
                    bar.update(1)
            if next_frame == len(frames):
                break
        if bar is not None:
            bar.close()
        if next_frame != len(frames):
            raise DataFormatError(f"bag {self.bag_path}: {len(frames) - next_frame} frames could not be completed "
                                  "(messages missing on the second read)")

    def _decode(self, c, raw, sizes):
        """One cloud (structured points) or image (checked against its CameraInfo size) of pass 2."""
        msg = self.reader.deserialize(raw, c.msgtype)
        r, name = self.role[_conn_key(c)]
        if r == "cloud":
            return pointcloud2_to_array(msg, drop_invalid=self.cfg.drop_invalid_points)
        data = image_to_array(msg)
        want = sizes[name]
        if data.shape[:2] != want:
            raise CalibrationError(f"camera {name!r}: image is {data.shape[1]}x{data.shape[0]} but "
                                   f"CameraInfo says {want[1]}x{want[0]}")
        return data


def _world_name(cfg, odom, tf, base):
    if cfg.odometry and odom:
        return odom[0][1]
    if cfg.world_frame:
        return cfg.world_frame
    return tf.chain(base)[-1] if tf.parent(base) else None


def _base_poses(cfg, tf: TFTree, odom, base, extrinsic, warnings):
    """``(stamps [T] int ns, T_world_base [T, 4, 4])`` from odometry or the TF tree."""
    if cfg.odometry and odom:
        odom.sort(key=lambda o: o[0])
        ns = np.array([o[0] for o in odom], dtype=np.int64)
        T = np.stack([o[3] for o in odom])
        child = (odom[0][2] or base).lstrip("/")
        if child != base:  # odometry of another body frame: T_world_base = T_world_child T_child_base
            T_child_base = invert(extrinsic(child, "odometry child_frame_id", int(ns[0])))
            T = T @ T_child_base
        keep = np.concatenate([ns[1:] != ns[:-1], [True]])
        return ns[keep], T[keep]
    if cfg.odometry and not odom:
        warnings.append(f"no odometry on {cfg.odometry!r}; poses from /tf")
    if tf.parent(base) is None:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4))
    world = (cfg.world_frame or tf.chain(base)[-1]).lstrip("/")
    if world not in tf.chain(base):
        raise ConfigError(f"import config world_frame {world!r} is not an ancestor of {base!r} in TF "
                          f"(chain: {tf.chain(base)})")
    ns = tf.dynamic_stamps(world, base)
    if not len(ns):
        warnings.append(f"TF chain {world} <- {base} has no dynamic transforms; no poses")
        return ns, np.zeros((0, 4, 4))
    T, valid = tf.lookup(world, base, ns)
    return ns[valid], T[valid]
