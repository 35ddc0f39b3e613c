"""The on-disk sequence format (ROUGH per-sequence layout) and its readers/writer.

Layout of one sequence folder ``SEQ`` (see ``docs/data.md``)::

    SEQ/images/<stamp>_<camera>.png       RGB uint8
    SEQ/clouds/<stamp>.npz                key "cloud": structured array x, y, z (float32), optional intensity, ...
                                          in the lidar frame (default ``os_sensor``)
    SEQ/calibration/cameras/<camera>.yaml ROS CameraInfo YAML (plumb_bob)
    SEQ/calibration/transformations.yaml  T_base_link__<frame>: rows, cols, data (4x4 row-major; numbers or strings)
    SEQ/poses/lidar_poses.csv             stamp, T00..T23 (T_world_lidar, the top 3 rows)
    SEQ/controls/cmd_vel.csv              stamp, v (m/s), w (rad/s)
    SEQ/terrain/maps.npz + meta.yaml      synthetic ground truth maps, world frame
    SEQ/labels/<stamp>.npz                terrain labels written by fit-terrain
    SEQ/meta.yaml                         written LAST by SequenceWriter.close()

``<stamp>`` is ``"<sec>_<nsec:09d>"``. Stamps in csv files are ``<sec>.<nsec:09d>`` seconds.

A folder written by :class:`SequenceWriter` that has no ``meta.yaml`` (or still has the
``.writing`` marker) is an *incomplete* sequence and is refused on load. A folder without
``meta.yaml`` and without the marker but with the ROUGH layout (``calibration/`` and
``images/`` or ``clouds/``) is a real ROUGH sequence.

Every file is written atomically (:func:`monoforce.utils.io.atomic_write`).
"""
from __future__ import annotations

import io
import math
import re
import time
from dataclasses import dataclass, field
from decimal import ROUND_HALF_EVEN, Decimal
from pathlib import Path

import numpy as np
import yaml

from ..errors import CalibrationError, DataFormatError, NonFiniteError, ShapeError
from ..geometry.camera import scale_intrinsics
from ..utils.io import atomic_write, atomic_write_text

FORMAT_VERSION = 1
DEFAULT_LIDAR_FRAME = "os_sensor"
WRITING_MARKER = ".writing"
_STAMP_RE = re.compile(r"^(\d+)_(\d{9})$")
_IMAGE_RE = re.compile(r"^(\d+_\d{9})_(.+)\.png$")


# --------------------------------------------------------------------------- stamps
def stamp_to_str(stamp) -> str:
    """Seconds (float or str ``"sec_nsec"``) -> ``"<sec>_<nsec:09d>"`` (nanoseconds rounded half-even).

    Note: a float64 epoch stamp (~1.7e9 s) only resolves ~240 ns; use the file stem
    (``Sample.stamp_name``) where exact names matter.
    """
    if isinstance(stamp, str):
        if _STAMP_RE.match(stamp):
            return stamp
        stamp = float(stamp)
    stamp = float(stamp)
    if not math.isfinite(stamp) or stamp < 0:
        raise DataFormatError(f"stamp must be a finite, non-negative number of seconds, got {stamp!r}")
    ns = int(Decimal(stamp).quantize(Decimal("1e-9"), rounding=ROUND_HALF_EVEN) * 1_000_000_000)
    return f"{ns // 1_000_000_000}_{ns % 1_000_000_000:09d}"


def str_to_stamp(name: str) -> float:
    """``"<sec>_<nsec:09d>"`` -> seconds (float64)."""
    m = _STAMP_RE.match(name)
    if not m:
        raise DataFormatError(f"stamp name must look like '<sec>_<nsec:09d>', got {name!r}")
    return int(m.group(1)) + int(m.group(2)) * 1e-9


def _csv_stamp(stamp: float) -> str:
    return stamp_to_str(stamp).replace("_", ".")


# --------------------------------------------------------------------------- calibration
@dataclass
class CameraCalibration:
    """One camera: image size (px), intrinsics ``K [3,3]``, plumb_bob ``dist [5]``,
    extrinsics ``T_base_camera [4,4]`` (= ``T_base_link__<name>``, maps optical-frame points to base_link)."""

    name: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    T_base_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    distortion_model: str = "plumb_bob"

    def __post_init__(self):
        self.K = _as_matrix(f"camera {self.name!r} K", self.K, (3, 3))
        self.dist = _as_matrix(f"camera {self.name!r} dist", np.asarray(self.dist, dtype=np.float64).reshape(-1), (5,))
        self.T_base_camera = _as_matrix(f"camera {self.name!r} T_base_camera", self.T_base_camera, (4, 4))
        _check_rigid(f"camera {self.name!r} T_base_camera", self.T_base_camera)
        if int(self.width) != self.width or int(self.height) != self.height or self.width <= 0 or self.height <= 0:
            raise CalibrationError(f"camera {self.name!r}: width/height must be positive integers, got {self.width}x{self.height}")
        self.width, self.height = int(self.width), int(self.height)
        if self.distortion_model not in ("plumb_bob", "none"):
            raise CalibrationError(f"camera {self.name!r}: distortion_model must be 'plumb_bob', got {self.distortion_model!r}")
        if not (self.K[0, 0] > 0 and self.K[1, 1] > 0 and self.K[2, 2] == 1.0):
            raise CalibrationError(f"camera {self.name!r}: K must have fx, fy > 0 and K[2,2] == 1, got\n{self.K}")

    def resized(self, width: int, height: int) -> "CameraCalibration":
        """Calibration of the same camera for an image resized to ``width x height``.

        Pixel centres: (0, 0) is the centre of the top-left pixel, so
        ``u' = (u + 0.5) sx - 0.5``: ``fx' = sx fx``, ``cx' = sx (cx + 0.5) - 0.5`` (same for y).
        Distortion acts on normalized coordinates and is unchanged.
        """
        K = scale_intrinsics(self.K, width / self.width, height / self.height)
        return CameraCalibration(self.name, width, height, K, self.dist.copy(), self.T_base_camera.copy(), self.distortion_model)

    def to_camera_info(self) -> dict:
        """ROS CameraInfo-style dict (as in the ROUGH calibration files)."""
        P = np.zeros((3, 4))
        P[:, :3] = self.K
        return {
            "image_width": self.width,
            "image_height": self.height,
            "camera_name": self.name,
            "camera_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in self.K.reshape(-1)]},
            "distortion_model": self.distortion_model,
            "distortion_coefficients": {"rows": 1, "cols": 5, "data": [float(v) for v in self.dist]},
            "rectification_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in np.eye(3).reshape(-1)]},
            "projection_matrix": {"rows": 3, "cols": 4, "data": [float(v) for v in P.reshape(-1)]},
        }


def _as_matrix(name, value, shape, error=CalibrationError) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise error(f"{name} must be numeric with shape {list(shape)}: {exc}") from None
    if a.shape != tuple(shape):
        raise error(f"{name} must have shape {list(shape)}, got {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise NonFiniteError(f"{name} contains NaN/inf: {a.tolist()}")
    return a


def _check_rigid(name, T, tol=2e-2):
    """Homogeneous rigid transform check; the tolerance admits the 3-decimal rounding of ROUGH files."""
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise CalibrationError(f"{name}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol or np.linalg.det(R) < 0:
        raise CalibrationError(f"{name}: rotation part is not a rotation (|R^T R - I| = {err:.3g}, det = {np.linalg.det(R):.3g})")


def read_text_file(path: Path, what: str = "file") -> str:
    """The UTF-8 text of ``path``; DataFormatError naming the file when it is missing, unreadable or binary."""
    try:
        return Path(path).read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise DataFormatError(f"missing file {path}") from None
    except UnicodeDecodeError as exc:
        raise DataFormatError(f"{path}: not a text {what} (byte {exc.start} is not UTF-8: {exc.reason}); the file "
                              f"is binary or corrupt") from None
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None


def _read_yaml(path: Path):
    text = read_text_file(path, "YAML file")
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise DataFormatError(f"{path}: not valid YAML ({' '.join(str(exc).split())})") from None


def _yaml_matrix(path, key, entry, shape) -> np.ndarray:
    """ROS-style ``{rows, cols, data}`` (data may be numbers or strings) -> array of ``shape``."""
    if not isinstance(entry, dict) or "data" not in entry:
        raise CalibrationError(f"{path}: '{key}' must be a mapping with rows, cols, data; got {entry!r:.200}")
    try:
        data = np.array([float(v) for v in entry["data"]], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{path}: '{key}' data is not numeric ({exc})") from None
    rows, cols = entry.get("rows"), entry.get("cols")
    n = int(np.prod(shape))
    if data.size != n or (rows is not None and cols is not None and int(rows) * int(cols) != n):
        raise CalibrationError(
            f"{path}: '{key}' must have shape {list(shape)} ({n} values), got rows={rows}, cols={cols}, {data.size} values")
    if not np.all(np.isfinite(data)):
        raise NonFiniteError(f"{path}: '{key}' contains NaN/inf")
    return data.reshape(shape)


def read_camera_info(path, T_base_camera=None, name: str | None = None) -> CameraCalibration:
    """Read a ROS CameraInfo YAML (``camera_matrix``, ``distortion_coefficients``, ``image_width/height``)."""
    path = Path(path)
    d = _read_yaml(path)
    if not isinstance(d, dict):
        raise CalibrationError(f"{path}: expected a CameraInfo mapping, got {type(d).__name__}")
    for key in ("camera_matrix", "image_width", "image_height"):
        if key not in d:
            raise CalibrationError(f"{path}: missing '{key}'")
    K = _yaml_matrix(path, "camera_matrix", d["camera_matrix"], (3, 3))
    model = d.get("distortion_model", "plumb_bob")
    if "distortion_coefficients" in d:
        dist = _yaml_matrix(path, "distortion_coefficients", d["distortion_coefficients"], (5,))
    else:
        dist, model = np.zeros(5), "none" if model is None else model
    if model not in ("plumb_bob", "none"):
        raise CalibrationError(f"{path}: distortion_model must be 'plumb_bob', got {model!r}")
    try:
        return CameraCalibration(name or d.get("camera_name") or path.stem, int(d["image_width"]), int(d["image_height"]),
                                 K, dist, np.eye(4) if T_base_camera is None else T_base_camera, model)
    except (CalibrationError, NonFiniteError) as exc:
        raise type(exc)(f"{path}: {exc}") from None


def read_transformations(path) -> dict[str, np.ndarray]:
    """``transformations.yaml`` -> ``{frame: T_base_link__frame [4,4]}`` (values may be strings; rotations
    re-orthonormalized)."""
    path = Path(path)
    d = _read_yaml(path)
    if not isinstance(d, dict):
        raise CalibrationError(f"{path}: expected a mapping of T_base_link__<frame> entries")
    out = {}
    for key, entry in d.items():
        if not str(key).startswith("T_base_link__"):
            continue
        T = _yaml_matrix(path, key, entry, (4, 4))
        _check_rigid(f"{path}: {key}", T)
        # ROUGH files round rotations to 3 decimals (0.707): project onto the nearest rotation (SVD)
        U, _, Vt = np.linalg.svd(T[:3, :3])
        T[:3, :3] = U @ Vt
        out[str(key)[len("T_base_link__"):]] = T
    return out


def _transform_entry(T: np.ndarray) -> dict:
    return {"rows": 4, "cols": 4, "data": [float(v) for v in np.asarray(T, dtype=np.float64).reshape(-1)]}


# --------------------------------------------------------------------------- csv files
def _read_csv(path: Path, ncols: int, what: str):
    """Read a comma-separated file with a header; returns (stamps [N] float64, values [N, ncols-1] float64)."""
    text = read_text_file(path, f"{what} CSV file")
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines:
        raise DataFormatError(f"{path}: empty {what} file (expected a header line)")
    if not text.endswith(("\n", "\r")) and len(lines) > 1:
        # every writer ends a row with a line break: without one the file was cut inside its last row (a
        # number cut short still parses, so the count of values alone cannot tell)
        raise DataFormatError(f"{path}: line {text.count(chr(10)) + 1} (the last) has no line end: the file is "
                              f"truncated inside its last row {lines[-1][:80]!r} (if the row is complete, end "
                              f"the file with a newline)")
    header = [h.strip() for h in lines[0].split(",")]
    if header[0] != "stamp" or len(header) != ncols:
        raise DataFormatError(f"{path}: header must be 'stamp' + {ncols - 1} columns, got {header}")
    rows = []
    for n, ln in enumerate(lines[1:], start=2):
        parts = ln.split(",")
        if len(parts) != ncols:
            raise DataFormatError(f"{path}: line {n} has {len(parts)} values, expected {ncols} (truncated?)")
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise DataFormatError(f"{path}: line {n} is not numeric: {ln[:120]!r}") from None
    a = np.array(rows, dtype=np.float64).reshape(-1, ncols)
    bad = ~np.isfinite(a)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise NonFiniteError(f"{path}: {int(bad.sum())} NaN/inf value(s) in {what}; first at line {r + 2}, column {header[c]!r}")
    stamps = a[:, 0]
    if stamps.size > 1:
        d = np.diff(stamps)
        if (d <= 0).any():
            k = int(np.argmax(d <= 0))
            raise DataFormatError(f"{path}: stamps must be strictly increasing; line {k + 3} ({stamps[k + 1]:.9f}) "
                                  f"is not after line {k + 2} ({stamps[k]:.9f})")
    return stamps, a[:, 1:]


def read_poses_csv(path) -> tuple[np.ndarray, np.ndarray]:
    """``poses/lidar_poses.csv`` -> ``stamps [N] s``, ``T_world_lidar [N,4,4]``."""
    path = Path(path)
    stamps, v = _read_csv(path, 13, "poses")
    T = np.tile(np.eye(4), (len(stamps), 1, 1))
    T[:, :3, :] = v.reshape(-1, 3, 4)
    # SLAM files store rotations rounded to 3 decimals: re-orthonormalize (SVD) so that interpolation
    # and inversion act on proper rotations; refuse rows that are not rotations at all.
    U, S, Vt = np.linalg.svd(T[:, :3, :3])
    if len(S) and (np.abs(S - 1).max() > 0.05 or (np.linalg.det(U @ Vt) < 0).any()):
        k = int(np.argmax(np.abs(S - 1).max(-1)))
        raise DataFormatError(f"{path}: line {k + 2} does not hold a rotation matrix (singular values {S[k].round(3).tolist()})")
    T[:, :3, :3] = U @ Vt
    return stamps, T


def read_cmd_vel_csv(path) -> tuple[np.ndarray, np.ndarray]:
    """``controls/cmd_vel.csv`` -> ``stamps [N] s``, ``controls [N,2]`` (v m/s, w rad/s)."""
    return _read_csv(Path(path), 3, "cmd_vel")


def _write_csv(path, header, stamps, values):
    buf = io.StringIO()
    buf.write(", ".join(header) + "\n")
    for s, row in zip(stamps, values):
        buf.write(_csv_stamp(s) + ", " + ", ".join(repr(float(x)) for x in row) + "\n")
    atomic_write_text(path, buf.getvalue())


# --------------------------------------------------------------------------- npz / png
def read_cloud(path) -> np.ndarray:
    """``clouds/<stamp>.npz`` -> structured array with at least x, y, z."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as d:
            if "cloud" not in d.files:
                raise DataFormatError(f"{path}: missing key 'cloud' (keys: {d.files})")
            cloud = d["cloud"]
    except DataFormatError:
        raise
    except FileNotFoundError:
        raise DataFormatError(f"missing file {path}") from None
    except Exception as exc:  # zipfile.BadZipFile, EOFError, ValueError, OSError on truncated files
        raise DataFormatError(f"{path}: corrupt or truncated npz ({type(exc).__name__}: {exc})") from None
    if cloud.dtype.names is None or not {"x", "y", "z"} <= set(cloud.dtype.names):
        raise DataFormatError(f"{path}: 'cloud' must be a structured array with fields x, y, z, got dtype {cloud.dtype}")
    return cloud.reshape(-1)


def read_npz(path) -> dict[str, np.ndarray]:
    """All arrays of an npz file (fully read, so truncation is detected here)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as d:
            return {k: d[k] for k in d.files}
    except FileNotFoundError:
        raise DataFormatError(f"missing file {path}") from None
    except Exception as exc:
        raise DataFormatError(f"{path}: corrupt or truncated npz ({type(exc).__name__}: {exc})") from None


def read_map_file(path, what: str = "map") -> tuple[np.ndarray, dict]:
    """A square map ``[H, W]`` from a ``.npy`` file, or from a ``.npz`` file's ``height`` array (or its only
    array), with the npz's other arrays (e.g. ``stiffness``, ``damping``, ``friction``, ``resolution``).

    Returns ``(map float32 [H, W], {name: array})``. Raises DataFormatError naming ``what`` and the file
    when it is not .npy/.npz, unreadable, holds no (or several unnamed) arrays, or the map is not a
    finite square.
    """
    p = Path(path)
    if p.suffix not in (".npy", ".npz"):
        raise DataFormatError(f"{what} must be a .npy or .npz file, got {p.name!r}")
    try:
        if p.suffix == ".npy":
            arr, extras = np.load(p, allow_pickle=False), {}
        else:
            with np.load(p, allow_pickle=False) as z:
                keys = list(z.files)
                if "height" not in keys and len(keys) != 1:
                    raise DataFormatError(f"{what} {p} must hold a 'height' array or a single array (has {keys})")
                key = "height" if "height" in keys else keys[0]
                arr, extras = z[key], {k: z[k] for k in keys if k != key}
    except DataFormatError:
        raise
    except Exception as exc:  # missing, truncated zip, bad header, pickled object array ...
        kind = "heightmap" if "height" in what else "map"
        raise DataFormatError(f"{what}: cannot read {kind}: {p} is not a readable {p.suffix} file "
                              f"({type(exc).__name__}: {exc})") from None
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise DataFormatError(f"{what} must hold a square [H, W] map, got shape {list(arr.shape)} in {p}")
    if not np.all(np.isfinite(arr)):
        raise DataFormatError(f"{what} contains NaN/inf values ({p}); fill holes first")
    return arr.astype(np.float32), extras


def read_image(path, size: tuple[int, int] | None = None) -> np.ndarray:
    """PNG -> ``uint8 [H, W, 3]`` RGB; ``size=(width, height)`` resizes (bilinear, antialiased)."""
    from PIL import Image

    path = Path(path)
    try:
        with Image.open(path) as im:
            im.load()
            im = im.convert("RGB")
            if size is not None and im.size != tuple(size):
                im = im.resize(tuple(size), Image.BILINEAR)
            return np.asarray(im)
    except FileNotFoundError:
        raise DataFormatError(f"missing file {path}") from None
    except Exception as exc:  # PIL.UnidentifiedImageError, OSError("image file is truncated"), SyntaxError
        raise DataFormatError(f"{path}: corrupt or truncated image ({type(exc).__name__}: {exc})") from None


def label_path(seq_path, stamp) -> Path:
    """Path of the terrain label file of one frame: ``SEQ/labels/<stamp>.npz``.

    ``stamp`` is the frame's stamp name (``Sample.stamp_name``, exact) or seconds; a float is
    matched to the nearest existing frame name of the sequence within 1 microsecond (float64 cannot
    hold nanoseconds of an epoch stamp), else converted with :func:`stamp_to_str`.
    """
    seq_path = Path(seq_path)
    if isinstance(stamp, str) and _STAMP_RE.match(stamp):
        return seq_path / "labels" / f"{stamp}.npz"
    name = stamp_to_str(stamp)
    names = list_frame_names(seq_path)
    if names and name not in names:
        t = np.array([str_to_stamp(n) for n in names])
        k = int(np.argmin(np.abs(t - float(stamp))))
        if abs(t[k] - float(stamp)) < 1e-6:
            name = names[k]
    return seq_path / "labels" / f"{name}.npz"


def list_frame_names(seq_path) -> list[str]:
    """Sorted stamp names that have an image or a cloud."""
    seq_path = Path(seq_path)
    names = set()
    if (seq_path / "clouds").is_dir():
        names |= {p.stem for p in (seq_path / "clouds").glob("*.npz") if _STAMP_RE.match(p.stem)}
    if (seq_path / "images").is_dir():
        for p in (seq_path / "images").glob("*.png"):
            m = _IMAGE_RE.match(p.name)
            if m:
                names.add(m.group(1))
    return sorted(names, key=lambda n: tuple(int(x) for x in n.split("_")))


def _structured_cloud(cloud, name="cloud") -> np.ndarray:
    cloud = np.asarray(cloud)
    if cloud.dtype.names is None:
        if cloud.ndim != 2 or cloud.shape[1] not in (3, 4):
            raise ShapeError(f"{name} must be a structured array (x, y, z, ...) or [P, 3|4], got shape {list(cloud.shape)}")
        fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("intensity", "<f4")] if cloud.shape[1] == 4 else [])
        out = np.empty(cloud.shape[0], dtype=fields)
        for k, (f, _) in enumerate(fields):
            out[f] = cloud[:, k]
        return out
    if not {"x", "y", "z"} <= set(cloud.dtype.names):
        raise ShapeError(f"{name} must have fields x, y, z, got {cloud.dtype.names}")
    return cloud.reshape(-1)


# --------------------------------------------------------------------------- labels
def write_label(path, label: dict) -> None:
    """Atomically write one terrain label ``SEQ/labels/<stamp>.npz`` (``FitResult.label(b)``: height,
    mask, properties, grid and the fit report); a reader sees the old file or the complete new one."""
    with atomic_write(Path(path)) as f:
        np.savez_compressed(f, **label)


def read_label_status(path) -> str | None:
    """The fit ``status`` stored in a label file, or None when there is none or the file cannot be read
    (a damaged label is treated as missing: it is fitted again)."""
    try:
        with np.load(path) as z:
            return str(z["status"]) if "status" in z.files else None
    except Exception:  # noqa: BLE001 - any unreadable file is simply "no label"
        return None


# --------------------------------------------------------------------------- writer
class SequenceWriter:
    """Write one sequence folder in the ROUGH layout, file by file, atomically.

    Args:
        path: sequence folder (created; must not already hold a complete sequence unless ``overwrite``).
        robot: robot preset name (stored in meta.yaml).
        source: ``"synthetic"`` or ``"real"``.
        cameras: list of :class:`CameraCalibration`.
        T_base_lidar: ``[4,4]`` lidar (``lidar_frame``) -> base_link.
        extra_transforms: more ``{frame: T_base_link__frame [4,4]}`` for transformations.yaml.
        lidar_frame: name of the lidar frame (ROUGH: ``os_sensor``).
        meta: extra entries for meta.yaml (seed, scene, ...).
        png_compress_level: 0..9 (PIL); 1 is fast and still lossless.

    The folder holds a ``.writing`` marker until :meth:`close` writes ``meta.yaml`` (last).
    """

    def __init__(self, path, robot: str, source: str = "synthetic", cameras=(), T_base_lidar=None,
                 extra_transforms: dict | None = None, lidar_frame: str = DEFAULT_LIDAR_FRAME,
                 meta: dict | None = None, overwrite: bool = False, png_compress_level: int = 1):
        self.path = Path(path)
        if (self.path / "meta.yaml").exists() and not overwrite:
            raise DataFormatError(f"{self.path} already holds a complete sequence (meta.yaml); pass overwrite=True")
        if source not in ("synthetic", "real"):
            raise DataFormatError(f"source must be 'synthetic' or 'real', got {source!r}")
        self.robot, self.source, self.lidar_frame = str(robot), source, lidar_frame
        self.cameras = {}
        for cal in cameras:
            if not isinstance(cal, CameraCalibration):
                raise CalibrationError(f"cameras must be CameraCalibration objects, got {type(cal).__name__}")
            if cal.name in self.cameras:
                raise CalibrationError(f"camera name {cal.name!r} appears twice")
            self.cameras[cal.name] = cal
        self.T_base_lidar = _as_matrix("T_base_lidar", np.eye(4) if T_base_lidar is None else T_base_lidar, (4, 4))
        _check_rigid("T_base_lidar", self.T_base_lidar)
        self.extra_transforms = {k: _as_matrix(f"extra_transforms[{k!r}]", v, (4, 4)) for k, v in (extra_transforms or {}).items()}
        self.meta = dict(meta or {})
        self.png_compress_level = int(png_compress_level)
        self.frames: list[str] = []
        self._last_stamp = -math.inf
        self._closed = False
        self.path.mkdir(parents=True, exist_ok=True)
        if (self.path / "meta.yaml").exists():
            (self.path / "meta.yaml").unlink()
        atomic_write_text(self.path / WRITING_MARKER, f"started {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}\n")
        self._write_calibration()

    def _write_calibration(self):
        cal_dir = self.path / "calibration"
        for cal in self.cameras.values():
            atomic_write_text(cal_dir / "cameras" / f"{cal.name}.yaml", yaml.safe_dump(cal.to_camera_info(), sort_keys=False))
        transforms = {f"T_base_link__{name}": _transform_entry(c.T_base_camera) for name, c in self.cameras.items()}
        transforms[f"T_base_link__{self.lidar_frame}"] = _transform_entry(self.T_base_lidar)
        for k, T in self.extra_transforms.items():
            transforms[f"T_base_link__{k}"] = _transform_entry(T)
        atomic_write_text(cal_dir / "transformations.yaml", yaml.safe_dump(transforms, sort_keys=False))

    def _check_open(self):
        if self._closed:
            raise DataFormatError(f"SequenceWriter for {self.path} is closed")

    def add_frame(self, stamp: float, images: dict | None = None, cloud=None) -> str:
        """Write one frame at ``stamp`` (s, or an exact ``"<sec>_<nsec:09d>"`` name). ``images {camera: uint8 [H,W,3]}`` (sizes as calibrated), ``cloud`` structured
        array (x, y, z float32, ...) or ``[P,3|4]`` float array in the lidar frame. Returns the stamp name."""
        from PIL import Image

        self._check_open()
        name = stamp_to_str(stamp)  # a "<sec>_<nsec:09d>" string is taken exactly (float64 cannot hold epoch ns)
        stamp = str_to_stamp(name) if isinstance(stamp, str) else float(stamp)
        if not stamp > self._last_stamp:
            raise DataFormatError(f"add_frame: stamps must increase, got {stamp!r} after {self._last_stamp!r}")
        for cam, img in (images or {}).items():
            if cam not in self.cameras:
                raise CalibrationError(f"add_frame: image for camera {cam!r} but no calibration; cameras: {list(self.cameras)}")
            img = np.asarray(img)
            cal = self.cameras[cam]
            if img.dtype != np.uint8 or img.shape != (cal.height, cal.width, 3):
                raise ShapeError(f"add_frame: images[{cam!r}] must be uint8 [{cal.height}, {cal.width}, 3], "
                                 f"got {img.dtype} {list(img.shape)}")
            with atomic_write(self.path / "images" / f"{name}_{cam}.png") as f:
                Image.fromarray(img).save(f, format="PNG", compress_level=self.png_compress_level)
        if cloud is not None:
            cloud = _structured_cloud(cloud)
            with atomic_write(self.path / "clouds" / f"{name}.npz") as f:
                np.savez(f, cloud=cloud)
        self._last_stamp = stamp
        self.frames.append(name)
        return name

    def write_base_poses(self, stamps, T_world_base):
        """Poses of base_link, ``stamps [T] s``, ``T_world_base [T,4,4]``; stored as lidar poses
        (``T_world_lidar = T_world_base @ T_base_lidar``) in ``poses/lidar_poses.csv``."""
        self._check_open()
        stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
        T = np.asarray(T_world_base, dtype=np.float64)
        if T.shape != (len(stamps), 4, 4):
            raise ShapeError(f"write_base_poses: T_world_base must have shape [{len(stamps)}, 4, 4], got {list(T.shape)}")
        _check_series("write_base_poses", stamps, T.reshape(len(stamps), -1))
        T_wl = T @ self.T_base_lidar
        header = ["stamp"] + [f"T{r}{c}" for r in range(3) for c in range(4)]
        _write_csv(self.path / "poses" / "lidar_poses.csv", header, stamps, T_wl[:, :3, :].reshape(len(stamps), 12))

    def write_controls(self, stamps, v, w):
        """Commanded twist ``v [Tc] m/s``, ``w [Tc] rad/s`` at ``stamps [Tc] s`` -> controls/cmd_vel.csv."""
        self._check_open()
        stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
        vw = np.stack([np.asarray(v, dtype=np.float64).reshape(-1), np.asarray(w, dtype=np.float64).reshape(-1)], -1) \
            if np.size(v) == np.size(w) == len(stamps) else None
        if vw is None:
            raise ShapeError(f"write_controls: stamps, v, w must have the same length, got {len(stamps)}, {np.size(v)}, {np.size(w)}")
        _check_series("write_controls", stamps, vw)
        _write_csv(self.path / "controls" / "cmd_vel.csv", ["stamp", "v", "w"], stamps, vw)

    def write_truth(self, maps: dict, resolution: float, material_names=None, meta: dict | None = None):
        """Synthetic ground truth in the WORLD frame: square ``[H,W]`` maps centred on the world origin,
        index i along +x, j along +y (GridSpec convention), ``resolution`` m per cell.
        Keys include support_height, visible_height (m, world z), stiffness, damping, friction, material (int)."""
        self._check_open()
        if not maps:
            raise DataFormatError("write_truth: maps is empty")
        shapes = {k: np.shape(v) for k, v in maps.items()}
        first = next(iter(shapes.values()))
        if len(first) != 2 or first[0] != first[1] or any(s != first for s in shapes.values()):
            raise ShapeError(f"write_truth: maps must all be square [H, H] of one size, got {shapes}")
        if not resolution > 0:
            raise DataFormatError(f"write_truth: resolution must be > 0 m, got {resolution}")
        arrays = {}
        for k, v in maps.items():
            a = np.asarray(v)
            if k == "material" or np.issubdtype(a.dtype, np.integer):
                arrays[k] = a.astype(np.int16 if k == "material" else a.dtype)
            else:
                a = a.astype(np.float32)
                if not np.all(np.isfinite(a)):
                    raise NonFiniteError(f"write_truth: maps[{k!r}] contains NaN/inf")
                arrays[k] = a
        with atomic_write(self.path / "terrain" / "maps.npz") as f:
            np.savez_compressed(f, **arrays)
        tmeta = {"frame": "world", "resolution": float(resolution), "size": int(first[0]),
                 "convention": "index i along +x, j along +y, cell centres x_i = (i + 0.5) res - L/2",
                 "maps": sorted(arrays), "material_names": list(material_names) if material_names is not None else None,
                 "meta": _plain(meta or {})}
        atomic_write_text(self.path / "terrain" / "meta.yaml", yaml.safe_dump(tmeta, sort_keys=False))

    def close(self):
        """Write ``meta.yaml`` (last) and remove the ``.writing`` marker: the sequence is complete."""
        if self._closed:
            return
        meta = {"format_version": FORMAT_VERSION, "robot": self.robot, "source": self.source,
                "cameras": list(self.cameras), "lidar_frame": self.lidar_frame, "num_frames": len(self.frames),
                "has_truth": (self.path / "terrain" / "maps.npz").exists(),
                "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        meta.update(_plain(self.meta))
        _make_readable(self.path)  # mkstemp creates 0600 files; a dataset is meant to be shared
        atomic_write_text(self.path / "meta.yaml", yaml.safe_dump(meta, sort_keys=False))
        _make_readable(self.path / "meta.yaml")
        (self.path / WRITING_MARKER).unlink(missing_ok=True)
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()  # on error the folder stays incomplete (no meta.yaml), and is refused on load


def _make_readable(path: Path):
    """chmod a+r (respecting nothing else) for a file or every file below a folder."""
    import os
    import stat

    files = [path] if path.is_file() else [Path(r) / f for r, _, fs in os.walk(path) for f in fs]
    for f in files:
        try:
            os.chmod(f, os.stat(f).st_mode | stat.S_IRUSR | stat.S_IRGRP | stat.S_IROTH)
        except OSError:
            pass


def _check_series(what, stamps, values):
    if not np.all(np.isfinite(stamps)) or not np.all(np.isfinite(values)):
        raise NonFiniteError(f"{what}: stamps/values contain NaN/inf")
    if stamps.size > 1 and (np.diff(stamps) <= 0).any():
        k = int(np.argmax(np.diff(stamps) <= 0))
        raise DataFormatError(f"{what}: stamps must be strictly increasing; stamps[{k + 1}] = {stamps[k + 1]!r} after {stamps[k]!r}")


def _plain(x):
    """numpy scalars/arrays -> plain Python for YAML."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    return x
