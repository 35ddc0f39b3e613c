"""Atomic file writing: a file is either its old self or complete, never half-written."""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb"):
    """Open a temporary file beside ``path``; on success fsync and ``os.replace`` it into place.

    Usage::

        with atomic_write(out / "x.npz") as f:
            np.savez(f, a=a)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes 0600 files; give the file the permissions a plain open() would have
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_save_torch(obj, path) -> None:
    """``torch.save`` through :func:`atomic_write`."""
    import torch

    with atomic_write(path) as f:
        torch.save(obj, f)


def atomic_write_text(path, text: str) -> None:
    with atomic_write(path, "w") as f:
        f.write(text)


def write_summary(folder, summary: dict) -> Path:
    """``folder/summary.json`` (atomically): what a command did and produced, for people and scripts.

    Every command that writes results writes one (angles in degrees, like the printed output). Values
    that are not JSON types (paths, numpy scalars) are written as strings."""
    import json

    path = Path(folder) / "summary.json"
    atomic_write_text(path, json.dumps(summary, indent=2, default=str))
    return path
