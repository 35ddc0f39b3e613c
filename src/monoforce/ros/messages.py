"""Build and decode ROS messages (rosbags dataclasses) from/to numpy arrays.

Every builder takes ``ros_version`` (2 default, 1 for noetic bags) and returns
a message of :func:`monoforce.ros.types.typestore` for that version. Decoders
accept messages of either version (they also accept messages deserialized by a
bag reader's own type store).

grid_map storage convention (why :func:`gridmap_message` flips and transposes)
-----------------------------------------------------------------------------
grid_map stores layer ``l`` as an Eigen matrix ``M[r, c]`` with ``rows = length_x /
res`` and ``cols = length_y / res``. Index ``(0, 0)`` is the cell at the map's
(+x, +y) corner and indices grow towards -x (row) and -y (column)::

    x(r) = cx + length_x/2 - (r + 0.5) res,   y(c) = cy + length_y/2 - (c + 0.5) res

Our maps are ``a[i, j]`` with ``x_i = (i + 0.5) res - L/2`` (i along +x, j along
+y), hence ``M = a[::-1, ::-1]``. In the message, ``M`` is flattened in Eigen's
default COLUMN-MAJOR order (``data[c * rows + r] = M[r, c]``) into a
``std_msgs/Float32MultiArray`` with ``layout.dim[0] = ("column_index", cols,
rows*cols)`` and ``layout.dim[1] = ("row_index", rows, rows)``.
``outer_start_index`` / ``inner_start_index`` (the circular-buffer start row /
column) are written 0 and honoured when reading. Invalid cells are NaN.
"""
from __future__ import annotations

import io
from typing import Mapping

import numpy as np

from ..errors import DataFormatError, ShapeError
from .transforms import (
    make_transform, matrix_to_quat, ns_to_time, quat_to_matrix, stamps_to_ns, time_to_ns, to_numpy,
)
from .types import typestore

#: canonical grid_map layer names written by monoforce, with unit and meaning
LAYERS = {
    "geometric_height": "m; geometric terrain height (lidar / H_g), map frame z",
    "support_height": "m; support height where contact forces start (H_t, Terrain.height)",
    "stiffness": "s^-2; contact stiffness per unit point mass (Terrain.stiffness)",
    "damping": "s^-1; contact damping per unit point mass (Terrain.damping)",
    "friction": "1; Coulomb friction coefficient mu (Terrain.friction)",
}
#: accepted input keys -> canonical layer name (other keys are written unchanged)
LAYER_ALIASES = {
    "hm_geom": "geometric_height", "geom": "geometric_height", "geometric": "geometric_height",
    "elevation": "geometric_height", "height_geom": "geometric_height",
    "hm_terrain": "support_height", "terrain": "support_height", "height": "support_height",
    "support": "support_height", "height_terrain": "support_height",
    "mu": "friction",
}

#: default frame of exported maps and rollouts: the sample's map frame (base_link at the
#: sample time with roll and pitch removed); publish it with :func:`map_frame_tf_message`
DEFAULT_MAP_FRAME = "monoforce_map"

GRID_MAP_COLUMN = "column_index"
GRID_MAP_ROW = "row_index"


# --- helpers --------------------------------------------------------------------------
def _store(ros_version: int):
    return typestore(ros_version)


def header(stamp, frame_id: str, ros_version: int = 2):
    """``std_msgs/Header`` with ``stamp`` (int ns or float s) and ``frame_id``."""
    store = _store(ros_version)
    Header = store.types["std_msgs/msg/Header"]
    t = ns_to_time(int(stamps_to_ns(np.asarray(stamp))), store)
    if ros_version == 1:
        return Header(seq=0, stamp=t, frame_id=frame_id)
    return Header(stamp=t, frame_id=frame_id)


def _field(msg, *names):
    """First of ``names`` present on ``msg`` (ROS 1 CameraInfo uses K/D, ROS 2 k/d)."""
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise DataFormatError(f"{msg.__msgtype__} has none of the fields {names}")


def pose_message(T, ros_version: int = 2):
    """``T [4, 4]`` -> ``geometry_msgs/Pose``."""
    store = _store(ros_version)
    T = to_numpy(T)
    q = matrix_to_quat(T[:3, :3])
    P, Q, Pose = (store.types[f"geometry_msgs/msg/{n}"] for n in ("Point", "Quaternion", "Pose"))
    return Pose(position=P(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                orientation=Q(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def pose_to_matrix(pose) -> np.ndarray:
    """``geometry_msgs/Pose`` -> ``T [4, 4]``."""
    p, o = pose.position, pose.orientation
    return make_transform(quat_to_matrix([o.x, o.y, o.z, o.w]), [p.x, p.y, p.z])


def transform_to_matrix(tf) -> np.ndarray:
    """``geometry_msgs/Transform`` -> ``T [4, 4]``."""
    p, o = tf.translation, tf.rotation
    return make_transform(quat_to_matrix([o.x, o.y, o.z, o.w]), [p.x, p.y, p.z])


# --- grid_map -------------------------------------------------------------------------
def _canonical(name: str) -> str:
    return LAYER_ALIASES.get(name, name)


def gridmap_message(maps: Mapping[str, object], resolution: float, frame_id: str = DEFAULT_MAP_FRAME,
                    stamp=0, center_xy=(0.0, 0.0), center_z: float = 0.0, orientation_xyzw=(0.0, 0.0, 0.0, 1.0),
                    mask=None, basic_layers=(), canonical_names: bool = True, ros_version: int = 2):
    """Terrain maps -> ``grid_map_msgs/GridMap`` (see module docstring for the layout).

    Args:
        maps: layer name -> ``[H, W]`` array/tensor (monoforce grid: i along +x, j along +y),
            all the same shape. Names in :data:`LAYER_ALIASES` (``hm_geom``, ``height``, ...)
            become the canonical :data:`LAYERS` names when ``canonical_names``.
        resolution: cell size, m.
        frame_id: frame of the map (for predictions: the sample's map frame, i.e. a
            gravity-aligned frame at base_link following its yaw).
        stamp: int ns or float s.
        center_xy: map centre in ``frame_id``, m (monoforce maps are centred on the origin).
        center_z, orientation_xyzw: rest of ``info.pose``; grid_map itself supports only
            axis-aligned maps and ignores the orientation, keep it identity.
        mask: ``[H, W]`` bool (True = valid) applied to all layers, or a dict per layer;
            invalid cells become NaN (grid_map's "no data").
        basic_layers: layers that must be valid for a cell to be valid.
    Returns:
        the message (ROS 2 layout with top-level header; ROS 1: header in ``info``).
    """
    if not maps:
        raise ShapeError("maps must hold at least one [H, W] layer, got an empty mapping")
    if not (float(resolution) > 0):
        raise ShapeError(f"resolution must be > 0 m, got {resolution}")
    store = _store(ros_version)
    T = store.types
    layers, arrays = [], []
    shape = None
    for name, a in maps.items():
        a = to_numpy(a, np.float32)
        if a.ndim != 2:
            raise ShapeError(f"maps[{name!r}] must have shape [H, W], got {list(a.shape)}")
        if shape is None:
            shape = a.shape
        elif a.shape != shape:
            raise ShapeError(f"maps[{name!r}] must have shape {list(shape)} like the first layer, got {list(a.shape)}")
        m = mask.get(name) if isinstance(mask, Mapping) else mask
        if m is not None:
            m = to_numpy(m, bool)
            if m.shape != a.shape:
                raise ShapeError(f"mask for {name!r} must have shape {list(a.shape)}, got {list(m.shape)}")
            a = np.where(m, a, np.float32(np.nan))
        layers.append(_canonical(name) if canonical_names else name)
        arrays.append(a)
    if len(set(layers)) != len(layers):
        raise ShapeError(f"maps give the same layer twice after alias resolution: {layers}")
    rows, cols = shape  # rows along x, cols along y
    Dim, Layout, F32 = T["std_msgs/msg/MultiArrayDimension"], T["std_msgs/msg/MultiArrayLayout"], T["std_msgs/msg/Float32MultiArray"]
    data = []
    for a in arrays:
        M = a[::-1, ::-1]  # grid_map (0, 0) = (+x, +y) corner
        layout = Layout(dim=[Dim(label=GRID_MAP_COLUMN, size=cols, stride=rows * cols),
                             Dim(label=GRID_MAP_ROW, size=rows, stride=rows)], data_offset=0)
        data.append(F32(layout=layout, data=np.ascontiguousarray(M.ravel(order="F"), dtype=np.float32)))
    P, Q, Pose = (T[f"geometry_msgs/msg/{n}"] for n in ("Point", "Quaternion", "Pose"))
    q = [float(v) for v in orientation_xyzw]
    pose = Pose(position=P(x=float(center_xy[0]), y=float(center_xy[1]), z=float(center_z)),
                orientation=Q(x=q[0], y=q[1], z=q[2], w=q[3]))
    hdr = header(stamp, frame_id, ros_version)
    basic = [_canonical(b) if canonical_names else b for b in basic_layers]
    if missing := [b for b in basic if b not in layers]:
        raise ShapeError(f"basic_layers {missing} are not among the layers {layers}")
    common = dict(resolution=float(resolution), length_x=rows * float(resolution),
                  length_y=cols * float(resolution), pose=pose)
    Info, GridMap = T["grid_map_msgs/msg/GridMapInfo"], T["grid_map_msgs/msg/GridMap"]
    if ros_version == 1:
        return GridMap(info=Info(header=hdr, **common), layers=layers, basic_layers=basic, data=data,
                       outer_start_index=0, inner_start_index=0)
    return GridMap(header=hdr, info=Info(**common), layers=layers, basic_layers=basic, data=data,
                   outer_start_index=0, inner_start_index=0)


def _layer_matrix(arr, name: str) -> np.ndarray:
    """Float32MultiArray of one grid_map layer -> grid_map matrix ``M [rows, cols]``."""
    dims = arr.layout.dim
    if len(dims) != 2:
        raise DataFormatError(f"grid_map layer {name!r} must have 2 layout dims, got {len(dims)}")
    data = np.asarray(arr.data, dtype=np.float32)[int(arr.layout.data_offset):]
    labels = (dims[0].label, dims[1].label)
    if labels == (GRID_MAP_COLUMN, GRID_MAP_ROW):  # column-major (grid_map default)
        cols, rows = int(dims[0].size), int(dims[1].size)
        order = "F"
    elif labels == (GRID_MAP_ROW, GRID_MAP_COLUMN):  # row-major
        rows, cols = int(dims[0].size), int(dims[1].size)
        order = "C"
    else:
        raise DataFormatError(f"grid_map layer {name!r}: layout labels must be "
                              f"('column_index', 'row_index') or reversed, got {labels}")
    if data.size < rows * cols:
        raise DataFormatError(f"grid_map layer {name!r} has {data.size} values, expected {rows}x{cols}")
    return data[: rows * cols].reshape((rows, cols), order=order)


def gridmap_to_arrays(msg) -> tuple[dict[str, np.ndarray], float, tuple[float, float]]:
    """``grid_map_msgs/GridMap`` -> ``(maps, resolution, center_xy)``.

    ``maps``: layer name -> float32 ``[H, W]`` in the monoforce grid (i along +x,
    j along +y, NaN = no data); ``resolution`` m; ``center_xy`` m in the
    message's frame (``info.pose.position``). Inverse of :func:`gridmap_message`
    and also reads row-major layers and non-zero circular-buffer start indices.
    """
    res = float(msg.info.resolution)
    outer, inner = int(msg.outer_start_index), int(msg.inner_start_index)
    maps = {}
    for name, arr in zip(msg.layers, msg.data):
        M = _layer_matrix(arr, name)
        if outer or inner:  # buffer row `outer` holds map row 0
            M = np.roll(M, (-outer, -inner), axis=(0, 1))
        maps[name] = np.ascontiguousarray(M[::-1, ::-1])
    pos = msg.info.pose.position
    return maps, res, (float(pos.x), float(pos.y))


def gridmap_header(msg):
    """The header of a GridMap of either ROS version."""
    return msg.header if hasattr(msg, "header") else msg.info.header


def terrain_gridmap_message(terrain, index: int = 0, geometric_height=None, frame_id: str = DEFAULT_MAP_FRAME,
                            stamp=0, ros_version: int = 2, **kw):
    """``monoforce.Terrain`` (batch element ``index``) -> GridMap with layers support_height,
    stiffness, damping, friction (+ geometric_height ``[H, W]`` m when given, e.g. the encoder's
    geometric head or the lidar map). ``kw`` go to :func:`gridmap_message` (mask, center_xy, ...)."""
    h = to_numpy(terrain.height, np.float32)
    h = h[index] if h.ndim == 3 else h
    maps = {}
    if geometric_height is not None:
        g = to_numpy(geometric_height, np.float32)
        maps["geometric_height"] = g[index] if g.ndim == 3 else g
    maps["support_height"] = h
    for name in ("stiffness", "damping", "friction"):
        a = to_numpy(getattr(terrain, name), np.float32)
        a = a[index] if a.ndim == 3 else a
        maps[name] = np.broadcast_to(a, h.shape)
    return gridmap_message(maps, float(terrain.resolution), frame_id, stamp=stamp, ros_version=ros_version, **kw)


def trajectory_path_message(traj, index=0, stamp=0, frame_id: str = DEFAULT_MAP_FRAME, include_initial: bool = True,
                            ros_version: int = 2):
    """``monoforce.physics.Trajectory`` rollout ``index`` (int, or tuple for ``[B, K]`` rollouts) -> Path.

    Pose stamps are ``stamp + traj.t`` (``stamp`` int ns or float s: the sample time); with
    ``include_initial`` the state at t = 0 (``traj.initial``) is the first pose.
    """
    idx = index if isinstance(index, tuple) else (index,)
    x = to_numpy(traj.x)[idx]
    R = to_numpy(traj.R)[idx]
    dt = getattr(traj, "dt", None)
    # t[k] = (k + 1) dt by contract; recomputing it in float64 avoids float32 rounding of traj.t (~us)
    t = (np.arange(x.shape[-2]) + 1) * float(dt) if dt else to_numpy(traj.t)
    t_ns = np.round(t * 1e9).astype(np.int64)
    base = int(stamps_to_ns(np.asarray(stamp)))
    ns = base + t_ns
    if include_initial and getattr(traj, "initial", None) is not None:
        x = np.concatenate([to_numpy(traj.initial.x)[idx][None], x])
        R = np.concatenate([to_numpy(traj.initial.R)[idx][None], R])
        ns = np.concatenate([[base], ns])
    return path_message(x, R, ns.astype(np.int64), frame_id, stamp=base, ros_version=ros_version)


def map_frame_tf_message(T_world_base, stamp, world_frame: str = "odom", map_frame: str = DEFAULT_MAP_FRAME,
                         ros_version: int = 2):
    """``tf2_msgs/TFMessage`` placing the sample's map frame in ``world_frame``.

    The map frame is base_link at the sample time with roll and pitch removed: origin at the
    base, x along the heading projected on the horizontal plane, z up (``docs/DESIGN.md``).
    ``T_world_base [4, 4]`` (z of ``world_frame`` must be up). Publish it on ``/tf`` next to
    GridMaps / Paths in :data:`DEFAULT_MAP_FRAME` so RViz shows them in place.
    """
    T = to_numpy(T_world_base)
    fwd = T[:3, 0]
    yaw = np.arctan2(fwd[1], fwd[0])
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return tf_message([(stamp, world_frame, map_frame, make_transform(Rz, T[:3, 3]))], ros_version=ros_version)


# --- nav_msgs/Path ---------------------------------------------------------------------
def path_message(x, R, stamps=None, frame_id: str = DEFAULT_MAP_FRAME, stamp=None, ros_version: int = 2):
    """Trajectory -> ``nav_msgs/Path``.

    Args:
        x: ``[T, 3]`` m positions of base_link in ``frame_id``.
        R: ``[T, 3, 3]`` rotations (body -> frame_id) or ``[T, 4]`` quaternions (x, y, z, w).
        stamps: ``[T]`` pose stamps, int ns or float s (e.g. ``stamp0 + traj.t``); None: all ``stamp``.
        frame_id: frame of the poses (predictions: the sample's map frame).
        stamp: header stamp; default ``stamps[0]`` (0 if no stamps).
    """
    x = to_numpy(x)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ShapeError(f"x must have shape [T, 3], got {list(x.shape)}")
    n = x.shape[0]
    R = to_numpy(R)
    if R.shape == (n, 4):
        q = R / np.linalg.norm(R, axis=-1, keepdims=True)
    elif R.shape == (n, 3, 3):
        q = matrix_to_quat(R)
    else:
        raise ShapeError(f"R must have shape [{n}, 3, 3] or [{n}, 4] (x, y, z, w), got {list(R.shape)}")
    if stamps is None:
        ns = np.full(n, 0 if stamp is None else int(stamps_to_ns(np.asarray(stamp))), dtype=np.int64)
    else:
        ns = stamps_to_ns(stamps).reshape(-1)
        if ns.shape != (n,):
            raise ShapeError(f"stamps must have shape [{n}], got {list(np.shape(stamps))}")
    if stamp is None:
        stamp = int(ns[0]) if n else 0
    store = _store(ros_version)
    T = store.types
    P, Q, Pose, PS = (T[f"geometry_msgs/msg/{k}"] for k in ("Point", "Quaternion", "Pose", "PoseStamped"))
    poses = [PS(header=header(int(ns[k]), frame_id, ros_version),
                pose=Pose(position=P(x=float(x[k, 0]), y=float(x[k, 1]), z=float(x[k, 2])),
                          orientation=Q(x=float(q[k, 0]), y=float(q[k, 1]), z=float(q[k, 2]), w=float(q[k, 3]))))
             for k in range(n)]
    return T["nav_msgs/msg/Path"](header=header(stamp, frame_id, ros_version), poses=poses)


def path_to_arrays(msg) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """``nav_msgs/Path`` -> ``(x [T, 3] m, R [T, 3, 3], stamps [T] int ns, frame_id)``."""
    n = len(msg.poses)
    x = np.zeros((n, 3))
    q = np.zeros((n, 4))
    ns = np.zeros(n, dtype=np.int64)
    for k, ps in enumerate(msg.poses):
        p, o = ps.pose.position, ps.pose.orientation
        x[k] = (p.x, p.y, p.z)
        q[k] = (o.x, o.y, o.z, o.w)
        ns[k] = time_to_ns(ps.header.stamp)
    R = quat_to_matrix(q) if n else np.zeros((0, 3, 3))
    return x, R, ns, msg.header.frame_id


# --- sensors (used by the importer and to write test bags) -----------------------------
def image_message(img, stamp, frame_id: str, encoding: str = "rgb8", ros_version: int = 2):
    """``uint8 [H, W, 3]`` (rgb) or ``[H, W]`` (mono8) -> ``sensor_msgs/Image`` in ``encoding``."""
    img = np.asarray(img)
    if img.dtype != np.uint8:
        raise ShapeError(f"img must be uint8, got {img.dtype}")
    if encoding == "mono8":
        if img.ndim != 2:
            raise ShapeError(f"mono8 img must have shape [H, W], got {list(img.shape)}")
        chans = 1
    elif encoding in ("rgb8", "bgr8"):
        if img.ndim != 3 or img.shape[2] != 3:
            raise ShapeError(f"{encoding} img must have shape [H, W, 3] (rgb), got {list(img.shape)}")
        img = img[..., ::-1] if encoding == "bgr8" else img
        chans = 3
    else:
        raise ShapeError(f"encoding must be rgb8, bgr8 or mono8, got {encoding!r}")
    h, w = img.shape[:2]
    return _store(ros_version).types["sensor_msgs/msg/Image"](
        header=header(stamp, frame_id, ros_version), height=h, width=w, encoding=encoding,
        is_bigendian=0, step=w * chans, data=np.ascontiguousarray(img).reshape(-1))


def compressed_image_message(img, stamp, frame_id: str, fmt: str = "png", ros_version: int = 2):
    """``uint8 [H, W, 3]`` rgb -> ``sensor_msgs/CompressedImage`` (``fmt`` png or jpeg)."""
    from PIL import Image as PILImage

    buf = io.BytesIO()
    PILImage.fromarray(np.asarray(img, dtype=np.uint8)).save(buf, format=fmt.upper())
    return _store(ros_version).types["sensor_msgs/msg/CompressedImage"](
        header=header(stamp, frame_id, ros_version), format=fmt,
        data=np.frombuffer(buf.getvalue(), dtype=np.uint8))


def image_to_array(msg) -> np.ndarray:
    """``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or ``CompressedImage`` -> ``uint8 [H, W, 3]`` rgb."""
    if msg.__msgtype__.endswith("CompressedImage"):
        from PIL import Image as PILImage

        with PILImage.open(io.BytesIO(bytes(np.asarray(msg.data, dtype=np.uint8)))) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8)
    enc = msg.encoding.lower()
    chans = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}.get(enc)
    if chans is None:
        raise DataFormatError(f"image encoding {msg.encoding!r} is not supported "
                              "(rgb8, bgr8, rgba8, bgra8, mono8; or CompressedImage)")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    raw = np.asarray(msg.data, dtype=np.uint8)
    if raw.size < h * step or step < w * chans:
        raise DataFormatError(f"image data has {raw.size} bytes, expected height*step = {h}*{step} with step >= {w * chans}")
    a = raw[: h * step].reshape(h, step)[:, : w * chans].reshape(h, w, chans)
    if chans == 1:
        return np.repeat(a, 3, axis=2)
    a = a[..., :3]
    if enc.startswith("bgr"):
        a = a[..., ::-1]
    return np.ascontiguousarray(a)


def camera_info_message(K, dist, width: int, height: int, stamp, frame_id: str, ros_version: int = 2):
    """Intrinsics ``K [3, 3]``, plumb_bob ``dist [5]`` -> ``sensor_msgs/CameraInfo``."""
    store = _store(ros_version)
    K = to_numpy(K).reshape(3, 3)
    dist = to_numpy(dist).reshape(-1)
    P = np.zeros((3, 4))
    P[:, :3] = K
    roi = store.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    kw = dict(header=header(stamp, frame_id, ros_version), height=int(height), width=int(width),
              distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi)
    arrays = dict(d=dist, k=K.reshape(-1), r=np.eye(3).reshape(-1), p=P.reshape(-1))
    if ros_version == 1:
        arrays = {k.upper(): v for k, v in arrays.items()}
    return store.types["sensor_msgs/msg/CameraInfo"](**kw, **arrays)


def camera_info_to_arrays(msg) -> tuple[np.ndarray, np.ndarray, int, int]:
    """``sensor_msgs/CameraInfo`` -> ``(K [3, 3], dist [5] plumb_bob, width, height)``.

    ``plumb_bob`` with 5 coefficients, an empty ``D`` (no distortion) and
    ``rational_polynomial`` whose k4..k6 are zero are accepted; other models raise
    :class:`~monoforce.errors.DataFormatError` (monoforce cameras are plumb_bob only).
    """
    K = np.asarray(_field(msg, "k", "K"), dtype=np.float64).reshape(3, 3)
    D = np.asarray(_field(msg, "d", "D"), dtype=np.float64).reshape(-1)
    model = msg.distortion_model
    if D.size == 0:
        D = np.zeros(5)
    elif model in ("plumb_bob", "rational_polynomial") and D.size >= 5 and not np.any(D[5:]):
        D = D[:5]
    else:
        raise DataFormatError(f"camera {msg.header.frame_id!r}: distortion model {model!r} with {D.size} "
                              "coefficients is not supported (plumb_bob k1 k2 p1 p2 k3 only)")
    return K, D, int(msg.width), int(msg.height)


_PF_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def pointcloud2_message(cloud, stamp, frame_id: str, ros_version: int = 2):
    """Structured array (fields x, y, z float32, any more numeric fields) -> ``sensor_msgs/PointCloud2`` (unorganized)."""
    cloud = np.asarray(cloud)
    if cloud.dtype.names is None or not {"x", "y", "z"} <= set(cloud.dtype.names):
        raise ShapeError(f"cloud must be a structured array with fields x, y, z, got dtype {cloud.dtype}")
    store = _store(ros_version)
    PF = store.types["sensor_msgs/msg/PointField"]
    rev = {np.dtype(v).str[1:]: k for k, v in _PF_DTYPES.items()}
    fields = []
    packed = np.ascontiguousarray(cloud.reshape(-1))
    for name in packed.dtype.names:
        dt, off = packed.dtype.fields[name][:2]
        code = rev.get(dt.newbyteorder("<").str[1:])
        if code is None or dt.shape:
            raise ShapeError(f"cloud field {name!r} has unsupported dtype {dt}")
        fields.append(PF(name=name, offset=off, datatype=code, count=1))
    raw = packed.astype(packed.dtype.newbyteorder("<"), copy=False).view(np.uint8).reshape(-1)
    step = packed.dtype.itemsize
    return store.types["sensor_msgs/msg/PointCloud2"](
        header=header(stamp, frame_id, ros_version), height=1, width=len(packed), fields=fields,
        is_bigendian=False, point_step=step, row_step=step * len(packed), data=raw, is_dense=True)


def pointcloud2_to_array(msg, drop_invalid: bool = True) -> np.ndarray:
    """``sensor_msgs/PointCloud2`` -> packed structured array ``[N]`` (x, y, z float32 first, other numeric fields kept).

    ``drop_invalid`` drops points with non-finite xyz and points at exactly (0, 0, 0)
    (how Ouster/Velodyne drivers mark missing returns in organized clouds).
    """
    names = [f.name for f in msg.fields]
    if not {"x", "y", "z"} <= set(names):
        raise DataFormatError(f"PointCloud2 needs fields x, y, z, got {names}")
    order = ">" if msg.is_bigendian else "<"
    fmt = {"names": [], "formats": [], "offsets": [], "itemsize": int(msg.point_step)}
    for f in msg.fields:
        if f.datatype not in _PF_DTYPES or int(f.count) not in (0, 1) or not f.name:
            continue  # skip padding/array fields
        fmt["names"].append(f.name)
        fmt["formats"].append(order + _PF_DTYPES[f.datatype])
        fmt["offsets"].append(int(f.offset))
    h, w, step, row = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    raw = np.asarray(msg.data, dtype=np.uint8)
    if raw.size < h * row or row < w * step:
        raise DataFormatError(f"PointCloud2 data has {raw.size} bytes, expected height*row_step = {h}*{row}")
    rows = raw[: h * row].reshape(h, row)[:, : w * step]
    pts = np.ascontiguousarray(rows).view(np.dtype(fmt)).reshape(-1)
    keep = ["x", "y", "z"] + [n for n in fmt["names"] if n not in ("x", "y", "z")]
    out_dtype = [(n, np.float32 if n in "xyz" else np.dtype(pts.dtype.fields[n][0]).newbyteorder("="))
                 for n in keep]
    out = np.empty(len(pts), dtype=out_dtype)
    for n in keep:
        out[n] = pts[n]
    if drop_invalid:
        xyz = np.stack([out["x"], out["y"], out["z"]], axis=1)
        ok = np.isfinite(xyz).all(axis=1) & np.any(xyz != 0, axis=1)
        out = out[ok]
    return out


def odometry_message(T, stamp, frame_id: str, child_frame_id: str, linear=(0, 0, 0), angular=(0, 0, 0),
                     ros_version: int = 2):
    """Pose ``T_frame_child [4, 4]`` (+ body twist) -> ``nav_msgs/Odometry``."""
    t = _store(ros_version).types
    V = t["geometry_msgs/msg/Vector3"]
    twist = t["geometry_msgs/msg/Twist"](linear=V(*map(float, linear)), angular=V(*map(float, angular)))
    return t["nav_msgs/msg/Odometry"](
        header=header(stamp, frame_id, ros_version), child_frame_id=child_frame_id,
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose_message(T, ros_version), covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))


def tf_message(transforms, ros_version: int = 2):
    """``[(stamp, parent, child, T_parent_child [4, 4]), ...]`` -> ``tf2_msgs/TFMessage``."""
    t = _store(ros_version).types
    V, Q = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Quaternion"]
    out = []
    for stamp, parent, child, T in transforms:
        T = to_numpy(T)
        q = matrix_to_quat(T[:3, :3])
        tr = t["geometry_msgs/msg/Transform"](translation=V(*map(float, T[:3, 3])), rotation=Q(*map(float, q)))
        out.append(t["geometry_msgs/msg/TransformStamped"](
            header=header(stamp, parent, ros_version), child_frame_id=child, transform=tr))
    return t["tf2_msgs/msg/TFMessage"](transforms=out)


def twist_message(v: float, w: float, stamp=None, frame_id: str = "base_link", ros_version: int = 2):
    """Command ``(v m/s, w rad/s)`` -> ``geometry_msgs/Twist`` (``stamp`` None) or ``TwistStamped``."""
    t = _store(ros_version).types
    V = t["geometry_msgs/msg/Vector3"]
    tw = t["geometry_msgs/msg/Twist"](linear=V(float(v), 0.0, 0.0), angular=V(0.0, 0.0, float(w)))
    if stamp is None:
        return tw
    return t["geometry_msgs/msg/TwistStamped"](header=header(stamp, frame_id, ros_version), twist=tw)
