"""How often is "the ground is flat" wrong on the synthetic test splits?

Generates test splits like ``monoforce demo``'s (96x160 images, 4 cameras) and replays every sample
through the same physics on ``flat_ground`` (a plane at the robot's level), the lidar heightmap and
the true support (oracle). Prints, per split, the share of samples where flat ground is more than
0.2 m off (mean Δx of the sample) — the samples where seeing the terrain matters — and the Δx of
each source::

    .venv/bin/python benchmarks/world_flatness.py --sequences 4 --frames 10 --seeds 0,1
    .venv/bin/python benchmarks/world_flatness.py --preset previous   # the worlds and drives before the change
    .venv/bin/python benchmarks/world_flatness.py --min-rise 0.3        # drives that meet relief (DriveConfig.min_rise)

``--preset previous`` rebuilds the earlier scene settings (no terraces, 6 % slopes, fewer rocks/logs/ditches,
obstacles always replace the grass) and drives (aimed at an obstacle 3-10 m away with probability 0.5).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

PREVIOUS_SCENES = {
    "rigid": dict(rock_density=1.0, log_density=0.15, ditches=2, slope=0.06, step_density=0.0,
                  hidden_obstacles=False),
    "vegetation": dict(mud_cover=0.05, rock_density=0.15, log_density=0.06, ditches=1, slope=0.06, step_density=0.0,
                       hidden_obstacles=False, hill_amplitude=0.5),
}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=("current", "previous"), default="current")
    ap.add_argument("--sequences", type=int, default=4)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--horizon", type=float, default=5.0)
    ap.add_argument("--work", default="runs/world_flatness")
    ap.add_argument("--scenes", default="rigid,vegetation")
    ap.add_argument("--min-rise", type=float, default=0.0, help="DriveConfig.min_rise, m")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()

    import torch

    from monoforce.evaluate.pipeline import Models, evaluate_splits
    from monoforce.evaluate.run import EvalConfig
    from monoforce.physics import Robot
    from monoforce.world import generate_dataset
    from monoforce.world.driving import DriveConfig
    from monoforce.world.terrain import SCENE_CONFIGS

    torch.set_num_threads(1)
    robot = Robot.preset("marv")
    out = {}
    for seed in [int(s) for s in a.seeds.split(",")]:
        splits = {}
        t0 = time.perf_counter()
        run_dir = Path(a.work) / f"{a.preset}-rise{a.min_rise:g}" / f"seed{seed}"
        for k, scene in enumerate(("rigid", "vegetation")):
            if scene not in a.scenes.split(","):
                continue
            d = run_dir / scene
            scfg, dcfg = None, DriveConfig(min_rise=a.min_rise)
            if a.preset == "previous":
                scfg = dataclasses.replace(SCENE_CONFIGS[scene], **PREVIOUS_SCENES[scene])
                dcfg = DriveConfig(aim_probability=0.5, aim_distance=(3.0, 10.0), aim_weights=(), min_rise=a.min_rise)
            if not d.exists():
                generate_dataset(d, sequences=a.sequences, scene=scene, seed=1000 * seed + 100 * k + 10, frames=a.frames,
                                 image_size=(96, 160), duration=a.frames / 10 + a.horizon + 1.0, progress=False,
                                 scene_config=scfg, drive_config=dcfg)
            splits[scene] = sorted(p for p in d.iterdir() if (p / "meta.yaml").is_file())
        t_gen = time.perf_counter() - t0
        res = evaluate_splits(splits, Models(robot=robot), run_dir / "eval",
                              config=EvalConfig(horizon=a.horizon), figures=False)
        out[seed] = res
        for split, rows in res.items():
            f = rows["flat_ground"]
            print(f"{a.preset} seed {seed} {split:10s}: flat ground > 0.2 m off on {f['far_off_share']:.0%} of "
                  f"{f['n']} samples (Δx), true support > 0.2 m from the plane along the path on "
                  f"{f.get('terrain_off_share', float('nan')):.0%} (mean max deviation {f.get('path_relief_m', float('nan')):.2f} m); Δx flat {f['dx_m']:.3f} m, lidar {rows['lidar_interp']['dx_m']:.3f} m, "
                  f"oracle {rows['oracle']['dx_m']:.3f} m; flips flat {f['flip_rate']:.2f}, "
                  f"lidar {rows['lidar_interp']['flip_rate']:.2f}, oracle {rows['oracle']['flip_rate']:.2f}", flush=True)
        print(f"(world generation {t_gen:.0f} s for {2 * a.sequences * a.frames} frames)")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
