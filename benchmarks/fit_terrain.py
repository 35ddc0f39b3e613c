"""Benchmark of terrain fitting (H_t*): horizon strategies, accuracy against the true support, time.

Synthetic known-truth case (``monoforce.learn.testing.synthetic_case``: a robot drives through
a vegetation patch whose lidar-visible top is ``--grass`` m above the true support), or a dataset
written by ``monoforce world generate`` (``--dataset``; uses the samples' truth maps).

    .venv/bin/python benchmarks/fit_terrain.py --strategies chunks,single,multiple_shooting,curriculum \
        --duration 4 --batch 2 --size 64 --iterations 30

Prints one line per configuration (a Markdown table row) and writes JSON lines with ``--out``.
"""
from __future__ import annotations

import argparse
import importlib
import json
import math
import statistics
import time

import torch


def _med(reports, key):
    v = [r[key] for r in reports if isinstance(r.get(key), float) and math.isfinite(r[key])]
    return statistics.median(v) if v else float("nan")


def run(batch, robot, cfg, label):
    ft = importlib.import_module("monoforce.learn.fit_terrain")
    t0, c0 = time.perf_counter(), time.process_time()
    res = ft.fit_terrain(batch, robot, cfg)
    sec, cpu = time.perf_counter() - t0, time.process_time() - c0
    rep = res.report
    row = {
        "config": label, "n": len(rep), "strategy": cfg.strategy,
        "truth_lidar_cm": _med(rep, "truth_err_lidar_cm"), "truth_start_cm": _med(rep, "truth_err_start_cm"), "truth_fit_cm": _med(rep, "truth_err_fit_cm"),
        "dx_before": _med(rep, "dx_before"), "dx_after": _med(rep, "dx_after"),
        "dR_before": _med(rep, "dR_before_deg"), "dR_after": _med(rep, "dR_after_deg"),
        "dx_chunk_before": _med(rep, "dx_chunk_before"), "dx_chunk_after": _med(rep, "dx_chunk_after"),
        "iterations": statistics.median([r["iterations"] for r in rep]),
        "seconds_per_sample": sec / len(rep), "cpu_seconds_per_sample": cpu / len(rep), "status": [r["status"] for r in rep],
    }
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--strategies", default="chunks,single,multiple_shooting,curriculum")
    ap.add_argument("--duration", type=float, default=4.0, help="s of recorded trajectory")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--grass", type=float, default=0.3)
    ap.add_argument("--drag", type=float, default=0.0)
    ap.add_argument("--clip", default="0", help="comma list of clip_start values (0/1)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dataset", default=None, help="a folder of sequences (world generate) instead of the synthetic case")
    ap.add_argument("--limit", type=int, default=4)
    ap.add_argument("--every", type=int, default=10, help="dataset: take every k-th frame")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    ft = importlib.import_module("monoforce.learn.fit_terrain")
    from monoforce.learn.testing import synthetic_case
    from monoforce.geometry import GridSpec

    if a.dataset:
        from monoforce import Robot
        from monoforce.data import find_sequences
        from monoforce.learn.labelling import robot_name as _robot_name, sequence_samples as _samples

        samples, seq0 = [], None
        for seq in find_sequences(a.dataset):
            ds = _samples(seq, a.duration, GridSpec(0.1, a.size))
            for i in range(0, len(ds), a.every):
                if len(samples) < a.limit:
                    samples.append(ds[i])
                    seq0 = seq0 or seq
        robot = Robot.preset(_robot_name(samples[0], seq0))
        batch = ft.FitBatch.from_samples(samples)
        case = f"dataset {a.dataset} ({len(samples)} samples, {a.duration} s)"
    else:
        t0 = time.perf_counter()
        batch, robot = synthetic_case(batch=a.batch, grid=GridSpec(0.1, a.size), duration=a.duration,
                                         grass_height=a.grass, grass_drag=a.drag)
        case = (f"synthetic vegetation, B={a.batch}, {a.size}x{a.size} @ 0.1 m, {a.duration} s, grass {a.grass} m, "
                f"drag {a.drag} (generated in {time.perf_counter() - t0:.1f} s)")
    print(f"# {case}; {a.threads} threads; torch {torch.__version__}", flush=True)
    print("| config | truth err lidar / start -> fit (cm, median in W_t) | dx before -> after (m) | dR before -> after (deg) "
          "| 1 s chunk dx before -> after (m) | iterations | wall (cpu) s / sample | status |", flush=True)
    print("|---|---|---|---|---|---|---|---|", flush=True)
    for strat in a.strategies.split(","):
        for clip in a.clip.split(","):
            kw = dict(strategy=strat, iterations=a.iterations, clip_start=bool(int(clip)))
            if a.lr is not None:
                kw["lr_height"] = a.lr
            cfg = ft.FitConfig(**kw)
            label = f"{strat}{' +clip' if cfg.clip_start else ''}"
            r = run(batch, robot, cfg, label)
            r["case"] = case
            print(f"| {label} | {r['truth_lidar_cm']:.1f} / {r['truth_start_cm']:.1f} -> {r['truth_fit_cm']:.1f} | {r['dx_before']:.3f} -> "
                  f"{r['dx_after']:.3f} | {r['dR_before']:.2f} -> {r['dR_after']:.2f} | {r['dx_chunk_before']:.3f} -> "
                  f"{r['dx_chunk_after']:.3f} | {r['iterations']:.0f} | {r['seconds_per_sample']:.1f} ({r['cpu_seconds_per_sample']:.1f} cpu) | "
                  f"{','.join(r['status'])} |", flush=True)
            if a.out:
                with open(a.out, "a") as f:
                    f.write(json.dumps(r) + "\n")


if __name__ == "__main__":
    main()
