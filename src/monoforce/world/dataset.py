"""Synthetic sequences on disk (ROUGH layout) through :class:`monoforce.data.format.SequenceWriter`."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ..errors import ConfigError
from .driving import DriveConfig, drive
from .materials import MATERIALS
from .sensors import CameraRig, LidarConfig, RenderConfig, default_rig, lidar_scan, render_cameras
from .terrain import SCENES, World, make_world

#: first stamp of sequence k is STAMP0 + 1000 k s (plausible epoch seconds, distinct per sequence)
STAMP0 = 1_700_000_000.0


def generate_sequence(path, world: World, seed: int = 0, frames: int = 100, robot: str = "marv",
                      rig: CameraRig | None = None, lidar: LidarConfig | None = None,
                      duration: float | None = None, image_every: int = 1, drive_config: DriveConfig | None = None,
                      render_config: RenderConfig | None = None, stamp0: int = int(STAMP0), progress=None,
                      meta: dict | None = None) -> Path:
    """Drive through ``world`` and write one sequence folder at ``path``.

    Args:
        frames: sensor frames (images + scan) at 10 Hz from the start.
        duration: s of driving; default ``frames / 10 + 5`` (poses and controls are recorded over
            the whole drive, so the last frames have a future trajectory too). At least ``frames / 10``.
        image_every: render camera images only every k-th frame (scans are written every frame).
        progress: optional tqdm bar, advanced once per frame.
    """
    from ..data.format import SequenceWriter

    rig = rig or default_rig()
    lidar = lidar or LidarConfig()
    dcfg = drive_config or DriveConfig()
    frames = int(frames)
    if frames < 1:
        raise ConfigError(f"frames must be >= 1, got {frames}")
    if int(image_every) < 1:
        raise ConfigError(f"image_every must be >= 1, got {image_every}")
    dur = frames / dcfg.rate + 5.0 if duration is None else max(float(duration), frames / dcfg.rate)
    d = drive(world, robot, seed=seed, duration=dur, config=dcfg)
    stamps = stamp0 + d.stamps
    meta_all = {"scene": world.scene, "world_seed": world.seed, "drive_seed": int(seed),
                "difficulty": world.difficulty, "generator": "monoforce.world", "drive": d.info,
                "dt": dcfg.dt, "image_every": int(image_every),
                "lidar": {"beams": lidar.beams, "azimuths": lidar.azimuths, "vfov": list(lidar.vfov),
                          "range_noise": lidar.range_noise},
                "pose_noise": {"drift_rate": dcfg.drift_rate, "jitter": list(dcfg.jitter)}, **(meta or {})}
    w = SequenceWriter(path, robot=robot if isinstance(robot, str) else "custom", source="synthetic",
                       cameras=rig.calibrations(), T_base_lidar=rig.T_base_lidar.double().numpy(), meta=meta_all,
                       overwrite=True)
    for k in range(frames):
        T = torch.as_tensor(d.T_world_base_true[k], dtype=torch.float32)
        images = render_cameras(world, T, rig, render_config, seed=int(seed) * 100003 + k) if k % image_every == 0 else None
        cloud = lidar_scan(world, T, rig.T_base_lidar, lidar, seed=int(seed) * 100019 + k)
        ns = int(round(d.stamps[k] * 1e9))  # exact names: float64 cannot hold epoch nanoseconds
        w.add_frame(f"{int(stamp0) + ns // 1_000_000_000}_{ns % 1_000_000_000:09d}", images=images, cloud=cloud)
        if progress is not None:
            progress.update(1)
    w.write_base_poses(stamps, d.T_world_base)
    w.write_controls(stamps, d.controls[:, 0], d.controls[:, 1])
    w.write_truth(world.maps(), world.resolution, list(world.material_names),
                  meta={"scene": world.scene, "seed": world.seed, "difficulty": world.difficulty,
                        "vegetation_layer": {m.name: {"stiffness": m.vegetation_stiffness, "drag": m.vegetation_drag}
                                             for m in MATERIALS if m.deformable},
                        "true_poses_T_world_base": d.T_world_base_true[:, :3, :].reshape(len(stamps), 12).tolist()})
    w.close()
    return Path(path)


def generate_dataset(out_dir, sequences: int = 2, scene: str = "mixed", seed: int = 0, frames: int = 100,
                     robot: str = "marv", image_size=(256, 416), progress: bool = True, difficulty: float = 0.5,
                     duration: float | None = None, image_every: int = 1, world_size: int = 512,
                     resolution: float = 0.1, support_mesh=None, lidar: LidarConfig | None = None,
                     drive_config: DriveConfig | None = None, render_config: RenderConfig | None = None,
                     scene_config=None) -> list:
    """Generate ``sequences`` synthetic sequences under ``out_dir`` (one folder each), one world per sequence.

    Sequence ``k`` uses world seed ``1000 seed + k`` and drive seed ``1000 seed + k`` (same arguments,
    same dataset). Folders are named ``<scene>_s<seed>_<k:03d>``.

    Args:
        scene: ``rigid`` | ``vegetation`` | ``mixed``. difficulty: 0..1.
        frames: sensor frames per sequence (10 Hz). duration: s of driving (default frames/10 + 5).
        image_size: (H, W) px of every camera (the MARV intrinsics are scaled to it).
        image_every: render images only every k-th frame.
        world_size, resolution: world grid (cells, m); default 512 x 0.1 m = 51.2 m.
        support_mesh: optional OBJ to use as the rigid ground shape.
        scene_config: a :class:`monoforce.world.terrain.SceneConfig` replacing the scene's defaults.

    Returns:
        list of sequence folders.
    """
    if scene not in SCENES:
        raise ConfigError(f"scene must be one of {SCENES}, got {scene!r}")
    if int(sequences) < 1:
        raise ConfigError(f"sequences must be >= 1, got {sequences}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rig = default_rig(tuple(int(s) for s in image_size))
    dcfg = drive_config or DriveConfig()
    if world_size * resolution < 2 * dcfg.start_margin + 4:
        dcfg = replace(dcfg, start_margin=max(world_size * resolution / 4, 1.0))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=int(sequences) * int(frames), desc=f"world {scene}", unit="frame")
    paths = []
    try:
        for k in range(int(sequences)):
            s = 1000 * int(seed) + k
            world = make_world(scene, seed=s, difficulty=difficulty, size=world_size, resolution=resolution,
                               support_mesh=support_mesh, config=scene_config)
            p = out_dir / f"{scene}_s{seed}_{k:03d}"
            paths.append(generate_sequence(p, world, seed=s, frames=frames, robot=robot, rig=rig, lidar=lidar,
                                           duration=duration, image_every=image_every, drive_config=dcfg,
                                           render_config=render_config, stamp0=int(STAMP0) + 1000 * k, progress=bar,
                                           meta={"support_mesh": str(support_mesh) if support_mesh else None}))
    finally:
        if bar is not None:
            bar.close()
    return paths
