"""Training throughput and inference latency of the MonoForce model; produces the shipped checkpoint.

Measure (4 cameras, the shipped model's encoder config, random inputs shaped like real samples)::

    .venv/bin/python benchmarks/train.py --threads 2
    .venv/bin/python benchmarks/train.py --threads 2 --batch 2 --steps 5 --traj   # + L_tau through the physics

prints training samples/s (forward + backward + AdamW step) and the inference latency of
``predict_terrain`` and of ``predict`` (terrain + a 5 s rollout) for one sample, and writes JSON
with ``--json``.

Produce the shipped checkpoint (generates the worlds of ``SHIP_PLAN`` if absent, fits every frame's
terrain label, trains ``configs/ship.yaml``, exports fp16)::

    .venv/bin/python benchmarks/train.py --produce-checkpoint --work runs/ship
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
SHIP_CONFIG = "ship"


def fake_batch(B, N, image_size, T=21, horizon=2.0, grid=None, seed=0):
    """Random inputs shaped like a collated batch of the synthetic world (4 cameras around the robot)."""
    from monoforce.geometry import rpy_to_matrix

    g = torch.Generator().manual_seed(seed)
    h, w = image_size
    K = torch.tensor([[0.6 * w, 0, w / 2], [0, 0.6 * w, h / 2], [0, 0, 1.0]])
    optical = torch.tensor([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])  # optical -> base for a camera looking +x
    cams = []
    for k in range(N):
        Tc = torch.eye(4)
        Tc[:3, :3] = rpy_to_matrix(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(k * 2 * 3.14159 / N)) @ optical
        Tc[2, 3] = 0.4
        cams.append(Tc)
    size = grid.size
    t = torch.linspace(0, horizon, T)
    batch = {
        "images": torch.rand(B, N, 3, h, w, generator=g),
        "intrinsics": K.expand(B, N, 3, 3).clone(), "distortion": torch.zeros(B, N, 5),
        "cam_to_base": torch.stack(cams).expand(B, N, 4, 4).clone(), "base_to_map": torch.eye(4).expand(B, 4, 4).clone(),
        "hm_geom": 0.1 * torch.randn(B, size, size, generator=g), "hm_geom_mask": torch.rand(B, size, size, generator=g) > 0.5,
        "hm_terrain": 0.1 * torch.randn(B, size, size, generator=g), "hm_terrain_mask": torch.rand(B, size, size, generator=g) > 0.9,
        "traj_t": t.expand(B, T).clone(),
        "traj_x": torch.stack([0.5 * t, 0 * t, 0 * t], -1).expand(B, T, 3).clone(),
        "traj_R": torch.eye(3).expand(B, T, 3, 3).clone(), "traj_valid": torch.ones(B, T, dtype=torch.bool),
        "controls": torch.tensor([0.5, 0.0]).expand(B, 2 * T, 2).clone(),
        "control_t": torch.linspace(0, horizon, 2 * T).expand(B, 2 * T).clone(),
        "control_valid": torch.ones(B, 2 * T, dtype=torch.bool),
        "has_trajectory": torch.ones(B, dtype=torch.bool), "has_controls": torch.ones(B, dtype=torch.bool),
    }
    return batch


def benchmark(args) -> dict:
    from monoforce.learn.config import load_config
    from monoforce.learn.train import build_model, compute_losses

    torch.set_num_threads(args.threads)
    cfg = load_config(args.config)
    if args.traj:
        cfg.loss.traj_weight = 1.0
        cfg.loss.traj_max_chunks = 1
    torch.manual_seed(0)
    model = build_model(cfg)
    n_params = sum(p.numel() for p in model.encoder.parameters())
    grid = cfg.grid.spec()
    batch = fake_batch(args.batch, args.cameras, tuple(cfg.data.image_size), grid=grid)
    opt = torch.optim.AdamW(model.encoder.parameters(), lr=1e-4)
    model.train()
    times = []
    for i in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        out = compute_losses(model, batch, cfg.loss)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        opt.step()
        if i >= args.warmup:
            times.append(time.perf_counter() - t0)
    step_s = statistics.median(times)
    res = {
        "threads": args.threads, "cameras": args.cameras, "batch": args.batch, "image_size": cfg.data.image_size,
        "grid": [grid.size, grid.resolution], "encoder_params": n_params, "config": str(args.config),
        "with_L_tau": bool(args.traj), "train_step_s_median": step_s, "train_samples_per_s": args.batch / step_s,
        "train_step_s_all": times,
    }
    model.eval()
    one = fake_batch(1, args.cameras, tuple(cfg.data.image_size), grid=grid, seed=1)
    lat = []
    with torch.inference_mode():
        for i in range(args.warmup + args.steps):
            t0 = time.perf_counter()
            model.predict_terrain(one)
            if i >= args.warmup:
                lat.append(time.perf_counter() - t0)
    res["infer_terrain_ms_median"] = 1e3 * statistics.median(lat)
    controls = torch.tensor([0.5, 0.0]).expand(1, int(5.0 / model.dt), 2)
    lat = []
    with torch.no_grad():
        for i in range(1 + max(1, args.steps // 2)):
            t0 = time.perf_counter()
            model.predict(one, controls, contact_forces=False)
            if i >= 1:
                lat.append(time.perf_counter() - t0)
    res["infer_terrain_plus_5s_rollout_ms_median"] = 1e3 * statistics.median(lat)
    return res


# --------------------------------------------------------------------------- shipped checkpoint


def _run(cmd, check: bool = True, env=None) -> int:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    return subprocess.run([str(c) for c in cmd], check=check, cwd=REPO, env=env).returncode


#: the shipped checkpoint's synthetic dataset: many short drives, one world each (docs/training.md).
#: (split, scene, difficulty, world seed, sequences); every split/scene/difficulty has its own seed.
SHIP_SCENES = ("rigid", "vegetation", "mixed")
SHIP_DIFFICULTIES = (0.3, 0.6, 0.9)
SHIP_PLAN = [("train", scene, diff, 100 + 10 * si + di, 24)
             for si, scene in enumerate(SHIP_SCENES) for di, diff in enumerate(SHIP_DIFFICULTIES)] + \
            [("val", scene, 0.6, 200 + si, 4) for si, scene in enumerate(SHIP_SCENES)]
#: held-out worlds (seeds no training or validation world has) for the evaluation in BENCHMARKS.md
SHIP_TEST_PLAN = [("test", scene, 0.6, 300 + si, 8) for si, scene in enumerate(SHIP_SCENES[:2])]
WORLD_ARGS = ["--frames", "10", "--duration", "7", "--image-size", "96x160", "--world-size", "256",
              "--lidar-azimuths", "512"]
#: terrain labels H_t* for every sequence (chunks strategy, 4 s of trajectory, one batch per sequence)
FIT_ARGS = ["--iterations", "30", "--horizon", "4", "--batch-size", "10", "--keep-failed"]


def _ship_entry(work: Path, mf: list, entry, fit: bool, env=None) -> Path:
    """Generate (and label) one ``(split, scene, difficulty, seed, n)`` entry of a plan; resumable."""
    split, scene, diff, seed, n = entry
    root = work / split / f"{scene}-d{diff:g}"
    done = root.is_dir() and sum(1 for q in root.iterdir() if (q / "meta.yaml").is_file()) >= n
    if not done:
        _run(mf + ["world", "generate", "--out", root, "--scene", scene, "--seed", seed, "--sequences", n,
                   "--difficulty", diff] + WORLD_ARGS, env=env)
    if fit:
        # exit code 1 = some samples failed to fit (e.g. fit_worse: their label is the lidar map);
        # the summary names them and the trainer skips failed labels, so the plan goes on
        if _run(mf + ["fit-terrain", root] + FIT_ARGS, check=False, env=env) not in (0, 1):
            raise RuntimeError(f"fit-terrain failed on {root}")
    return root


def ship_data(work: Path, mf: list, plan=None, fit: bool = True, jobs: int = 1) -> dict:
    """Generate (and label) the dataset of ``plan``; returns ``{split: [folders]}``. Resumable.

    ``jobs`` > 1 runs that many plan entries at once, each process with ``cores // jobs`` threads
    (the entries are independent: own folders, own seeds).
    """
    plan = plan or SHIP_PLAN
    env = None
    if jobs > 1:
        env = dict(os.environ, OMP_NUM_THREADS=str(max(1, (os.cpu_count() or 1) // jobs)))
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        roots = list(pool.map(lambda e: _ship_entry(work, mf, e, fit, env), plan))
    out = {}
    for (split, *_), root in zip(plan, roots):
        out.setdefault(split, []).append(root)
    return out


def produce_checkpoint(args) -> None:
    """Worlds + labels (:data:`SHIP_PLAN`) -> ``monoforce train ship`` -> fp16 export.

    Every stage is skipped when its output exists (world folders, labels, ``last.pt`` resumes), so an
    interrupted run continues where it stopped.
    """
    from monoforce.learn.train import export_checkpoint
    from monoforce.model import MonoForce, shipped_checkpoint_path

    exe = Path(sys.executable).with_name("monoforce")
    mf = [str(exe)] if exe.exists() else [sys.executable, "-c", "from monoforce.cli import main; main()"]
    work = Path(args.work).resolve()
    data = ship_data(work, mf, fit=not args.skip_fit, jobs=args.jobs)
    if args.evaluate:  # held-out worlds now, so a parallel pool generates them beside the training data
        ship_data(work, mf, SHIP_TEST_PLAN, fit=False, jobs=args.jobs)
    run_dir = work / "runs" / "ship"
    if not args.skip_train:
        lst = lambda dirs: "[" + ",".join(str(d) for d in dirs) + "]"  # noqa: E731
        _run(mf + ["train", SHIP_CONFIG, "--set", f"data.train={lst(data['train'])}",
                   "--set", f"data.val={lst(data['val'])}", "--out-dir", run_dir]
             + sum((["--set", o] for o in args.set or []), []))
    best = run_dir / "best.pt"
    dst = Path(args.dst) if args.dst else shipped_checkpoint_path("synthetic")
    export_checkpoint(best, dst, torch.float16, extra={
        "produced_by": "benchmarks/train.py --produce-checkpoint",
        "world_args": WORLD_ARGS, "fit_args": FIT_ARGS, "config": SHIP_CONFIG,
        "plan": [list(p) for p in SHIP_PLAN], "test_plan": [list(p) for p in SHIP_TEST_PLAN],
    })
    MonoForce.from_checkpoint(dst)  # must load
    print(f"wrote {dst} ({dst.stat().st_size / 1e6:.1f} MB) from {best}")
    if args.evaluate:
        # held-out worlds: seeds that no training or validation world has
        test = ship_data(work, mf, SHIP_TEST_PLAN, fit=False)["test"]
        splits = sum(([f"--{d.name.split('-')[0]}", d] for d in test), [])
        _run(mf + ["evaluate", "--model", dst, "--out", work / "eval"] + splits)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=SHIP_CONFIG, help="training config (name or path) whose model to time")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cameras", type=int, default=4)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--traj", action="store_true", help="include L_tau (one 1 s chunk per sample)")
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--produce-checkpoint", action="store_true")
    p.add_argument("--work", default="data/ship")
    p.add_argument("--jobs", type=int, default=1,
                   help="dataset entries generated and labelled at once (processes); threads split between them")
    p.add_argument("--skip-fit", action="store_true", help="do not run fit-terrain (labels already written)")
    p.add_argument("--skip-train", action="store_true", help="only export WORK/runs/ship/best.pt")
    p.add_argument("--evaluate", action="store_true",
                   help="also generate the held-out worlds (SHIP_TEST_PLAN) and run `monoforce evaluate` on them")
    p.add_argument("--set", action="append", help="extra `monoforce train --set` overrides (repeatable)")
    p.add_argument("--dst", default=None, help="export path (default: the shipped checkpoint)")
    args = p.parse_args(argv)
    if args.produce_checkpoint:
        produce_checkpoint(args)
        return
    res = benchmark(args)
    print(json.dumps({k: v for k, v in res.items() if k != "train_step_s_all"}, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
