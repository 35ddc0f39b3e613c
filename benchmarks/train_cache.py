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

``--interleaved N`` (the robust measurement on a shared machine): one model and one batch list,
the cache filled first; then N uncached and N cached training steps (forward + backward + AdamW)
alternate, so both see the same machine load; prints the median step time of each::

    .venv/bin/python benchmarks/train_cache.py --data DIR --interleaved 20 --threads 1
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


def interleaved(data, n, variants, threads, batch):
    """Median seconds per training step, uncached vs cached (all hits), alternating steps."""
    from monoforce.data import collate_samples
    from monoforce.learn.config import config_from_dict
    from monoforce.learn.feature_cache import TrunkFeatureCache
    from monoforce.learn.train import build_datasets, build_model, compute_losses, derived_seed, prepare_images

    cfg = config_from_dict({"seed": 0, "device": "cpu", "threads": threads, "out_dir": "runs/train_cache_interleaved",
                            "grid": {"resolution": 0.1, "size": 128},
                            "data": {"train": [str(d) for d in data], "val_fraction": 0.0, "image_size": [96, 160],
                                     "batch_size": batch, "horizon": 4.0},
                            "model": {"robot": "marv", "encoder": ENCODER}})
    train_ds, _ = build_datasets(cfg)
    model = build_model(cfg).train()
    params = [p for p in model.encoder.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4)
    cache = TrunkFeatureCache(variants, 0, True)
    batches = [collate_samples([train_ds[(k * batch + i) % len(train_ds)] for i in range(batch)]) for k in range(n)]
    t0 = time.perf_counter()
    for step, b in enumerate(batches):  # fill the cache for the steps to come
        cache.prepare(model, b, step=step)
    fill = time.perf_counter() - t0

    def step_time(b, step, cached):
        t = time.perf_counter()
        if cached:
            b, extra = cache.prepare(model, b, step=step)
        else:
            g = torch.Generator().manual_seed(derived_seed(0, step, 0, 3))
            b, extra = prepare_images(model, b, train=True, generator=g), None
        loss = compute_losses(model, b, cfg.loss, encoder_kwargs=extra)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return time.perf_counter() - t

    times = {"uncached": [], "cached": []}
    for step, b in enumerate(batches):
        for name in (("uncached", "cached") if step % 2 == 0 else ("cached", "uncached")):
            times[name].append(step_time(b, step, name == "cached"))
    med = {k: statistics.median(v) for k, v in times.items()}
    for k in ("uncached", "cached"):
        print(f"{k:9s}: median {med[k]:.3f} s per step of {batch} -> {batch / med[k]:.2f} samples/s "
              f"(min {min(times[k]):.3f} s, {len(times[k])} steps)")
    print(f"speed-up {med['uncached'] / med['cached']:.2f}x; filling the cache for {n} batches took {fill:.1f} s "
          f"({cache.misses} trunk passes, {cache.bytes / 1e6:.0f} MB)")
    # where a cached step's time goes (forward parts, then the backward + AdamW of the whole step)
    from monoforce.encoder.splat import splat, splat_geometry
    from monoforce.model import encoder_inputs

    enc = model.encoder
    parts = {"trunk (skipped when cached)": [], "camera head (fuse + depth/feature conv)": [], "splat": [],
             "BEV net": [], "heads": [], "backward + AdamW": []}
    for step, b in enumerate(batches[: min(n, 6)]):
        bc, extra = cache.prepare(model, b, step=step)
        inp = encoder_inputs(bc)
        t = time.perf_counter()
        with torch.no_grad():
            enc.trunk_features(inp["images"])
        parts["trunk (skipped when cached)"].append(time.perf_counter() - t)
        t = time.perf_counter()
        depth, feats = enc.encode_images(trunk_features=extra["trunk_features"])
        parts["camera head (fuse + depth/feature conv)"].append(time.perf_counter() - t)
        t = time.perf_counter()
        vox, geo = splat(depth, feats, extra["splat_index"]), splat_geometry(depth, extra["splat_index"])
        bev_in, _, _ = enc.bev_input(vox, geo)
        parts["splat"].append(time.perf_counter() - t)
        t = time.perf_counter()
        if enc.config.channels_last:
            bev_in = bev_in.contiguous(memory_format=torch.channels_last)
        f = enc.bev(bev_in)
        parts["BEV net"].append(time.perf_counter() - t)
        t = time.perf_counter()
        out = enc.heads(f)
        parts["heads"].append(time.perf_counter() - t)
        loss = sum(v.float().mean() for v in out.values())
        t = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        parts["backward + AdamW"].append(time.perf_counter() - t)
    for k, v in parts.items():
        print(f"  {k:42s} {1000 * statistics.median(v):7.0f} ms per batch of {batch}")
    return {"uncached_s_per_step": med["uncached"], "cached_s_per_step": med["cached"], "fill_s": fill,
            "speedup": med["uncached"] / med["cached"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", nargs="*", default=None, help="sequence folders or folders of sequences")
    ap.add_argument("--work", default="runs/train_cache")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--variants", type=int, default=4)
    ap.add_argument("--warm-epochs", type=int, default=4, help="epochs excluded from the steady-state rate")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    ap.add_argument("--interleaved", type=int, default=0, help="alternate N uncached and N cached steps")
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
    if a.interleaved:
        res = interleaved(data, a.interleaved, a.variants, a.threads, a.batch)
        if a.json:
            Path(a.json).write_text(json.dumps(res, indent=2))
        return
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
