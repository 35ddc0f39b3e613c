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
``interpolation="bilinear"``, ``normal_model="normal"``, ``twist`` or ``tracks`` controls,
any ``substeps``, flippers (constant or per step: the engine rotates the points in torch and hands
the kernel per-rollout or per-step points), no ``external_force``, ``return_contacts`` False or
``"total"`` (the summed contact force per step, differentiable; per-point forces need the torch
engine). Gradients reach the terrain tensors, the controls, the initial state, the flipper angles,
the robot's ``points``, ``point_masses``, ``mass``, ``cog`` and ``inertia``. Not
twice differentiable. Threads: ``torch.get_num_threads()`` (parallel over rollouts).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import torch

__all__ = ["available", "unavailable_reason", "unsupported_reason", "rollout"]

_SOURCE = Path(__file__).resolve().parent / "csrc" / "rollout.c"
_FLAGS = ["-O3", "-march=native", "-fno-trapping-math", "-fno-math-errno", "-fPIC", "-pthread", "-std=gnu11"]
_lock = threading.Lock()
_state: dict = {}


class _Args(ctypes.Structure):
    """Mirror of ``mf_args`` in csrc/rollout.c (same field order)."""

    _fields_ = ([(n, ctypes.c_int64) for n in ("R", "T", "N", "C", "S", "K", "Bw", "nthreads", "substeps",
                                                "want_table", "want_ctrl", "want_params")]
                + [(n, ctypes.c_double) for n in ("res", "dt", "vs", "mass")]
                + [(n, ctypes.c_void_p) for n in ("table", "ctrl", "A", "xc0", "vc0", "R0", "w0", "pb", "m_pts", "J",
                                                   "Jinv", "X", "V", "Rt", "W", "gX", "gV", "gR", "gW", "g_table",
                                                   "g_ctrl", "g_xc0", "g_vc0", "g_R0", "g_w0", "g_pb", "g_m_pts",
                                                   "g_mass", "g_J", "g_Jinv", "Ft", "gFt")]
                + [(n, ctypes.c_int64) for n in ("pb_rs", "pb_ts")])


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


def _compile(cc: str, out: Path, flags: list) -> None:
    """Two objects (float, double) from the one source, linked into ``out`` atomically."""
    out.parent.mkdir(parents=True, exist_ok=True)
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
        os.replace(lib, out)  # atomic: a concurrent process sees the old file or the whole new one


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
        src = _SOURCE.read_bytes()
        key = hashlib.sha256(src + repr((_FLAGS, cc, _cpu_key(), sys.platform)).encode()).hexdigest()[:16]
        candidates = [_cache_dir(), Path(tempfile.gettempdir()) / f"monoforce-{os.getuid()}" / "kernels"]
        for d in candidates:
            path = d / key / "librollout.so"
            try:
                if not path.exists():
                    try:
                        _compile(cc, path, _FLAGS)
                    except subprocess.CalledProcessError:  # e.g. a compiler without -march=native
                        _compile(cc, path, [f for f in _FLAGS if not f.startswith("-march")])
                lib = ctypes.CDLL(str(path))
                break
            except subprocess.CalledProcessError as e:
                _state["why"] = f"compiling {_SOURCE.name} with {cc} failed: {(e.stderr or '').strip()[:500]}"
                return None
            except OSError as e:  # unwritable cache folder or unloadable file: try the next folder
                _state["why"] = f"cannot build or load the kernel in {d}: {e}"
        else:
            return None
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


def unsupported_reason(robot, terrain, *, external_force=None, return_contacts=False, interpolation="bilinear",
                       normal_model="normal", control_mode="twist", point_elements: int = 0) -> str | None:
    """None when :func:`rollout` can run these settings, else why not (one line). ``point_elements``:
    size of the per-step body points that time-varying flippers need (``R T N 3``)."""
    if terrain.device.type != "cpu":
        return f"the kernel runs on the CPU (terrain is on {terrain.device})"
    if terrain.dtype not in (torch.float32, torch.float64):
        return f"the kernel runs float32 or float64 (got {terrain.dtype})"
    if interpolation != "bilinear":
        return "the kernel implements interpolation='bilinear' only"
    if normal_model != "normal":
        return "the kernel implements normal_model='normal' only"
    if external_force is not None:
        return "the kernel has no external_force hook"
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


class _Rollout(torch.autograd.Function):
    """``(table [Bw S S, 4], ctrl [R, T, C], A [C, N], xc0, vc0 [R, 3], R0 [R, 3, 3], w0 [R, 3], pb [N, 3],
    m_pts [N], mass [], J, J_inv [3, 3])`` -> ``xc, vc [R, T, 3], R [R, T, 3, 3], w [R, T, 3]`` and the total
    terrain force ``[R, T, 3]`` N during each step."""

    @staticmethod
    def forward(ctx, cfg, table, ctrl, A, xc0, vc0, R0, w0, pb, m_pts, mass, J, J_inv):
        S, K, Bw, res, dt, vs, n_sub = cfg
        ins = [t.detach().contiguous() for t in (table, ctrl, A, xc0, vc0, R0, w0, pb, m_pts, J, J_inv)]
        table, ctrl, A, xc0, vc0, R0, w0, pb, m_pts, J, J_inv = ins
        R_, T, C = ctrl.shape
        X = torch.empty(R_, T, 3, dtype=table.dtype)
        V, W = torch.empty_like(X), torch.empty_like(X)
        Rt = torch.empty(R_, T, 3, 3, dtype=table.dtype)
        Ft = torch.empty_like(X)
        args = _args(cfg, ins, float(mass), R_, T, C, pb.shape[-2])
        args.X, args.V, args.Rt, args.W, args.Ft = _ptr(X), _ptr(V), _ptr(Rt), _ptr(W), _ptr(Ft)
        _check(getattr(_load(), "mf_forward_" + _suffix(table.dtype))(ctypes.byref(args)))
        ctx.cfg = cfg
        ctx.mass = float(mass)
        ctx.save_for_backward(*ins, X, V, Rt, W)
        return X, V, Rt, W, Ft

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gX, gV, gR, gW, gFt):
        cfg = ctx.cfg
        saved = ctx.saved_tensors
        ins, (X, V, Rt, W) = list(saved[:11]), saved[11:]
        table, ctrl, A, xc0, vc0, R0, w0, pb, m_pts, J, J_inv = ins
        need = ctx.needs_input_grad  # (cfg, table, ctrl, A, xc0, vc0, R0, w0, pb, m_pts, mass, J, J_inv)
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
            "g_pb": torch.zeros_like(pb), "g_m_pts": torch.zeros_like(m_pts),
            "g_mass": torch.zeros((), dtype=table.dtype), "g_J": torch.zeros_like(J), "g_Jinv": torch.zeros_like(J_inv),
        }
        args = _args(cfg, ins, ctx.mass, R_, T, C, N)
        args.want_table, args.want_ctrl, args.want_params = int(need[1]), int(need[2]), int(want_params)
        args.X, args.V, args.Rt, args.W = _ptr(X), _ptr(V), _ptr(Rt), _ptr(W)
        args.gX, args.gV, args.gR, args.gW = _ptr(gX), _ptr(gV), _ptr(gR), _ptr(gW)
        if gFt is not None:
            gFt = gFt.contiguous()
            args.gFt = _ptr(gFt)
        for name, t in g.items():
            setattr(args, name, _ptr(t))
        _check(getattr(_load(), "mf_backward_" + _suffix(table.dtype))(ctypes.byref(args)))
        pick = lambda i, t: t if need[i] else None  # noqa: E731
        return (None, pick(1, g["g_table"]), pick(2, g["g_ctrl"]), None, pick(4, g["g_xc0"]), pick(5, g["g_vc0"]),
                pick(6, g["g_R0"]), pick(7, g["g_w0"]), pick(8, g["g_pb"]), pick(9, g["g_m_pts"]),
                pick(10, g["g_mass"]), pick(11, g["g_J"]), pick(12, g["g_Jinv"]))


def _check(code: int) -> None:
    if code == -1:
        raise MemoryError("the rollout kernel could not allocate its scratch memory")
    if code != 0:
        raise ValueError(f"the rollout kernel refused its arguments (code {code}: map or point count too large)")


def _suffix(dtype) -> str:
    return "f32" if dtype == torch.float32 else "f64"


def _args(cfg, ins, mass: float, R_: int, T: int, C: int, N: int) -> _Args:
    S, K, Bw, res, dt, vs, n_sub = cfg
    table, ctrl, A, xc0, vc0, R0, w0, pb, m_pts, J, J_inv = ins
    a = _Args()
    a.R, a.T, a.N, a.C, a.S, a.K, a.Bw = R_, T, N, C, S, K, Bw
    a.nthreads, a.substeps = max(1, torch.get_num_threads()), n_sub
    a.res, a.dt, a.vs, a.mass = res, dt, vs, mass
    if pb.dim() == 2:  # one [N, 3] for every rollout and step
        a.pb_rs, a.pb_ts = 0, 0
    elif pb.dim() == 3:  # [R, N, 3]: constant flippers
        a.pb_rs, a.pb_ts = 1, 0
    else:  # [R, T, N, 3]: flippers per step
        a.pb_rs, a.pb_ts = T, 1
    for name, t in zip(("table", "ctrl", "A", "xc0", "vc0", "R0", "w0", "pb", "m_pts", "J", "Jinv"), ins):
        setattr(a, name, _ptr(t))
    return a


def rollout(robot, terrain, ctrl, dt: float, xc0, vc0, R0, w0, n_sub: int, control_mode: str, K: int, points=None):
    """Run the kernel. ``ctrl [R, T, C]``, CoG state ``xc0, vc0 [R, 3]`` m, m/s, ``R0 [R, 3, 3]``,
    ``w0 [R, 3]`` rad/s (R = B K rollouts, rollout ``r`` on world ``r // K``, or all on world 0 when the
    terrain batch is 1); ``dt`` s per output step, ``n_sub`` sub-steps each. ``points``: body points
    (base_link frame, m) when flippers move them: ``[R, N, 3]`` constant or ``[R, T, N, 3]`` per step;
    None = ``robot.points``.

    Returns the CoG states after each step: ``xc, vc [R, T, 3]``, ``R [R, T, 3, 3]``, ``w [R, T, 3]``, and
    ``F [R, T, 3]`` N, the sum of the terrain forces on all points during each step (its last sub-step).
    """
    from .lookup import corner_table

    dtype = terrain.dtype
    S = terrain.size
    table = corner_table(terrain.stacked())  # [Bw S S, 4]; autograd to the four maps outside the kernel
    A = robot.drive_matrix(control_mode).to(dtype)
    cog = robot.cog.to(dtype)
    pb = (robot.points if points is None else points).to(dtype) - cog
    J = robot.inertia.to(dtype)
    cfg = (S, int(K), terrain.batch_size, float(terrain.resolution), float(dt), float(robot.slip_scale), int(n_sub))
    return _Rollout.apply(cfg, table, ctrl, A, xc0, vc0, R0, w0, pb, robot.point_masses.to(dtype),
                          robot.mass.to(dtype), J, torch.linalg.inv(J))
