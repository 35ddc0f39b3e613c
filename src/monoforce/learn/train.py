"""The trainer behind ``monoforce train CONFIG`` (paper, "Learning and losses").

``train(config)`` trains the terrain encoder of a :class:`monoforce.model.MonoForce`
with ``L_t + λ_g L_g`` (+ ``w_τ L_τ`` through the physics when
``loss.traj_weight > 0``), validates every epoch by the paper's criterion
``L = L_t + λ_g L_g``, and writes into ``out_dir``:

* ``last.pt`` — everything for an exact resume (model, optimizer, scheduler,
  python/numpy/torch RNG states, epoch and step, config, robot, grid);
* ``best.pt`` — the model with the lowest validation L so far;
* ``train.csv`` / ``val.csv`` — logs (TensorBoard too when installed and enabled);
* ``config.yaml`` — the resolved config.

Determinism: the shuffling order depends only on ``(seed, epoch)``
(``DistributedSampler`` seeded with ``seed``), image augmentation draws from a
generator seeded by ``(seed, step, rank)``, DataLoader workers are seeded from a
per-epoch generator, and the global RNG states are checkpointed, so a resumed
run continues exactly as the uninterrupted one (tested). On CPU
``torch.use_deterministic_algorithms(True, warn_only=True)`` is set.

DDP: under ``torchrun`` (``WORLD_SIZE`` > 1) each process trains on its shard of
every epoch (``DistributedSampler``), gradients are all-reduced (gloo on CPU,
nccl on CUDA) and only rank 0 writes files.
"""
from __future__ import annotations

import math
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from ..utils.batch import batch_field
from ..errors import ConfigError, DataFormatError
from ..utils.io import atomic_save_torch, atomic_write_text
from .config import TrainConfig, config_from_dict, dump_config, load_config
from .runtime import (CsvLog, SkipSampler, batch_size_of, derived_seed, replace_fields, resolve_device,  # noqa: F401
                      rng_state, seed_everything, set_rng_state, tensorboard_writer, to_device)
from .losses import compute_losses, state_from_pose, trajectory_loss  # noqa: F401  (the losses of one batch)

_replace_fields = replace_fields  # the name the feature cache imported before

# --------------------------------------------------------------------------- data


def find_sequences(paths, base_dir=None) -> list[Path]:
    """Sequence folders from a config's list of sequence folders or folders holding sequences.

    Relative paths resolve against ``base_dir`` first, then the current directory; what counts as a
    sequence is :func:`monoforce.data.sequence.is_sequence_dir` (found by :func:`monoforce.data.find_sequences`).
    """
    from ..data.sequence import find_sequences as sequences_below

    out = []
    for p in paths:
        p = Path(p).expanduser()
        if not p.is_absolute() and base_dir is not None and (Path(base_dir) / p).exists():
            p = Path(base_dir) / p
        if not p.exists():
            raise DataFormatError(
                f"data path {str(p)!r} does not exist. Generate a synthetic world with e.g. "
                f"`monoforce world generate --out {p} --scene rigid --sequences 4` and label it with "
                f"`monoforce fit-terrain {p}`, or point data.train / data.val at your sequences")
        subs = sequences_below(p)
        if not subs:
            raise DataFormatError(f"data path {str(p)!r} is neither a sequence (meta.yaml, or the ROUGH "
                                  f"calibration/ + images/ layout) nor a folder of sequences")
        out.extend(subs)
    return out


class _Subset(Dataset):
    def __init__(self, dataset, indices):
        self.dataset, self.indices = dataset, list(indices)
        self.collate_fn = getattr(dataset, "collate_fn", None)

    def __len__(self):
        return len(self.indices)

    def __getitem__(self, i):
        return self.dataset[self.indices[i]]


def _cap(dataset, max_samples, seed):
    if max_samples is None or len(dataset) <= max_samples:
        return dataset
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(dataset), generator=g)[:max_samples].sort().values.tolist()
    return _Subset(dataset, idx)


def build_datasets(cfg: TrainConfig):
    """Train / validation ``MonoforceDataset``s from ``cfg.data`` (sequence-level split when val is empty)."""
    from ..data import MonoforceDataset

    train_seqs = find_sequences(cfg.data.train, cfg.base_dir)
    if cfg.data.val:
        val_seqs = find_sequences(cfg.data.val, cfg.base_dir)
    else:
        n_val = int(round(cfg.data.val_fraction * len(train_seqs)))
        if cfg.data.val_fraction > 0 and len(train_seqs) >= 2:
            n_val = max(1, n_val)
        val_seqs = train_seqs[len(train_seqs) - n_val:] if n_val else []
        train_seqs = train_seqs[:len(train_seqs) - n_val]
    kwargs = dict(horizon=cfg.data.horizon, grid=cfg.grid.spec(), image_size=tuple(cfg.data.image_size))
    if cfg.data.cameras is not None:
        kwargs["cameras"] = list(cfg.data.cameras)
    kwargs.update(cfg.data.dataset_kwargs)

    def make(seqs):
        if not seqs:
            return None
        try:
            return MonoforceDataset([str(s) for s in seqs], **kwargs)
        except TypeError as exc:
            raise ConfigError(f"data.dataset_kwargs / data fields rejected by MonoforceDataset: {exc}") from None

    kwargs.setdefault("cache_dir", str(Path(cfg.out_dir) / "hm_cache"))  # lidar heightmaps, computed once
    kwargs.setdefault("frames_with_images_only", True)  # the world generator may render every k-th frame
    train_ds, val_ds = make(train_seqs), make(val_seqs)
    if train_ds is None or len(train_ds) == 0:
        raise DataFormatError(f"no training samples in {cfg.data.train}")
    train_ds = _cap(train_ds, cfg.data.max_samples, cfg.seed)
    if val_ds is not None:
        val_ds = _cap(val_ds, cfg.data.max_samples, cfg.seed + 1)
    return train_ds, val_ds


def _collate_for(dataset):
    fn = getattr(dataset, "collate_fn", None)
    if fn is not None:
        return fn
    try:
        from ..data import collate_samples

        return collate_samples
    except ImportError:
        from torch.utils.data import default_collate

        return default_collate


def _worker_init(worker_id):
    # each worker's torch seed is set by the DataLoader from its (seeded) generator; derive the others
    s = torch.initial_seed() % 2**32
    random.seed(s)
    np.random.seed(s)


# --------------------------------------------------------------------------- model


def build_model(cfg: TrainConfig, encoder_factory: Callable | None = None):
    """A :class:`MonoForce` whose encoder config is ``cfg.model.encoder`` + image size + grid from cfg."""
    from ..model import MonoForce, build_encoder

    enc = dict(cfg.model.encoder)
    tied = {"image_size": list(cfg.data.image_size), "grid_resolution": cfg.grid.resolution,
            "grid_size": cfg.grid.size}
    for key, value in tied.items():
        if key in enc and (list(enc[key]) if isinstance(enc[key], (list, tuple)) else enc[key]) != value:
            src = "data.image_size" if key == "image_size" else "grid"
            raise ConfigError(f"model.encoder.{key} = {enc[key]!r} disagrees with {src} ({value!r}); "
                              f"set it through {src} only")
        enc[key] = value
    if "height_init" not in enc:
        # start H_g at the robot's ground level: base_link is the map origin, the ground is below it
        from ..physics import Robot

        enc["height_init"] = float(Robot.preset(cfg.model.robot).points[:, 2].min())
    try:
        encoder = (encoder_factory or build_encoder)(enc)
    except ConfigError as exc:
        raise ConfigError(f"model.encoder: {exc}") from None
    except TypeError as exc:
        raise ConfigError(f"model.encoder: {exc}") from None
    return MonoForce(encoder, cfg.model.robot, cfg.grid.spec(), dt=cfg.model.dt, encoder_config=enc,
                     image_size=cfg.data.image_size, simulate_kwargs=cfg.model.simulate_kwargs)


def _augmentation_config(model):
    try:
        from ..encoder.config import EncoderConfig

        return EncoderConfig.from_dict(dict(model.encoder_config)).augmentation
    except Exception:
        return None


def prepare_images(model, batch, train: bool, generator: torch.Generator | None):
    """Resize/crop (and in training randomly augment) the batch images to the encoder input size.

    Adds ``post_rot`` / ``post_tran`` (the matching pixel post-transforms) to the batch.
    A no-op (identity transforms) when the images already have the encoder size and ``train`` is False.
    """
    images = batch_field(batch, "images")
    out_size = tuple(model.image_size) if model.image_size else tuple(images.shape[-2:])
    if not train and tuple(images.shape[-2:]) == out_size:
        return batch
    from ..encoder.augment import augment_images

    images, post_rot, post_tran = augment_images(images, out_size, _augmentation_config(model), train=train,
                                                 generator=generator)
    old_rot, old_tran = batch_field(batch, "post_rot"), batch_field(batch, "post_tran")
    if old_rot is not None:  # compose with transforms the loader already applied
        post_tran = (post_rot @ old_tran.unsqueeze(-1)).squeeze(-1) + post_tran
        post_rot = post_rot @ old_rot
    return _replace_fields(batch, images=images, post_rot=post_rot, post_tran=post_tran)


# --------------------------------------------------------------------------- the trainer


def _make_scheduler(optimizer, cfg: TrainConfig, total_steps: int, steps_per_epoch: int):
    o = cfg.optim

    def factor(step: int) -> float:
        warm = min(1.0, (step + 1) / o.warmup_steps) if o.warmup_steps > 0 else 1.0
        if o.scheduler == "constant":
            return warm
        if o.scheduler == "step":
            return warm * o.step_gamma ** (step // max(1, o.step_every_epochs * steps_per_epoch))
        progress = min(1.0, step / max(1, total_steps))
        return warm * 0.5 * (1.0 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def _param_groups(encoder, o) -> list[dict]:
    """The trainable parameters: the image trunk's at ``lr * trunk_lr_scale`` (a pretrained trunk is
    fine-tuned more gently than the randomly initialised layers after it), the rest at ``lr``. A frozen
    trunk has none; at scale 1 they are a single list (the optimizer state of older checkpoints)."""
    params = [p for p in encoder.parameters() if p.requires_grad]
    trunk_module = getattr(getattr(encoder, "cam_encoder", None), "trunk", None)  # custom encoders may have none
    if o.trunk_lr_scale == 1.0 or trunk_module is None:  # one group, as checkpoints written before the option have
        return params
    trunk = {id(p) for p in trunk_module.parameters()}
    groups = [{"params": [p for p in params if id(p) not in trunk], "lr": o.lr},
              {"params": [p for p in params if id(p) in trunk], "lr": o.lr * o.trunk_lr_scale}]
    return [g for g in groups if g["params"]]


def _make_optimizer(params, o):
    if o.name == "adamw":
        return torch.optim.AdamW(params, lr=o.lr, weight_decay=o.weight_decay)
    if o.name == "adam":
        return torch.optim.Adam(params, lr=o.lr, weight_decay=o.weight_decay)
    return torch.optim.SGD(params, lr=o.lr, momentum=o.momentum, weight_decay=o.weight_decay)


@dataclass
class TrainResult:
    out_dir: Path
    step: int
    epoch: int
    best_val: float | None
    last_val: dict | None
    history: list = field(default_factory=list)  # per-epoch validation rows
    stopped_early: bool = False


def _load_init(model, path, cfg):
    from ..model import load_checkpoint

    ckpt = load_checkpoint(path)
    grid = {"resolution": cfg.grid.resolution, "size": cfg.grid.size}
    if ckpt["grid"] != grid:
        raise ConfigError(f"init_from {path!r} was trained on grid {ckpt['grid']}, this config uses {grid}")
    if ckpt["robot"] != model.robot_name:
        raise ConfigError(f"init_from {path!r} was trained for robot {ckpt['robot']!r}, this config uses "
                          f"{model.robot_name!r}")
    p = next(model.encoder.parameters())
    state = {k: (v.to(p.dtype) if v.is_floating_point() else v) for k, v in ckpt["model"].items()}
    try:
        model.encoder.load_state_dict(state)
    except RuntimeError as exc:
        raise ConfigError(f"init_from {path!r}: weights do not fit this model.encoder config: {exc}") from None


def train(config: TrainConfig | dict | str | os.PathLike = "default", *, train_dataset=None, val_dataset=None,
          encoder_factory: Callable | None = None, stop_after_steps: int | None = None,
          overrides=None) -> TrainResult:
    """Train a MonoForce terrain encoder.

    Args:
        config: a :class:`TrainConfig`, a nested dict, or a YAML path / shipped config name.
        train_dataset, val_dataset: datasets to use instead of building them from ``config.data``
            (items are ``Sample``s or dicts; a ``collate_fn`` attribute, else
            ``monoforce.data.collate_samples``, batches them). ``val_dataset=None`` with a
            given ``train_dataset`` skips validation.
        encoder_factory: callable(encoder config dict) -> nn.Module replacing the LSS encoder
            (tests use tiny stand-ins).
        stop_after_steps: stop (after writing ``last.pt``) once this many steps are done in total —
            simulates an interrupted run; resuming continues it exactly.
        overrides: ``["optim.lr=1e-4", ...]`` applied when ``config`` is a path or name.

    Returns:
        :class:`TrainResult`.
    """
    if isinstance(config, TrainConfig):
        cfg = config.validate()
    elif isinstance(config, dict):
        cfg = config_from_dict(config)
    else:
        cfg = load_config(config, overrides)

    # ---- process group / device ------------------------------------------------
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    distributed = world_size > 1
    device = resolve_device(cfg.device)
    created_group = False
    if distributed and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        created_group = True
    rank = dist.get_rank() if distributed else 0
    if device.type == "cuda":
        torch.cuda.set_device(device)
    is_main = rank == 0
    threads_before = torch.get_num_threads()
    try:
        result = _train(cfg, device, distributed, rank, world_size, is_main, train_dataset, val_dataset,
                        encoder_factory, stop_after_steps)
        if created_group:
            # every rank reaches the end before any tears the group down: rank 0 still writes its last
            # checkpoint, and a gloo rank whose peer closes the group mid-exchange aborts (SIGABRT)
            dist.barrier()
        return result
    finally:
        torch.set_num_threads(threads_before)
        if created_group:
            dist.destroy_process_group()


@dataclass
class _Progress:
    """Where a run stands: what ``last.pt`` stores so a resumed run continues exactly."""

    step: int = 0
    epoch: int = 0  # the epoch to (re)start
    batch_in_epoch: int = 0  # batches of ``epoch`` already done
    best_val: float | None = None
    history: list = field(default_factory=list)


_TRAIN_COLS = ["epoch", "step", "loss", "L", "L_t", "L_g", "L_tau", "L_f", "L_depth", "L_s", "lr", "samples_per_s",
               "time_s"]
_VAL_COLS = ["epoch", "step", "L", "L_t", "L_g", "L_tau", "best"]


class _RunLogs:
    """``train.csv``, ``val.csv``, ``config.yaml`` and TensorBoard of the main process (no-ops elsewhere)."""

    def __init__(self, out_dir: Path, cfg, is_main: bool, resume_step: int):
        self.train_log = self.val_log = self.tb = None
        if is_main:
            self.train_log = CsvLog(out_dir / "train.csv", _TRAIN_COLS, resume_step=resume_step)
            self.val_log = CsvLog(out_dir / "val.csv", _VAL_COLS, resume_step=resume_step)
            atomic_write_text(out_dir / "config.yaml", dump_config(cfg))
            self.tb = tensorboard_writer(cfg.log.tensorboard, out_dir)

    def write(self, split: str, row: dict, step: int, keys) -> None:
        log = self.train_log if split == "train" else self.val_log
        if log is None:
            return
        log.write(row)
        if self.tb is not None:
            for k in keys:
                if k in row:
                    self.tb.add_scalar(f"{split}/{k}", row[k], step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _configure_process(cfg) -> None:
    """Threads, deterministic algorithms and the global seeds of this process."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False
    seed_everything(cfg.seed)


def _with_encoder_defaults(model: dict | None) -> dict | None:
    """The ``model`` section of a config with every encoder key it leaves out set to its
    :class:`~monoforce.encoder.config.EncoderConfig` default: a key a run did not set means its default, so a
    run written before a new encoder option existed resumes with that option at its default."""
    import dataclasses

    from ..encoder.config import EncoderConfig

    if not isinstance(model, dict) or not isinstance(model.get("encoder"), dict):
        return model
    defaults = {f.name: f.default for f in dataclasses.fields(EncoderConfig) if f.default is not dataclasses.MISSING}
    return {**model, "encoder": {**defaults, **model["encoder"]}}


def _resume(path: Path, cfg, model, optimizer, scheduler, rank: int) -> _Progress:
    """Restore model, optimizer, scheduler and this rank's RNG state from ``last.pt``."""
    from ..utils.torchfile import load_torch_file  # weights_only: plain data, never code

    ckpt = load_torch_file(path, "training checkpoint")
    if _with_encoder_defaults(ckpt.get("config", {}).get("model")) != _with_encoder_defaults(cfg.to_dict()["model"]) \
            or ckpt.get("grid") != {
            "resolution": cfg.grid.resolution, "size": cfg.grid.size}:
        raise ConfigError(f"{path} was written with a different model/grid config; "
                          f"use another out_dir or set resume: false")
    model.encoder.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    scheduler.load_state_dict(ckpt["scheduler"])
    rng = ckpt["rng"]
    if isinstance(rng, list):  # one state per rank of the run that wrote it
        rng = rng[rank] if rank < len(rng) else rng[0]
    set_rng_state(rng)
    return _Progress(step=ckpt["step"], epoch=ckpt["epoch"], batch_in_epoch=ckpt["batch_in_epoch"],
                     best_val=ckpt.get("best_val"), history=list(ckpt.get("history", [])))


def _save_checkpoint(path: Path, model, optimizer, scheduler, cfg, progress: _Progress, epoch: int,
                     batch_in_epoch: int, val_metrics=None, distributed=False, world_size=1,
                     is_main=True) -> None:
    """Write ``last.pt`` atomically (every rank must call it: the RNG states are gathered)."""
    rng = rng_state()
    if distributed:  # every rank's RNG state, so each continues exactly
        gathered = [None] * world_size
        dist.all_gather_object(gathered, rng)
        rng = gathered
    if not is_main:
        return
    payload = model.checkpoint_payload()
    payload.update(
        optimizer=optimizer.state_dict(), scheduler=scheduler.state_dict(), rng=rng, epoch=epoch,
        batch_in_epoch=batch_in_epoch, step=progress.step, config=cfg.to_dict(), best_val=progress.best_val,
        history=progress.history, val_metrics=val_metrics, world_size=world_size,
        trained_on={"train": [str(p) for p in cfg.data.train], "val": [str(p) for p in cfg.data.val],
                    "init_from": cfg.init_from},
    )
    atomic_save_torch(payload, path)


def _promote_best(out_dir: Path) -> None:
    """``best.pt`` := ``last.pt`` (copied, then renamed: never a half-written best.pt)."""
    import shutil

    tmp = out_dir / ".best.pt.tmp"
    shutil.copyfile(out_dir / "last.pt", tmp)
    os.replace(tmp, out_dir / "best.pt")


def _progress_bar(cfg, epoch, skip, steps_per_epoch, total_steps, step):
    from tqdm import tqdm

    # the epochs and steps this run will really do (a step budget can end it before cfg.optim.epochs)
    n_epochs = min(cfg.optim.epochs, math.ceil(total_steps / max(1, steps_per_epoch)))
    budget = f", step budget {total_steps}" if total_steps < cfg.optim.epochs * steps_per_epoch else ""
    return tqdm(total=min(steps_per_epoch, skip + total_steps - step), initial=skip,
                desc=f"epoch {epoch + 1}/{n_epochs}{budget}", leave=False, dynamic_ncols=True)


def _train_step(model, encoder, batch, cfg, cache, optimizer, scheduler, step: int, rank: int) -> dict:
    """One optimiser step on one batch; returns the batch's losses."""
    extra = None
    if cache is not None:
        batch, extra = cache.prepare(model, batch, step=step, rank=rank, train=cfg.data.augment)
    else:
        gen = torch.Generator(device="cpu").manual_seed(derived_seed(cfg.seed, step, rank, 3))
        batch = prepare_images(model, batch, train=cfg.data.augment, generator=gen)
    losses = compute_losses(model, batch, cfg.loss, encoder=encoder, encoder_kwargs=extra)
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    if cfg.optim.grad_clip:
        torch.nn.utils.clip_grad_norm_(model.encoder.parameters(), cfg.optim.grad_clip)
    optimizer.step()
    scheduler.step()
    return losses


def _loss_row(losses: dict) -> dict:
    """The logged columns of one batch's losses, as floats."""
    return {k: float(v.detach()) if isinstance(v, torch.Tensor) else float(v)
            for k, v in losses.items() if k in _TRAIN_COLS}


def _record_validation(metrics: dict, run: _Progress, epoch: int, logs: _RunLogs):
    """Append one validation row to the history and the logs; returns ``(row, improved)``."""
    improved = run.best_val is None or metrics["L"] < run.best_val
    if improved:
        run.best_val = metrics["L"]
    row = dict(metrics, epoch=epoch, step=run.step, best=improved)
    run.history.append(row)
    logs.write("val", row, run.step, ("L", "L_t", "L_g", "L_tau"))
    return row, improved


def _epoch_loader(cfg, dataset, sampler, epoch: int, rank: int) -> DataLoader:
    """The training batches of one epoch; worker seeds depend only on ``(seed, epoch, rank)``."""
    g = torch.Generator().manual_seed(derived_seed(cfg.seed, epoch, rank, 17))
    return DataLoader(dataset, batch_size=cfg.data.batch_size, sampler=sampler, num_workers=cfg.data.num_workers,
                      collate_fn=_collate_for(dataset), generator=g, worker_init_fn=_worker_init,
                      persistent_workers=False, pin_memory=False)


def _setup(cfg, device, distributed, rank, world_size, train_ds, encoder_factory, resume_path: Path):
    """Model (+ DDP wrapper), optimiser and schedule over the step budget, restored from ``resume_path``
    when resuming."""
    model = build_model(cfg, encoder_factory).to(device)
    resuming = cfg.resume and resume_path.is_file()
    if cfg.init_from and not resuming:
        _load_init(model, cfg.init_from, cfg)
    encoder = model.encoder
    if distributed:
        encoder = nn.parallel.DistributedDataParallel(
            model.encoder, device_ids=[device.index] if device.type == "cuda" else None)
    train_sampler = DistributedSampler(train_ds, num_replicas=world_size, rank=rank, shuffle=True,
                                       seed=cfg.seed, drop_last=False)
    steps_per_epoch = math.ceil(len(train_sampler) / cfg.data.batch_size)
    total_steps = cfg.optim.epochs * steps_per_epoch
    if cfg.optim.max_steps is not None:
        total_steps = min(total_steps, cfg.optim.max_steps)
    optimizer = _make_optimizer(_param_groups(model.encoder, cfg.optim), cfg.optim)
    scheduler = _make_scheduler(optimizer, cfg, total_steps, steps_per_epoch)
    run = _resume(resume_path, cfg, model, optimizer, scheduler, rank) if resuming else _Progress()
    return model, encoder, optimizer, scheduler, run, resuming, train_sampler, steps_per_epoch, total_steps


def _train(cfg, device, distributed, rank, world_size, is_main, train_ds, val_ds, encoder_factory,
           stop_after_steps) -> TrainResult:
    _configure_process(cfg)
    out_dir = Path(cfg.out_dir)  # relative to the working directory (data paths may be config-relative)
    if is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
    if train_ds is None:
        train_ds, val_ds = build_datasets(cfg)

    # ---- model, optimiser, schedule, resume -------------------------------------
    model, encoder, optimizer, scheduler, run, resuming, train_sampler, steps_per_epoch, total_steps = _setup(
        cfg, device, distributed, rank, world_size, train_ds, encoder_factory, out_dir / "last.pt")
    bs = cfg.data.batch_size
    cache = None
    if cfg.data.feature_cache:
        from .feature_cache import shared_cache

        # after init_from / resume: the trunk's weights decide which cached features are valid
        cache = shared_cache(model, cfg.data.augment_variants, cfg.seed, cfg.data.augment)
    logs = _RunLogs(out_dir, cfg, is_main, resume_step=run.step if resuming else -1)

    def save(epoch, batch_in_epoch, val_metrics=None):
        _save_checkpoint(out_dir / "last.pt", model, optimizer, scheduler, cfg, run, epoch, batch_in_epoch,
                         val_metrics, distributed, world_size, is_main)

    # ---- epochs ------------------------------------------------------------------
    stopped = False
    epoch = run.epoch
    last_val = run.history[-1] if run.history else None
    t_start = time.perf_counter()
    for epoch in range(run.epoch, cfg.optim.epochs):
        if run.step >= total_steps:
            break
        train_sampler.set_epoch(epoch)
        skip = run.batch_in_epoch if epoch == run.epoch else 0
        sampler = SkipSampler(train_sampler, skip * bs) if skip else train_sampler
        model.train()
        pbar = (_progress_bar(cfg, epoch, skip, steps_per_epoch, total_steps, run.step)
                if is_main and cfg.log.progress else None)
        b_in_epoch = skip
        t_last, n_last = time.perf_counter(), 0
        for batch in _epoch_loader(cfg, train_ds, sampler, epoch, rank):
            if run.step >= total_steps:
                break
            batch = to_device(batch, device)
            losses = _train_step(model, encoder, batch, cfg, cache, optimizer, scheduler, run.step, rank)
            run.step += 1
            b_in_epoch += 1
            n_last += batch_size_of(batch) * world_size
            if pbar is not None:
                pbar.update(1)
                pbar.set_postfix(loss=f"{float(losses['loss'].detach()):.4g}")
            if is_main and (run.step % cfg.log.every_steps == 0 or run.step == total_steps):
                now = time.perf_counter()
                logs.write("train", dict(_loss_row(losses), epoch=epoch, step=run.step, lr=scheduler.get_last_lr()[0],
                                         samples_per_s=n_last / max(now - t_last, 1e-9), time_s=now - t_start),
                           run.step, ("loss", "L", "L_t", "L_g", "L_tau"))
                t_last, n_last = now, 0
            if cfg.log.checkpoint_every_steps and run.step % cfg.log.checkpoint_every_steps == 0:
                save(epoch, b_in_epoch)
            if stop_after_steps is not None and run.step >= stop_after_steps:
                stopped = True
                break
        if pbar is not None:
            pbar.close()
        if stopped:
            save(epoch, b_in_epoch)
            break

        # ---- validation (the paper's model-selection criterion L) -------------------
        last_val, improved = None, False
        if val_ds is not None:
            last_val, improved = _record_validation(
                validate(model, val_ds, cfg, device, distributed, rank, world_size, cache=cache), run, epoch, logs)
        save(epoch + 1, 0, last_val)
        if is_main and (improved or val_ds is None):
            _promote_best(out_dir)
    logs.close()
    return TrainResult(out_dir=out_dir, step=run.step, epoch=epoch, best_val=run.best_val,
                       last_val=last_val, history=run.history, stopped_early=stopped)


@torch.no_grad()
def validate(model, val_ds, cfg, device, distributed=False, rank=0, world_size=1, cache=None) -> dict:
    """Mean ``L``, ``L_t``, ``L_g`` (and ``L_tau`` when enabled) over the validation set (sample-weighted).

    ``cache``: a :class:`~monoforce.learn.feature_cache.TrunkFeatureCache` (eval-transform entries)."""
    sampler = DistributedSampler(val_ds, num_replicas=world_size, rank=rank, shuffle=False, drop_last=False)
    loader = DataLoader(val_ds, batch_size=cfg.data.batch_size, sampler=sampler, num_workers=cfg.data.num_workers,
                        collate_fn=_collate_for(val_ds))
    was_training = model.training
    model.eval()
    keys = ["L", "L_t", "L_g"] + (["L_tau"] if cfg.loss.traj_weight > 0 else [])
    sums = torch.zeros(len(keys) + 1, dtype=torch.float64)
    for batch in loader:
        extra = None
        if cache is not None:
            batch, extra = cache.prepare(model, to_device(batch, device), train=False)
        else:
            batch = prepare_images(model, to_device(batch, device), train=False, generator=None)
        n = batch_size_of(batch)
        losses = compute_losses(model, batch, cfg.loss, encoder_kwargs=extra)
        sums[:-1] += torch.tensor([float(losses[k]) * n for k in keys], dtype=torch.float64)
        sums[-1] += n
    if distributed:
        sums = sums.to(device)
        dist.all_reduce(sums)
        sums = sums.cpu()
    model.train(was_training)
    n = max(float(sums[-1]), 1.0)
    return {k: float(sums[i]) / n for i, k in enumerate(keys)}


def export_checkpoint(src, dst, weights_dtype=torch.float16, extra: dict | None = None) -> Path:
    """Write a small inference checkpoint (model + config, no optimizer/RNG; weights in ``weights_dtype``)."""
    from ..model import load_checkpoint

    ckpt = load_checkpoint(src)
    keep = {k: ckpt[k] for k in ("format", "version", "encoder_config", "robot", "grid", "dt", "image_size",
                                 "simulate_kwargs", "config", "epoch", "step", "best_val", "val_metrics",
                                 "history", "trained_on") if k in ckpt}
    keep["model"] = {k: (v.to(weights_dtype) if v.is_floating_point() else v) for k, v in ckpt["model"].items()}
    keep["weights_dtype"] = str(weights_dtype).replace("torch.", "")
    keep.update(extra or {})
    atomic_save_torch(keep, dst)
    return Path(dst)
