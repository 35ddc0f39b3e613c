"""Reading ``.pt`` files (checkpoints, caches) without running code from them.

``torch.load(..., weights_only=False)`` unpickles arbitrary Python objects, so a shared checkpoint can run
any code on the machine that opens it. Every monoforce ``.pt`` reader goes through :func:`load_torch_file`,
which loads with ``weights_only=True``: tensors, numbers, strings, lists, tuples, dicts (the configs are
stored as plain data) and numpy arrays (the trainer's saved numpy RNG state) -- nothing that can call a
function. A file that needs anything else is refused with a :class:`~monoforce.errors.DataFormatError`
naming it, as is a truncated or damaged file.
"""
from __future__ import annotations

import pickle
import warnings
from pathlib import Path

import numpy as np
import torch

from ..errors import DataFormatError

__all__ = ["load_torch_file", "UnsafeFileError"]


class UnsafeFileError(DataFormatError):
    """A ``.pt`` file holds pickled Python objects beyond plain data, so loading it could run code."""


def _numpy_globals() -> list:
    """What a pickled plain numpy array needs (no arbitrary callables: only ndarray reconstruction and dtypes)."""
    try:
        from numpy._core.multiarray import _reconstruct  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core.multiarray import _reconstruct
    dtypes = [type(np.dtype(t)) for t in (np.bool_, np.uint8, np.int32, np.int64, np.uint32, np.uint64,
                                          np.float16, np.float32, np.float64)]
    return [_reconstruct, np.ndarray, np.dtype, *dtypes]


def _first_line(exc: BaseException, limit: int = 300) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def load_torch_file(path, what: str = "checkpoint", map_location="cpu"):
    """``torch.load(path, weights_only=True)`` with errors that name the file.

    Args:
        path: the ``.pt`` file.
        what: how to call the file in messages ("checkpoint", "training checkpoint", "heightmap cache"...).
        map_location: as for ``torch.load``.

    Raises:
        DataFormatError: missing, unreadable, truncated or not a torch file.
        UnsafeFileError (a DataFormatError): the file carries pickled objects other than plain data.
    """
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"{what} {str(path)!r} does not exist" if not path.exists()
                              else f"{what} {str(path)!r} is not a file")
    try:
        with torch.serialization.safe_globals(_numpy_globals()), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Detected pickle protocol")  # garbage: reported below
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        msg = str(exc)
        if "GLOBAL" in msg:  # a reference to a Python callable or class: what makes a pickle run code
            detail = next((ln.strip() for ln in msg.splitlines() if "GLOBAL" in ln), "")
            detail = detail.split("WeightsUnpickler error:")[-1].strip()[:200]
            raise UnsafeFileError(
                f"{what} {str(path)!r} holds pickled Python objects, not only tensors and plain data ({detail}); "
                f"refused, because loading it could run arbitrary code. Re-save it from a trusted copy with "
                f"plain-data contents (e.g. `monoforce train` writes such files)") from None
        detail = next((ln.strip() for ln in msg.splitlines() if ln.strip().startswith("Unsupported")),
                      _first_line(exc))
        raise DataFormatError(f"{what} {str(path)!r} is damaged or not a torch file ({detail[:200]})") from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, IndexError, TypeError, AttributeError,
            ImportError) as exc:
        raise DataFormatError(f"{what} {str(path)!r} is damaged, truncated or not a torch file "
                              f"({type(exc).__name__}: {_first_line(exc)})") from None
