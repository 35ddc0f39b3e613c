"""Training throughput with and without the frozen-trunk feature cache (``data.feature_cache``).

The demo's image-model configuration (96x160 images, 4 cameras, the shipped model's small encoder,
frozen ImageNet trunk, batch 4, L_t + L_g) trained for ``--steps`` optimizer steps on real synthetic
sequences, once with the trunk run at every step (a fresh random augmentation per step) and once
with the cache (``--variants`` fixed augmentations per image). Reports samples/s over the whole run
(cache filling included) and over the steps after the first ``--warm-epochs`` epochs (when most
entries exist), from the trainer's own ``train.csv``::

    .venv/bin/python benchmarks/train_cache.py --data /path/to/vegetation-train --steps 60 --threads 1

``--data``: sequence folders (labelled by ``monoforce fit-terrain`` or not); without it a small
vegetation world (1 sequence x 24 frames) is generated into ``--work``.
"""
from __future__ import annotations

import argparse
import csv
import json
import statistics
import time
from pathlib import Path

import torch

ENCODER = {"pretrained": True, "fuse_channels": 64, "feature_channels": 32, "depth_min": 1.0, "depth_max": 10.0,
           "depth_step": 0.5, "bev_width": 32, "head_width": 32, "freeze_backbone": True}


def run(data, out, steps, cache, variants, threads, batch):
    from monoforce.learn.train import train

    conf = {"seed": 0, "out_dir": str(out), "device": "cpu", "threads": threads, "resume": False,
            "grid": {"resolution": 0.1, "size": 128},
            "data": {"train": [str(d) for d in data], "val_fraction": 0.0, "image_size": [96, 160],
                     "batch_size": batch, "horizon": 4.0, "feature_cache": cache, "augment_variants": variants},
            "model": {"robot": "marv", "encoder": ENCODER},
            "loss": {"lambda_g": 1.0, "terrain_weight": 1.0, "traj_weight": 0.0},
            "optim": {"lr": 1e-3, "epochs": 1000, "max_steps": steps, "scheduler": "constant"},
            "log": {"progress": False, "every_steps": 1}}
    t0 = time.perf_counter()
    res = train(conf)
    wall = time.perf_counter() - t0
    with open(Path(out) / "train.csv") as f:
        rows = list(csv.DictReader(f))
    return res, wall, rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", nargs="*", default=None, help="sequence folders or folders of sequences")
    ap.add_argument("--work", default="/tmp/monoforce_train_cache")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--variants", type=int, default=4)
    ap.add_argument("--warm-epochs", type=int, default=4, help="epochs excluded from the steady-state rate")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    work = Path(a.work)
    data = a.data
    if not data:
        from monoforce.world import generate_dataset

        d = work / "world"
        if not d.exists():
            generate_dataset(d, sequences=1, scene="vegetation", seed=3, frames=24, image_size=(96, 160),
                             duration=8.0, world_size=256)
        data = [str(d)]
    out = {}
    for name, cache in (("uncached", False), ("cached", True)):
        res, wall, rows = run(data, work / name, a.steps, cache, a.variants, a.threads, a.batch)
        times = [float(r["time_s"]) for r in rows]
        per_step = [t1 - t0 for t0, t1 in zip([0.0] + times[:-1], times)]
        n_samples = [a.batch] * len(per_step)
        # steady state: after the first warm-epochs epochs
        epochs = [int(r["epoch"]) for r in rows]
        steady = [dt for dt, e in zip(per_step, epochs) if e >= a.warm_epochs]
        out[name] = {"steps": res.step, "wall_s": wall, "train_s": times[-1],
                     "samples_per_s": sum(n_samples) / times[-1],
                     "steady_samples_per_s": (a.batch / statistics.median(steady)) if steady else float("nan"),
                     "steady_steps": len(steady), "final_loss": float(rows[-1]["loss"])}
        print(f"{name:9s}: {res.step} steps in {times[-1]:.1f} s of training ({wall:.1f} s wall with data setup): "
              f"{out[name]['samples_per_s']:.2f} samples/s overall, "
              f"{out[name]['steady_samples_per_s']:.2f} samples/s after {a.warm_epochs} epochs "
              f"({len(steady)} steps), last loss {out[name]['final_loss']:.4g}", flush=True)
    print(f"speed-up: {out['cached']['samples_per_s'] / out['uncached']['samples_per_s']:.2f}x overall, "
          f"{out['cached']['steady_samples_per_s'] / out['uncached']['steady_samples_per_s']:.2f}x steady state")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
