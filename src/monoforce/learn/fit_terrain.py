"""Terrain labels H_t* fitted through the differentiable physics from recorded trajectories.

The paper (Sec. "Learning and losses", terrain loss) precomputes, for every
training sample, the terrain that makes the physics reproduce the recorded
trajectory, by backpropagating from the trajectory error to the terrain.
This module does that, batched over samples::

    result = fit_terrain(samples, robot, FitConfig())
    result.height      # [B, H, W] m, fitted support height H_t* (map frame)
    result.mask        # [B, H, W] bool, W_t: cells under the footprint along the trajectory
    result.report[b]   # dx/dR before and after, iterations, status, seconds

Method (see docs/terrain_fitting.md for the measurements behind each choice):

* start map: the lidar heightmap ``hm_geom`` with its holes filled by
  harmonic interpolation of the measured cells (:func:`monoforce.data.interpolate_holes`,
  ``start="lidar"``) or a flat plane at
  the robot's recorded bottom (``start="flat"``);
* the initial state is the recorded one: pose at the sample time (the map
  origin, rotation = ``base_to_map``) and velocities by finite differences of
  the recorded poses;
* the recorded ``cmd_vel`` controls are held (zero-order) on the physics
  time grid; simulated poses are compared with the recorded ones at the
  recorded stamps by linear interpolation in time (never nearest
  index);
* free parameters: a height offset per cell inside the optimisation region
  (W_t dilated by the bilinear stencil); optionally stiffness, damping and
  friction per cell mapped into ``PROPERTY_RANGES`` by a sigmoid, so they
  stay physical;
* loss per sample: mean squared position error + mean squared rotation
  error at the recorded stamps, + smoothness (squared differences of
  neighbouring fitted heights inside the region) + a weak prior pulling the
  height toward the start map;
* horizon strategies (``FitConfig.strategy``): ``"single"`` (one rollout
  over the whole horizon), ``"chunks"`` (1 s rollouts, each started from the
  recorded state at its start stamp, run in parallel; the paper's remedy),
  ``"multiple_shooting"`` (chunks whose start states are free and tied to
  the previous chunk's end by a defect penalty), ``"curriculum"`` (single
  shooting with a horizon that grows from one chunk to the whole horizon).
  Measured (docs/terrain_fitting.md): with the kinematic clip all reach ~2 cm;
  single shooting is slightly the most accurate at 4 s but costs horizon/dt
  sequential steps per iteration, chunks 1 s/dt whatever the horizon; the
  default is chunks, for the paper's 10 s horizon on CPU.

A bad sample (NaN input, no trajectory, a recorded flip, a simulation that
blows up) gets a ``status`` string and its start map back; it never stops the
batch.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F

from ..data.heightmap import interpolate_holes
from ..errors import ConfigError, ShapeError
from ..geometry import GridSpec, exp_so3, rotation_error
from ..utils.batch import batch_field
from .footprint import footprint_box, footprint_mask
from .replay import (chunk_starts, finite_difference_velocity, replay_commands, resample_controls,  # noqa: F401
                     start_states)

STRATEGIES = ("single", "chunks", "multiple_shooting", "curriculum")

# Status strings of a sample (FitResult.report[b]["status"]).
OK = "ok"
NOT_CONVERGED = "not_converged"  # fitted, but hit the iteration limit
NO_TRAJECTORY = "no_trajectory"  # fewer than 2 recorded poses
BAD_INPUT = "bad_input"  # NaN/inf in the recorded poses or controls
FLIPPED = "flipped"  # the recorded robot tilts more than FitConfig.max_tilt_deg
SIM_FAILED = "sim_failed"  # the rollout on the start terrain is not finite



@dataclass
class FitConfig:
    """How to fit H_t*. Defaults: clip + 1 s chunks (accurate and cheapest; docs/terrain_fitting.md).

    Attributes:
        strategy: horizon strategy, one of ``STRATEGIES``.
        chunk_duration: s, length of a chunk (``chunks``, ``multiple_shooting``) or the
            first curriculum stage.
        horizon: s, use only the first ``horizon`` seconds of the recording (None = all).
        dt: s, physics time step.
        iterations: maximal optimiser steps. 40 is cheap and close to the label quality of longer
            fits, but usually ends ``not_converged``: on generated worlds (MARV, 10 s, chunks) 120
            steps let 6 of 8 samples meet the stall criterion and moved the median truth error
            only from 9.7 to 9.5 cm, at several times the cost (docs/terrain_fitting.md).
        lr_height: m, Adam step size of the height offsets.
        lr_properties: Adam step size of the property logits.
        fit_stiffness, fit_damping, fit_friction: also fit these per cell.
        w_position: weight of the mean squared position error (per m^2).
        w_rotation: weight of the mean squared rotation error (per rad^2).
        w_smooth: weight of the sum of squared height differences of neighbouring cells
            in the region (per m^2), normalised by the region's size.
        w_prior: weight of the mean squared height offset from the start map (per m^2).
        w_defect: multiple shooting: weight of the chunk-continuity defects.
        tol: relative loss improvement under which an iteration counts as stalled.
        patience: stalled iterations in a row after which a sample has converged.
        start: ``"lidar"`` (hm_geom, holes filled) or ``"flat"``.
        clip_start: lower the start map under the recorded poses to the lowest robot point above
            each cell (the support cannot be above the tracks the robot drove on). Measured: without
            it chunked fits start with the robot launched by 0.3 m of penetration into the grass tops
            and end 11-13 cm off the truth after 20-30 iterations (single shooting 4 cm); with it,
            ~2 cm for every strategy (docs/terrain_fitting.md).
        region_margin: cells of dilation of W_t where heights are free (bilinear stencil).
        footprint_margin: m added around the robot footprint for W_t.
        max_tilt_deg: a recorded pose tilted more than this is a flip (sample skipped).
        interpolation: the terrain surface the fit simulates on (``simulate``'s option). **[choice]**
            ``"bilinear"``, not simulate's default ``"cliff"``: on the demo's generated worlds the labels are
            as close to the truth either way (rigid 2.38 / 2.40 cm, vegetation 2.48 / 2.38 cm median, bilinear /
            cliff), but the start maps' and the iterates' steep cells become faces on the cliff surface and
            their sub-steps made the fit 1.8x slower (docs/terrain_fitting.md).
        device, dtype: where and in which precision to optimise.
    """

    strategy: str = "chunks"
    chunk_duration: float = 1.0
    horizon: float | None = None
    dt: float = 0.01
    iterations: int = 40
    lr_height: float = 0.02
    lr_properties: float = 0.1
    fit_stiffness: bool = False
    fit_damping: bool = False
    fit_friction: bool = False
    w_position: float = 1.0
    w_rotation: float = 1.0
    w_smooth: float = 1e-3
    w_prior: float = 1e-3
    w_defect: float = 1.0
    tol: float = 1e-3
    patience: int = 6
    start: str = "lidar"
    clip_start: bool = True
    region_margin: int = 1
    footprint_margin: float = 0.0
    max_tilt_deg: float = 75.0
    interpolation: str = "bilinear"
    device: str = "cpu"
    dtype: str = "float32"

    def __post_init__(self):
        if self.strategy not in STRATEGIES:
            raise ConfigError(f"FitConfig.strategy must be one of {STRATEGIES}, got {self.strategy!r}")
        if self.start not in ("lidar", "flat"):
            raise ConfigError(f"FitConfig.start must be 'lidar' or 'flat', got {self.start!r}")
        if self.interpolation not in ("bilinear", "cliff"):
            raise ConfigError(f"FitConfig.interpolation must be 'bilinear' or 'cliff', got {self.interpolation!r}")
        if not (self.chunk_duration > 0 and self.dt > 0 and self.iterations >= 0):
            raise ConfigError("FitConfig: chunk_duration and dt must be > 0 s and iterations >= 0, got "
                              f"{self.chunk_duration}, {self.dt}, {self.iterations}")

    @classmethod
    def from_dict(cls, d: dict) -> "FitConfig":
        known = {f for f in cls.__dataclass_fields__}
        bad = set(d) - known
        if bad:
            raise ConfigError(f"unknown FitConfig option(s) {sorted(bad)}; known: {sorted(known)}")
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class FitBatch:
    """Recorded data of B samples, padded to common lengths (map frame of each sample).

    Attributes:
        hm_geom: ``[B, H, W]`` m, lidar heightmap (NaN where unmeasured allowed).
        hm_geom_mask: ``[B, H, W]`` bool, measured cells (None = finite cells).
        traj_t: ``[B, T]`` s after the sample time; first pose at t = 0.
        traj_x: ``[B, T, 3]`` m, base_link positions.
        traj_R: ``[B, T, 3, 3]`` base_link -> map rotations.
        traj_valid: ``[B, T]`` bool, real (not padded) poses.
        control_t: ``[B, Tc]`` s after the sample time.
        controls: ``[B, Tc, 2]`` (v m/s, omega rad/s) commands.
        control_valid: ``[B, Tc]`` bool.
        grid: map grid.
        truth_height: optional ``[B, H, W]`` m, true support (synthetic data), for evaluation only.
    """

    hm_geom: torch.Tensor
    hm_geom_mask: torch.Tensor | None
    traj_t: torch.Tensor
    traj_x: torch.Tensor
    traj_R: torch.Tensor
    traj_valid: torch.Tensor
    control_t: torch.Tensor
    controls: torch.Tensor
    control_valid: torch.Tensor
    grid: GridSpec = field(default_factory=GridSpec)
    truth_height: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.hm_geom.shape[0]

    @classmethod
    def from_samples(cls, samples, grid: GridSpec | None = None) -> "FitBatch":
        """Stack ``monoforce.data.Sample``s (or dicts with the same field names).

        The pose at t = 0 (map origin, rotation ``base_to_map[:3, :3]``) is prepended when
        the recorded trajectory starts later. Samples without a trajectory get zero valid
        poses (status ``no_trajectory`` later), never fabricated ones.
        """
        get = batch_field
        B = len(samples)
        if B == 0:
            raise ShapeError("fit_terrain needs at least one sample, got 0")
        hm0 = get(samples[0], "hm_geom")
        if grid is None:
            res = float(get(samples[0], "grid_resolution", None) or 0.1)
            grid = GridSpec(res, int(hm0.shape[-1]) if hm0 is not None else 128)
        S = grid.size
        trajs, ctrls = [], []
        for s in samples:
            t, x, R = get(s, "traj_t"), get(s, "traj_x"), get(s, "traj_R")
            has = get(s, "has_trajectory", True)
            if t is None or x is None or R is None or not has or len(t) == 0:
                t, x, R = torch.zeros(0), torch.zeros(0, 3), torch.zeros(0, 3, 3)
            else:
                t, x, R = torch.as_tensor(t).double(), torch.as_tensor(x).double(), torch.as_tensor(R).double()
                if float(t[0]) > 1e-6:
                    T_bm = get(s, "base_to_map")
                    R0 = torch.eye(3, dtype=torch.float64) if T_bm is None else torch.as_tensor(T_bm)[:3, :3].double()
                    t = torch.cat([t.new_zeros(1), t])
                    x = torch.cat([x.new_zeros(1, 3), x])
                    R = torch.cat([R0[None], R])
            trajs.append((t, x, R))
            ct, c = get(s, "control_t"), get(s, "controls")
            if ct is None or c is None:
                ct, c = torch.zeros(0), torch.zeros(0, 2)
            ctrls.append((torch.as_tensor(ct).double(), torch.as_tensor(c).double()))
        T = max(2, max(len(t) for t, _, _ in trajs))
        Tc = max(1, max(len(ct) for ct, _ in ctrls))
        traj_t = torch.zeros(B, T, dtype=torch.float64)
        traj_x = torch.zeros(B, T, 3, dtype=torch.float64)
        traj_R = torch.eye(3, dtype=torch.float64).repeat(B, T, 1, 1)
        traj_valid = torch.zeros(B, T, dtype=torch.bool)
        control_t = torch.zeros(B, Tc, dtype=torch.float64)
        controls = torch.zeros(B, Tc, 2, dtype=torch.float64)
        control_valid = torch.zeros(B, Tc, dtype=torch.bool)
        hm = torch.full((B, S, S), float("nan"))
        hm_mask = torch.zeros(B, S, S, dtype=torch.bool)
        truth = None
        for b, s in enumerate(samples):
            t, x, R = trajs[b]
            n = len(t)
            traj_t[b, :n], traj_x[b, :n], traj_R[b, :n], traj_valid[b, :n] = t, x, R, True
            if n:
                traj_t[b, n:] = t[-1]
            ct, c = ctrls[b]
            m = len(ct)
            control_t[b, :m], controls[b, :m], control_valid[b, :m] = ct, c, True
            h = get(s, "hm_geom")
            if h is not None:
                h = torch.as_tensor(h).float()
                if tuple(h.shape) != (S, S):
                    raise ShapeError(f"samples[{b}].hm_geom must have shape [{S}, {S}], got {list(h.shape)}")
                hm[b] = h
                mk = get(s, "hm_geom_mask")
                hm_mask[b] = torch.isfinite(h) if mk is None else (torch.as_tensor(mk).bool() & torch.isfinite(h))
            tr = _truth_height(get(s, "truth"))
            if tr is not None and tuple(tr.shape) == (S, S):
                if truth is None:
                    truth = torch.full((B, S, S), float("nan"))
                truth[b] = tr
        return cls(hm, hm_mask, traj_t, traj_x, traj_R, traj_valid, control_t, controls, control_valid, grid, truth)


def _truth_height(truth):
    """The true support height ``[H, W]`` from a Sample's ``truth`` (dict of maps) or None."""
    if truth is None:
        return None
    if isinstance(truth, torch.Tensor):
        return truth.float() if truth.dim() == 2 else None
    for key in ("support_height", "height", "support", "hm_terrain"):
        if key in truth and truth[key] is not None:
            h = torch.as_tensor(truth[key]).float()
            valid = truth.get("valid")
            if valid is not None:  # outside the true map the values are edge-replicated: unknown
                h = torch.where(torch.as_tensor(valid).bool(), h, torch.full_like(h, float("nan")))
            return h
    return None


@dataclass
class FitResult:
    """Fitted labels of B samples (map frame of each sample, the batch's grid).

    Attributes:
        height: ``[B, H, W]`` m, fitted support height H_t*.
        mask: ``[B, H, W]`` bool, W_t.
        stiffness, damping, friction: ``[B, H, W]`` fitted (or default) properties.
        start_height: ``[B, H, W]`` m, the map the fit started from.
        report: one dict per sample: ``status``, ``dx_before``/``dx_after`` (m),
            ``dR_before_deg``/``dR_after_deg`` (full-horizon open-loop rollout from the
            recorded initial state; "before" on the lidar map as it is, holes filled), ``dx_chunk_before``/``dx_chunk_after`` (1 s chunks
            from recorded states), ``iterations``, ``converged``, ``seconds`` (this sample's
            share of the batch time), ``loss_before``/``loss_after``; and when the truth is
            known, ``truth_err_start_cm``/``truth_err_fit_cm`` (median |h - h_true| in W_t).
        sim_after: dict of ``x [B, T, 3]``, ``R [B, T, 3, 3]`` full-horizon rollouts on the
            fitted terrain at the recorded stamps (and ``sim_before`` on the start terrain),
            for figures.
        grid: the map grid.
        config: the FitConfig used.
        history: per iteration, the ``[B]`` loss (for convergence plots).
        truth: ``[B, H, W]`` m true support height when the samples carry it, else None.
        recorded: ``[B, T, 3]`` m recorded positions (with the t = 0 pose).
    """

    height: torch.Tensor
    mask: torch.Tensor
    stiffness: torch.Tensor
    damping: torch.Tensor
    friction: torch.Tensor
    start_height: torch.Tensor
    report: list
    sim_before: dict
    sim_after: dict
    grid: GridSpec
    config: FitConfig
    history: list = field(default_factory=list)
    truth: torch.Tensor | None = None  # [B, H, W] m true support (synthetic data) or None
    recorded: torch.Tensor | None = None  # [B, T, 3] m recorded positions (t = 0 prepended)
    lidar_height: torch.Tensor | None = None  # [B, H, W] m the lidar map, holes filled (before the clip)

    def label(self, b: int) -> dict:
        """The label-file entries of sample ``b`` (numpy), as written by the CLI."""
        import numpy as np

        out = {
            "height": self.height[b].detach().cpu().float().numpy(),
            "mask": self.mask[b].detach().cpu().numpy().astype(np.float32),
            "stiffness": self.stiffness[b].detach().cpu().float().numpy(),
            "damping": self.damping[b].detach().cpu().float().numpy(),
            "friction": self.friction[b].detach().cpu().float().numpy(),
            "grid_resolution": np.float64(self.grid.resolution),
            "grid_size": np.int64(self.grid.size),
        }
        for k, v in self.report[b].items():
            if isinstance(v, (bool, int, float, str)) or v is None:
                out[k] = np.asarray("" if v is None else v)
        return out


# ----------------------------------------------------------------------------- physics adapter
def _physics():
    """Import the physics lazily (learn/ sits above physics/; tests can monkeypatch this)."""
    import monoforce.physics as physics

    return physics


def _property_ranges() -> dict:
    """The physics' ``PROPERTY_RANGES`` (the one table of physical property ranges) as floats."""
    from monoforce.physics.terrain import PROPERTY_RANGES

    return {k: (float(v[0]), float(v[1])) for k, v in dict(PROPERTY_RANGES).items()}


def _default_properties(height: torch.Tensor, grid: GridSpec) -> dict:
    """Default stiffness/damping/friction maps of ``Terrain`` for this height (its own defaults)."""
    T = _physics().Terrain(height, resolution=grid.resolution)
    out = {}
    for name in ("stiffness", "damping", "friction"):
        v = torch.as_tensor(getattr(T, name), dtype=height.dtype, device=height.device)
        out[name] = v.expand_as(height).clone()
    return out


# ----------------------------------------------------------------------------- helpers
def fill_holes(hm: torch.Tensor, mask: torch.Tensor, fallback: torch.Tensor | float = 0.0,
               iterations: int = 100) -> torch.Tensor:
    """Fill unmeasured cells of ``hm [B, H, W]`` with :func:`monoforce.data.interpolate_holes`.

    Measured, finite cells (``mask [B, H, W]``) are kept; holes get the harmonic interpolation of the
    measured cells (``iterations`` Laplace sweeps after push-pull); a map with no measured cell becomes
    ``fallback`` (scalar or ``[B]``).
    """
    mask = mask.bool() & torch.isfinite(hm)
    out = interpolate_holes(torch.nan_to_num(hm), mask, smooth_iterations=iterations)
    fb = torch.as_tensor(fallback, dtype=hm.dtype, device=hm.device).expand(hm.shape[0])
    empty = ~mask.flatten(1).any(1)
    return torch.where(empty[:, None, None], fb[:, None, None], out)


def interpolate_poses(sim_x, sim_R, dt, query_t):
    """Simulated poses at arbitrary times by linear interpolation between physics steps.

    The physics returns the state after step k at ``t_k = (k+1) dt`` relative to the rollout
    start; ``query_t [B, K, Q]`` s relative to the rollout start. Rotations are interpolated by
    ``R_k exp(s log(R_k^T R_{k+1}))`` (the geodesic). Before the first step the start pose is used
    (``sim_x``/``sim_R`` must then include it at index 0: pass ``t0_included=True`` layouts by
    prepending it).

    Args:
        sim_x: ``[B, K, S+1, 3]`` (index 0 = start state, index k = after step k).
        sim_R: ``[B, K, S+1, 3, 3]``.
        query_t: ``[B, K, Q]`` s.

    Returns:
        ``x [B, K, Q, 3]``, ``R [B, K, Q, 3, 3]``.
    """
    from ..physics.engine import interpolate_states

    return interpolate_states(sim_x[..., 0, :], sim_R[..., 0, :, :], sim_x[..., 1:, :], sim_R[..., 1:, :, :], dt, query_t)


def pose_errors(x, R, x_ref, R_ref, w):
    """Mean position error (m) and rotation angle (rad) over weighted poses ``w [..., Q]``."""
    dx = torch.linalg.vector_norm(x - x_ref, dim=-1)
    dR = rotation_error(R, R_ref)
    n = w.sum(-1).clamp_min(1e-9)
    return (torch.nan_to_num(dx, nan=1e3) * w).sum(-1) / n, (torch.nan_to_num(dR, nan=math.pi) * w).sum(-1) / n


def _smoothness(h, region):
    """Sum of squared neighbour differences of ``h [B, H, W]`` where both cells are in ``region``."""
    r = region.to(h.dtype)
    dx = (h[:, 1:] - h[:, :-1]) ** 2 * (r[:, 1:] * r[:, :-1])
    dy = (h[:, :, 1:] - h[:, :, :-1]) ** 2 * (r[:, :, 1:] * r[:, :, :-1])
    return dx.sum((1, 2)) + dy.sum((1, 2))


def _logit(p, lo, hi):
    u = ((p - lo) / (hi - lo)).clamp(1e-4, 1 - 1e-4)
    return torch.log(u) - torch.log1p(-u)


# ----------------------------------------------------------------------------- the fit
class _Problem:
    """Tensors of one batch fit, precomputed once (everything here is constant)."""

    def __init__(self, batch: FitBatch, robot, cfg: FitConfig, dtype, device):
        self.cfg, self.robot, self.grid = cfg, robot, batch.grid
        self.dtype, self.device = dtype, device
        to = dict(dtype=dtype, device=device)
        B = batch.batch_size
        self.B = B
        t = batch.traj_t.to(device=device, dtype=torch.float64)
        valid = batch.traj_valid.to(device)
        if cfg.horizon is not None:
            valid = valid & (t <= cfg.horizon + 1e-6)
        self.t = t.to(dtype)
        self.x = batch.traj_x.to(**to)
        self.R = batch.traj_R.to(**to)
        self.valid = valid
        self.status = [OK] * B
        finite = torch.isfinite(self.x).all(-1) & torch.isfinite(self.R).flatten(2).all(-1) & torch.isfinite(self.t)
        ctl_ok = (torch.isfinite(batch.controls).all(-1) | ~batch.control_valid).all(-1) & \
            (torch.isfinite(batch.control_t) | ~batch.control_valid).all(-1)
        tilt = self.R[..., 2, 2]
        for b in range(B):
            nb = int(valid[b].sum())
            if nb < 2:
                self.status[b] = NO_TRAJECTORY
            elif not bool(finite[b][valid[b]].all()) or not bool(ctl_ok[b]) or not bool(batch.control_valid[b].any()):
                self.status[b] = BAD_INPUT
            elif bool((tilt[b][valid[b]] < math.cos(math.radians(cfg.max_tilt_deg))).any()):
                self.status[b] = FLIPPED
        self.active = torch.tensor([s == OK for s in self.status], device=device)
        # sanitise inactive samples so that they simulate harmlessly (their results are discarded)
        inactive = ~self.active
        self.x = torch.where(inactive[:, None, None], torch.zeros_like(self.x), self.x)
        self.R = torch.where(inactive[:, None, None, None], torch.eye(3, **to).expand_as(self.R), self.R)
        self.t = torch.where(inactive[:, None], torch.arange(self.t.shape[1], **to)[None] * 0.1, self.t)
        self.valid = torch.where(inactive[:, None], torch.zeros_like(valid), valid)
        self.valid[:, :2] |= inactive[:, None]
        self.valid[:, 0] = True
        ctl = torch.nan_to_num(batch.controls.to(**to))
        ctl_t = torch.nan_to_num(batch.control_t.to(**to))
        cval = batch.control_valid.to(device) & self.active[:, None]
        self.control_t, self.controls, self.control_valid = ctl_t, ctl, cval
        self.n_valid = self.valid.sum(-1)  # [B]
        self.t_end = torch.gather(self.t, 1, (self.n_valid - 1)[:, None])[:, 0]  # [B] s

        # W_t and the optimisation region
        self.box = footprint_box(robot.points, getattr(robot, "part", None))
        self.mask = footprint_mask(self.x, self.R, self.grid, box=self.box, valid=self.valid,
                                   margin=cfg.footprint_margin) & self.active[:, None, None]
        m = cfg.region_margin
        reg = self.mask[:, None].float()
        if m > 0:
            reg = F.max_pool2d(reg, 2 * m + 1, stride=1, padding=m)
        self.region = reg[:, 0] > 0.5

        # start map
        bottom = self._robot_bottom()  # [B] m: lowest robot point at t = 0
        hm = batch.hm_geom.to(**to)
        hm_mask = (batch.hm_geom_mask if batch.hm_geom_mask is not None else torch.isfinite(batch.hm_geom)).to(device)
        if cfg.start == "lidar":
            start = fill_holes(hm, hm_mask & torch.isfinite(hm), fallback=bottom)
        else:
            start = bottom[:, None, None].expand(B, self.grid.size, self.grid.size).clone()
        self.lidar_start = start  # before the kinematic clip (for the report)
        if cfg.clip_start:
            start = torch.minimum(start, self._bottom_envelope(start))
        self.start = start
        self.truth = None if batch.truth_height is None else batch.truth_height.to(**to)

    def _robot_bottom(self):
        pts = self.robot.points.to(self.dtype).to(self.device)
        z = (self.R[:, 0] @ pts.T)[:, 2] + self.x[:, 0, 2:3]  # [B, N]
        return z.min(-1).values

    def _bottom_envelope(self, start):
        """Per cell, the lowest z of the robot's contact points over the recorded poses above it."""
        pts = self.robot.points.to(self.dtype).to(self.device)
        x0, x1, y0, y1 = self.box
        sel = (pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)
        pts = pts[sel]
        env = torch.full_like(start, float("inf"))
        B, T = self.x.shape[:2]
        q = torch.einsum("btij,nj->btni", self.R, pts) + self.x[:, :, None]  # [B,T,N,3]
        i, j = self.grid.xy_to_cell(q[..., 0], q[..., 1])
        ok = self.valid[:, :, None] & (i >= 0) & (i < self.grid.size) & (j >= 0) & (j < self.grid.size)
        for b in range(B):
            flat = (i[b][ok[b]] * self.grid.size + j[b][ok[b]])
            e = env[b].reshape(-1)
            e.scatter_reduce_(0, flat, q[b][..., 2][ok[b]], reduce="amin")
        return env

    # --- rollouts --------------------------------------------------------------------------
    def chunk_layout(self, duration):
        """Chunk starts ``[B, K]`` (indices of recorded poses, :func:`.replay.chunk_starts`, chained) and
        ``live [B, K]`` (real chunks; a shorter sample repeats its last start)."""
        starts = [chunk_starts(self.t[b, : int(self.n_valid[b])].double().cpu(), duration) for b in range(self.B)]
        K = max(len(s) for s in starts)
        idx = torch.zeros(self.B, K, dtype=torch.long)
        live = torch.zeros(self.B, K, dtype=torch.bool)
        for b, s in enumerate(starts):
            idx[b, : len(s)] = torch.tensor(s)
            idx[b, len(s):] = s[-1]
            live[b, : len(s)] = True
        return idx.to(self.device), live.to(self.device)

    def recorded_state(self, idx):
        """Recorded base_link pose, finite-difference velocities and stamp at pose ``idx [B, K]``."""
        return start_states(self.t, self.x, self.R, self.valid, idx)

    def targets(self, t0, duration, live):
        """Recorded poses in ``(t0, t0 + duration]`` for each rollout: weights ``[B, K, T]``."""
        rel = self.t[:, None, :] - t0[..., None]  # [B, K, T]
        w = (rel > 1e-6) & (rel <= duration + 1e-6) & self.valid[:, None, :] & live[..., None]
        return rel.clamp_min(0), w.to(self.dtype)

    def simulate(self, height, props, x0, R0, v0, w0, t0, steps):
        """Rollouts from base_link states ``[B, K, ...]`` for ``steps`` steps: ``x [B,K,S+1,3]``, ``R``."""
        phys = _physics()
        terrain = phys.Terrain(height, stiffness=props["stiffness"], damping=props["damping"],
                               friction=props["friction"], resolution=self.grid.resolution)
        traj = replay_commands(self.robot, terrain, phys.State(x=x0, R=R0, v=v0, omega=w0), self.control_t,
                               self.controls, self.control_valid, t0, steps, self.cfg.dt, substeps="auto",
                               interpolation=self.cfg.interpolation)
        x = torch.cat([x0[:, :, None], traj.x], 2)
        R = torch.cat([R0[:, :, None], traj.R], 2)
        return x, R


def _evaluate(prob: _Problem, height, props):
    """Open-loop errors over the whole horizon and over 1 s chunks, no grad.

    Returns dict of ``[B]`` tensors dx (m), dR (rad), dx_chunk, dR_chunk, and the full-horizon
    poses at the recorded stamps.
    """
    cfg = prob.cfg
    with torch.no_grad():
        z = torch.zeros(prob.B, 1, dtype=torch.long, device=prob.device)
        x0, R0, v0, w0, t0 = prob.recorded_state(z)
        horizon = float(prob.t_end.max())
        steps = max(1, int(math.ceil(horizon / cfg.dt - 1e-6)))
        sx, sR = prob.simulate(height, props, x0, R0, v0, w0, t0, steps)
        rel, w = prob.targets(t0, horizon + 1.0, torch.ones_like(z, dtype=torch.bool))
        qx, qR = interpolate_poses(sx, sR, cfg.dt, rel)
        dx, dR = pose_errors(qx, qR, prob.x[:, None], prob.R[:, None], w)
        idx, live = prob.chunk_layout(1.0)
        if idx.shape[1] == 1 and horizon <= 1.0 + 1e-6:  # one chunk == the whole horizon: no second rollout
            return {"dx": dx[:, 0], "dR": dR[:, 0], "dx_chunk": dx[:, 0], "dR_chunk": dR[:, 0],
                    "x": qx[:, 0], "R": qR[:, 0]}
        cx0, cR0, cv0, cw0, ct0 = prob.recorded_state(idx)
        csteps = max(1, int(math.ceil(1.0 / cfg.dt - 1e-6)))
        csx, csR = prob.simulate(height, props, cx0, cR0, cv0, cw0, ct0, csteps)
        crel, cw = prob.targets(ct0, 1.0, live)
        cqx, cqR = interpolate_poses(csx, csR, cfg.dt, crel)
        cdx, cdR = pose_errors(cqx, cqR, prob.x[:, None], prob.R[:, None], cw)
        wc = cw.sum(-1)
        dx_chunk = (cdx * wc).sum(-1) / wc.sum(-1).clamp_min(1e-9)
        dR_chunk = (cdR * wc).sum(-1) / wc.sum(-1).clamp_min(1e-9)
    return {"dx": dx[:, 0], "dR": dR[:, 0], "dx_chunk": dx_chunk, "dR_chunk": dR_chunk,
            "x": qx[:, 0], "R": qR[:, 0]}


def fit_terrain(samples, robot, config: FitConfig | None = None, grid: GridSpec | None = None,
                callback=None) -> FitResult:
    """Fit terrain labels H_t* (support height and optionally properties) for a batch of samples.

    Args:
        samples: a list of ``monoforce.data.Sample`` (or dicts with its field names), or a
            :class:`FitBatch` of padded tensors.
        robot: the ``monoforce.Robot`` that drove the samples.
        config: :class:`FitConfig` (defaults: the measured best).
        grid: map grid (default: inferred from the samples' heightmaps).
        callback: optional ``callback(iteration, loss [B])`` called every iteration.

    Returns:
        :class:`FitResult` with maps ``[B, H, W]`` and a report per sample.
    """
    cfg = config or FitConfig()
    t_wall = time.perf_counter()
    batch = samples if isinstance(samples, FitBatch) else FitBatch.from_samples(list(samples), grid)
    dtype, device = getattr(torch, cfg.dtype), torch.device(cfg.device)
    prob = _Problem(batch, robot, cfg, dtype, device)
    params = _Parameters(prob, cfg, dtype, device)
    ev0 = _evaluate(prob, prob.lidar_start, params.props0)  # before: the lidar map as it is
    strategy = (_ChunkRollouts if cfg.strategy in ("chunks", "multiple_shooting") else _HorizonRollouts)(
        prob, cfg, params.opt, dtype, device)
    progress = _Progress(prob, dtype, device)
    for it in range(cfg.iterations):
        if bool(progress.done.all()):
            break
        h, props = params.maps()
        qx, qR, wt, penalty, can_stop, restart = strategy.rollout(h, props, it)
        if restart:  # losses over different horizons are not comparable
            progress.restart()
        loss = _fit_loss(prob, cfg, params, h, qx, qR, wt, penalty)
        lv = progress.record(loss, params, can_stop, cfg)
        if callback is not None:
            callback(it, lv)
        params.step(loss, keep=torch.isfinite(loss) & prob.active & ~progress.done,
                    bad=~torch.isfinite(loss) & prob.active)
    with torch.no_grad():  # final parameters = best seen (curriculum: best at the final, full horizon)
        params.restore_best()
        h, props = params.maps()
        h, props = h.detach(), {k: v.detach() for k, v in props.items()}
    ev1 = ev0 if int(progress.iters.max()) == 0 else _evaluate(prob, h, props)
    for b in range(prob.B):  # a rollout that was never finite on the start map cannot be fitted
        if prob.status[b] == OK and int(progress.iters[b]) > 0 and not math.isfinite(float(progress.best[b])):
            prob.status[b] = SIM_FAILED
    seconds = (time.perf_counter() - t_wall) / max(1, prob.B)
    report = [_sample_report(b, prob, cfg, params, progress, h, props, ev0, ev1, seconds) for b in range(prob.B)]
    return FitResult(height=h, mask=prob.mask, stiffness=props["stiffness"], damping=props["damping"],
                     friction=props["friction"], start_height=prob.start, report=report,
                     sim_before={"x": ev0["x"], "R": ev0["R"], "t": prob.t, "valid": prob.valid},
                     sim_after={"x": ev1["x"], "R": ev1["R"], "t": prob.t, "valid": prob.valid},
                     grid=prob.grid, config=cfg, history=progress.history, truth=prob.truth,
                     recorded=prob.x.detach(), lidar_height=prob.lidar_start)


class _Parameters:
    """What the fit optimises, per sample: a height offset ``delta`` inside the region, and the sigmoid
    logits of the fitted properties (mapped into the physics' property ranges); with their optimiser
    and the best values seen."""

    def __init__(self, prob: _Problem, cfg: FitConfig, dtype, device):
        B, S = prob.B, prob.grid.size
        self.start, self.ranges = prob.start, _property_ranges()
        self.props0 = _default_properties(prob.start, prob.grid)
        self.region = prob.region & prob.active[:, None, None]
        self.regf = self.region.to(dtype)
        self.delta = torch.zeros(B, S, S, dtype=dtype, device=device, requires_grad=True)
        groups = [{"params": [self.delta], "lr": cfg.lr_height}]
        self.logits = {}
        for name, on in (("stiffness", cfg.fit_stiffness), ("damping", cfg.fit_damping), ("friction", cfg.fit_friction)):
            if on:
                lo, hi = self.ranges[name]
                self.logits[name] = _logit(self.props0[name], lo, hi).detach().clone().requires_grad_(True)
                groups.append({"params": [self.logits[name]], "lr": cfg.lr_properties})
        self.opt = torch.optim.Adam(groups)
        self.best_delta = torch.zeros_like(self.delta)
        self.best_logits = {k: v.detach().clone() for k, v in self.logits.items()}

    def maps(self):
        """``(height [B, H, W], {property: [B, H, W]})`` of the current parameters."""
        h = self.start + self.delta * self.regf
        props = {}
        for name in ("stiffness", "damping", "friction"):
            if name in self.logits:
                lo, hi = self.ranges[name]
                p = lo + (hi - lo) * torch.sigmoid(self.logits[name])
                props[name] = torch.where(self.region, p, self.props0[name])
            else:
                props[name] = self.props0[name]
        return h, props

    def keep_best(self, better):
        """Remember the current parameters of the samples where ``better [B]``."""
        self.best_delta = torch.where(better[:, None, None], self.delta.detach(), self.best_delta)
        for k in self.logits:
            self.best_logits[k] = torch.where(better[:, None, None], self.logits[k].detach(), self.best_logits[k])

    def restore_best(self):
        self.delta.data.copy_(self.best_delta)
        for k in self.logits:
            self.logits[k].data.copy_(self.best_logits[k])

    def step(self, loss, keep, bad):
        """One Adam step on the samples where ``keep [B]`` (finite, active, not done); a sample whose loss
        blew up (``bad``) goes back to its best height."""
        B = loss.shape[0]
        self.opt.zero_grad(set_to_none=False)
        torch.where(keep, loss, torch.zeros_like(loss)).sum().backward()
        with torch.no_grad():
            for g in self.opt.param_groups:
                for p in g["params"]:
                    if p.grad is not None:
                        p.grad.nan_to_num_(0.0, 0.0, 0.0)
                        p.grad.mul_(keep.reshape(B, *([1] * (p.dim() - 1))).to(p.dtype))
            if bool(bad.any()):
                self.delta.data = torch.where(bad[:, None, None], self.best_delta, self.delta.data)
        self.opt.step()


class _ChunkRollouts:
    """Horizon strategies ``chunks`` and ``multiple_shooting``: rollouts of ``chunk_duration`` from the
    recorded states, all chunks in parallel. Multiple shooting frees the start states of chunks 1..K-1
    (corrections optimised with the map) and penalises the defect between a chunk's end and the next
    chunk's start."""

    def __init__(self, prob: _Problem, cfg: FitConfig, opt, dtype, device):
        self.prob, self.cfg = prob, cfg
        dur = cfg.chunk_duration
        idx, self.live = prob.chunk_layout(dur)
        self.x0, self.R0, self.v0, self.w0, self.t0 = prob.recorded_state(idx)
        # the last chunk may be shorter; all share `steps` steps, targets limited by time
        self.steps = max(1, int(math.ceil(dur / cfg.dt - 1e-6)))
        self.rel, self.wts = prob.targets(self.t0, dur, self.live)
        self.shoot = None
        if cfg.strategy == "multiple_shooting":
            B, K = prob.B, idx.shape[1]
            self.shoot = {k: torch.zeros(B, K, 3, dtype=dtype, device=device, requires_grad=True)
                          for k in ("dx", "dphi", "dv", "dw")}
            opt.add_param_group({"params": list(self.shoot.values()), "lr": 0.01})
            self.first = torch.zeros(B, K, 1, dtype=dtype, device=device)
            self.first[:, 1:] = 1.0
            # chunk c's end time is chunk c+1's start time
            self.next_t0 = torch.cat([self.t0[:, 1:], self.t0[:, -1:]], 1)
            self.has_next = torch.cat([self.live[:, 1:], torch.zeros_like(self.live[:, :1])], 1)

    def rollout(self, h, props, it):
        """``(qx, qR, weights, penalty [B] or None, can_stop, restart)``: the simulated poses at the recorded
        stamps of every chunk, their weights and the multiple-shooting defect term."""
        cfg, sh = self.cfg, self.shoot
        x0, R0, v0, w0 = self.x0, self.R0, self.v0, self.w0
        if sh is not None:
            x0 = self.x0 + self.first * sh["dx"]
            R0 = exp_so3(self.first * sh["dphi"]) @ self.R0
            v0 = self.v0 + self.first * sh["dv"]
            w0 = self.w0 + self.first * sh["dw"]
        sx, sR = self.prob.simulate(h, props, x0, R0, v0, w0, self.t0, self.steps)
        qx, qR = interpolate_poses(sx, sR, cfg.dt, self.rel)
        penalty = None
        if sh is not None:
            # defect: chunk c simulated at chunk c+1's start vs chunk c+1's start state
            ex_, eR_ = interpolate_poses(sx, sR, cfg.dt, (self.next_t0 - self.t0)[..., None])
            nx0 = torch.cat([x0[:, 1:], x0[:, -1:]], 1)
            nR0 = torch.cat([R0[:, 1:], R0[:, -1:]], 1)
            hn = self.has_next.to(qx.dtype)
            dfx = ((ex_[:, :, 0] - nx0) ** 2).sum(-1) + 0.5 * ((eR_[:, :, 0] - nR0) ** 2).sum((-1, -2))
            penalty = cfg.w_defect * (dfx * hn).sum(-1) / hn.sum(-1).clamp_min(1.0)
        return qx, qR, self.wts, penalty, True, False


class _HorizonRollouts:
    """Horizon strategies ``single`` (one rollout over the whole horizon from the recorded start state) and
    ``curriculum`` (the same with a horizon that grows by ``chunk_duration`` per stage over the first 70 %
    of the iterations; the fit may stop only at the full horizon)."""

    def __init__(self, prob: _Problem, cfg: FitConfig, opt, dtype, device):
        self.prob, self.cfg = prob, cfg
        idx = torch.zeros(prob.B, 1, dtype=torch.long, device=device)
        self.live = torch.ones(prob.B, 1, dtype=torch.bool, device=device)
        self.x0, self.R0, self.v0, self.w0, self.t0 = prob.recorded_state(idx)
        self.horizon = float(prob.t_end.max())
        self.n_stages = max(1, int(math.ceil(self.horizon / cfg.chunk_duration - 1e-6)))
        self.stage = None

    def rollout(self, h, props, it):
        """``(qx, qR, weights, None, can_stop, restart)`` over this iteration's horizon; ``restart`` when a
        curriculum stage begins."""
        cfg, hz, can_stop, restart = self.cfg, self.horizon, True, False
        if cfg.strategy == "curriculum":
            stage = min(self.n_stages, 1 + (it * self.n_stages) // max(1, int(0.7 * cfg.iterations)))
            hz = min(self.horizon, stage * cfg.chunk_duration)
            can_stop = hz >= self.horizon - 1e-6
            restart, self.stage = stage != self.stage, stage
        steps = max(1, int(math.ceil(hz / cfg.dt - 1e-6)))
        sx, sR = self.prob.simulate(h, props, self.x0, self.R0, self.v0, self.w0, self.t0, steps)
        rel, wt = self.prob.targets(self.t0, hz, self.live)
        qx, qR = interpolate_poses(sx, sR, cfg.dt, rel)
        return qx, qR, wt, None, can_stop, restart


def _fit_loss(prob: _Problem, cfg: FitConfig, params: _Parameters, h, qx, qR, wt, penalty):
    """Per-sample loss ``[B]``: weighted squared pose error at the recorded stamps, the strategy's penalty,
    smoothness of the map in the region and a prior on the height offset."""
    ex = ((qx - prob.x[:, None]) ** 2).sum(-1)  # [B, K, T] m^2
    eR = ((qR - prob.R[:, None]) ** 2).sum((-1, -2)) * 0.5  # ~ angle^2 for small angles
    n = wt.sum((1, 2)).clamp_min(1.0)
    track = (cfg.w_position * ex + cfg.w_rotation * eR) * wt
    loss = (track.sum((1, 2)) / n).clone()  # [B]
    if penalty is not None:
        loss = loss + penalty
    nreg = params.regf.sum((1, 2)).clamp_min(1.0)
    loss = loss + cfg.w_smooth * _smoothness(h, params.region) / nreg * 100.0
    return loss + cfg.w_prior * ((params.delta * params.regf) ** 2).sum((1, 2)) / nreg


class _Progress:
    """Per-sample bookkeeping of the iterations: best loss, iterations without improvement (``stall``),
    done (converged or inactive), iterations run, the loss history and the first loss."""

    def __init__(self, prob: _Problem, dtype, device):
        B = prob.B
        self.active = prob.active
        self.best = torch.full((B,), float("inf"), dtype=dtype, device=device)
        self.stall = torch.zeros(B, dtype=torch.long, device=device)
        self.done = ~prob.active
        self.iters = torch.zeros(B, dtype=torch.long, device=device)
        self.history, self.loss_first = [], None

    def restart(self):
        self.best = torch.full_like(self.best, float("inf"))
        self.stall = torch.zeros_like(self.stall)

    def record(self, loss, params: _Parameters, can_stop: bool, cfg: FitConfig):
        """Book one iteration's ``loss [B]`` (keeping the best parameters); returns the detached loss
        (inf where not finite)."""
        active, done = self.active, self.done
        lv = torch.where(torch.isfinite(loss), loss, torch.full_like(loss, float("inf"))).detach()
        if self.loss_first is None:
            self.loss_first = lv.clone()
        improved = (lv < self.best * (1 - cfg.tol)) & active & ~done
        better = (lv < self.best) & active
        params.keep_best(better)
        self.best = torch.where(better, lv, self.best)
        self.stall = torch.where(improved, torch.zeros_like(self.stall), self.stall + 1)
        self.iters = torch.where(done, self.iters, self.iters + 1)
        if can_stop:
            self.done = done | (self.stall >= cfg.patience)
        self.history.append(lv.cpu())
        return lv


def _sample_report(b: int, prob: _Problem, cfg: FitConfig, params: _Parameters, progress: _Progress, h, props,
                   ev0, ev1, seconds: float) -> dict:
    """The report of sample ``b`` (status, errors before/after, iterations, truth errors when known). A fit
    that reproduces the drive worse than its start, or any failed sample, gets the start map back (in
    ``h`` and ``props``, in place)."""
    st = prob.status[b]
    r = {"status": st, "strategy": cfg.strategy}
    if st in (OK,):
        converged = bool(progress.stall[b] >= cfg.patience)
        if not converged:
            st = NOT_CONVERGED
        # never return a fit that reproduces the trajectory worse than the start
        if not (float(ev1["dx"][b]) <= float(ev0["dx"][b]) * 1.5 + 0.05) or not torch.isfinite(h[b]).all():
            h[b] = prob.start[b]
            for k in props:
                props[k][b] = params.props0[k][b]
            st = "fit_worse"
        r.update(status=st, converged=converged)
    else:
        r.update(converged=False)
        h[b] = prob.start[b]
    r.update(
        dx_before=float(ev0["dx"][b]), dx_after=float(ev1["dx"][b]),
        dR_before_deg=math.degrees(float(ev0["dR"][b])), dR_after_deg=math.degrees(float(ev1["dR"][b])),
        dx_chunk_before=float(ev0["dx_chunk"][b]), dx_chunk_after=float(ev1["dx_chunk"][b]),
        dR_chunk_before_deg=math.degrees(float(ev0["dR_chunk"][b])),
        dR_chunk_after_deg=math.degrees(float(ev1["dR_chunk"][b])),
        iterations=int(progress.iters[b]), seconds=seconds,
        loss_before=float(progress.loss_first[b]) if progress.loss_first is not None else float("nan"),
        loss_after=float(progress.best[b]),
        mask_cells=int(prob.mask[b].sum()),
    )
    if prob.truth is not None:
        m = prob.mask[b] & torch.isfinite(prob.truth[b])
        if bool(m.any()):
            r["truth_err_lidar_cm"] = 100 * float((prob.lidar_start[b][m] - prob.truth[b][m]).abs().median())
            r["truth_err_start_cm"] = 100 * float((prob.start[b][m] - prob.truth[b][m]).abs().median())
            r["truth_err_fit_cm"] = 100 * float((h[b][m] - prob.truth[b][m]).abs().median())
            r["truth_bias_fit_cm"] = 100 * float((h[b][m] - prob.truth[b][m]).median())
    if st not in (OK, NOT_CONVERGED, "fit_worse"):
        for k in ("dx_after", "dR_after_deg", "dx_chunk_after", "dR_chunk_after_deg"):
            r[k] = float("nan")
    return r


def __getattr__(name):
    """``synthetic_case`` moved to :mod:`monoforce.learn.testing`; it stays importable from here."""
    if name == "synthetic_case":
        from .testing import synthetic_case

        return synthetic_case
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
