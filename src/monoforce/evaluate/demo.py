"""``monoforce demo``: the whole method on a small synthetic world, with a report.

Steps (each is skipped when its output already exists, so an interrupted demo resumes):

1. generate a rigid and a vegetation world (train and test sequences, different seeds);
2. fit the terrain labels H_t*, W_t through the physics on the training sequences;
3. train the lidar completion baseline (self-supervised on the lidar heightmaps);
4. train the image models: MonoForce (L_t + λ_g L_g), LSS (L_g only) and the ablation without L_g
   — each trained on the rigid and vegetation worlds together (``joint_stage``; or, as in the paper,
   pretrained on the rigid world and fine-tuned on the vegetation world);
5. evaluate every terrain source on the rigid and vegetation test splits (Tables I-III);
6. write figures, ``report.md``/``report.html`` and ``metrics.json``.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..geometry import GridSpec
from ..utils.io import atomic_save_torch, atomic_write_text


@dataclass
class DemoConfig:
    """Sizes of the demo. The defaults are sized for about 15 minutes on 2 CPU cores; ``quick()`` about 2.

    **[choice] many worlds, not many epochs.** Each scene's training data is many short sequences
    (``train_sequences`` x ``train_frames``, default ``frames``), one world each, at the ``train_difficulties`` in turn; the
    image models select their checkpoint on ``val_sequences`` held-out worlds per scene and are
    tested on ``test_sequences`` further worlds (all seeds differ). Every training frame is labelled.
    """

    seeds: list = field(default_factory=lambda: [0])
    robot: str = "marv"
    train_sequences: int = 20  # per scene, one world each
    val_sequences: int = 4  # per scene: held-out worlds for checkpoint selection
    test_sequences: int = 10  # per scene
    frames: int = 4  # camera/lidar frames per sequence (10 Hz): frames 0.1 s apart are near-copies, worlds are not
    train_frames: int | None = None  # frames per training sequence (None: ``frames``); validation and test keep ``frames``
    drive_seconds: float = 6.0  # length of each drive (>= frames / 10 + eval_horizon)
    image_size: tuple = (96, 160)  # (h, w) rendered and fed to the encoder (the shipped checkpoint's)
    grid_size: int = 128
    resolution: float = 0.1
    label_horizon: float = 4.0  # s of trajectory the labels are fitted to
    label_iterations: int = 30
    label_every: int = 1  # fit every k-th frame's sample
    label_batch: int = 32  # samples fitted together
    eval_horizon: float = 5.0  # s of trajectory predicted in the evaluation
    pretrain_steps: int = 140  # optimizer steps on the rigid world
    finetune_steps: int = 140  # optimizer steps on the vegetation world
    scheduler: str = "cosine"  # learning rate per stage: cosine decay to 0 at its last step, or "constant"
    # [choice] True: one stage of pretrain_steps + finetune_steps on the rigid and vegetation worlds together,
    # model selection on both scenes' validation worlds (the shipped recipe): better than the paper's two
    # stages (False) on every seed and split over 3 seeds (BENCHMARKS.md), at the same cost
    joint_stage: bool = True
    batch_size: int = 4
    completion_steps: int = 150
    # False: all three image models start from the ImageNet trunk with the same budget (a fair
    # comparison); True: MonoForce and LSS fine-tune the shipped checkpoint (which has seen L_t)
    init_from_shipped: bool = False
    freeze_backbone: bool = True  # train depth/feature head, BEV net and heads on the frozen ImageNet trunk
    trunk_lr_scale: float = 0.1  # with freeze_backbone False: the trunk is fine-tuned at this fraction of the lr
    feature_cache: bool = True  # with the frozen trunk: compute its features once per image and augmentation
    augment_variants: int = 4
    footprint_weight: float = 1.0  # L_f: H_g and H_t at the robot's ground contacts (all image models)
    depth_weight: float = 1.0  # L_depth: lidar points supervise the depth distributions (all image models)
    traj_weight: float = 0.0  # L_tau through the physics, for the models that learn H_t (not LSS)
    zero_init_heads: bool = True  # every image model starts from flat ground at the robot's level
    feature_stride: int = 16  # pixels per depth distribution: 16, or 8 with the trunk's stride-8 map fused in
    depth_step: float = 0.5  # m between depth bins (1 to 10 m of camera z-depth; the shipped model's 0.5)
    depth_point_channels: bool = False  # BEV channels from one point per ray at its expected depth (EncoderConfig)
    ground_depth_prior: bool = False  # depth logits start at each ray's crossing with the ground plane (EncoderConfig)
    lift_upsample: int = 4  # one frustum ray per feature_stride / lift_upsample px (4 px) instead of per feature cell
    # [choice] the BEV U-Net and heads at width 16 (the shipped model's 32 costs twice the step time for the
    # same held-out error at 300 steps, BENCHMARKS.md): the time goes into more optimizer steps
    bev_width: int = 16
    head_width: int = 16
    bev_stride: int = 1  # physics cells per BEV U-Net cell (EncoderConfig.bev_stride; 2: a 0.2 m U-Net, ~3x cheaper)
    height_diff_beta: float = 1.0  # sharpness of the H_d softplus (EncoderConfig.height_diff_beta)
    difficulty: float = 0.5  # of the validation and test worlds
    train_difficulties: tuple = (0.3, 0.5, 0.7)  # cycled over the training sequences
    world_size: int = 384  # cells per side of each world (38.4 m at 0.1 m; 25.6 m worlds hold a third of the obstacles)
    # [choice] validation and test drives that meet relief: each is redrawn (up to 8 times) until the true base
    # height changes by this many m within 3 s (DriveConfig.min_rise), so that on most test samples "the
    # ground is flat" is wrong (BENCHMARKS.md)
    eval_min_rise: float = 0.3
    train_min_rise: float = 0.0  # the same for the training drives (0: as drawn)
    lidar_azimuths: int = 512  # columns of the 32-beam scan (the shipped recipe's; H_g* at 0.1 m cells needs no more)

    @staticmethod
    def quick() -> "DemoConfig":
        return DemoConfig(train_sequences=1, val_sequences=1, test_sequences=1, frames=8, drive_seconds=6.0,
                          label_horizon=3.0, label_iterations=25, label_every=2, eval_horizon=3.0, pretrain_steps=15,
                          finetune_steps=15, batch_size=2, completion_steps=30, train_difficulties=(0.5,),
                          world_size=256)

    def frames_of(self, split: str) -> int:
        """Frames per sequence of ``split`` (train / val / test)."""
        return int(self.train_frames) if split == "train" and self.train_frames is not None else int(self.frames)

    @property
    def grid(self) -> GridSpec:
        return GridSpec(self.resolution, self.grid_size)


class Log:
    """Prints progress with elapsed time (the demo's own progress line; steps show tqdm bars)."""

    def __init__(self):
        self.t0 = time.perf_counter()

    def __call__(self, msg: str):
        print(f"[demo {time.perf_counter() - self.t0:6.0f} s] {msg}", flush=True)


def _complete(seq_root: Path, n: int) -> bool:
    return seq_root.is_dir() and sum(1 for p in seq_root.iterdir() if (p / "meta.yaml").is_file()) >= n


def generate_worlds(cfg: DemoConfig, root: Path, seed: int, log) -> dict:
    """``{(scene, split): [sequence dirs]}`` for scenes rigid/vegetation and splits train/val/test.

    Training sequences cycle through ``cfg.train_difficulties`` (one ``generate_dataset`` call, and
    world seed, per difficulty); every split and difficulty has its own seeds.
    """
    from ..world import DriveConfig, LidarConfig, generate_dataset

    out = {}
    for scene_k, scene in enumerate(("rigid", "vegetation")):
        splits = (("train", cfg.train_sequences), ("val", cfg.val_sequences), ("test", cfg.test_sequences))
        for split_k, (split, n) in enumerate(splits):
            d = root / f"{scene}-{split}"
            if n <= 0:
                out[(scene, split)] = []
                continue
            diffs = list(cfg.train_difficulties) if split == "train" else [cfg.difficulty]
            drives = DriveConfig(min_rise=cfg.train_min_rise if split == "train" else cfg.eval_min_rise)
            groups = [(diff, sum(1 for k in range(n) if k % len(diffs) == g)) for g, diff in enumerate(diffs)]
            if not _complete(d, n):
                for g, (diff, count) in enumerate(groups):
                    if count == 0:
                        continue
                    world_seed = 1000 * seed + 100 * scene_k + 10 * split_k + g
                    frames = cfg.frames_of(split)
                    log(f"generating {scene} {split}: {count} sequence(s) x {frames} frames, difficulty {diff} "
                        f"(seed {world_seed})")
                    generate_dataset(d, sequences=count, scene=scene, seed=world_seed, frames=frames,
                                     robot=cfg.robot, image_size=tuple(cfg.image_size), progress=True, difficulty=diff,
                                     duration=cfg.drive_seconds, world_size=cfg.world_size,
                                     lidar=LidarConfig(azimuths=cfg.lidar_azimuths),
                                     drive_config=drives)
            out[(scene, split)] = sorted(p for p in d.iterdir() if (p / "meta.yaml").is_file())
    return out


def fit_labels(cfg: DemoConfig, seqs: list, log):
    """Terrain labels H_t* of every sequence through :func:`monoforce.learn.label_dataset` (resumable:
    labelled samples are skipped, failed ones retried)."""
    from ..learn import FitConfig, label_dataset

    for seq in seqs:
        log(f"fitting terrain labels H_t* for {seq.name}")
        # one batch of a sequence's samples (in the kernel a batch costs in proportion to its size: 16
        # samples of 4 sequences in one batch took as long as 4 batches of 4, BENCHMARKS.md)
        summary = label_dataset(seq, FitConfig(iterations=cfg.label_iterations), GridSpec(cfg.resolution, cfg.grid_size),
                                horizon=cfg.label_horizon, batch_size=cfg.label_batch, every=cfg.label_every, log=log)
        if summary.n_failed:
            log(f"  {summary.n_failed} sample(s) of {seq.name} failed to fit (see fit_terrain_summary.json)")


def train_completion_net(cfg: DemoConfig, seqs: list, path: Path, log):
    from ..data import MonoforceDataset
    from .completion import CompletionTrainConfig, LidarCompletionNet, train_completion

    if path.exists():
        from ..utils.torchfile import load_torch_file  # weights_only: plain data, never code

        state = load_torch_file(path, "completion-network checkpoint")
        net = LidarCompletionNet(state["width"], state["height_scale"])
        net.load_state_dict(state["model"])
        return net.eval()
    ds = MonoforceDataset(seqs, horizon=1.0, grid=cfg.grid, load_images=False)
    hs, ms = [], []
    for i in range(len(ds)):
        s = ds[i]
        if s.hm_geom is not None:
            hs.append(s.hm_geom)
            ms.append(s.hm_geom_mask)
    log(f"training the lidar completion network on {len(hs)} lidar heightmaps")
    tc = CompletionTrainConfig(steps=cfg.completion_steps)
    net, losses = train_completion(torch.stack(hs), torch.stack(ms), tc)
    atomic_save_torch({"model": net.state_dict(), "width": tc.width, "height_scale": net.height_scale,
                       "losses": losses}, path)
    return net


VARIANTS = {
    # name: loss settings
    "monoforce": {"lambda_g": 1.0, "terrain_weight": 1.0},
    "lss_geom": {"lambda_g": 1.0, "terrain_weight": 0.0},
    "monoforce_no_geom": {"lambda_g": 0.0, "terrain_weight": 1.0},
}


def _shipped_compatible(cfg: DemoConfig) -> str | None:
    from ..model import load_checkpoint

    try:
        ck = load_checkpoint("synthetic")
    except Exception:  # noqa: BLE001 - no shipped checkpoint: train from the ImageNet trunk
        return None
    ok = ck.get("grid") == {"resolution": cfg.resolution, "size": cfg.grid_size} and \
        tuple(ck.get("image_size") or ()) == tuple(cfg.image_size) and ck.get("robot") == cfg.robot
    return "synthetic" if ok else None


def train_variant(cfg: DemoConfig, name: str, data: dict, run_root: Path, seed: int, log):
    """Train one image model: one stage on both scenes (``joint_stage``), or pretrain on the rigid world and
    fine-tune on the vegetation world; returns the best checkpoint."""
    from ..learn.train import train

    # the ablation without L_g never starts from the shipped checkpoint: that one has seen L_g
    init = _shipped_compatible(cfg) if cfg.init_from_shipped and name != "monoforce_no_geom" else None
    if init is not None:
        log(f"note: {name} fine-tunes the shipped checkpoint, which was trained with L_t + L_g + L_tau; "
            "rows are then not an independent comparison")
    loss = dict(VARIANTS[name])
    # one small, CPU-friendly architecture for every variant (the shipped model's, with the BEV net and heads at
    # cfg.bev_width / head_width), so rows compare like with like
    encoder = {"pretrained": True, "fuse_channels": 64, "feature_channels": 32, "depth_min": 1.0, "depth_max": 10.0,
               "depth_step": cfg.depth_step, "bev_width": cfg.bev_width, "head_width": cfg.head_width,
               "bev_stride": cfg.bev_stride,
               "freeze_backbone": cfg.freeze_backbone,
               "zero_init_heads": cfg.zero_init_heads, "lift_upsample": cfg.lift_upsample, "height_diff_init": 0.01,
               "feature_stride": cfg.feature_stride, "depth_point_channels": cfg.depth_point_channels,
               "ground_depth_prior": cfg.ground_depth_prior,
               "height_diff_beta": cfg.height_diff_beta}
    if init is not None:
        from ..model import load_checkpoint

        encoder = {k: v for k, v in load_checkpoint(init)["encoder_config"].items()
                   if k not in ("image_size", "grid_size", "grid_resolution")}
        encoder["freeze_backbone"] = cfg.freeze_backbone
    stages = [("pretrain", data[("rigid", "train")], cfg.pretrain_steps),
              ("finetune", data[("vegetation", "train")], cfg.finetune_steps)]
    scene_of = {"pretrain": ("rigid",), "finetune": ("vegetation",), "joint": ("rigid", "vegetation")}
    if init is not None:
        stages = stages[1:]  # the shipped checkpoint already saw the rigid world
    elif cfg.joint_stage:
        stages = [("joint", data[("rigid", "train")] + data[("vegetation", "train")],
                   cfg.pretrain_steps + cfg.finetune_steps)]
    for stage, seqs, steps in stages:
        out = run_root / f"{name}-{stage}"
        log(f"training {name}: {stage} for {steps} steps" + (f" from {init}" if init else ""))
        val = [q for scene in scene_of[stage] for q in data.get((scene, "val")) or []]
        conf = {
            "seed": seed, "out_dir": str(out), "init_from": init, "device": "auto",
            "grid": {"resolution": cfg.resolution, "size": cfg.grid_size},
            "data": {"train": [str(s) for s in seqs], "val": [str(s) for s in val],
                     "val_fraction": 0.0 if val or len(seqs) < 2 else 0.5,
                     "image_size": list(cfg.image_size), "batch_size": cfg.batch_size, "horizon": cfg.label_horizon,
                     "feature_cache": bool(cfg.feature_cache and cfg.freeze_backbone),
                     "augment_variants": cfg.augment_variants},
            "model": {"robot": cfg.robot, "encoder": encoder},
            # L_f for every image model: the support under the robot's contacts (docs/training.md, "Diagnosis")
            "loss": {**loss, "traj_weight": cfg.traj_weight if loss["terrain_weight"] > 0 else 0.0,
                     "footprint_weight": cfg.footprint_weight,
                     "depth_weight": cfg.depth_weight},
            "optim": {"lr": 1e-3 if init is None else 3e-4, "epochs": 1000, "max_steps": steps,
                      "scheduler": cfg.scheduler, "trunk_lr_scale": cfg.trunk_lr_scale},
            "log": {"progress": True},
        }
        res = train(conf)
        best = Path(res.out_dir) / "best.pt"
        init = str(best if best.exists() else Path(res.out_dir) / "last.pt")
    return init


def training_curves_figure(run_root: Path, path: Path):
    """Train L (every logged step) vs validation L (held-out worlds, every epoch) of every image model
    and stage, from the trainer's ``train.csv`` / ``val.csv``; the selected checkpoint is circled."""
    import csv

    import matplotlib.pyplot as plt

    from ..viz.figures import save_figure

    runs = sorted(p for p in Path(run_root).iterdir() if (p / "train.csv").is_file())
    if not runs:
        return None
    fig, axes = plt.subplots(1, len(VARIANTS), figsize=(4.6 * len(VARIANTS), 3.4), squeeze=False)
    for ax, name in zip(axes[0], VARIANTS):
        offset = 0
        for stage in ("joint", "pretrain", "finetune"):
            d = Path(run_root) / f"{name}-{stage}"
            if not (d / "train.csv").is_file():
                continue
            with open(d / "train.csv") as f:
                tr = [r for r in csv.DictReader(f) if r.get("L")]
            va = []
            if (d / "val.csv").is_file():
                with open(d / "val.csv") as f:
                    va = [r for r in csv.DictReader(f) if r.get("L")]
            st = [offset + int(float(r["step"])) for r in tr]
            ax.semilogy(st, [float(r["L"]) for r in tr], lw=0.8, label=f"{stage}: train")
            if va:
                vs = [offset + int(float(r["step"])) for r in va]
                ax.semilogy(vs, [float(r["L"]) for r in va], "o-", ms=3, label=f"{stage}: validation")
                best = [(x, float(r["L"])) for x, r in zip(vs, va) if str(r.get("best")) == "True"]
                if best:
                    ax.plot(*best[-1], "ko", mfc="none", ms=9)
            offset = max(st + [offset])
        ax.set(title=name, xlabel="step", ylabel="L = L_t + λ_g L_g [m²]")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def run_demo(out_dir, cfg: DemoConfig = DemoConfig()) -> dict:
    """Run the whole demo into ``out_dir``; returns ``metrics.json`` content."""
    from ..learn.feature_cache import clear_shared_caches
    from ..model import MonoForce
    from ..physics import Robot
    from .pipeline import Models, evaluate_splits
    from .report import aggregate_seeds, metrics_json, write_tables
    from .run import EvalConfig

    out_dir = Path(out_dir)
    log = Log()
    atomic_write_text(out_dir / "demo_config.json", json.dumps(dataclasses.asdict(cfg), indent=2))
    per_seed, figures, ood_results = [], [], []
    for seed in cfg.seeds:
        root = out_dir / f"seed{seed}"
        data = generate_worlds(cfg, root / "world", seed, log)
        # the validation worlds are labelled too: model selection uses L = L_t + λ_g L_g on them
        fit_labels(cfg, [q for sc in ("rigid", "vegetation") for sp in ("train", "val") for q in data[(sc, sp)]], log)
        completion = train_completion_net(cfg, data[("rigid", "train")] + data[("vegetation", "train")],
                                          root / "completion.pt", log)
        ckpts = {name: train_variant(cfg, name, data, root / "runs", seed, log) for name in VARIANTS}
        training_curves_figure(root / "runs", root / "figures" / "training_curves.png")
        figures.append((f"Training vs validation (held-out worlds) loss L, seed {seed}",
                        f"seed{seed}/figures/training_curves.png"))
        models = Models(completion=completion, robot=Robot.preset(cfg.robot),
                        **{name: MonoForce.from_checkpoint(p) for name, p in ckpts.items()})
        log("evaluating on the rigid and vegetation test splits")
        res = evaluate_splits({"rigid": data[("rigid", "test")], "vegetation": data[("vegetation", "test")]},
                              models, root, grid=cfg.grid, config=EvalConfig(horizon=cfg.eval_horizon))
        per_seed.append(res)
        log("out-of-distribution case: driving into a wall (Fig. 6)")
        from .ood import wall_case

        ood = wall_case({k: getattr(models, k) for k in ("monoforce", "monoforce_no_geom", "lss_geom")},
                        models.robot, root / "figures" / "ood_wall.png", cfg.image_size, grid=cfg.grid, seed=seed + 7)
        ood_results.append(ood)
        figures.append((f"Out-of-distribution: a wall 3 m ahead, seed {seed} (cf. paper Fig. 6)",
                        f"seed{seed}/figures/ood_wall.png"))
        figures += [(f"Qualitative comparison, {s} test split, seed {seed} (cf. paper Fig. 5)",
                     f"seed{seed}/figures/qualitative_{s}.png") for s in ("rigid", "vegetation")]
        clear_shared_caches()  # the next seed trains on other worlds: they would never hit this seed's entries
    agg = aggregate_seeds(per_seed)
    write_tables(agg, out_dir)
    metrics = metrics_json(agg)
    atomic_write_text(out_dir / "metrics.json", json.dumps(metrics, indent=2, sort_keys=True))
    atomic_write_text(out_dir / "ood_wall.json", json.dumps(ood_results, indent=2))
    _write_demo_report(out_dir, cfg, agg, figures, log, ood_results)
    log(f"done: {out_dir / 'report.html'}")
    return metrics


def _claim(agg: dict, margin: float = 0.1) -> str:
    """The verdict: every image row against flat ground (the baseline each must beat), then the
    paper's claim — on vegetation MonoForce beats every other source by > ``margin`` (relative) in
    both Δx and ΔR; on rigid terrain all sources are comparable."""
    from .report import flat_ground_verdict

    veg, rig = agg.get("vegetation", {}), agg.get("rigid", {})
    lines = flat_ground_verdict(agg)
    if "monoforce" in veg:
        m = veg["monoforce"]
        for other in ("lidar_interp", "lidar_completion", "lss_geom", "flat_ground"):
            if other not in veg:
                continue
            o = veg[other]
            better = m["dx_m"] < (1 - margin) * o["dx_m"] and m["dR_deg"] < (1 - margin) * o["dR_deg"]
            lines.append(f"Vegetation, MonoForce vs {other}: Δx {m['dx_m']:.3f} vs {o['dx_m']:.3f} m, ΔR "
                         f"{m['dR_deg']:.2f} vs {o['dR_deg']:.2f}° — {'clearly better' if better else 'NOT clearly better'} "
                         f"(> {margin:.0%} in both).")
    if rig:
        dxs = {k: v["dx_m"] for k, v in rig.items() if k != "oracle" and math.isfinite(v["dx_m"])}
        if dxs:
            lines.append(f"Rigid split: Δx ranges {min(dxs.values()):.3f}–{max(dxs.values()):.3f} m across methods "
                         f"({', '.join(f'{k} {v:.3f}' for k, v in dxs.items())}).")
    return "\n\n".join(lines) or "No comparable results."


def _ood_markdown(ood_results: list) -> str:
    if not ood_results:
        return "Not run."
    from .ood import WALL_SEEN_M

    lines = ["| seed | source | blocked by the wall | flipped | max x [m] | height over the wall's cells [m] |",
             "|---|---|---|---|---|---|"]
    for seed, res in enumerate(ood_results):
        for name, r in res.items():
            lines.append(f"| {seed} | {name} | {r['blocked']} | {r['flipped']} | {r['max_x_m']:.2f} "
                         f"| {r['wall_height_m']:.2f} |")
    return ("The robot drives straight at 0.6 m/s toward a 1.2 m wall 3 m ahead (truth = the world's physics). "
            "The last column is the median height of the simulated map (H_t; LSS: H_g) over the wall's cells above "
            f"the true ground; a model predicts the wall when it is at least {WALL_SEEN_M} m.\n\n" + "\n".join(lines))


def _write_demo_report(out_dir: Path, cfg: DemoConfig, agg: dict, figures: list, log, ood_results=()):
    from .report import ablation_markdown, table_markdown, write_report

    tables = "\n".join([table_markdown(agg, s) for s in ("rigid", "vegetation") if s in agg] +
                       ([ablation_markdown(agg)] if "vegetation" in agg else []))
    steps_text = (f"{cfg.pretrain_steps + cfg.finetune_steps} training steps per image model on both scenes at once"
                  if cfg.joint_stage else
                  f"{cfg.pretrain_steps} + {cfg.finetune_steps} training steps per image model (rigid, then vegetation)")
    sections = [
        ("What was run", f"Seeds {cfg.seeds}; robot {cfg.robot}; per scene {cfg.train_sequences} train "
                         f"(difficulties {', '.join(str(d) for d in cfg.train_difficulties)}), {cfg.val_sequences} "
                         f"validation and {cfg.test_sequences} test sequence(s), one world each, of "
                         f"{cfg.frames_of('train')} (train) / {cfg.frames} frames; "
                         f"{steps_text}; "
                         f"images {cfg.image_size[0]}x{cfg.image_size[1]}; "
                         f"grid {cfg.grid_size} x {cfg.resolution} m; labels fitted over {cfg.label_horizon} s; "
                         f"evaluation horizon {cfg.eval_horizon} s. Spread (±) is the standard deviation over seeds."),
        ("The claim", _claim(agg)),
        ("Tables", tables),
        ("Out-of-distribution: a wall", _ood_markdown(list(ood_results))),
    ]
    write_report(out_dir, "MonoForce demo on the synthetic off-road world", sections, figures)
