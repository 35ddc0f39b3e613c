"""Read and validate one sequence folder (synthetic or real ROUGH) into a :class:`Sequence`.

``load_sequence`` reads the small files (calibration, poses, controls, truth, file lists) and checks
their consistency; images, clouds and labels are read lazily per frame (and their corruption is
reported then, naming the file), or all at once with ``validate(full=True)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import yaml

from ..errors import CalibrationError, DataFormatError
from ..geometry import exp_so3, log_so3
from . import format as fmt
from .format import CameraCalibration


@dataclass
class Truth:
    """Synthetic ground-truth maps in the WORLD frame: square ``[S, S]`` maps centred on the world origin,
    index i along +x, j along +y, ``resolution`` m per cell. Heights are world z (m)."""

    maps: dict[str, np.ndarray]
    resolution: float
    material_names: list[str] | None = None
    meta: dict = field(default_factory=dict)

    @property
    def size(self) -> int:
        return next(iter(self.maps.values())).shape[0]


@dataclass
class Sequence:
    """One sequence. ``stamps [N] s`` of its frames (``frame_names`` are the file stems), calibration,
    poses of base_link ``T_world_base [M,4,4]`` at ``pose_stamps [M]``, controls ``[Mc,2]`` (v m/s, w rad/s)
    at ``control_stamps [Mc]``, optional truth. Missing parts are ``None``."""

    path: Path
    robot: str
    source: str
    meta: dict
    frame_names: list[str]
    stamps: np.ndarray
    cameras: dict[str, CameraCalibration]
    camera_names: list[str]
    transforms: dict[str, np.ndarray]
    lidar_frame: str | None
    T_base_lidar: np.ndarray | None
    has_clouds: bool
    pose_stamps: np.ndarray | None = None
    T_world_base: np.ndarray | None = None
    control_stamps: np.ndarray | None = None
    controls: np.ndarray | None = None
    truth: Truth | None = None
    image_frames: frozenset = frozenset()  # frame names that have camera images (all cameras)

    def __len__(self) -> int:
        return len(self.frame_names)

    def has_images(self, k: int) -> bool:
        """Whether frame ``k`` has camera images (lidar-only frames have none)."""
        return self.frame_names[k] in self.image_frames

    # ---------------------------------------------------------------- paths
    def image_path(self, k: int, camera: str) -> Path:
        return self.path / "images" / f"{self.frame_names[k]}_{camera}.png"

    def cloud_path(self, k: int) -> Path:
        return self.path / "clouds" / f"{self.frame_names[k]}.npz"

    def label_path(self, k: int) -> Path:
        return fmt.label_path(self.path, self.frame_names[k])

    # ---------------------------------------------------------------- per-frame data
    def load_cloud(self, k: int) -> np.ndarray | None:
        """Raw structured cloud of frame ``k`` (lidar frame), or None if the sequence has no clouds."""
        return fmt.read_cloud(self.cloud_path(k)) if self.has_clouds else None

    def cloud_base(self, k: int) -> np.ndarray | None:
        """``[P, 3]`` float32 m, frame ``k``'s finite, non-zero lidar points in base_link."""
        c = self.load_cloud(k)
        if c is None:
            return None
        xyz = np.stack([c["x"], c["y"], c["z"]], -1).astype(np.float64)
        ok = np.isfinite(xyz).all(-1) & (np.linalg.norm(xyz, axis=-1) > 1e-3)  # Ouster: NaN / 0 = no return
        xyz = xyz[ok] @ self.T_base_lidar[:3, :3].T + self.T_base_lidar[:3, 3]
        return xyz.astype(np.float32)

    def load_images(self, k: int, cameras=None, size: tuple[int, int] | None = None) -> np.ndarray:
        """``uint8 [C, H, W, 3]`` images of frame ``k`` for ``cameras`` (default all), resized to ``size=(H, W)``."""
        cameras = self.camera_names if cameras is None else cameras
        imgs = []
        for cam in cameras:
            cal = self.cameras[cam]
            wh = None if size is None else (size[1], size[0])
            img = fmt.read_image(self.image_path(k, cam), wh)
            if size is None and img.shape[:2] != (cal.height, cal.width):
                raise CalibrationError(f"{self.image_path(k, cam)}: image is {img.shape[1]}x{img.shape[0]} px but "
                                       f"calibration/cameras/{cam}.yaml says {cal.width}x{cal.height}")
            imgs.append(img)
        shapes = {im.shape for im in imgs}
        if len(shapes) > 1:
            raise DataFormatError(f"{self.path}: cameras {list(cameras)} have different image sizes {sorted(shapes)}; "
                                  "pass image_size=(H, W) to resize them to one size")
        return np.stack(imgs) if imgs else np.zeros((0, 0, 0, 3), np.uint8)

    def load_label(self, k: int) -> dict | None:
        """Terrain labels of frame ``k`` (``labels/<stamp>.npz``) or None."""
        p = self.label_path(k)
        if not p.exists():
            return None
        d = fmt.read_npz(p)
        missing = {"height", "mask"} - set(d)
        if missing:
            raise DataFormatError(f"{p}: label file lacks keys {sorted(missing)} (has {sorted(d)})")
        return d

    # ---------------------------------------------------------------- poses
    def pose_at(self, stamps) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated ``T_world_base [N, 4, 4]`` at ``stamps [N] s`` and ``valid [N]`` (inside the pose span).

        Linear interpolation of position, slerp (geodesic) of rotation between the two neighbouring
        recorded poses. Outside the recorded span the pose is unknown: ``valid`` False, identity there.
        """
        stamps = np.atleast_1d(np.asarray(stamps, dtype=np.float64))
        out = np.tile(np.eye(4), (len(stamps), 1, 1))
        if self.pose_stamps is None or len(self.pose_stamps) == 0:
            return out, np.zeros(len(stamps), bool)
        ps, T = self.pose_stamps, self.T_world_base
        valid = (stamps >= ps[0]) & (stamps <= ps[-1])
        if len(ps) == 1:
            out[valid] = T[0]
            return out, valid
        k = np.clip(np.searchsorted(ps, stamps, side="right") - 1, 0, len(ps) - 2)
        a = np.clip((stamps - ps[k]) / (ps[k + 1] - ps[k]), 0.0, 1.0)
        out[:, :3, 3] = (1 - a)[:, None] * T[k, :3, 3] + a[:, None] * T[k + 1, :3, 3]
        R0 = torch.as_tensor(T[k, :3, :3])
        R1 = torch.as_tensor(T[k + 1, :3, :3])
        phi = log_so3(R0.transpose(-1, -2) @ R1) * torch.as_tensor(a)[:, None]
        out[:, :3, :3] = (R0 @ exp_so3(phi)).numpy()
        out[~valid] = np.eye(4)
        return out, valid

    # ---------------------------------------------------------------- validation
    def validate(self, full: bool = True) -> None:
        """Open every image, cloud and label file (``full``) and raise DataFormatError naming the first bad one."""
        if not full:
            return
        for k in range(len(self)):
            self.load_images(k)
            if self.has_clouds:
                self.load_cloud(k)
            self.load_label(k)


def is_sequence_dir(path) -> bool:
    """True for a folder with ``meta.yaml`` or the ROUGH layout (``calibration/`` + ``images/`` or ``clouds/``)."""
    p = Path(path)
    return p.is_dir() and ((p / "meta.yaml").is_file() or (p / fmt.WRITING_MARKER).exists() or (
        (p / "calibration").is_dir() and ((p / "images").is_dir() or (p / "clouds").is_dir())))


def find_sequences(root) -> list[Path]:
    """Sequence folders at or below ``root`` (sorted; does not descend into a sequence)."""
    root = Path(root)
    if is_sequence_dir(root):
        return [root]
    out = []
    for p in sorted(root.iterdir()) if root.is_dir() else []:
        if p.is_dir():
            out += find_sequences(p)
    return out


def load_sequence(path, robot: str | None = None, validate: bool = False) -> Sequence:
    """Read and check one sequence folder.

    Args:
        path: the sequence folder.
        robot: robot name; overrides meta.yaml (a real ROUGH folder has none: default ``"marv"``).
        validate: also open every image/cloud/label file now (slow; else checked lazily per frame).

    Raises:
        DataFormatError: missing/incomplete folder, files, stamps out of order, inconsistent frames.
        CalibrationError: missing camera calibration for an image, bad matrix shapes, missing extrinsics.
        NonFiniteError: NaN/inf in poses, controls or calibration.
    """
    path = Path(path)
    meta, source = _read_meta(path)
    frame_names = fmt.list_frame_names(path)
    if not frame_names:
        raise DataFormatError(f"{path}: no frames (no images/<stamp>_<camera>.png and no clouds/<stamp>.npz)")
    images_per_cam = _images_per_camera(path)
    tr_path = path / "calibration" / "transformations.yaml"
    if not tr_path.exists():
        raise CalibrationError(f"{path}: missing calibration file {tr_path}")
    transforms = fmt.read_transformations(tr_path)
    cameras = _read_cameras(path, meta, transforms, images_per_cam)
    any_image = _check_images(path, frame_names, list(cameras), images_per_cam)
    has_clouds, lidar_frame, T_base_lidar = _read_lidar(path, meta, transforms, frame_names)
    seq = Sequence(path=path, robot=str(robot or meta.get("robot") or "marv"), source=str(source), meta=meta,
                   frame_names=frame_names, stamps=np.array([fmt.str_to_stamp(n) for n in frame_names]),
                   cameras=cameras, camera_names=list(cameras), transforms=transforms, lidar_frame=lidar_frame,
                   T_base_lidar=T_base_lidar, has_clouds=has_clouds,
                   image_frames=frozenset(n for n in frame_names if n in any_image))
    # poses are stored as lidar poses; the sequence keeps base_link poses
    pose_file = path / "poses" / "lidar_poses.csv"
    if pose_file.exists():
        ps, T_wl = fmt.read_poses_csv(pose_file)
        if T_base_lidar is None:
            raise CalibrationError(f"{pose_file}: lidar poses need 'T_base_link__{lidar_frame or fmt.DEFAULT_LIDAR_FRAME}' in {tr_path}")
        seq.pose_stamps = ps
        seq.T_world_base = T_wl @ np.linalg.inv(T_base_lidar)
    ctrl_file = path / "controls" / "cmd_vel.csv"
    if ctrl_file.exists():
        seq.control_stamps, seq.controls = fmt.read_cmd_vel_csv(ctrl_file)
    seq.truth = _read_truth(path / "terrain")
    if validate:
        seq.validate(full=True)
    return seq


def _read_meta(path: Path) -> tuple[dict, str]:
    """``(meta.yaml contents, source)`` of a sequence folder; a real ROUGH folder without meta.yaml is
    recognised by its layout (source ``"real"``). Refuses a missing, incomplete or foreign folder."""
    if not path.is_dir():
        raise DataFormatError(f"sequence folder {path} does not exist")
    meta_path = path / "meta.yaml"
    if (path / fmt.WRITING_MARKER).exists() or (not meta_path.exists() and (path / "terrain").exists()):
        raise DataFormatError(f"{path} is an incomplete sequence: the writer did not close it (no meta.yaml)")
    if meta_path.exists():
        meta = fmt._read_yaml(meta_path) or {}
        if not isinstance(meta, dict):
            raise DataFormatError(f"{meta_path}: expected a mapping, got {type(meta).__name__}")
        return meta, meta.get("source", "synthetic")
    if is_sequence_dir(path):
        return {}, "real"
    raise DataFormatError(f"{path} is not a sequence folder: no meta.yaml and no ROUGH layout "
                          "(calibration/ with images/ or clouds/)")


def _images_per_camera(path: Path) -> dict[str, set]:
    """``{camera: {stamp names}}`` of the files ``images/<stamp>_<camera>.png``."""
    out: dict[str, set] = {}
    if (path / "images").is_dir():
        for p in (path / "images").glob("*.png"):
            m = fmt._IMAGE_RE.match(p.name)
            if m:
                out.setdefault(m.group(2), set()).add(m.group(1))
    return out


def _read_cameras(path: Path, meta: dict, transforms: dict, images_per_cam: dict) -> dict[str, CameraCalibration]:
    """Calibration of every camera that has images, in meta.yaml's order (then by name); each needs its
    ``calibration/cameras/<camera>.yaml`` and extrinsics."""
    cal_dir = path / "calibration"
    order = list(meta.get("cameras") or sorted(images_per_cam))
    order += [c for c in sorted(images_per_cam) if c not in order]
    cameras: dict[str, CameraCalibration] = {}
    for cam in order:
        if cam not in images_per_cam:
            continue
        cam_file = cal_dir / "cameras" / f"{cam}.yaml"
        if not cam_file.exists():
            example = sorted(images_per_cam[cam])[0]
            raise CalibrationError(f"{path}: images/{example}_{cam}.png has no camera calibration file {cam_file}")
        if cam not in transforms:
            raise CalibrationError(f"{cal_dir / 'transformations.yaml'}: missing extrinsics 'T_base_link__{cam}' "
                                   f"for camera {cam!r} (has {sorted(transforms)})")
        cameras[cam] = fmt.read_camera_info(cam_file, transforms[cam], name=cam)
    return cameras


def _check_images(path: Path, frame_names: list, camera_names: list, images_per_cam: dict) -> set:
    """The frames that have images. Frames with no image at all are lidar-only frames (``world generate
    --image-every k``); a frame with some cameras but not others is an error."""
    frame_set = set(frame_names)
    any_image = set().union(*images_per_cam.values()) if images_per_cam else set()
    for cam in camera_names:
        missing = sorted((frame_set & any_image) - images_per_cam[cam])
        if missing:
            raise DataFormatError(f"{path}: missing image file images/{missing[0]}_{cam}.png "
                                  f"({len(missing)} frame(s) lack camera {cam!r})")
    return any_image


def _read_lidar(path: Path, meta: dict, transforms: dict, frame_names: list):
    """``(has_clouds, lidar_frame, T_base_lidar or None)``; with clouds every frame needs one and the lidar
    needs its extrinsics."""
    cloud_names = {p.stem for p in (path / "clouds").glob("*.npz")} if (path / "clouds").is_dir() else set()
    has_clouds = bool(cloud_names)
    lidar_frame = meta.get("lidar_frame") or (fmt.DEFAULT_LIDAR_FRAME if fmt.DEFAULT_LIDAR_FRAME in transforms else None)
    if has_clouds:
        missing = sorted(set(frame_names) - cloud_names)
        if missing:
            raise DataFormatError(f"{path}: missing cloud file clouds/{missing[0]}.npz ({len(missing)} frame(s) without a scan)")
        if lidar_frame is None or lidar_frame not in transforms:
            tr_path = path / "calibration" / "transformations.yaml"
            raise CalibrationError(f"{tr_path}: missing lidar extrinsics 'T_base_link__{lidar_frame or fmt.DEFAULT_LIDAR_FRAME}' "
                                   f"(has {sorted(transforms)})")
    return has_clouds, lidar_frame, transforms.get(lidar_frame)


def _read_truth(tdir: Path) -> Truth | None:
    """The synthetic truth ``terrain/maps.npz`` + ``terrain/meta.yaml``, or None without maps."""
    if not (tdir / "maps.npz").exists():
        return None
    tmeta = fmt._read_yaml(tdir / "meta.yaml") if (tdir / "meta.yaml").exists() else None
    if not isinstance(tmeta, dict) or "resolution" not in tmeta:
        raise DataFormatError(f"{tdir / 'meta.yaml'}: missing or lacks 'resolution' for terrain/maps.npz")
    maps = fmt.read_npz(tdir / "maps.npz")
    shapes = {k: v.shape for k, v in maps.items()}
    first = next(iter(shapes.values()), None)
    if first is None or len(first) != 2 or first[0] != first[1] or any(s != first for s in shapes.values()):
        raise DataFormatError(f"{tdir / 'maps.npz'}: maps must all be square [S, S] of one size, got {shapes}")
    return Truth(maps, float(tmeta["resolution"]), tmeta.get("material_names"), tmeta.get("meta") or {})


def yaml_dump(x) -> str:
    return yaml.safe_dump(fmt._plain(x), sort_keys=False)
