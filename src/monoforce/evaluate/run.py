"""Trajectory-prediction evaluation: every terrain source through the same physics.

Each *terrain source* turns a collated batch into a :class:`monoforce.Terrain` in the samples'
map frames. The recorded controls are then replayed from the recorded initial state (pose at the
sample's stamp and its finite-difference velocity) over the recorded horizon, with the same robot,
time step and controls for every source, and the predicted poses are compared with the recorded
ones at the recorded stamps (:func:`monoforce.evaluate.metrics.trajectory_errors`).

Sources (the paper's Table I/II rows plus an oracle):

* ``lidar_interp``: lidar heightmap ``H_g*`` with holes interpolated (Wang et al.), rigid properties;
* ``lidar_completion``: the learned lidar completion network (:mod:`.completion`), rigid properties;
* ``lss_geom``: ``H_g`` of an image model trained with the geometrical loss only, rigid properties;
* ``monoforce``: ``H_t`` and the predicted stiffness, damping and friction;
* ``flat_ground``: a horizontal plane at the robot's ground level (the lowest robot point at the
  sample's recorded pose), rigid properties — the simplest prediction, which every image model
  must beat to have learned anything from the images;
* ``oracle``: the world's true support height and properties (synthetic data only).

**[choice]** Geometry-only sources get the default firm-ground properties of
:class:`monoforce.Terrain` (``DEFAULT_STIFFNESS`` etc.): they predict no properties, and this is
what a user of a geometric heightmap would simulate on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

from ..geometry import GridSpec
from ..learn.replay import replay_commands, start_states
from ..physics import State, Terrain
from ..physics.terrain import PROPERTY_RANGES
from .metrics import FAR_OFF_M, trajectory_errors

TerrainSource = Callable[[dict], Terrain]


@dataclass
class EvalConfig:
    """Settings shared by every terrain source.

    Attributes:
        dt: physics step, s.
        horizon: seconds of recorded future to predict (None: all the sample has).
        batch_size: samples per batched rollout.
        substeps: passed to ``simulate`` ("auto" guards against stiff predicted terrain).
    """

    dt: float = 0.01
    horizon: float | None = None
    batch_size: int = 8
    substeps: int | str = "auto"


# ----------------------------------------------------------------------------- sources
def geometric_terrain(height: torch.Tensor, grid: GridSpec) -> Terrain:
    """A geometry-only terrain: ``height [B,H,W]`` m with default firm-ground properties."""
    return Terrain(height, resolution=grid.resolution)


def lidar_interp_source(grid: GridSpec) -> TerrainSource:
    from ..data.heightmap import interpolate_holes

    def source(batch):
        h = interpolate_holes(batch["hm_geom"], batch["hm_geom_mask"])
        return geometric_terrain(torch.nan_to_num(h, nan=0.0), grid)

    return source


def lidar_completion_source(net, grid: GridSpec) -> TerrainSource:
    def source(batch):
        with torch.no_grad():
            h = net(batch["hm_geom"], batch["hm_geom_mask"])
        return geometric_terrain(h, grid)

    return source


def encoder_source(model, output: str = "terrain") -> TerrainSource:
    """Terrain from an image model (:class:`monoforce.model.MonoForce`).

    ``output="terrain"``: H_t with the predicted properties (MonoForce); ``"geom"``: H_g with
    default properties (LSS).
    """
    if output not in ("terrain", "geom"):
        raise ValueError(f"output must be 'terrain' or 'geom', got {output!r}")

    def source(batch):
        with torch.no_grad():
            maps = model.predict_terrain(batch)
        if output == "geom":
            return geometric_terrain(maps["height_geom"].float(), model.grid)
        return model.terrain({k: v.float() for k, v in maps.items()})

    return source


def flat_ground_height(robot, batch) -> torch.Tensor:
    """Ground level ``[B]`` m (map frame) under each sample's robot: the lowest robot point.

    The robot's contact points (``robot.points`` in base_link, flippers at 0) are placed at the
    first recorded pose of the sample (``traj_x[:, 0]``, ``traj_R[:, 0]`` — the pose the replay
    starts from) and the lowest map-frame z is taken. **[choice]** the pose, not base_link alone:
    on a slope the robot is tilted and its lowest point, not the base_link origin's offset, is
    what touches the ground; the robot starting at rest on the support therefore starts just on
    the plane (less the ~1-1.5 cm static sinkage into firm ground).
    """
    x0 = batch["traj_x"][:, 0].float()  # [B, 3]
    R0 = batch["traj_R"][:, 0].float()  # [B, 3, 3]
    pts = robot.points.to(device=x0.device, dtype=x0.dtype)  # [N, 3]
    z = torch.einsum("bj,nj->bn", R0[:, 2], pts) + x0[:, 2:3]  # [B, N] map-frame z of every point
    return z.min(dim=1).values


def flat_ground_source(robot, grid: GridSpec) -> TerrainSource:
    """The baseline "the ground is flat": a horizontal plane at :func:`flat_ground_height`, with
    ``Terrain``'s default firm-ground stiffness, damping and friction (no input is used)."""

    def source(batch):
        h = flat_ground_height(robot, batch)
        return geometric_terrain(h[:, None, None].expand(-1, grid.size, grid.size).contiguous(), grid)

    return source


def path_relief(robot, batch, grid: GridSpec, horizon: float | None = None) -> torch.Tensor:
    """``[B]`` m: the largest height difference between the true support under the recorded path
    (every recorded position within ``horizon`` s, inside the map) and the flat-ground plane
    (:func:`flat_ground_height`) — how far "the ground is flat" is off along the way. NaN without
    truth maps or path."""
    truth = batch.get("truth") or {}
    B = batch["traj_x"].shape[0]
    if "support_height" not in truth:
        return torch.full((B,), float("nan"))
    sup = truth["support_height"].float()
    x = batch["traj_x"].float()
    valid = batch["traj_valid"].bool()
    if horizon is not None:
        valid = valid & (batch["traj_t"].float() <= horizon + 1e-6)
    i, j = grid.xy_to_cell(x[..., 0], x[..., 1])
    inside = valid & (i >= 0) & (i < grid.size) & (j >= 0) & (j < grid.size)
    if "valid" in truth:
        inside = inside & truth["valid"].bool()[torch.arange(B)[:, None], i.clamp(0, grid.size - 1),
                                                 j.clamp(0, grid.size - 1)]
    h = sup[torch.arange(B)[:, None], i.clamp(0, grid.size - 1), j.clamp(0, grid.size - 1)]  # [B, T]
    dev = (h - flat_ground_height(robot, batch)[:, None]).abs()
    dev = torch.where(inside, dev, torch.full_like(dev, -1.0)).max(1).values
    return torch.where(dev >= 0, dev, torch.full_like(dev, float("nan")))


def truth_terrain(batch, grid: GridSpec, height: torch.Tensor | None = None) -> Terrain:
    """A ``Terrain`` with the world's true properties (``batch["truth"]``; stiffness, damping and friction
    clamped into ``PROPERTY_RANGES``) and ``height [B, S, S]`` m: the true support when None, or any
    other map of the same grid (``benchmarks/map_fidelity.py`` degrades the truth's)."""
    truth = batch.get("truth") or {}
    if "support_height" not in truth:
        raise KeyError("the truth's terrain needs synthetic truth maps (truth['support_height'])")
    props = {}
    for name in ("stiffness", "damping", "friction"):
        if name in truth:
            lo, hi = PROPERTY_RANGES[name]
            props[name] = truth[name].float().clamp(lo, hi)
    return Terrain(truth["support_height"].float() if height is None else height, resolution=grid.resolution,
                   **props)


def oracle_source(grid: GridSpec) -> TerrainSource:
    """The world's true support terrain and properties (needs ``batch["truth"]``)."""
    return lambda batch: truth_terrain(batch, grid)


# ----------------------------------------------------------------------------- replay
def recorded_initial_state(batch) -> State:
    """Pose of the first recorded future pose (the sample stamp) and its finite-difference velocity."""
    t, x, R, valid = batch["traj_t"], batch["traj_x"], batch["traj_R"], batch["traj_valid"]
    idx = torch.zeros(t.shape[0], 1, dtype=torch.long)
    _, _, v, w, _ = start_states(t.double(), x.double(), R.double(), valid, idx)
    return State(x[:, 0].float(), R[:, 0].float(), v[:, 0].float(), w[:, 0].float())


def replay(robot, terrain: Terrain, batch, config: EvalConfig = EvalConfig()):
    """Replay the recorded controls on ``terrain`` from the recorded initial state
    (:func:`monoforce.learn.replay.replay_commands`).

    Returns:
        ``x_pred [B,T,3]``, ``R_pred [B,T,3,3]`` at the recorded stamps ``batch["traj_t"]`` and the
        mask ``valid [B,T]`` of recorded poses inside the horizon.
    """
    t, valid = batch["traj_t"].float(), batch["traj_valid"].bool()
    if config.horizon is not None:
        valid = valid & (t <= config.horizon + 1e-6)
    t_end = float(torch.where(valid, t, torch.zeros_like(t)).max())
    steps = max(1, int(math.ceil(t_end / config.dt - 1e-6)))
    traj = replay_commands(robot, terrain, recorded_initial_state(batch), batch["control_t"].float(),
                           batch["controls"].float(), batch["control_valid"].bool(), torch.zeros(t.shape[0]), steps,
                           config.dt, substeps=config.substeps)
    x, R = traj.interpolate(t)  # per-sample recorded stamps
    return x, R, valid


# ----------------------------------------------------------------------------- evaluation
def evaluate_sources(dataset, robot, sources: dict[str, TerrainSource], config: EvalConfig = EvalConfig(),
                     grid: GridSpec = GridSpec(), progress: Callable | None = None) -> tuple[dict, list[dict]]:
    """Evaluate every source on every sample of ``dataset`` that has a trajectory and controls.

    Returns:
        ``{method: summary}`` (pooled Δx m, ΔR deg, final Δx, flip rate, share of samples more than
        0.2 m off, n; ``flat_ground`` with truth maps also ``terrain_off_share``: the share of samples
        whose true support along the path leaves the plane by more than 0.2 m, see :func:`path_relief`)
        and per-sample records ``[{"index", "method", "dx_m", "dR_deg", "final_dx_m", "flipped",
        "n_poses", "path_relief_m"}]``.
    """
    from ..data import collate_samples

    usable = [i for i in range(len(dataset)) if _usable(dataset, i)]
    per_method: dict[str, list] = {m: [] for m in sources}
    reliefs: list[torch.Tensor] = []
    records: list[dict] = []
    for start in range(0, len(usable), config.batch_size):
        idx = usable[start:start + config.batch_size]
        batch = collate_samples([dataset[i] for i in idx])
        relief = path_relief(robot, batch, grid, config.horizon)
        reliefs.append(relief)
        for method, source in sources.items():
            terrain = source(batch)
            x, R, valid = replay(robot, terrain, batch, config)
            err = trajectory_errors(x, R, batch["traj_x"].float(), batch["traj_R"].float(), valid, grid)
            per_method[method].append(err)
            for k, i in enumerate(idx):
                records.append({"index": i, "method": method, "dx_m": float(err.dx_per_sample[k]),
                                "dR_deg": math.degrees(float(err.dR_per_sample[k])),
                                "final_dx_m": float(err.final_dx[k]), "flipped": bool(err.flipped[k]),
                                "n_poses": int(err.n_poses[k]), "path_relief_m": float(relief[k])})
        if progress is not None:
            progress(len(idx))
    summaries = {m: _pool(errs) for m, errs in per_method.items()}
    rel = torch.cat(reliefs) if reliefs else torch.zeros(0)
    rel = rel[torch.isfinite(rel)]
    if "flat_ground" in summaries and rel.numel():
        # synthetic data: how often the true support along the path leaves the plane by > 0.2 m
        summaries["flat_ground"]["terrain_off_share"] = float((rel > FAR_OFF_M).float().mean())
        summaries["flat_ground"]["path_relief_m"] = float(rel.mean())
    return summaries, records


def _usable(dataset, i) -> bool:
    meta = getattr(dataset, "sample_info", None)
    s = meta(i) if callable(meta) else dataset[i]
    return bool(getattr(s, "has_trajectory", False)) and bool(getattr(s, "has_controls", False))


def _pool(errs) -> dict:
    if not errs:
        return {"dx_m": float("nan"), "dR_deg": float("nan"), "final_dx_m": float("nan"), "flip_rate": float("nan"),
                "far_off_share": float("nan"), "n": 0, "n_poses": 0}
    from .metrics import TrajectoryErrors

    cat = TrajectoryErrors(*(torch.cat([getattr(e, f) for e in errs]) for f in
                             ("dx_per_sample", "dR_per_sample", "final_dx", "flipped", "n_poses")))
    return cat.summary()
