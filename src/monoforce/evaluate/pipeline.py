"""The paper's evaluation end to end: sources -> tables I-III -> figures (Fig. 5, Fig. 6) -> report.

Used by ``monoforce evaluate`` (on existing data and checkpoints) and ``monoforce demo`` (which
first makes the data and the models, see :mod:`monoforce.evaluate.demo`).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..geometry import GridSpec
from ..utils.io import atomic_write_text
from .report import aggregate_seeds, metrics_json, write_tables
from .run import (
    EvalConfig, encoder_source, evaluate_sources, flat_ground_source, lidar_completion_source, lidar_interp_source,
    oracle_source, replay,
)


@dataclass
class Models:
    """What is evaluated. Any entry may be None (that row is left out)."""

    monoforce: object = None  # MonoForce trained with L_t + λ_g L_g
    lss_geom: object = None  # image model trained with L_g only (its H_g is used)
    monoforce_no_geom: object = None  # ablation: trained without L_g (its H_t is used)
    completion: object = None  # LidarCompletionNet
    robot: object = None  # monoforce.Robot; default: the monoforce model's


def build_sources(models: Models, grid: GridSpec, with_oracle: bool = True, robot=None) -> dict:
    """``{method: source}``: lidar rows, the image models given in ``models``, ``flat_ground``
    (needs a robot: ``robot`` or ``models.robot``) and, with truth maps, the oracle."""
    sources = {"lidar_interp": lidar_interp_source(grid)}
    if models.completion is not None:
        sources["lidar_completion"] = lidar_completion_source(models.completion, grid)
    if models.lss_geom is not None:
        sources["lss_geom"] = encoder_source(models.lss_geom, "geom")
    if models.monoforce is not None:
        sources["monoforce"] = encoder_source(models.monoforce, "terrain")
    if models.monoforce_no_geom is not None:
        sources["monoforce_no_geom"] = encoder_source(models.monoforce_no_geom, "terrain")
    robot = robot if robot is not None else models.robot
    if robot is not None:
        sources["flat_ground"] = flat_ground_source(robot, grid)
    if with_oracle:
        sources["oracle"] = oracle_source(grid)
    return sources


def image_size_of(models: Models):
    for m in (models.monoforce, models.lss_geom, models.monoforce_no_geom):
        if m is not None and getattr(m, "image_size", None):
            return tuple(m.image_size)
    return None


def evaluate_splits(splits: dict[str, list], models: Models, out_dir, grid: GridSpec = GridSpec(),
                    config: EvalConfig = EvalConfig(horizon=5.0), figures: bool = True, progress=None) -> dict:
    """Evaluate every source on every split; write per-sample records, figures; return summaries.

    Args:
        splits: ``{"rigid": [sequence dirs], "vegetation": [...]}``.
    Returns:
        ``{split: {method: summary}}``.
    """
    from ..data import MonoforceDataset

    out_dir = Path(out_dir)
    robot = models.robot or (models.monoforce.robot if models.monoforce is not None else None)
    if robot is None:
        raise ValueError("evaluate_splits needs a robot (Models.robot) or a monoforce model")
    image_size = image_size_of(models)
    results, all_records = {}, {}
    for split, paths in splits.items():
        ds = MonoforceDataset(paths, horizon=config.horizon or 10.0, grid=grid, image_size=image_size,
                              load_images=image_size is not None)
        has_truth = bool(getattr(ds[0], "has_truth", False)) if len(ds) else False
        sources = build_sources(models, grid, with_oracle=has_truth, robot=robot)
        summaries, records = evaluate_sources(ds, robot, sources, config, grid=grid, progress=progress)
        results[split] = summaries
        all_records[split] = records
        if figures and len(ds):
            qualitative_figure(ds, robot, sources, config, grid, out_dir / "figures" / f"qualitative_{split}.png",
                               records=records)
    atomic_write_text(out_dir / "per_sample.json", json.dumps(all_records, indent=1))
    return results


def _pick_sample(records, methods=("monoforce", "lidar_interp")) -> int:
    """The sample where MonoForce and the lidar baseline differ most (most instructive)."""
    by = {}
    for r in records:
        by.setdefault(r["index"], {})[r["method"]] = r["dx_m"]
    best, gap = None, -1.0
    for i, d in by.items():
        if all(m in d for m in methods):
            g = d[methods[1]] - d[methods[0]]
            if math.isfinite(g) and g > gap:
                best, gap = i, g
    return best if best is not None else next(iter(by), 0)


def qualitative_figure(ds, robot, sources: dict, config: EvalConfig, grid: GridSpec, path, records=None, index=None):
    """Fig. 5-like: front image with projected paths; per-source support maps with paths."""
    import matplotlib.pyplot as plt

    from ..data import collate_samples
    from ..viz.figures import plot_map, plot_paths, project_paths_on_image, save_figure

    i = index if index is not None else (_pick_sample(records) if records else 0)
    batch = collate_samples([ds[i]])
    valid = batch["traj_valid"][0]
    paths = {"recorded": batch["traj_x"][0][valid]}
    maps = {}
    for name, src in sources.items():
        terrain = src(batch)
        x, _, v = replay(robot, terrain, batch, config)
        paths[name] = x[0][v[0]]
        maps[name] = terrain.height[0]
    n = len(maps) + 1
    cols = min(n, 4)
    rows = (n + cols - 1) // cols
    fig = plt.figure(figsize=(4.2 * cols, 3.6 * rows))
    ax = fig.add_subplot(rows, cols, 1)
    if batch.get("images") is not None:
        names = batch["camera_names"][0]
        c = names.index("camera_front") if "camera_front" in names else 0
        cam_to_map = batch["base_to_map"][0].double() @ batch["cam_to_base"][0, c].double()
        project_paths_on_image(ax, batch["images"][0, c], paths, batch["intrinsics"][0, c], batch["distortion"][0, c],
                               cam_to_map)
        ax.set_title("front camera, projected trajectories", fontsize=9)
    else:
        ax.axis("off")
    lo = min(float(m.min()) for m in maps.values())
    hi = max(float(m.max()) for m in maps.values())
    for k, (name, m) in enumerate(maps.items()):
        a = fig.add_subplot(rows, cols, k + 2)
        plot_map(a, m, grid, f"{name}: support height", vmin=lo, vmax=hi)
        plot_paths(a, {"recorded": paths["recorded"], name: paths[name]})
    fig.suptitle(f"{Path(batch['sequence'][0]).name} frame {int(batch['frame_index'][0])}", fontsize=10)
    return save_figure(fig, path)
