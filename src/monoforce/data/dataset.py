"""The torch Dataset of :class:`Sample` s (one per frame of each sequence) and its collate function.

Frames (see ``docs/DESIGN.md``): base_link x forward, y left, z up; the **map frame** of a sample is
base_link at the frame time with roll and pitch removed (yaw kept): ``base_to_map = T_map_base``
is a pure rotation (roll/pitch), and ``T_world_map = T_world_base @ inv(base_to_map)`` is a yaw
rotation plus the base position.
"""
from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import CalibrationError, DataFormatError
from ..geometry import GridSpec
from ..utils.io import atomic_save_torch
from .heightmap import HeightmapConfig, cloud_to_map, heightmap_from_config
from .sequence import Sequence, find_sequences, is_sequence_dir, load_sequence


@dataclass
class Sample:
    """One frame. Tensors are float32 unless said; map frame unless said. ``None`` = not available.

    images [C,3,H,W] 0..1 RGB; camera_names [C]; intrinsics [C,3,3] px (for the returned image size);
    distortion [C,5] plumb_bob; cam_to_base [C,4,4] (optical -> base_link); base_to_map [4,4]
    (roll/pitch only; identity when the pose is unknown, has_pose False); T_world_map [4,4] float64
    (None when the pose is unknown); cloud [P,3] m base_link; hm_geom [H,W] m, hm_geom_mask [H,W] bool;
    traj_t [T] s from 0 (the frame time), traj_x [T,3] m, traj_R [T,3,3] (body -> map);
    controls [Tc,2] (v m/s, w rad/s) at control_t [Tc] s relative to the frame time;
    hm_terrain [H,W] m, hm_terrain_mask [H,W] bool, terrain_labels {name: [H,W] or scalar};
    truth {name: [H,W]} true maps on this sample's grid (heights relative to base_link, m),
    with truth["valid"] [H,W] bool (inside the true map).
    """

    robot: str
    sequence: str
    stamp: float
    stamp_name: str
    frame_index: int
    camera_names: list
    intrinsics: torch.Tensor
    distortion: torch.Tensor
    cam_to_base: torch.Tensor
    image_hw: tuple
    base_to_map: torch.Tensor
    has_pose: bool
    images: torch.Tensor | None = None
    T_world_map: torch.Tensor | None = None
    cloud: torch.Tensor | None = None
    hm_geom: torch.Tensor | None = None
    hm_geom_mask: torch.Tensor | None = None
    traj_t: torch.Tensor | None = None
    traj_x: torch.Tensor | None = None
    traj_R: torch.Tensor | None = None
    has_trajectory: bool = False
    controls: torch.Tensor | None = None
    control_t: torch.Tensor | None = None
    has_controls: bool = False
    hm_terrain: torch.Tensor | None = None
    hm_terrain_mask: torch.Tensor | None = None
    terrain_labels: dict | None = None
    has_labels: bool = False
    truth: dict | None = None
    truth_material_names: list | None = None
    has_truth: bool = False


#: s: the last command before a frame is "in effect" at the frame time if it is at most this old
#: (velocity controllers time out stale cmd_vel after about this long)
CONTROL_HOLD_S = 1.0


def roll_pitch_matrix(R_world_base: np.ndarray) -> np.ndarray:
    """``base_to_map`` rotation ``[3,3]``: ``R_map_base = R_yaw^T R_world_base`` with ``R_yaw`` the heading
    (the body x axis projected on the horizontal plane)."""
    fx = R_world_base[:, 0]
    yaw = np.arctan2(fx[1], fx[0])
    c, s = np.cos(yaw), np.sin(yaw)
    R_yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R_yaw.T @ R_world_base


def _as_hw(image_size):
    if image_size is None:
        return None
    try:
        h, w = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise DataFormatError(f"image_size must be (height, width) px, got {image_size!r}") from None
    if h <= 0 or w <= 0:
        raise DataFormatError(f"image_size must be positive (height, width) px, got {image_size!r}")
    return h, w


class MonoforceDataset(torch.utils.data.Dataset):
    """Samples of one or more sequences (synthetic or real ROUGH), one per frame.

    Args:
        sequence_paths: a sequence folder, a folder of sequence folders, or a list of either.
        horizon: s, future trajectory and controls window after the frame time.
        grid: map grid of hm_geom, labels and truth.
        image_size: ``(height, width)`` px to resize images to (intrinsics updated); None keeps them.
        cameras: camera names (subset and order); None = all cameras of each sequence.
        load_images: False skips image decoding (calibration is still returned).
        robot: robot name for sequences without meta.yaml (real ROUGH); default "marv".
        heightmap: :class:`HeightmapConfig` for hm_geom; None skips the lidar heightmap.
        cache_dir: folder for cached lidar heightmaps (torch files keyed by sequence, frame, grid, config).
        dtype: float dtype of returned tensors.
        num_threads: torch intra-op threads while building a sample (restored afterwards); None leaves
            them alone. Default 1: per-sample work is on ~1e5 elements, where threads only add overhead,
            and on an oversubscribed CPU they made it ~100x slower (measured: 170 ms vs 1.7 ms per op).
        frames_with_images_only: keep only frames whose images exist for every used camera (the world
            generator may render every k-th frame); the trainer sets it.
    """

    def __init__(self, sequence_paths, horizon: float = 10.0, grid: GridSpec = GridSpec(), image_size=None,
                 cameras=None, load_images: bool = True, robot: str | None = None,
                 heightmap: HeightmapConfig | None = HeightmapConfig(), cache_dir=None, dtype=torch.float32,
                 num_threads: int | None = 1, frames_with_images_only: bool = False):
        if isinstance(sequence_paths, (str, Path, Sequence)):
            sequence_paths = [sequence_paths]
        if not horizon > 0:
            raise DataFormatError(f"horizon must be > 0 s, got {horizon}")
        paths = []
        for p in sequence_paths:  # a root folder of sequences expands to its sequences
            if isinstance(p, Sequence) or is_sequence_dir(p) or not Path(p).is_dir():
                paths.append(p)
            else:
                paths += find_sequences(p) or [p]
        self.sequences = [p if isinstance(p, Sequence) else load_sequence(p, robot=robot) for p in paths]
        if not self.sequences:
            raise DataFormatError("sequence_paths is empty")
        self.horizon, self.grid = float(horizon), grid
        self.image_size = _as_hw(image_size)
        self.cameras = list(cameras) if cameras is not None else None
        self.load_images, self.heightmap, self.dtype = load_images, heightmap, dtype
        self.num_threads = num_threads
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        for seq in self.sequences:
            if self.cameras is not None:
                missing = [c for c in self.cameras if c not in seq.cameras]
                if missing:
                    raise CalibrationError(f"{seq.path}: cameras {missing} not in this sequence (has {seq.camera_names})")
        self.index = [(s, k) for s, seq in enumerate(self.sequences) for k in range(len(seq))]
        if frames_with_images_only:
            self.index = [(s, k) for s, k in self.index
                          if all(self.sequences[s].image_path(k, c).is_file()
                                 for c in (self.cameras or self.sequences[s].camera_names))]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, idx: int) -> Sample:
        s, k = self.index[idx]
        if self.num_threads is None:
            return make_sample(self.sequences[s], k, self)
        before = torch.get_num_threads()
        torch.set_num_threads(self.num_threads)
        try:
            return make_sample(self.sequences[s], k, self)
        finally:
            torch.set_num_threads(before)

    # --------------------------------------------------------------------- heightmap cache
    def _hm_cache_path(self, seq: Sequence, k: int) -> Path | None:
        if self.cache_dir is None:
            return None
        key = hashlib.sha1(f"{seq.path.resolve()}|{self.grid}|{self.heightmap}".encode()).hexdigest()[:16]
        return self.cache_dir / key / f"{seq.frame_names[k]}.pt"


def _read_hm_cache(path: Path, grid: GridSpec) -> dict | None:
    """A cached lidar heightmap ``{"height", "mask"}``, or None (with a warning naming the file) when the
    file is damaged or does not match the grid: the caller then rebuilds it."""
    from ..utils.torchfile import load_torch_file

    try:
        d = load_torch_file(path, "heightmap cache file")
        shape = (grid.size, grid.size)
        if not (isinstance(d, dict) and isinstance(d.get("height"), torch.Tensor) and isinstance(d.get("mask"), torch.Tensor)
                and tuple(d["height"].shape) == shape and tuple(d["mask"].shape) == shape):
            raise DataFormatError(f"heightmap cache file {str(path)!r} does not hold height and mask {list(shape)}")
    except DataFormatError as exc:
        warnings.warn(f"{exc}; rebuilding it from the point cloud", RuntimeWarning, stacklevel=3)
        return None
    return d


def make_sample(seq: Sequence, k: int, ds: MonoforceDataset) -> Sample:
    """Build the :class:`Sample` of frame ``k`` of ``seq`` with the settings of ``ds``."""
    dt = ds.dtype
    stamp = float(seq.stamps[k])
    cams = ds.cameras or seq.camera_names
    cals = [seq.cameras[c] for c in cams]
    if ds.image_size is not None:
        cals = [c.resized(ds.image_size[1], ds.image_size[0]) for c in cals]
    image_hw = (cals[0].height, cals[0].width) if cals else (0, 0)
    images = None
    if ds.load_images and cams and seq.has_images(k):
        imgs = seq.load_images(k, cams, ds.image_size)
        images = torch.from_numpy(imgs).permute(0, 3, 1, 2).to(dt) / 255.0
        image_hw = tuple(images.shape[-2:])
    T_wb, has_pose, base_to_map, T_world_map = _map_frame(seq, stamp)
    sample = Sample(
        robot=seq.robot, sequence=str(seq.path), stamp=stamp, stamp_name=seq.frame_names[k], frame_index=k,
        camera_names=list(cams),
        intrinsics=torch.tensor(np.stack([c.K for c in cals]) if cals else np.zeros((0, 3, 3)), dtype=dt),
        distortion=torch.tensor(np.stack([c.dist for c in cals]) if cals else np.zeros((0, 5)), dtype=dt),
        cam_to_base=torch.tensor(np.stack([c.T_base_camera for c in cals]) if cals else np.zeros((0, 4, 4)), dtype=dt),
        image_hw=image_hw, base_to_map=torch.tensor(base_to_map, dtype=dt), has_pose=has_pose, images=images,
        T_world_map=None if T_world_map is None else torch.tensor(T_world_map, dtype=torch.float64),
    )
    if seq.has_clouds:
        _add_cloud_and_heightmap(sample, seq, k, ds)
    if has_pose and seq.pose_stamps is not None:
        _add_trajectory(sample, seq, stamp, T_wb, T_world_map, ds.horizon, dt)
    if seq.controls is not None and len(seq.control_stamps):
        _add_controls(sample, seq, stamp, ds.horizon, dt)
    _add_labels(sample, seq, k, ds.grid, dt)
    if seq.truth is not None and has_pose:  # synthetic truth resampled onto this sample's grid
        sample.truth = resample_truth(seq.truth, T_world_map, ds.grid, dt)
        sample.truth_material_names = seq.truth.material_names
        sample.has_truth = True
    return sample


def _map_frame(seq: Sequence, stamp: float):
    """``(T_world_base [1, 4, 4], has_pose, base_to_map [4, 4], T_world_map [4, 4] or None)`` at ``stamp``:
    the map frame is base_link without its roll and pitch (identity without a pose)."""
    T_wb, valid = seq.pose_at([stamp])
    if not bool(valid[0]):
        return T_wb, False, np.eye(4), None
    base_to_map = np.eye(4)
    base_to_map[:3, :3] = roll_pitch_matrix(T_wb[0, :3, :3])
    return T_wb, True, base_to_map, T_wb[0] @ np.linalg.inv(base_to_map)


def _add_cloud_and_heightmap(sample: Sample, seq: Sequence, k: int, ds: MonoforceDataset) -> None:
    """The frame's cloud (base_link) and, with ``ds.heightmap``, its lidar heightmap (from the cache
    when one is valid, else built and cached)."""
    dt, grid = ds.dtype, ds.grid
    cloud = torch.from_numpy(seq.cloud_base(k)).to(dt)
    sample.cloud = cloud
    if ds.heightmap is None:
        return
    cache = ds._hm_cache_path(seq, k)
    d = _read_hm_cache(cache, grid) if cache is not None and cache.exists() else None
    if d is not None:
        sample.hm_geom, sample.hm_geom_mask = d["height"].to(dt), d["mask"]
        return
    b2m = sample.base_to_map.to(torch.float32)
    origin = torch.tensor(seq.T_base_lidar[:3, 3], dtype=torch.float32) @ b2m[:3, :3].T
    h, m = heightmap_from_config(cloud_to_map(cloud.float(), b2m), grid, ds.heightmap, b2m, origin)
    sample.hm_geom, sample.hm_geom_mask = h.to(dt), m
    if cache is not None:
        atomic_save_torch({"height": h, "mask": m}, cache)


def _add_trajectory(sample: Sample, seq: Sequence, stamp: float, T_wb, T_world_map, horizon: float, dt) -> None:
    """The future trajectory in the map frame: the pose at t = 0 (interpolated) and the recorded poses in
    ``(0, horizon]``."""
    ps = seq.pose_stamps
    sel = (ps > stamp + 1e-6) & (ps <= stamp + horizon + 1e-9)
    t = np.concatenate([[0.0], ps[sel] - stamp])
    T = np.concatenate([T_wb, seq.T_world_base[sel]])
    T_m = np.linalg.inv(T_world_map) @ T
    sample.traj_t = torch.tensor(t, dtype=dt)
    sample.traj_x = torch.tensor(T_m[:, :3, 3], dtype=dt)
    sample.traj_R = torch.tensor(T_m[:, :3, :3], dtype=dt)
    sample.has_trajectory = len(t) >= 2


def _add_controls(sample: Sample, seq: Sequence, stamp: float, horizon: float, dt) -> None:
    """The commands in the window; the command in effect at t = 0 (the last one before it, at most
    CONTROL_HOLD_S old, when the recording continues into the window) has ``control_t < 0``."""
    cs = seq.control_stamps
    sel = (cs >= stamp - 1e-9) & (cs <= stamp + horizon + 1e-9)
    before = np.nonzero((cs < stamp - 1e-9) & (cs >= stamp - CONTROL_HOLD_S))[0]
    if len(before) and sel.any():
        sel[before[-1]] = True
    if sel.any():
        sample.controls = torch.tensor(seq.controls[sel], dtype=dt)
        sample.control_t = torch.tensor(cs[sel] - stamp, dtype=dt)
        sample.has_controls = True


def _add_labels(sample: Sample, seq: Sequence, k: int, grid: GridSpec, dt) -> None:
    """The frame's terrain label (``labels/<stamp>.npz``), if any; its grid must be the dataset's."""
    lab = seq.load_label(k)
    if lab is None:
        return
    res = float(lab.get("grid_resolution", grid.resolution))
    size = int(lab.get("grid_size", lab["height"].shape[-1]))
    if abs(res - grid.resolution) > 1e-6 * grid.resolution or size != grid.size or lab["height"].shape != (grid.size, grid.size):
        raise DataFormatError(f"{seq.label_path(k)}: label grid {size} x {res} m (height {list(lab['height'].shape)}) "
                              f"does not match the dataset grid {grid.size} x {grid.resolution} m")
    sample.hm_terrain = torch.tensor(lab["height"], dtype=dt)
    sample.hm_terrain_mask = torch.tensor(lab["mask"]).bool()
    sample.terrain_labels = {kk: (torch.tensor(v, dtype=dt) if v.ndim == 2 else
                                  (v.item() if v.ndim == 0 else torch.tensor(v)))
                             for kk, v in lab.items() if kk not in ("height", "mask")}
    sample.has_labels = True


def resample_truth(truth, T_world_map: np.ndarray, grid: GridSpec, dtype=torch.float32) -> dict:
    """World-frame truth maps -> this sample's map-frame grid ``[H, W]``.

    Bilinear for continuous maps, nearest for ``material`` (and integer maps); maps whose name contains
    ``height`` become heights relative to the map-frame origin (world z minus base z). ``valid`` marks cells
    inside the true map; outside, values are edge-replicated (border) and must not be used.
    """
    xm, ym = grid.meshgrid(dtype=torch.float64)
    Tw = torch.as_tensor(T_world_map, dtype=torch.float64)
    xw = Tw[0, 0] * xm + Tw[0, 1] * ym + Tw[0, 3]
    yw = Tw[1, 0] * xm + Tw[1, 1] * ym + Tw[1, 3]
    tgrid = GridSpec(resolution=truth.resolution, size=truth.size)
    fi, fj = tgrid.xy_to_ij(xw, yw)
    S = truth.size
    # grid_sample (align_corners=True): last grid coordinate indexes the input's last dim (j), first index (i) is the other
    norm = torch.stack([2 * fj / (S - 1) - 1, 2 * fi / (S - 1) - 1], -1)[None].float()
    out = {}
    for name, m in truth.maps.items():
        a = torch.as_tensor(np.asarray(m))
        nearest = name == "material" or not a.is_floating_point()
        v = F.grid_sample(a.float()[None, None], norm, mode="nearest" if nearest else "bilinear",
                          padding_mode="border", align_corners=True)[0, 0]
        if nearest:
            out[name] = v.round().long()
        else:
            v = v.double()
            if "height" in name:
                v = v - Tw[2, 3]
            out[name] = v.to(dtype)
    out["valid"] = tgrid.contains(xw, yw)
    return out


# ------------------------------------------------------------------------- collate
def collate_samples(samples: list) -> dict:
    """Batch samples into a dict of tensors ``[B, ...]``.

    Fixed-size fields are stacked; the future trajectory and controls are padded to the longest in the
    batch with masks ``traj_valid [B, T]`` and ``control_valid [B, Tc]`` (padded entries are x = 0,
    R = I, t = 0: meaningless, never use them unmasked). Optional maps (hm_geom, hm_terrain, truth maps,
    label maps) are stacked with zeros where a sample lacks them and flags ``has_* [B]``. ``cloud`` is a
    list of ``[P_b, 3]``; names and strings are lists.
    """
    if not samples:
        raise DataFormatError("collate_samples: empty list")
    B = len(samples)
    s0 = samples[0]
    dt = s0.intrinsics.dtype
    out = {"robot": [s.robot for s in samples], "sequence": [s.sequence for s in samples],
           "stamp": torch.tensor([s.stamp for s in samples], dtype=torch.float64),
           "stamp_name": [s.stamp_name for s in samples], "frame_index": torch.tensor([s.frame_index for s in samples]),
           "camera_names": [s.camera_names for s in samples], "cloud": [s.cloud for s in samples],
           "image_hw": [s.image_hw for s in samples]}
    for name in ("intrinsics", "distortion", "cam_to_base", "base_to_map"):
        shapes = {tuple(getattr(s, name).shape) for s in samples}
        if len(shapes) > 1:
            raise DataFormatError(f"collate_samples: {name} shapes differ across the batch {sorted(shapes)} "
                                  "(different camera sets: pass cameras=[...] to the dataset)")
        out[name] = torch.stack([getattr(s, name) for s in samples])
    for flag in ("has_pose", "has_trajectory", "has_controls", "has_labels", "has_truth"):
        out[flag] = torch.tensor([bool(getattr(s, flag)) for s in samples])
    if all(s.images is not None for s in samples):
        shapes = {tuple(s.images.shape) for s in samples}
        if len(shapes) > 1:
            raise DataFormatError(f"collate_samples: image tensors differ {sorted(shapes)}; pass image_size=(H, W)")
        out["images"] = torch.stack([s.images for s in samples])
    else:
        out["images"] = None
    out["T_world_map"] = torch.stack([s.T_world_map if s.T_world_map is not None else torch.eye(4, dtype=torch.float64)
                                      for s in samples])

    def stack_maps(getter, like_shape, dtype):
        return torch.stack([getter(s) if getter(s) is not None else torch.zeros(like_shape, dtype=dtype) for s in samples])

    ref = next((s.hm_geom for s in samples if s.hm_geom is not None), None)
    HW = tuple(ref.shape) if ref is not None else None
    if HW is None:
        ref = next((s.hm_terrain for s in samples if s.hm_terrain is not None), None)
        HW = tuple(ref.shape) if ref is not None else None
    if HW is not None:
        out["hm_geom"] = stack_maps(lambda s: s.hm_geom, HW, dt)
        out["hm_geom_mask"] = stack_maps(lambda s: s.hm_geom_mask, HW, torch.bool)
        out["hm_terrain"] = stack_maps(lambda s: s.hm_terrain, HW, dt)
        out["hm_terrain_mask"] = stack_maps(lambda s: s.hm_terrain_mask, HW, torch.bool)
        keys = sorted({k for s in samples if s.terrain_labels for k, v in s.terrain_labels.items()
                       if isinstance(v, torch.Tensor) and v.dim() == 2})
        out["terrain_labels"] = {k: stack_maps(lambda s, k=k: (s.terrain_labels or {}).get(k), HW, dt) for k in keys}
        tkeys = sorted({k for s in samples if s.truth for k in s.truth})
        truth = {}
        for k in tkeys:
            like = next(s.truth[k] for s in samples if s.truth and k in s.truth)
            truth[k] = stack_maps(lambda s, k=k: (s.truth or {}).get(k), tuple(like.shape), like.dtype)
        out["truth"] = truth
    # --- padded sequences
    T = max([len(s.traj_t) for s in samples if s.traj_t is not None], default=0)
    out["traj_t"] = torch.zeros(B, T, dtype=dt)
    out["traj_x"] = torch.zeros(B, T, 3, dtype=dt)
    out["traj_R"] = torch.eye(3, dtype=dt).repeat(B, T, 1, 1)
    out["traj_valid"] = torch.zeros(B, T, dtype=torch.bool)
    Tc = max([len(s.control_t) for s in samples if s.control_t is not None], default=0)
    out["controls"] = torch.zeros(B, Tc, 2, dtype=dt)
    out["control_t"] = torch.zeros(B, Tc, dtype=dt)
    out["control_valid"] = torch.zeros(B, Tc, dtype=torch.bool)
    for b, s in enumerate(samples):
        if s.traj_t is not None:
            n = len(s.traj_t)
            out["traj_t"][b, :n], out["traj_x"][b, :n], out["traj_R"][b, :n] = s.traj_t, s.traj_x, s.traj_R
            out["traj_valid"][b, :n] = True
        if s.control_t is not None:
            n = len(s.control_t)
            out["controls"][b, :n], out["control_t"][b, :n] = s.controls, s.control_t
            out["control_valid"][b, :n] = True
    return out


SAMPLE_FIELDS = [f.name for f in fields(Sample)]
