"""The CPU rollout kernel: the whole Euler rollout, forward and reverse, in compiled C.

Same model as :func:`monoforce.physics.engine.simulate` with ``method="euler"`` (bilinear lookup,
force along the normal); the formulas are in docs/physics.md and in ``csrc/rollout.c``. The C file
holds the forward loop and a hand-derived reverse pass (vector-Jacobian product of every step);
tests check it against the torch engine's autograd in float64 and with ``gradcheck``.

Why: the torch engine runs ~40 small tensor ops per step, and even compiled it spends its time in
generic code for 190-point gathers (BENCHMARKS.md). One C loop per rollout keeps the rigid-body
state in registers, visits each point once per step, and in the reverse pass visits only the points
that were in contact (a point without contact force contributes nothing to any gradient).

Build: compiled on first use with the system C compiler (``cc``, or ``$CC``) into a cache folder
(``$MONOFORCE_CACHE`` or ``~/.cache/monoforce``), keyed by the source, flags and CPU; about 2 s
once per machine. Without a compiler, or with ``MONOFORCE_KERNEL=0``, :func:`available` is False and
``simulate`` uses the torch engine (same results, slower; a RuntimeWarning says so once, unless the
kernel was turned off on purpose).

Supported (else ``backend="auto"`` uses the torch engine): CPU tensors in float32 or float64,
``interpolation="bilinear"`` or ``"cliff"``, ``normal_model="normal"``, ``twist`` or ``tracks`` controls,
any ``substeps``, flippers (constant or per step: the engine rotates the points in torch and hands
the kernel per-rollout or per-step points), no ``external_force`` except a
:class:`~monoforce.physics.layer.PenetrableLayer` on the terrain's grid (forward only: with a gradient
required the torch engine runs it), ``return_contacts`` False or
``"total"`` (the summed contact force per step, differentiable; per-point forces need the torch
engine). Gradients reach the terrain tensors, the controls, the initial state, the flipper angles,
the robot's ``points``, ``point_masses``, ``mass``, ``cog`` and ``inertia``. Not
twice differentiable. Threads: ``torch.get_num_threads()`` (parallel over rollouts).
"""
from __future__ import annotations

import ctypes
import hashlib
import math
import os
import platform
import shutil
import stat
import subprocess
import sys
import tempfile
import weakref
import threading
from pathlib import Path

import torch

from .constants import CLIFF_EDGE_ROUNDING, GRAVITY, INTERPOLATION, SLIP_EPS
from ..errors import ConfigError

__all__ = ["available", "unavailable_reason", "unsupported_reason", "rollout"]

_SOURCE = Path(__file__).resolve().parent / "csrc" / "rollout.c"
_FLAGS = ["-O3", "-march=native", "-fno-trapping-math", "-fno-math-errno", "-fPIC", "-pthread", "-std=gnu11"]
_lock = threading.Lock()
_state: dict = {}


class _Args(ctypes.Structure):
    """Mirror of ``mf_args`` in csrc/rollout.c (same field order)."""

    _fields_ = ([(n, ctypes.c_int64) for n in ("R", "T", "N", "C", "S", "K", "Bw", "nthreads", "substeps",
                                                "want_table", "want_ctrl", "want_params")]
                + [(n, ctypes.c_double) for n in ("res", "dt", "vs", "mass", "gravity", "slip_eps")]
                + [(n, ctypes.c_void_p) for n in ("table", "ctrl", "A", "xc0", "vc0", "R0", "w0", "pb", "m_pts", "J",
                                                   "Jinv", "X", "V", "Rt", "W", "gX", "gV", "gR", "gW", "g_table",
                                                   "g_ctrl", "g_xc0", "g_vc0", "g_R0", "g_w0", "g_pb", "g_m_pts",
                                                   "g_mass", "g_J", "g_Jinv", "Ft", "gFt")]
                + [(n, ctypes.c_int64) for n in ("pb_rs", "pb_ts")]
                + [(n, ctypes.c_void_p) for n in ("db", "g_db")]
                + [("stick", ctypes.c_int64), ("Z", ctypes.c_void_p), ("layer", ctypes.c_void_p), ("layer_Bw", ctypes.c_int64)]
                + [(n, ctypes.c_double) for n in ("layer_max_lift", "layer_floor", "layer_min_thickness")]
                + [("cliff", ctypes.c_int64), ("cliff_round", ctypes.c_double)]
                + [("Z0", ctypes.c_void_p), ("ZT", ctypes.c_void_p)])


def _cpu_key() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith("flags")), "")
    except OSError:
        flags = ""
    return f"{platform.machine()}|{platform.processor()}|{flags}"


def _cache_dir() -> Path:
    root = os.environ.get("MONOFORCE_CACHE")
    if root:
        return Path(root) / "kernels"
    base = os.environ.get("XDG_CACHE_HOME") or (Path.home() / ".cache")
    return Path(base) / "monoforce" / "kernels"


def _build_key(cc: str) -> str:
    """Cache key of a build: the source, flags, compiler and CPU (public inputs: it names, never authorises)."""
    src = _SOURCE.read_bytes()
    return hashlib.sha256(src + repr((_FLAGS, cc, _cpu_key(), sys.platform)).encode()).hexdigest()[:16]


def _fallback_cache_dir() -> Path:
    """Where the kernel is cached when the per-user cache is unusable (checked like it: see _private_dir)."""
    uid = os.getuid() if hasattr(os, "getuid") else 0
    return Path(tempfile.gettempdir()) / f"monoforce-{uid}" / "kernels"


# ----------------------------------------------------------------------------- cache security
# The library is loaded into the process, so whoever can write it can run code as the user. A cache
# folder is used only when it and its parent are owned by the user and not writable by group or others
# (folders it creates are 0700); the library and its SHA-256 record (written at build time, beside it)
# must be too, and the library must match the record, else it is rebuilt. When no cache folder can be
# trusted, the library is built in a fresh private temporary folder for this process.
_LIB_NAME = "librollout.so"
_HASH_SUFFIX = ".sha256"


class UnsafeCacheError(OSError):
    """A kernel cache folder or file that another user could have written."""


def _check_private(p: Path, what: str) -> None:
    """``p`` is owned by this user, not a symbolic link and not group/world-writable; UnsafeCacheError else."""
    st = os.lstat(p)
    if stat.S_ISLNK(st.st_mode):
        raise UnsafeCacheError(f"{what} {p} is a symbolic link")
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        raise UnsafeCacheError(f"{what} {p} is owned by uid {st.st_uid}, not by this user (uid {os.getuid()})")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise UnsafeCacheError(f"{what} {p} is writable by group or others (mode {stat.S_IMODE(st.st_mode):o})")


def _private_dir(d: Path) -> Path:
    """Create ``d`` and its missing parents with mode 0700; refuse ``d`` and its parent unless private."""
    missing = [p for p in [d, *d.parents] if not os.path.lexists(p)]
    for p in reversed(missing):
        try:
            p.mkdir(mode=0o700)
        except FileExistsError:  # a concurrent process: checked below like any existing folder
            pass
    _check_private(d.parent, "kernel cache folder")
    _check_private(d, "kernel cache folder")
    return d


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _verified(path: Path) -> bool:
    """Whether ``path`` is a private library that matches the SHA-256 recorded when it was built here."""
    record = path.with_name(path.name + _HASH_SUFFIX)
    if not os.path.lexists(path) or not os.path.lexists(record):
        return False
    _check_private(path, "kernel library")
    _check_private(record, "kernel library record")
    return record.read_text().strip() == _sha256(path)


def _compile(cc: str, out: Path, flags: list) -> None:
    """Two objects (float, double) from the one source, linked into ``out`` atomically, with the library's
    SHA-256 recorded in ``out.sha256``. ``out.parent`` must exist (and be private)."""
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        objs = []
        for real, suffix, extra in (("float", "f32", ["-fsingle-precision-constant"]), ("double", "f64", [])):
            obj = Path(tmp) / f"rollout_{suffix}.o"
            subprocess.run([cc, *flags, *extra, f"-DREAL={real}", f"-DSUFFIX={suffix}", "-c", str(_SOURCE), "-o",
                            str(obj)], check=True, capture_output=True, text=True)
            objs.append(str(obj))
        lib = Path(tmp) / out.name
        subprocess.run([cc, "-shared", "-pthread", "-o", str(lib), *objs, "-lm"], check=True, capture_output=True,
                       text=True)
        os.chmod(lib, 0o700)
        record = Path(tmp) / (out.name + _HASH_SUFFIX)
        record.write_text(_sha256(lib) + "\n")
        os.chmod(record, 0o600)
        os.replace(lib, out)  # atomic: a concurrent process sees the old file or the whole new one
        os.replace(record, out.with_name(out.name + _HASH_SUFFIX))


def _build_and_load(cc: str, path: Path):
    """The verified library at ``path`` (built there when missing, unverified or stale), loaded."""
    _private_dir(path.parent)
    if not _verified(path):
        try:
            _compile(cc, path, _FLAGS)
        except subprocess.CalledProcessError:  # e.g. a compiler without -march=native
            _compile(cc, path, [f for f in _FLAGS if not f.startswith("-march")])
        if not _verified(path):
            raise UnsafeCacheError(f"kernel library {path} changed while it was built")
    return ctypes.CDLL(str(path))


def _warn_refused(reasons: list) -> None:
    import warnings

    warnings.warn("monoforce: kernel cache folder(s) refused (" + "; ".join(reasons) + "); the kernel is built in a "
                  "private temporary folder for this process. Set MONOFORCE_CACHE to a folder only you can write.",
                  RuntimeWarning, stacklevel=4)


def _load():
    """The loaded library, or None (reason in ``_state['why']``)."""
    with _lock:
        if "lib" in _state:
            return _state["lib"]
        _state["lib"], _state["why"] = None, None
        if os.environ.get("MONOFORCE_KERNEL", "1").lower() in ("0", "false", "no", "off"):
            _state["why"] = "disabled by MONOFORCE_KERNEL=0"
            return None
        cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
        if not cc or not shutil.which(cc):
            _state["why"] = (f"C compiler {cc!r} not found" if cc else "no C compiler found") + " (install gcc, or set CC)"
            return None
        key = _build_key(cc)
        candidates = [_cache_dir(), _fallback_cache_dir()]
        refused = []
        lib = None
        for d in candidates:
            try:
                lib = _build_and_load(cc, _private_dir(d) / key / _LIB_NAME)
                break
            except subprocess.CalledProcessError as e:
                _state["why"] = f"compiling {_SOURCE.name} with {cc} failed: {(e.stderr or '').strip()[:500]}"
                return None
            except UnsafeCacheError as e:  # another user could have written it: never load from there
                refused.append(str(e))
                _state["why"] = f"refused the kernel cache in {d}: {e}"
            except OSError as e:  # unwritable cache folder or unloadable file: try the next folder
                _state["why"] = f"cannot build or load the kernel in {d}: {e}"
        if lib is None:  # no cache folder usable: a fresh private folder, for this process only
            try:
                with tempfile.TemporaryDirectory(prefix="monoforce-kernel-") as tmp:  # 0700, unpredictable
                    lib = _build_and_load(cc, Path(tmp) / key / _LIB_NAME)  # stays mapped once loaded
            except subprocess.CalledProcessError as e:
                _state["why"] = f"compiling {_SOURCE.name} with {cc} failed: {(e.stderr or '').strip()[:500]}"
                return None
            except OSError as e:
                _state["why"] = f"cannot build or load the kernel in a private temporary folder: {e}"
                return None
            if refused:
                _warn_refused(refused)
        for suffix in ("f32", "f64"):
            for name in ("mf_forward", "mf_backward"):
                fn = getattr(lib, f"{name}_{suffix}")
                fn.argtypes = [ctypes.POINTER(_Args)]
                fn.restype = ctypes.c_int
            size = getattr(lib, f"mf_args_size_{suffix}")
            size.restype = ctypes.c_int
            if size() != ctypes.sizeof(_Args):
                _state["why"] = "kernel.py and csrc/rollout.c disagree on the argument layout"
                return None
        _state["lib"], _state["why"] = lib, None
        return lib


def available() -> bool:
    """Whether the compiled kernel can be used on this machine (builds it on the first call)."""
    return _load() is not None


def unavailable_reason() -> str | None:
    _load()
    return _state.get("why")


#: most numbers of per-step body points (R T N 3) the kernel takes for time-varying flippers
MAX_POINT_ELEMENTS = 1 << 26


def unsupported_reason(robot, terrain, *, external_force=None, return_contacts=False, interpolation=INTERPOLATION,
                       normal_model="normal", control_mode="twist", point_elements: int = 0,
                       needs_grad: bool = False) -> str | None:
    """None when :func:`rollout` can run these settings, else why not (one line). ``point_elements``:
    size of the per-step body points that time-varying flippers need (``R T N 3``); ``needs_grad``: a reverse
    pass will follow (the kernel has none through a PenetrableLayer)."""
    if terrain.device.type != "cpu":
        return f"the kernel runs on the CPU (terrain is on {terrain.device})"
    if terrain.dtype not in (torch.float32, torch.float64):
        return f"the kernel runs float32 or float64 (got {terrain.dtype})"
    if interpolation not in ("bilinear", "cliff"):
        return "the kernel implements interpolation='bilinear' and 'cliff' only"
    if normal_model != "normal":
        return "the kernel implements normal_model='normal' only"
    if external_force is not None:
        why = layer_unsupported_reason(robot, terrain, external_force)
        if why:
            return why
        if needs_grad:
            return "the kernel applies a PenetrableLayer in the forward pass only, and a gradient is required"
    if return_contacts and return_contacts != "total":
        return "the kernel returns the total contact force only (return_contacts='total'), not per point"
    if control_mode not in ("twist", "tracks"):
        return f"unknown control_mode {control_mode!r}"
    if 4 * terrain.size * terrain.size >= 2 ** 31 or robot.num_points >= 2 ** 29:
        return f"the kernel indexes a map of up to 23,170 cells a side (this one has {terrain.size})"
    if point_elements > MAX_POINT_ELEMENTS:
        return (f"time-varying flippers for this many rollouts x steps need {point_elements} per-step point "
                f"coordinates (limit {MAX_POINT_ELEMENTS}); the torch engine computes them step by step")
    if not available():
        _warn_unavailable()
        return unavailable_reason()
    return None


def layer_unsupported_reason(robot, terrain, external_force) -> str | None:
    """None when the kernel applies ``external_force`` itself (a PenetrableLayer on the terrain's grid, with the
    robot's point masses, batch 1 or the terrain's), else why not."""
    from .layer import PenetrableLayer

    if not isinstance(external_force, PenetrableLayer):
        return "the kernel has no external_force hook for a Python callable (a PenetrableLayer it applies itself)"
    lay = external_force
    if lay.size != terrain.size or abs(lay.resolution - float(terrain.resolution)) > 1e-9 * lay.resolution:
        return (f"the PenetrableLayer's grid ({lay.size} cells of {lay.resolution} m) is not the terrain's "
                f"({terrain.size} of {float(terrain.resolution)} m)")
    if lay.batch_size not in (1, terrain.batch_size):
        return f"the PenetrableLayer has {lay.batch_size} maps for {terrain.batch_size} terrains"
    m = robot.point_masses
    if lay.point_masses.shape != m.shape or not torch.allclose(lay.point_masses.to(m), m):
        return "the PenetrableLayer was built for other point masses than this robot's"
    if lay.top.device.type != "cpu":
        return f"the kernel runs on the CPU (the PenetrableLayer is on {lay.top.device})"
    return None


def _warn_unavailable() -> None:
    """Say once per process why ``simulate`` runs the slower torch engine (not when turned off on purpose)."""
    why = _state.get("why") or ""
    if _state.get("warned") or why.startswith("disabled"):
        return
    _state["warned"] = True
    import warnings

    warnings.warn(f"monoforce: the C rollout kernel is unavailable ({why}); simulate runs the torch engine "
                  "(same results, about 20x slower on the CPU). Set MONOFORCE_KERNEL=0 to silence this.",
                  RuntimeWarning, stacklevel=3)


def _ptr(t: torch.Tensor | None):
    return None if t is None else ctypes.c_void_p(t.data_ptr())


class _BristleBuffers:
    """Memory for the bristles a static-friction forward saves for its reverse pass (``[R, T, N, 3]``, 74 MB at
    R = 64, T = 500, marv). A fresh allocation of that size costs its first-touch page faults, about 40 ms, most of
    what static friction adds to a forward+backward; so the buffer of a rollout whose autograd node is gone (the
    graph freed) is kept and reused by a later rollout that fits in it. Two are kept (the largest), because in a
    training loop the previous step's graph is still referenced when the next forward runs."""

    KEEP = 2

    def __init__(self):
        self.free: list[torch.Tensor] = []

    def take(self, owner, shape, dtype) -> torch.Tensor:
        """A ``shape`` buffer (uninitialised) that returns here when ``owner`` (the autograd ctx) is collected."""
        n = math.prod(int(d) for d in shape)
        fits = [b for b in self.free if b.dtype == dtype and b.numel() >= n]
        if fits:
            base = min(fits, key=torch.Tensor.numel)
            self.free = [b for b in self.free if b is not base]
        else:
            base = torch.empty(n, dtype=dtype)
        weakref.finalize(owner, self._give_back, base)
        return base[:n].view(*shape)

    def _give_back(self, base: torch.Tensor) -> None:
        self.free = sorted(self.free + [base], key=torch.Tensor.numel, reverse=True)[:self.KEEP]


_BRISTLES = _BristleBuffers()


class _Rollout(torch.autograd.Function):
    """``(table [Bw S S, 4], ctrl [R, T, C], A [C, N], xc0, vc0 [R, 3], R0 [R, 3, 3], w0 [R, 3], pb [N, 3],
    db [N, 3], m_pts [N], mass [], J, J_inv [3, 3])`` -> ``xc, vc [R, T, 3], R [R, T, 3, 3], w [R, T, 3]`` and
    the total terrain force ``[R, T, 3]`` N during each step, and with static friction the bristles after the
    last step ``[R, N, 3]`` (else an empty tensor; no gradient: they are the next call's start, which the
    reverse pass treats as a constant, ``bristle`` here). With faces (``cliff``) the table is flattened and
    followed by the cells' ramp widths ``[Bw S S, 2]``. ``pb`` are the points relative to the CoG and
    ``db`` their drive directions (body axes; both ``[R, N, 3]`` or ``[R, T, N, 3]`` with flippers)."""

    @staticmethod
    def forward(ctx, cfg, table, ctrl, A, xc0, vc0, R0, w0, pb, db, m_pts, mass, J, J_inv, bristle):
        S, K, Bw, res, dt, vs, n_sub, stick, layer, cliff = cfg
        if layer is not None and any(ctx.needs_input_grad):
            raise ConfigError("the kernel applies a PenetrableLayer in the forward pass only; with gradients "
                              "required, simulate runs the torch engine (backend='auto' or 'torch')")
        ins = [t.detach().contiguous() for t in (table, ctrl, A, xc0, vc0, R0, w0, pb, db, m_pts, J, J_inv)]
        table, ctrl, A, xc0, vc0, R0, w0, pb, db, m_pts, J, J_inv = ins
        R_, T, C = ctrl.shape
        X = torch.empty(R_, T, 3, dtype=table.dtype)
        V, W = torch.empty_like(X), torch.empty_like(X)
        Rt = torch.empty(R_, T, 3, 3, dtype=table.dtype)
        Ft = torch.empty_like(X)
        args = _args(cfg, ins, float(mass), R_, T, C, pb.shape[-2])
        args.X, args.V, args.Rt, args.W, args.Ft = _ptr(X), _ptr(V), _ptr(Rt), _ptr(W), _ptr(Ft)
        # static friction: the bristles at the start of every step, for the reverse pass (only if one follows)
        Z = _BRISTLES.take(ctx, (R_, T, pb.shape[-2], 3), table.dtype) if stick and any(ctx.needs_input_grad) else None
        args.Z = _ptr(Z)
        Z0 = None if bristle is None else bristle.detach().contiguous()
        ZT = torch.empty(R_, pb.shape[-2], 3, dtype=table.dtype) if stick else torch.empty(0, dtype=table.dtype)
        args.Z0, args.ZT = _ptr(Z0), (_ptr(ZT) if stick else None)
        _check(getattr(_load(), "mf_forward_" + _suffix(table.dtype))(ctypes.byref(args)))
        ctx.cfg = cfg
        ctx.mass = float(mass)
        ctx.save_for_backward(*ins, X, V, Rt, W, *(() if Z is None else (Z,)))
        ctx.mark_non_differentiable(ZT)
        return X, V, Rt, W, Ft, ZT

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gX, gV, gR, gW, gFt, gZT):
        cfg = ctx.cfg
        saved = ctx.saved_tensors
        ins, (X, V, Rt, W), Z = list(saved[:12]), saved[12:16], (saved[16] if len(saved) > 16 else None)
        table, ctrl, A, xc0, vc0, R0, w0, pb, db, m_pts, J, J_inv = ins
        need = ctx.needs_input_grad  # (cfg, table, ctrl, A, xc0, vc0, R0, w0, pb, db, m_pts, mass, J, J_inv)
        R_, T, C = ctrl.shape
        N = pb.shape[-2]
        z = lambda g, like: torch.zeros_like(like) if g is None else g.contiguous()  # noqa: E731
        gX, gV, gR, gW = z(gX, X), z(gV, V), z(gR, Rt), z(gW, W)
        want_params = any(need[8:])
        g = {
            "g_table": torch.zeros_like(table),  # accumulated in place (never allocated per step)
            "g_ctrl": torch.zeros_like(ctrl),
            "g_xc0": torch.empty_like(xc0), "g_vc0": torch.empty_like(vc0), "g_R0": torch.empty_like(R0),
            "g_w0": torch.empty_like(w0),
            "g_pb": torch.zeros_like(pb), "g_db": torch.zeros_like(db), "g_m_pts": torch.zeros_like(m_pts),
            "g_mass": torch.zeros((), dtype=table.dtype), "g_J": torch.zeros_like(J), "g_Jinv": torch.zeros_like(J_inv),
        }
        args = _args(cfg, ins, ctx.mass, R_, T, C, N)
        args.want_table, args.want_ctrl, args.want_params = int(need[1]), int(need[2]), int(want_params)
        args.X, args.V, args.Rt, args.W = _ptr(X), _ptr(V), _ptr(Rt), _ptr(W)
        args.gX, args.gV, args.gR, args.gW = _ptr(gX), _ptr(gV), _ptr(gR), _ptr(gW)
        args.Z = _ptr(Z)
        if gFt is not None:
            gFt = gFt.contiguous()
            args.gFt = _ptr(gFt)
        for name, t in g.items():
            setattr(args, name, _ptr(t))
        _check(getattr(_load(), "mf_backward_" + _suffix(table.dtype))(ctypes.byref(args)))
        pick = lambda i, t: t if need[i] else None  # noqa: E731
        return (None, pick(1, g["g_table"]), pick(2, g["g_ctrl"]), None, pick(4, g["g_xc0"]), pick(5, g["g_vc0"]),
                pick(6, g["g_R0"]), pick(7, g["g_w0"]), pick(8, g["g_pb"]), pick(9, g["g_db"]),
                pick(10, g["g_m_pts"]), pick(11, g["g_mass"]), pick(12, g["g_J"]), pick(13, g["g_Jinv"]), None)


def _check(code: int) -> None:
    if code == -1:
        raise MemoryError("the rollout kernel could not allocate its scratch memory")
    if code != 0:
        raise ValueError(f"the rollout kernel refused its arguments (code {code}: map or point count too large)")


def _suffix(dtype) -> str:
    return "f32" if dtype == torch.float32 else "f64"


def _args(cfg, ins, mass: float, R_: int, T: int, C: int, N: int) -> _Args:
    S, K, Bw, res, dt, vs, n_sub, stick, layer, cliff = cfg
    table, ctrl, A, xc0, vc0, R0, w0, pb, db, m_pts, J, J_inv = ins
    a = _Args()
    if layer is not None:  # (node table [Bw S S, 4], its batch, max_lift, floor, min_thickness); kept alive by cfg
        a.layer, a.layer_Bw = _ptr(layer[0]), layer[1]
        a.layer_max_lift, a.layer_floor, a.layer_min_thickness = layer[2:]
    a.R, a.T, a.N, a.C, a.S, a.K, a.Bw = R_, T, N, C, S, K, Bw
    a.nthreads, a.substeps = max(1, torch.get_num_threads()), n_sub
    a.res, a.dt, a.vs, a.mass = res, dt, vs, mass
    a.gravity, a.slip_eps = GRAVITY, SLIP_EPS
    a.stick = int(stick)
    a.cliff, a.cliff_round = int(cliff), CLIFF_EDGE_ROUNDING
    if pb.dim() == 2:  # one [N, 3] for every rollout and step
        a.pb_rs, a.pb_ts = 0, 0
    elif pb.dim() == 3:  # [R, N, 3]: constant flippers
        a.pb_rs, a.pb_ts = 1, 0
    else:  # [R, T, N, 3]: flippers per step
        a.pb_rs, a.pb_ts = T, 1
    for name, t in zip(("table", "ctrl", "A", "xc0", "vc0", "R0", "w0", "pb", "db", "m_pts", "J", "Jinv"), ins):
        setattr(a, name, _ptr(t))
    return a


def rollout(robot, terrain, ctrl, dt: float, xc0, vc0, R0, w0, n_sub: int, control_mode: str, K: int, points=None,
            drive_dirs=None, bristle=None, layer=None, cliff: bool = False):
    """Run the kernel. ``ctrl [R, T, C]``, CoG state ``xc0, vc0 [R, 3]`` m, m/s, ``R0 [R, 3, 3]``,
    ``w0 [R, 3]`` rad/s (R = B K rollouts, rollout ``r`` on world ``r // K``, or all on world 0 when the
    terrain batch is 1); ``dt`` s per output step, ``n_sub`` sub-steps each. ``points``: body points
    (base_link frame, m) when flippers move them: ``[R, N, 3]`` constant or ``[R, T, N, 3]`` per step;
    None = ``robot.points``; ``drive_dirs`` their drive directions in the same layout (None =
    ``robot.drive_dir``). ``bristle``: static friction, starting from these bristles ``[R, N, 3]`` m (None:
    the regularized law); ``cliff``: ``interpolation="cliff"``; ``layer``: a PenetrableLayer (forward only).

    Returns the CoG states after each step: ``xc, vc [R, T, 3]``, ``R [R, T, 3, 3]``, ``w [R, T, 3]``,
    ``F [R, T, 3]`` N, the sum of the terrain forces on all points during each step (its last sub-step), and
    the bristles after the last step ``[R, N, 3]`` m (None without static friction).
    """
    from .contact import face_widths
    from .lookup import corner_table

    dtype = terrain.dtype
    S = terrain.size
    table = corner_table(terrain.stacked())  # [Bw S S, 4]; autograd to the four maps outside the kernel
    widths = face_widths(terrain, "cliff") if cliff else None
    cliff = widths is not None
    if cliff:  # then the cells' ramp widths [Bw S S, 2] (functions of the heights, differentiated here)
        table = torch.cat([table.reshape(-1), corner_table(widths).reshape(-1)])
    A = robot.drive_matrix(control_mode).to(dtype)
    cog = robot.cog.to(dtype)
    pb = (robot.points if points is None else points).to(dtype) - cog
    db = (robot.drive_dir if drive_dirs is None else drive_dirs).to(dtype)
    J = robot.inertia.to(dtype)
    lay = None if layer is None else (layer.node_table(dtype).contiguous(), layer.batch_size, layer.max_lift,
                                      layer.floor, layer.min_thickness)
    stick = bristle is not None
    cfg = (S, int(K), terrain.batch_size, float(terrain.resolution), float(dt), float(robot.slip_scale), int(n_sub),
           stick, lay, bool(cliff))
    *out, zT = _Rollout.apply(cfg, table, ctrl, A, xc0, vc0, R0, w0, pb, db, robot.point_masses.to(dtype),
                              robot.mass.to(dtype), J, torch.linalg.inv(J), bristle)
    return (*out, zT if stick else None)
