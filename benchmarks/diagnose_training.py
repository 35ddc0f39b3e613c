"""Instrumented training: why does a briefly trained image model predict "flat" or a robot-flipping terrain?

Trains the demo's image-model configuration (frozen ImageNet trunk, the shipped model's small encoder,
96x160 images, batch 4, the trunk-feature cache) with the chosen losses, and every ``--every`` steps
records on a fixed held-out batch (``--val``, sequences with truth maps):

* the error of the predicted support (H_t, or H_g for ``--output geom``) against the **true support**
  in four cell sets: under the robot at the sample time (``footprint``: the robot's contact points,
  which neither lidar nor cameras see well), along the recorded path (``path``: within 0.4 m of the
  next 5 s of recorded positions), lidar-measured cells (``measured``, W_g) and the rest of the
  central 8 x 8 m (``other``);
* how far the prediction is from flat ground at the robot's level along the path (``relief``: mean
  |H - h_flat|; the truth's value is printed once), and the predicted height under the robot
  relative to the robot's lowest point (``lift``: > 0 means the robot starts buried in its terrain);
* the replay (5 s of recorded controls, same physics) on the predicted terrain: Δx and flips;
* the depth distributions along the camera rays: mean entropy / log D (1 = uniform over the bins)
  and the mean standard deviation of depth along a ray (m);
* the gradient norms of L_g, L_t (and L_tau if ``--traj``) with respect to the trainable
  parameters, each alone, on the training batch of that step.

Writes ``OUT/diagnose.csv`` and ``OUT/diagnose.png``::

    .venv/bin/python benchmarks/diagnose_training.py --train DIR --val DIR --losses lss --steps 120 --out OUT
"""
from __future__ import annotations

import argparse
import csv
import math
import time
from pathlib import Path

import torch

ENCODER = {"pretrained": True, "fuse_channels": 64, "feature_channels": 32, "depth_min": 1.0, "depth_max": 10.0,
           "depth_step": 0.5, "bev_width": 32, "head_width": 32, "freeze_backbone": True}
LOSSES = {"monoforce": {"lambda_g": 1.0, "terrain_weight": 1.0}, "lss": {"lambda_g": 1.0, "terrain_weight": 0.0},
          "no_geom": {"lambda_g": 0.0, "terrain_weight": 1.0}}


def cell_sets(batch, robot, grid, path_radius=0.4, horizon=5.0):
    """Boolean ``[B, S, S]`` masks: footprint, path, measured, other (central 8 m square)."""
    B = batch["traj_x"].shape[0]
    X, Y = grid.meshgrid()
    x0, R0 = batch["traj_x"][:, 0].float(), batch["traj_R"][:, 0].float()
    pts = torch.einsum("bij,nj->bni", R0, robot.points.float()) + x0[:, None]  # [B, N, 3]
    i, j = grid.xy_to_cell(pts[..., 0], pts[..., 1])
    foot = torch.zeros(B, grid.size, grid.size, dtype=torch.bool)
    for b in range(B):
        ok = (i[b] >= 0) & (i[b] < grid.size) & (j[b] >= 0) & (j[b] < grid.size)
        foot[b, i[b][ok], j[b][ok]] = True
    valid = batch["traj_valid"].bool() & (batch["traj_t"] <= horizon + 1e-6)
    path = torch.zeros_like(foot)
    for b in range(B):
        p = batch["traj_x"][b][valid[b]].float()
        d2 = (X[None] - p[:, 0, None, None]) ** 2 + (Y[None] - p[:, 1, None, None]) ** 2
        path[b] = (d2 < path_radius**2).any(0)
    measured = batch["hm_geom_mask"].bool()
    central = (X.abs() < 4) & (Y.abs() < 4)
    other = central[None] & ~foot & ~path & ~measured
    return {"footprint": foot, "path": path & ~foot, "measured": measured & central[None], "other": other}


def depth_stats(depth, bins):
    """``depth [B, N, D, fh, fw]`` probabilities -> (mean entropy / log D, mean std of depth along a ray, m)."""
    p = depth.clamp_min(1e-12)
    ent = -(p * p.log()).sum(2) / math.log(depth.shape[2])
    mean = (depth * bins.view(1, 1, -1, 1, 1)).sum(2)
    var = (depth * (bins.view(1, 1, -1, 1, 1) - mean[:, :, None]) ** 2).sum(2)
    return float(ent.mean()), float(var.clamp_min(0).sqrt().mean())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train", nargs="+", required=True)
    ap.add_argument("--val", nargs="+", required=True)
    ap.add_argument("--losses", choices=sorted(LOSSES), default="lss")
    ap.add_argument("--output", choices=("auto", "geom", "terrain"), default="auto",
                    help="which height the physics sees (auto: geom for lss, terrain otherwise)")
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--val-samples", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--traj", type=float, default=0.0, help="weight of L_tau (0: off, as in the demo)")
    ap.add_argument("--footprint", type=float, default=0.0, help="weight of L_f (H at the robot's ground contacts)")
    ap.add_argument("--depth", type=float, default=0.0, help="weight of L_depth (lidar supervises the depth bins)")
    ap.add_argument("--smooth", type=float, default=0.0, help="weight of L_s (total variation of H_g and H_t)")
    ap.add_argument("--encoder", default="", help="extra encoder settings, key=value,...")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cosine", action="store_true", help="cosine learning-rate decay to 0 at the last step")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)

    from monoforce.data import MonoforceDataset, collate_samples
    from monoforce.evaluate.metrics import trajectory_errors
    from monoforce.evaluate.run import EvalConfig, flat_ground_height, flat_ground_source, geometric_terrain, replay
    from monoforce.learn.config import config_from_dict
    from monoforce.learn.feature_cache import TrunkFeatureCache
    from monoforce.learn.train import build_model, compute_losses, find_sequences
    from monoforce.model import encoder_inputs

    enc = dict(ENCODER)
    for kv in filter(None, a.encoder.split(",")):
        k, v = kv.split("=")
        enc[k] = type(enc.get(k, 0.0))(v) if k in enc else float(v)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    conf = {"seed": a.seed, "device": "cpu", "grid": {"resolution": 0.1, "size": 128},
            "data": {"train": list(a.train), "image_size": [96, 160], "batch_size": a.batch, "horizon": 5.0,
                     "feature_cache": True},
            "model": {"robot": "marv", "encoder": enc},
            "loss": {**LOSSES[a.losses], "traj_weight": a.traj, "traj_max_chunks": 1, "footprint_weight": a.footprint,
                     "depth_weight": a.depth, "smooth_weight": a.smooth},
            "optim": {"lr": a.lr}}
    cfg = config_from_dict(conf)
    model = build_model(cfg)
    grid = model.grid
    kw = dict(horizon=5.0, grid=grid, image_size=(96, 160), cache_dir=str(out / "hm_cache"))
    train_ds = MonoforceDataset([str(s) for s in find_sequences(a.train)], **kw)
    val_ds = MonoforceDataset([str(s) for s in find_sequences(a.val)], **kw)
    g = torch.Generator().manual_seed(1)
    vidx = torch.randperm(len(val_ds), generator=g)[:a.val_samples].tolist()
    vbatch = collate_samples([val_ds[i] for i in vidx])
    sets = cell_sets(vbatch, model.robot, grid)
    truth = vbatch["truth"]["support_height"].float()
    h_flat = flat_ground_height(model.robot, vbatch)[:, None, None]
    truth_relief = float(((truth - h_flat).abs()[sets["path"]]).mean())
    print(f"held-out batch: {len(vidx)} samples; true relief along the path (|support - flat|) {truth_relief:.3f} m")
    # the baseline every row is compared with: the same replay on flat ground at the robot's level
    fx, fR, fvalid = replay(model.robot, flat_ground_source(model.robot, grid)(vbatch), vbatch, EvalConfig(horizon=5.0))
    flat_err = trajectory_errors(fx, fR, vbatch["traj_x"].float(), vbatch["traj_R"].float(), fvalid, grid)
    flat_path_err = float((h_flat.expand_as(truth) - truth).abs()[sets["path"]].mean())
    print(f"flat ground: replay dx {flat_err.dx_m:.3f} m, |H - true| on the path {flat_path_err:.3f} m")
    output = a.output if a.output != "auto" else ("geom" if a.losses == "lss" else "terrain")
    key = "height_geom" if output == "geom" else "height_terrain"
    params = [p for p in model.encoder.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=a.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(a.steps, 1)) if a.cosine else None
    cache = TrunkFeatureCache(4, a.seed, True)
    bins = model.encoder.depth_bins
    rows = []
    order = torch.randperm(len(train_ds), generator=torch.Generator().manual_seed(a.seed)).tolist()
    t0 = time.perf_counter()
    for step in range(a.steps + 1):
        if step % a.every == 0 or step == a.steps:
            model.eval()
            vb, extra = cache.prepare(model, vbatch, train=False)
            with torch.no_grad():
                maps = model.encoder(**encoder_inputs(vb),
                                     return_aux=True, **extra)
            h = maps[key]
            row = {"step": step}
            for name, m in sets.items():
                row[f"err_{name}"] = float((h - truth).abs()[m].mean()) if m.any() else float("nan")
            row["relief_path"] = float(((h - h_flat).abs()[sets["path"]]).mean())
            row["lift_footprint"] = float((h - h_flat)[sets["footprint"]].mean())
            row["h_std_central"] = float(h[:, 44:84, 44:84].std())
            row["depth_entropy"], row["depth_std_m"] = depth_stats(maps["depth"], bins)
            terrain = geometric_terrain(h.float(), grid) if output == "geom" else \
                model.terrain({k: v.float() for k, v in maps.items() if k in
                               ("height_geom", "height_diff", "height_terrain", "stiffness", "damping", "friction")})
            x, R, valid = replay(model.robot, terrain, vbatch, EvalConfig(horizon=5.0))
            err = trajectory_errors(x, R, vbatch["traj_x"].float(), vbatch["traj_R"].float(), valid, grid)
            row["replay_dx_m"] = err.dx_m
            row["replay_flips"] = int(err.flipped.sum())
            model.train()
        if step == a.steps:
            rows.append(row)
            break
        idx = [order[(step * a.batch + k) % len(order)] for k in range(a.batch)]
        batch = collate_samples([train_ds[i] for i in idx])
        batch, extra = cache.prepare(model, batch, step=step, train=True)
        losses = compute_losses(model, batch, cfg.loss, encoder_kwargs=extra)
        if step % a.every == 0:
            for name in ("L_g", "L_t") + (("L_tau",) if a.traj > 0 else ()):
                gr = torch.autograd.grad(losses[name], params, retain_graph=True, allow_unused=True)
                row[f"grad_{name}"] = float(torch.sqrt(sum((x.detach() ** 2).sum() for x in gr if x is not None)))
            row.update(train_L_g=float(losses["L_g"].detach()), train_L_t=float(losses["L_t"].detach()),
                       time_s=time.perf_counter() - t0)
            rows.append(row)
            print(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()), flush=True)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(params, 5.0)
        opt.step()
        if sched is not None:
            sched.step()
    cols = sorted({k for r in rows for k in r}, key=lambda c: (c != "step", c))
    with open(out / "diagnose.csv", "w", newline="") as f:
        w = csv.DictWriter(f, cols)
        w.writeheader()
        w.writerows(rows)
    plot(rows, out / "diagnose.png", f"{a.losses}{' + L_f' if a.footprint else ''}{' + L_depth' if a.depth else ''}{' + L_s' if a.smooth else ''} "
         f"({output} height simulated); "
         f"true path relief {truth_relief:.2f} m",
         truth_relief)
    print(f"wrote {out / 'diagnose.csv'} and {out / 'diagnose.png'}")


def plot(rows, path, title, truth_relief):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = [r["step"] for r in rows]
    fig, ax = plt.subplots(1, 4, figsize=(17, 3.6))
    for k in ("footprint", "path", "measured", "other"):
        ax[0].plot(s, [r[f"err_{k}"] for r in rows], label=k)
    ax[0].plot(s, [r["relief_path"] for r in rows], "k--", label="|H - flat| on path")
    ax[0].axhline(truth_relief, color="k", lw=0.8, ls=":", label="true |support - flat| on path")
    ax[0].set(title="|H - true support| by cell set [m]", xlabel="step")
    ax[0].legend(fontsize=7)
    ax[1].plot(s, [r["lift_footprint"] for r in rows], label="H - robot level under the robot [m]")
    ax[1].plot(s, [r["replay_dx_m"] for r in rows], label="replay Δx [m]")
    ax2 = ax[1].twinx()
    ax2.plot(s, [r["replay_flips"] for r in rows], "r.", label="flips (of the held-out batch)")
    ax[1].set(title="under the robot; replay", xlabel="step")
    ax[1].legend(fontsize=7, loc="upper left")
    ax2.legend(fontsize=7, loc="upper right")
    for k in ("grad_L_g", "grad_L_t", "grad_L_tau"):
        if k in rows[0]:
            ax[2].semilogy([r["step"] for r in rows if k in r], [r[k] for r in rows if k in r], label=k)
    ax[2].set(title="gradient norm of each loss alone", xlabel="step")
    ax[2].legend(fontsize=7)
    ax[3].plot(s, [r["depth_entropy"] for r in rows], label="depth entropy / log D")
    ax3 = ax[3].twinx()
    ax3.plot(s, [r["depth_std_m"] for r in rows], "g", label="depth std along a ray [m]")
    ax[3].set(title="depth distributions along rays", xlabel="step")
    ax[3].legend(fontsize=7, loc="lower left")
    ax3.legend(fontsize=7, loc="lower right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


if __name__ == "__main__":
    main()
