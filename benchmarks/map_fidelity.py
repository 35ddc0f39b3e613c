"""How good must a terrain map be for the trajectory error to beat flat ground? (not a test)

Replays every test sample of the given synthetic splits (recorded start state and controls, 5 s, the
evaluation's physics) on degraded copies of the world's **true support** and reports the mean Δx of each
next to flat ground (the evaluation's baseline) and the truth itself:

* ``blur σ``: the true support smoothed by a Gaussian of σ m (what a map that is right at scales above
  ~2σ and blind below them gives);
* ``shrink α``: ``flat + α (truth − flat)``, the true relief at a fraction α of its amplitude (a map that
  is right in shape but too timid, which is what an image model trained with squared losses drifts to);
* vegetation splits also ``seen − grass``: the *visible* surface (grass and bush tops, what cameras and
  lidar see) minus, on each vegetated cell, the sample's median vegetation height of that cell's class
  (grass or bush), raw and smoothed by 1 m: an estimate of the support from the seen surface that is
  given the true vegetation mask, the classes and their median heights, so an upper bound of what a
  sensor that sees only the top of the vegetation can infer with one height per class (the world's
  grass height varies smoothly within a patch and is not visible from above).

The truth's stiffness, damping and friction are used throughout, so only the geometry differs.

    .venv/bin/python benchmarks/map_fidelity.py --rigid DEMO/seed0/world/rigid-test \\
        --vegetation DEMO/seed0/world/vegetation-test [--out map_fidelity.json]

Several ``--rigid`` / ``--vegetation`` folders are pooled sample-wise (their means are averaged per folder).
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch
import torch.nn.functional as F

from monoforce.data import MonoforceDataset
from monoforce.evaluate.run import (EvalConfig, evaluate_sources, flat_ground_height, flat_ground_source,
                                   truth_terrain)
from monoforce.geometry import GridSpec
from monoforce.physics import Robot
from monoforce.utils.io import atomic_write_text

VEGETATED_M = 0.05  # a cell is vegetated where the visible surface stands this far above the support


def gaussian_blur(h: torch.Tensor, sigma_m: float, resolution: float) -> torch.Tensor:
    """``h [B, S, S]`` m smoothed by a separable Gaussian of ``sigma_m`` m (edges replicated)."""
    if sigma_m <= 0:
        return h
    s = sigma_m / resolution
    r = int(math.ceil(3 * s))
    x = torch.arange(-r, r + 1, dtype=h.dtype)
    k = torch.exp(-0.5 * (x / s) ** 2)
    k = k / k.sum()
    hp = F.pad(h[:, None], (r, r, r, r), mode="replicate")
    hp = F.conv2d(F.conv2d(hp, k.view(1, 1, 1, -1)), k.view(1, 1, -1, 1))
    return hp[:, 0]


def degraded_truth(robot, grid, sigma: float = 0.0, alpha: float = 1.0):
    """Terrain source: ``flat + alpha (blur_sigma(support) - flat)`` with the truth's properties."""
    def source(batch):
        flat = flat_ground_height(robot, batch)[:, None, None]
        sup = batch["truth"]["support_height"].float()
        return truth_terrain(batch, grid, flat + alpha * (gaussian_blur(sup, sigma, grid.resolution) - flat))
    return source


def seen_minus_grass(grid, sigma: float = 0.0):
    """Terrain source: the visible surface minus, on vegetated cells, each sample's median vegetation
    height of that cell's material class (grass, bush: the truth's class map; one median per class)."""
    def source(batch):
        truth = batch["truth"]
        vis, sup = truth["visible_height"].float(), truth["support_height"].float()
        grass = vis - sup
        veg = grass > VEGETATED_M
        cls = truth["material"].long() if "material" in truth else torch.zeros_like(veg, dtype=torch.long)
        drop = torch.zeros_like(vis)
        for b in range(vis.shape[0]):
            for c in torch.unique(cls[b][veg[b]]).tolist():
                cells = veg[b] & (cls[b] == c)
                drop[b][cells] = grass[b][cells].median()
        return truth_terrain(batch, grid, gaussian_blur(vis - drop, sigma, grid.resolution))
    return source


def sources_for(split: str, robot, grid, sigmas, alphas) -> dict:
    src = {"flat_ground": flat_ground_source(robot, grid), "truth": degraded_truth(robot, grid)}
    for s in sigmas:
        src[f"blur {s:g} m"] = degraded_truth(robot, grid, sigma=s)
    for a in alphas:
        src[f"shrink {a:g}"] = degraded_truth(robot, grid, alpha=a)
    if split == "vegetation":
        src["seen - grass"] = seen_minus_grass(grid)
        src["seen - grass, blur 1 m"] = seen_minus_grass(grid, sigma=1.0)
    return src


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rigid", action="append", default=[], help="a rigid test split folder (repeatable)")
    ap.add_argument("--vegetation", action="append", default=[], help="a vegetation test split folder (repeatable)")
    ap.add_argument("--robot", default="marv")
    ap.add_argument("--horizon", type=float, default=5.0, help="s of recorded future replayed")
    ap.add_argument("--sigmas", default="0.25,0.5,1,2", help="blur widths, m")
    ap.add_argument("--alphas", default="0.75,0.5,0.25", help="relief fractions")
    ap.add_argument("--resolution", type=float, default=0.1)
    ap.add_argument("--grid-size", type=int, default=128)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="also write the table as JSON here")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if not (a.rigid or a.vegetation):
        ap.error("give at least one --rigid or --vegetation folder")
    robot, grid = Robot.preset(a.robot), GridSpec(a.resolution, a.grid_size)
    sigmas = [float(s) for s in a.sigmas.split(",") if s]
    alphas = [float(s) for s in a.alphas.split(",") if s]
    table = {}
    for split, folders in (("rigid", a.rigid), ("vegetation", a.vegetation)):
        per_folder = {}
        for folder in folders:
            ds = MonoforceDataset([Path(folder)], horizon=a.horizon, grid=grid, load_images=False)
            if not len(ds) or not getattr(ds[0], "has_truth", False):
                raise SystemExit(f"{folder}: no samples with synthetic truth maps (this needs a synthetic split)")
            summ, _ = evaluate_sources(ds, robot, sources_for(split, robot, grid, sigmas, alphas),
                                       EvalConfig(horizon=a.horizon), grid)
            for name, s in summ.items():
                per_folder.setdefault(name, []).append((s["dx_m"], s["flip_rate"]))
        if per_folder:
            table[split] = {name: {"dx_m": sum(d for d, _ in v) / len(v), "flip_rate": sum(f for _, f in v) / len(v)}
                            for name, v in per_folder.items()}
    for split, rows in table.items():
        flat = rows["flat_ground"]["dx_m"]
        print(f"\n{split} ({len(a.rigid if split == 'rigid' else a.vegetation)} folder(s))\n")
        print("| map | Δx [m] | / flat ground | flip rate |\n|---|---|---|---|")
        for name, r in rows.items():
            print(f"| {name} | {r['dx_m']:.3f} | {r['dx_m'] / flat:.2f}x | {r['flip_rate']:.2f} |")
    if a.out is not None:
        atomic_write_text(a.out, json.dumps(table, indent=1))


if __name__ == "__main__":
    main()
