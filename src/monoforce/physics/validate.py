"""Checks of the public physics inputs' values, used by :class:`~monoforce.physics.Terrain`,
:func:`~monoforce.physics.simulate` (through :func:`.inputs.simulate_args`, which adds the terrain's range
check :func:`.terrain.check_terrain_ranges` beside the one table) and :func:`~monoforce.physics.max_stable_dt`.
This module imports no other physics module.

Every check raises a :mod:`monoforce.errors` exception whose message names the argument, what was expected
and what was given, before any computation can fail deep inside (or, worse, return a wrong answer):

* :class:`~monoforce.errors.ConfigError`: not a number / tensor at all (``None``, a string), a value out of
  its range (terrain properties outside :data:`~monoforce.physics.terrain.PROPERTY_RANGES`, ``dt <= 0``,
  ``safety`` outside (0, 1], a non-positive or non-finite resolution, ``substeps`` not a positive int or
  ``"auto"``), a tensor on the ``meta`` device (it holds no values);
* :class:`~monoforce.errors.ShapeError`: an unsupported dtype (the physics computes in float32 or float64),
  a wrong shape, an empty terrain batch, a state ``R`` that is not a rotation matrix;
* :class:`~monoforce.errors.NonFiniteError`: NaN or infinity.

Conventions (documented in docs/physics.md):

* terrain ``height`` must be a float32 or float64 tensor (lists and arrays become float32); the three
  properties may be Python numbers, lists, arrays or tensors of any real dtype, and take the height's
  dtype and device;
* controls, state fields and flipper angles may be tensors, arrays or (nested) lists of real numbers; they
  take the terrain's dtype and device;
* a :class:`Terrain` is a container of maps: its construction checks shape, dtype, device, finiteness and
  non-negative properties (a lookup of arbitrary channels is legitimate); :func:`simulate` -- where the
  physics runs -- also requires stiffness, damping and friction within ``PROPERTY_RANGES`` (checked in
  ``terrain.py``, beside the table's one definition); the height is not bounded (any finite offset is valid physics);
* a state rotation ``R`` must satisfy ``|RᵀR - I| <= ROTATION_TOL`` entry-wise and ``|det R - 1| <=
  ROTATION_TOL`` (loose enough for float32 states taken from a long rollout).
"""
from __future__ import annotations

import math
import numbers

import torch

from ..errors import ConfigError, NonFiniteError, ShapeError
from .constants import FRICTION_MODEL, INTERPOLATION

#: dtypes the physics computes in
SUPPORTED_DTYPES = (torch.float32, torch.float64)
#: entry-wise tolerance of ``RᵀR = I`` and ``det R = 1`` for a state rotation
ROTATION_TOL = 1e-3


def _kind(value) -> str:
    if isinstance(value, torch.Tensor):
        return f"a {value.dtype} tensor of shape {list(value.shape)}"
    return f"{type(value).__name__} {value!r}" if isinstance(value, (str, bytes)) or value is None \
        else type(value).__name__


def _reject_meta(name: str, t: torch.Tensor) -> None:
    if t.device.type == "meta":
        raise ConfigError(f"{name} is a tensor on the 'meta' device, which holds no values; "
                          f"give a CPU or GPU tensor")


def _finite(name: str, t: torch.Tensor) -> None:
    bad = ~torch.isfinite(t.detach())
    if bool(bad.any()):
        first = [int(i) for i in torch.nonzero(bad)[0]]
        raise NonFiniteError(f"{name} contains {int(bad.sum())} NaN/inf value(s); first at index {first}")


def as_real_tensor(name: str, value, dtype=None, device=None) -> torch.Tensor:
    """``value`` (tensor, array, number or nested list of real numbers) as a tensor (``dtype``/``device``
    when given, else as it is). Raises ConfigError for anything else and ShapeError for bool/complex."""
    if value is None or isinstance(value, (str, bytes, dict, set)):
        raise ConfigError(f"{name} must be a tensor, an array or a number, got {_kind(value)}")
    if isinstance(value, torch.Tensor):
        t = value
    else:
        try:
            t = torch.as_tensor(value)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ConfigError(f"{name} must be a tensor, an array or a (nested) list of numbers, got "
                              f"{_kind(value)} ({exc})") from None
    _reject_meta(name, t)
    if t.dtype == torch.bool or t.is_complex():
        raise ShapeError(f"{name} must hold real numbers, got dtype {t.dtype}")
    if dtype is not None or device is not None:
        t = t.to(dtype=dtype if dtype is not None else t.dtype, device=device if device is not None else t.device)
    return t


def real_number(name: str, value, what: str = "a number") -> float:
    """A Python float from a real number (int, float, numpy scalar or one-element tensor); ConfigError else."""
    if isinstance(value, torch.Tensor) and value.numel() == 1 and value.device.type != "meta" \
            and not value.is_complex() and value.dtype != torch.bool:
        return float(value.detach())
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{name} must be {what}, got {_kind(value)}")
    return float(value)


# ----------------------------------------------------------------------------- scalar options
def check_dt(dt) -> float:
    """``dt`` s as a float: a finite number > 0."""
    v = real_number("dt", dt, "a positive number of seconds")
    if not (v > 0) or not math.isfinite(v):
        raise ConfigError(f"dt must be a positive number of seconds, got {dt!r}")
    return v


def check_safety(safety) -> float:
    """The stability ``safety`` fraction as a float in (0, 1]."""
    v = real_number("safety", safety, "a number in (0, 1]")
    if not (0.0 < v <= 1.0):
        raise ConfigError(f"safety must be in (0, 1] (the fraction of the explicit stability limit dt may use), "
                          f"got {safety!r}")
    return v


def check_substeps(substeps):
    """``substeps``: a positive int (bool and non-integral numbers are refused) or ``"auto"``."""
    if isinstance(substeps, str):
        if substeps == "auto":
            return substeps
    elif isinstance(substeps, numbers.Integral) and not isinstance(substeps, bool) and int(substeps) >= 1:
        return int(substeps)
    raise ConfigError(f"substeps must be a positive int or 'auto', got {substeps!r}")


def check_resolution(resolution) -> float:
    """Terrain cell size m as a float: finite and > 0."""
    v = real_number("Terrain resolution", resolution, "a positive number of metres per cell")
    if not (v > 0) or not math.isfinite(v):
        raise ConfigError(f"Terrain resolution must be a finite number of metres per cell > 0, got {resolution!r}")
    return v


# ----------------------------------------------------------------------------- terrain
def terrain_fields(height, stiffness, damping, friction, resolution) -> dict:
    """Checked and normalised fields of a :class:`~monoforce.physics.Terrain` (see the module docstring):
    ``height [B, H, W]`` float32/float64, properties expanded to its shape, dtype and device, ``resolution``
    a float."""
    h = as_real_tensor("Terrain height", height)
    if not isinstance(height, torch.Tensor):
        h = h.to(torch.float32)
    if h.dim() == 2:
        h = h.unsqueeze(0)
    if not h.is_floating_point():
        raise ShapeError(f"Terrain height must be a floating-point tensor (float32 or float64), got {h.dtype}")
    if h.dtype not in SUPPORTED_DTYPES:
        raise ShapeError(f"Terrain height has dtype {h.dtype}; the physics supports float32 and float64 only "
                         f"(convert with .float() or .double())")
    if h.dim() != 3 or h.shape[1] != h.shape[2] or h.shape[1] < 2:
        raise ShapeError(f"Terrain height must have shape [B, H, W] with H == W >= 2, got {list(h.shape)}")
    if h.shape[0] == 0:
        raise ShapeError(f"Terrain height has an empty batch (shape {list(h.shape)}); give at least one map")
    _finite("Terrain height", h)
    out = {"height": h}
    for name, v in (("stiffness", stiffness), ("damping", damping), ("friction", friction)):
        label = f"Terrain {name}"
        t = as_real_tensor(label, v)
        if t.dim() == 2:
            t = t.unsqueeze(0)
        try:
            t = t.to(dtype=h.dtype, device=h.device).expand(h.shape)
        except RuntimeError:
            raise ShapeError(f"{label} must be a scalar or broadcast to the height shape {list(h.shape)}, "
                             f"got {list(t.shape)}") from None
        _finite(label, t)
        if bool((t.detach() < 0).any()):
            raise ConfigError(f"{label} must be >= 0 everywhere, got min {float(t.detach().min()):g}")
        out[name] = t
    out["resolution"] = check_resolution(resolution)
    return out


# ----------------------------------------------------------------------------- simulate
def check_rotation(name: str, R: torch.Tensor) -> None:
    """``R [..., 3, 3]`` orthonormal with det +1 (within :data:`ROTATION_TOL`); ShapeError naming the worst
    matrix otherwise."""
    if R.dim() < 2 or tuple(R.shape[-2:]) != (3, 3):
        raise ShapeError(f"{name} must have shape [..., 3, 3], got {list(R.shape)}")
    if R.numel() == 0:
        return
    Rd = R.detach().double()
    eye = torch.eye(3, dtype=Rd.dtype, device=Rd.device)
    orth = (Rd.transpose(-1, -2) @ Rd - eye).abs().amax(dim=(-1, -2))
    det = (torch.linalg.det(Rd) - 1.0).abs()
    err = torch.maximum(orth, det).reshape(-1)
    worst = int(err.argmax())
    if float(err[worst]) > ROTATION_TOL:
        idx = list(torch.unravel_index(torch.tensor(worst), R.shape[:-2])) if R.dim() > 2 else []
        M = Rd.reshape(-1, 3, 3)[worst]
        raise ShapeError(f"{name} must be rotation matrices (RᵀR = I and det R = +1 within {ROTATION_TOL:g}); "
                         f"at index {[int(i) for i in idx]} |RᵀR - I| = {float(orth.reshape(-1)[worst]):.3g}, "
                         f"det R = {float(torch.linalg.det(M)):.4g}")


def check_state(state) -> None:
    """Fields of a :class:`~monoforce.physics.State`: real numbers, not meta, finite, ``R`` a rotation."""
    for n in ("x", "R", "v", "omega"):
        if not hasattr(state, n):
            raise ConfigError(f"state must be a monoforce.physics.State or None, got {type(state).__name__}")
        t = as_real_tensor(f"state.{n}", getattr(state, n))
        _finite(f"state.{n}", t)
        if n == "R":
            check_rotation("state.R", t)


def check_options(method="euler", return_contacts=False, backend="auto", interpolation=INTERPOLATION,
                   normal_model="normal", friction_model=FRICTION_MODEL) -> None:
    """ConfigError naming the option when one of simulate's string options is not one it knows."""
    allowed = {"method": ("euler", "adjoint", "fused"), "return_contacts": (False, True, "total"),
               "backend": ("auto", "kernel", "torch"), "interpolation": ("bilinear", "nearest", "cliff"),
               "normal_model": ("normal", "vertical"), "friction_model": ("regularized", "stick")}
    given = {"method": method, "return_contacts": return_contacts, "backend": backend,
             "interpolation": interpolation, "normal_model": normal_model, "friction_model": friction_model}
    for name, value in given.items():
        if not any(value is a or (type(value) is type(a) and value == a) for a in allowed[name]):
            raise ConfigError(f"{name} must be one of {list(allowed[name])}, got {value!r}")
    if backend == "kernel" and method != "euler":
        raise ConfigError(f"backend='kernel' computes method='euler', not {method!r}")
    if method == "adjoint" and return_contacts:
        raise ConfigError("method='adjoint' does not return contact forces; use method='euler'")
