"""What a training run needs besides the model: device choice, seeding and RNG state (for exact resume),
moving batches to a device, and the CSV / TensorBoard logs."""
from __future__ import annotations

import csv
import dataclasses
import os
import random
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Sampler

from ..errors import ConfigError
from ..utils.batch import batch_field
from ..utils.io import atomic_write_text


def resolve_device(name: str) -> torch.device:
    """``auto`` -> cuda if available else cpu; ``cuda`` under torchrun -> ``cuda:LOCAL_RANK``."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"device is {name!r} but CUDA is not available (use device: auto or cpu)")
        if name == "cuda" and "LOCAL_RANK" in os.environ:
            name = f"cuda:{int(os.environ['LOCAL_RANK'])}"
    return torch.device(name)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def derived_seed(*parts: int) -> int:
    """A well-mixed 63-bit seed from integers (same parts, same seed)."""
    return int(np.random.SeedSequence([int(p) % 2**32 for p in parts]).generate_state(2, dtype=np.uint32)
               .astype(np.uint64).dot(np.array([1, 2**31], dtype=np.uint64)) % np.uint64(2**63))


def rng_state() -> dict:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"].cpu() if hasattr(state["torch"], "cpu") else state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def to_device(obj, device, dtype=None):
    """Move every tensor inside a batch (dict / list / tuple / dataclass) to ``device``."""
    if isinstance(obj, torch.Tensor):
        if dtype is not None and obj.is_floating_point():
            return obj.to(device=device, dtype=dtype)
        return obj.to(device)
    if isinstance(obj, dict):
        return {k: to_device(v, device, dtype) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_device(v, device, dtype) for v in obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.replace(obj, **{f.name: to_device(getattr(obj, f.name), device, dtype)
                                           for f in dataclasses.fields(obj) if f.init})
    return obj


def batch_size_of(batch) -> int:
    images = batch_field(batch, "images")
    return int(images.shape[0])


def replace_fields(batch, **fields):
    """A copy of ``batch`` (dict or dataclass) with ``fields`` replaced."""
    if isinstance(batch, dict):
        out = dict(batch)
        out.update(fields)
        return out
    if dataclasses.is_dataclass(batch):
        known = {f.name for f in dataclasses.fields(batch)}
        if set(fields) <= known:
            return dataclasses.replace(batch, **fields)
    # objects without those fields: fall back to a dict view
    out = {k: getattr(batch, k) for k in dir(batch) if not k.startswith("_") and not callable(getattr(batch, k))}
    out.update(fields)
    return out


class SkipSampler(Sampler):
    """The indices of ``sampler`` after the first ``skip`` (resuming in the middle of an epoch)."""

    def __init__(self, sampler: Sampler, skip: int):
        self.sampler, self.skip = sampler, int(skip)

    def __iter__(self):
        it = iter(self.sampler)
        for _ in range(self.skip):
            next(it, None)
        yield from it

    def __len__(self):
        return max(0, len(self.sampler) - self.skip)


class CsvLog:
    """Append-only CSV with a fixed header; on resume rows after ``step`` are dropped (atomically)."""

    def __init__(self, path: Path, columns: list[str], resume_step: int | None = None):
        self.path, self.columns = Path(path), list(columns)
        rows = []
        if resume_step is not None and self.path.exists():
            with open(self.path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(float(r.get("step", 0))) <= resume_step]
        text = ",".join(self.columns) + "\n" + "".join(
            ",".join(str(r.get(c, "")) for c in self.columns) + "\n" for r in rows)
        atomic_write_text(self.path, text)

    def write(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            f.write(",".join(_fmt(row.get(c, "")) for c in self.columns) + "\n")


def _fmt(v) -> str:
    if isinstance(v, torch.Tensor):
        v = v.item()
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def tensorboard_writer(mode: str, out_dir: Path):
    """A TensorBoard ``SummaryWriter`` into ``out_dir/tensorboard`` (``mode`` on / auto / off), or None."""
    if mode == "off":
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter  # needs the `tensorboard` package
    except Exception:
        if mode == "on":
            raise ConfigError("log.tensorboard is 'on' but the tensorboard package is not installed "
                              "(use 'auto' or 'off'; CSV logs are always written)") from None
        return None
    return SummaryWriter(str(out_dir / "tensorboard"))
