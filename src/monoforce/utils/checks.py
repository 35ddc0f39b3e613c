"""Input validation helpers that raise monoforce errors with clear messages."""
from __future__ import annotations

import torch

from ..errors import NonFiniteError, ShapeError


def check_shape(name: str, x: torch.Tensor, shape: tuple) -> None:
    """Check ``x.shape`` against ``shape``; ``None`` entries match any size.

    ``check_shape("controls", c, (None, None, 2))`` ->
    ``ShapeError: controls must have shape [*, *, 2], got [4, 100, 3]``.
    """
    ok = x.dim() == len(shape) and all(s is None or s == d for s, d in zip(shape, x.shape))
    if not ok:
        want = ", ".join("*" if s is None else str(s) for s in shape)
        raise ShapeError(f"{name} must have shape [{want}], got {list(x.shape)}")


def check_finite(name: str, x: torch.Tensor) -> None:
    """Raise :class:`NonFiniteError` if ``x`` holds NaN or inf, saying how many and where first."""
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        first = [int(i) for i in torch.nonzero(bad)[0]]
        raise NonFiniteError(f"{name} contains {int(bad.sum())} NaN/inf value(s); first at index {first}")
