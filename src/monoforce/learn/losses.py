"""Training losses of MonoForce (paper, "Learning and losses" and "Prediction horizon").

* Geometric loss ``L_g = ||W_g ∘ (H_g − H_g*)||²`` against the lidar heightmap.
* Terrain loss ``L_t = ||W_t ∘ (H_t − H_t*)||² + λ_d ||H_d||²`` against the
  terrain labels fitted through the physics (``monoforce fit-terrain``).
* Model-selection criterion ``L = L_t + λ_g L_g`` (validation split).
* End-to-end trajectory loss ``L_τ`` through the differentiable physics on
  1 s chunks: every chunk starts from the *recorded* state at its first
  stamp, is simulated on the *predicted* terrain with the recorded controls,
  and is compared with the recorded poses at the recorded stamps.

**[choice] normalisation.** The paper writes squared norms; we use the
mask-weighted *mean* over cells (``Σ W d² / Σ W``), so the numbers do not
depend on the grid size or on how much of the map the lidar saw, and a batch
with no measured cell contributes exactly 0 (with a graph, so DDP still
all-reduces). ``λ_d ||H_d||²`` is the mean over all cells.

**[choice] rotation term.** ``2 (1 − cos θ) = 3 − tr(R̂ᵀ R*)`` with θ the
angle between predicted and recorded rotations: equal to θ² (rad²) to fourth
order and, unlike θ itself, smooth at θ = 0 (the norm inside ``log_so3`` has
an undefined gradient there).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..utils.batch import batch_field
from ..errors import ShapeError
from .replay import HOLD_TOLERANCE, chunk_starts, hold_controls, start_states  # noqa: F401
from .runtime import to_device


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """``Σ W (pred − target)² / Σ W`` over all elements (0 if ``Σ W == 0``).

    Args:
        pred, target: ``[B, H, W]`` (any equal shapes).
        mask: same shape, bool or float weights in [0, 1]; None = all ones.
            Cells where the mask is 0 may hold NaN in ``target`` (ignored).
    """
    if pred.shape != target.shape:
        raise ShapeError(f"target must have the prediction's shape {list(pred.shape)}, got {list(target.shape)}")
    if mask is None:
        return ((pred - target) ** 2).mean()
    if mask.shape != pred.shape:
        raise ShapeError(f"mask must have the prediction's shape {list(pred.shape)}, got {list(mask.shape)}")
    w = mask.to(pred.dtype)
    # zero the target where unmeasured so NaN/garbage there cannot leak into the sum or the gradient
    diff = torch.where(w > 0, pred - torch.nan_to_num(target), torch.zeros_like(pred))
    return (w * diff * diff).sum() / w.sum().clamp_min(1e-12) * (w.sum() > 0).to(pred.dtype)


def geometric_loss(height_geom: torch.Tensor, hm_geom: torch.Tensor | None,
                   hm_geom_mask: torch.Tensor | None) -> torch.Tensor:
    """``L_g``: ``[B,H,W]`` predicted H_g vs lidar H_g* (m) under W_g -> scalar, m².

    ``hm_geom`` None (no lidar heightmap in the batch) gives 0 (attached to the graph).
    """
    if hm_geom is None:
        return height_geom.sum() * 0.0
    return masked_mse(height_geom, hm_geom, hm_geom_mask)


def terrain_loss(height_terrain: torch.Tensor, height_diff: torch.Tensor, hm_terrain: torch.Tensor | None,
                 hm_terrain_mask: torch.Tensor | None, lambda_d: float = 0.01) -> torch.Tensor:
    """``L_t``: ``[B,H,W]`` predicted H_t vs labels H_t* (m) under W_t, plus ``λ_d mean(H_d²)`` -> scalar, m².

    ``hm_terrain`` None (no labels in the batch) leaves only the H_d penalty.
    """
    reg = lambda_d * (height_diff**2).mean()
    if hm_terrain is None:
        return reg
    return masked_mse(height_terrain, hm_terrain, hm_terrain_mask) + reg


FOOTPRINT_BAND_M = 0.05
"""Robot points within this height of the robot's lowest point (base_link) are its ground contacts
(the track bottoms) for :func:`footprint_targets`."""


def footprint_targets(robot, x0: torch.Tensor, R0: torch.Tensor, grid, valid: torch.Tensor | None = None,
                      band: float = FOOTPRINT_BAND_M):
    """Where the robot stands at the sample time: the support under its ground contacts.

    The robot's points within ``band`` m of its lowest point (base_link z; the track bottoms) are
    placed at the recorded pose ``x0 [B, 3]`` m, ``R0 [B, 3, 3]`` (map frame) and give, per cell they
    fall in, the lowest such point's z. Neither lidar (blind spot) nor the cameras measure these
    cells, yet they are known: the robot stands on them.

    Returns:
        ``height [B, S, S]`` m (0 where unmeasured) and ``mask [B, S, S]`` bool; ``valid [B]``
        (samples with a recorded pose) masks whole samples.
    """
    pts = robot.points.to(device=x0.device, dtype=x0.dtype)
    low = pts[pts[:, 2] <= pts[:, 2].min() + band]  # [M, 3] ground contacts in base_link
    p = torch.einsum("bij,mj->bmi", R0.to(x0.dtype), low) + x0[:, None]  # [B, M, 3] map frame
    i, j = grid.xy_to_cell(p[..., 0], p[..., 1])
    S = grid.size
    B = x0.shape[0]
    inside = (i >= 0) & (i < S) & (j >= 0) & (j < S)
    if valid is not None:
        inside = inside & valid.to(inside.device).bool()[:, None]
    flat = (torch.arange(B, device=x0.device)[:, None] * S * S + i.clamp(0, S - 1) * S + j.clamp(0, S - 1))
    z = torch.where(inside, p[..., 2], torch.full_like(p[..., 2], float("inf")))
    height = torch.full((B * S * S,), float("inf"), dtype=x0.dtype, device=x0.device)
    height = height.scatter_reduce(0, flat.reshape(-1), z.reshape(-1), reduce="amin")
    mask = torch.isfinite(height)
    height = torch.where(mask, height, torch.zeros_like(height))
    return height.view(B, S, S), mask.view(B, S, S)


def footprint_loss(maps: dict, height: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``L_f``: H_g and H_t at the robot's ground contacts (:func:`footprint_targets`), m².

    ``masked_mse(H_g) + masked_mse(H_t)``: the robot occupies that space (vegetation under it is
    pressed down), so both the geometry and the support are at the track bottoms there. A terrain
    predicted above them starts the simulated robot buried in it, which the contact resolves by
    launching it (the flips of briefly trained models, docs/training.md).
    """
    return masked_mse(maps["height_geom"], height, mask) + masked_mse(maps["height_terrain"], height, mask)


def smoothness_loss(maps: dict) -> torch.Tensor:
    """``L_s``: total variation of H_g and H_t, m per cell: the mean ``|Δh|`` between 4-neighbours of each map,
    summed over the two.

    **[choice]** L1 (total variation), not the squared gradient: it charges a step by its height once,
    whatever its steepness, so it removes cell-to-cell noise without rounding walls into ramps (a squared
    gradient prefers a 1 m step spread over ten cells, 10 x 0.1² = 0.1, to one cell, 1²).
    """
    total = 0.0
    for name in ("height_geom", "height_terrain"):
        h = maps[name]
        total = total + (h[..., 1:, :] - h[..., :-1, :]).abs().mean() + (h[..., :, 1:] - h[..., :, :-1]).abs().mean()
    return total


def lidar_depth_targets(clouds, intrinsics: torch.Tensor, distortion: torch.Tensor | None, cam_to_base: torch.Tensor,
                        post_rot: torch.Tensor, post_tran: torch.Tensor, feature_size: tuple, stride: int,
                        depth_min: float, depth_step: float, num_bins: int, max_slope: float = 1.5) -> torch.Tensor:
    """Depth-bin targets for the encoder's depth distributions from lidar points (as BEVDepth does).

    Every lidar point (``clouds``: B tensors ``[P_b, 3]`` m in base_link) is moved into each camera
    (``cam_to_base [B, N, 4, 4]`` optical -> base_link), projected with the intrinsics and plumb_bob
    distortion of the original image, mapped to network pixels by ``post_rot``/``post_tran`` (the
    augmentation) and to its stride-``stride`` feature cell. A cell's target is the bin
    (``depth_min + k depth_step``, k < ``num_bins``) of the *nearest* point in it (the visible
    surface). Points further than ``max_slope`` off the optical axis (|x/z| or |y/z|) are skipped
    (plumb_bob folds over far outside the image).

    Returns:
        ``[B, N, fh, fw]`` long bin index, -1 where no lidar point falls.
    """
    from ..geometry import project_points

    B, N = intrinsics.shape[:2]
    fh, fw = feature_size
    out = torch.full((B, N, fh, fw), -1, dtype=torch.long, device=intrinsics.device)
    for b in range(B):
        pts = clouds[b] if b < len(clouds) else None
        if pts is None or len(pts) == 0:
            continue
        pts = pts.to(device=intrinsics.device, dtype=intrinsics.dtype)[:, :3]
        base_to_cam = torch.linalg.inv(cam_to_base[b].to(intrinsics.dtype))  # [N, 4, 4]
        pc = torch.einsum("nij,pj->npi", base_to_cam[:, :3, :3], pts) + base_to_cam[:, None, :3, 3]  # [N, P, 3]
        z = pc[..., 2]
        ok = (z > 1e-3) & (pc[..., 0].abs() < max_slope * z) & (pc[..., 1].abs() < max_slope * z)
        uv, depth, valid = project_points(pc, intrinsics[b], None if distortion is None else distortion[b])
        uvn = torch.einsum("nij,npj->npi", post_rot[b][:, :2, :2].to(uv.dtype), uv) + post_tran[b][:, None, :2].to(uv.dtype)
        c = torch.floor((uvn[..., 0] + 0.5) / stride).long()
        r = torch.floor((uvn[..., 1] + 0.5) / stride).long()
        k = torch.round((depth - depth_min) / depth_step).long()
        ok = ok & valid & (c >= 0) & (c < fw) & (r >= 0) & (r < fh) & (k >= 0) & (k < num_bins)
        cam = torch.arange(N, device=pts.device)[:, None].expand_as(c)
        flat = (cam * fh + r.clamp(0, fh - 1)) * fw + c.clamp(0, fw - 1)
        best = torch.full((N * fh * fw,), float("inf"), dtype=depth.dtype, device=pts.device)
        best = best.scatter_reduce(0, flat[ok], depth[ok], reduce="amin")
        has = torch.isfinite(best)
        kb = torch.round((best - depth_min) / depth_step).long().clamp(0, num_bins - 1)
        out[b] = torch.where(has, kb, torch.full_like(kb, -1)).view(N, fh, fw)
    return out


def depth_loss(depth: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``L_depth``: mean cross-entropy ``-log p[target]`` of the depth distributions ``depth [B, N, D,
    fh, fw]`` (probabilities) at the feature cells with a lidar target (``target [B, N, fh, fw]``,
    -1 = none; :func:`lidar_depth_targets`); 0 (attached) when no cell has one."""
    has = target >= 0
    if not bool(has.any()):
        return depth.sum() * 0.0
    p = depth.gather(2, target.clamp_min(0)[:, :, None]).squeeze(2)  # [B, N, fh, fw]
    return -(torch.log(p.clamp_min(1e-6)) * has).sum() / has.sum()


def model_selection_loss(l_t: torch.Tensor, l_g: torch.Tensor, lambda_g: float = 1.0) -> torch.Tensor:
    """``L = L_t + λ_g L_g`` (paper, "Data": the criterion for choosing the best model)."""
    return l_t + lambda_g * l_g


def rotation_distance_sq(R_pred: torch.Tensor, R_true: torch.Tensor) -> torch.Tensor:
    """``3 − tr(R̂ᵀ R*) = 2 (1 − cos θ) ≈ θ²`` rad², ``[..., 3, 3] -> [...]`` (smooth at θ = 0)."""
    return 3.0 - (R_pred * R_true).sum((-1, -2))


# --------------------------------------------------------------------------- trajectory loss


@dataclass
class TrajectoryChunks:
    """Recorded 1 s pieces of trajectories, ready to be simulated as one batch of N rollouts.

    Attributes:
        sample: ``[N] long`` index of the batch sample (terrain) each chunk belongs to.
        x0: ``[N, 3]`` m, base_link position at the chunk start (map frame).
        R0: ``[N, 3, 3]`` rotation at the chunk start.
        v0: ``[N, 3]`` m/s, base_link velocity at the start (finite differences of the poses).
        omega0: ``[N, 3]`` rad/s, world angular velocity at the start (finite differences).
        controls: ``[N, S, 2]`` (v m/s, ω rad/s) at the physics steps ``t0 + (k+1) dt``, zero-order hold.
        times: ``[N, M]`` s since the chunk start of the recorded stamps to compare at (padded).
        x: ``[N, M, 3]`` m, recorded positions at ``times``.
        R: ``[N, M, 3, 3]`` recorded rotations at ``times``.
        mask: ``[N, M]`` bool, which of the M entries are real (not padding).
    """

    sample: torch.Tensor
    x0: torch.Tensor
    R0: torch.Tensor
    v0: torch.Tensor
    omega0: torch.Tensor
    controls: torch.Tensor
    times: torch.Tensor
    x: torch.Tensor
    R: torch.Tensor
    mask: torch.Tensor

    def __len__(self) -> int:
        return int(self.sample.shape[0])


def make_trajectory_chunks(batch, chunk: float = 1.0, dt: float = 0.01, max_chunks: int = 2,
                           min_stamps: int = 2) -> TrajectoryChunks | None:
    """Cut every sample's recorded future trajectory into chunks of ``chunk`` s.

    Chunk c starts at the first recorded stamp at or after ``c * chunk``
    (:func:`monoforce.learn.replay.chunk_starts` on the grid) and covers the stamps up to ``chunk`` s
    later. A chunk is kept only if it has at least ``min_stamps`` stamps after its start, a pose before
    and after its start for the finite-difference velocity, and a command at or before its start (no
    fabricated controls). Samples without a trajectory or controls are skipped. Returns None when no
    chunk qualifies.

    Batch fields used (per sample, padded tensors or lists): ``traj_t [T] s``,
    ``traj_x [T,3]``, ``traj_R [T,3,3]``, ``controls [Tc,2]``, ``control_t [Tc]``,
    optional padding masks ``traj_valid [T]`` / ``control_valid [Tc]`` (``collate_samples``;
    ``traj_mask`` / ``control_mask`` also accepted) and flags ``has_trajectory`` / ``has_controls [B]``.
    """
    rows = []
    for b, t, x, R, ct, cu in _recordings(batch):
        rows += _sample_chunks(b, t, x, R, ct, cu, chunk, dt, max_chunks, min_stamps)
    return _stack_chunks(rows) if rows else None


def _recordings(batch):
    """``(b, t, x, R, control_t, controls)`` of every sample with a trajectory (3 or more real poses) and
    commands, padding removed."""
    traj_t, traj_x, traj_R = batch_field(batch, "traj_t"), batch_field(batch, "traj_x"), batch_field(batch, "traj_R")
    controls, control_t = batch_field(batch, "controls"), batch_field(batch, "control_t")
    if traj_t is None or controls is None or control_t is None:
        return
    has_traj = batch_field(batch, "has_trajectory")
    # padding masks: collate_samples names them traj_valid / control_valid
    traj_mask = batch_field(batch, "traj_valid") if batch_field(batch, "traj_mask") is None else batch_field(batch, "traj_mask")
    control_mask = batch_field(batch, "control_valid") if batch_field(batch, "control_mask") is None else batch_field(batch, "control_mask")
    has_controls = batch_field(batch, "has_controls")
    for b in range(len(traj_t)):
        if has_traj is not None and not bool(has_traj[b]):
            continue
        if has_controls is not None and not bool(has_controls[b]):
            continue
        t, x, R = traj_t[b], traj_x[b], traj_R[b]
        ct, cu = control_t[b], controls[b]
        if t is None or ct is None or cu is None:
            continue
        if traj_mask is not None:
            m = traj_mask[b].bool()
            t, x, R = t[m], x[m], R[m]
        if control_mask is not None:
            m = control_mask[b].bool()
            ct, cu = ct[m], cu[m]
        if t.numel() < 3 or ct.numel() == 0:
            continue
        yield b, t, x, R, ct, cu


def _sample_chunks(b, t, x, R, ct, cu, chunk, dt, max_chunks, min_stamps) -> list[dict]:
    """The chunks of one sample's recording (see :func:`make_trajectory_chunks`), one dict each."""
    starts = chunk_starts(t, chunk, max_chunks, on_grid=True)
    if not starts:
        return []
    idx = torch.tensor([starts], dtype=torch.long, device=t.device)
    x0, R0, v0, omega0, t0 = start_states(t[None], x[None], R[None], torch.ones_like(t[None], dtype=torch.bool), idx)
    steps = int(round(chunk / dt))
    rows = []
    for c in range(len(starts)):
        sel = (t > t0[0, c]) & (t <= t0[0, c] + chunk + 1e-6)
        if int(sel.sum()) < min_stamps:
            break
        if float(ct[0]) > float(t0[0, c]) + 1e-6:
            continue  # the command at the chunk start is unknown
        # control k is held during step k (physics convention): the command at the step's start
        sim_t = t0[0, c] + dt * torch.arange(0, steps, dtype=t.dtype, device=t.device)
        rows.append(dict(sample=b, x0=x0[0, c], R0=R0[0, c], v0=v0[0, c], omega0=omega0[0, c],
                         controls=hold_controls(ct, cu, sim_t), times=t[sel] - t0[0, c], x=x[sel], R=R[sel]))
    return rows


def _stack_chunks(rows: list[dict]) -> TrajectoryChunks:
    """One padded :class:`TrajectoryChunks` from the chunks of :func:`_sample_chunks`."""
    M = max(int(r["times"].numel()) for r in rows)
    N = len(rows)
    ref = rows[0]["x0"]
    times = torch.zeros(N, M, dtype=ref.dtype, device=ref.device)
    xs = torch.zeros(N, M, 3, dtype=ref.dtype, device=ref.device)
    Rs = torch.eye(3, dtype=ref.dtype, device=ref.device).repeat(N, M, 1, 1)
    mask = torch.zeros(N, M, dtype=torch.bool, device=ref.device)
    for n, r in enumerate(rows):
        m = int(r["times"].numel())
        times[n, :m], xs[n, :m], Rs[n, :m], mask[n, :m] = r["times"], r["x"], r["R"], True
    return TrajectoryChunks(
        sample=torch.tensor([r["sample"] for r in rows], dtype=torch.long, device=ref.device),
        x0=torch.stack([r["x0"] for r in rows]), R0=torch.stack([r["R0"] for r in rows]),
        v0=torch.stack([r["v0"] for r in rows]), omega0=torch.stack([r["omega0"] for r in rows]),
        controls=torch.stack([r["controls"] for r in rows]).to(ref.dtype),
        times=times, x=xs, R=Rs, mask=mask,
    )


def interpolate_rollout(x0, R0, x, R, dt: float, times):
    """Pose of simulated rollouts at per-rollout times (``monoforce.physics.engine.interpolate_states``).

    Args:
        x0 ``[N,3]``, R0 ``[N,3,3]``: state at t = 0; ``x [N,S,3]``, ``R [N,S,3,3]``
            at ``t_k = (k+1) dt`` (the ``Trajectory`` convention).
        times: ``[N, M]`` s in ``[0, S dt]`` (clamped).
    Returns:
        ``x [N,M,3]`` (linear) and ``R [N,M,3,3]`` (geodesic between neighbours).
    """
    from ..physics.engine import interpolate_states

    return interpolate_states(x0, R0, x, R, dt, times)


def trajectory_loss_terms(x_pred, R_pred, x_true, R_true, mask):
    """Mean squared translation error (m²) and rotation term (≈ rad²) over the real entries."""
    w = mask.to(x_pred.dtype)
    denom = w.sum().clamp_min(1.0)
    trans = (((x_pred - x_true) ** 2).sum(-1) * w).sum() / denom
    rot = (rotation_distance_sq(R_pred, R_true) * w).sum() / denom
    return trans, rot


# --------------------------------------------------------------------------- the losses of one batch
def state_from_pose(model, terrain, x, R, v, omega):
    """Physics state for rollouts starting at recorded base_link poses ``x [N,3]``, ``R [N,3,3]``
    with base_link velocity ``v [N,3]`` m/s and world angular velocity ``omega [N,3]`` rad/s."""
    from ..physics import State

    return State(x=x, R=R, v=v, omega=omega)


def trajectory_loss(model, maps: dict, batch, loss_cfg) -> tuple[torch.Tensor, int]:
    """``L_τ`` on ``loss_cfg.traj_chunk``-second chunks of the recorded future trajectories.

    Returns the loss (translation m² + ``traj_rot_weight`` × rotation ≈ rad²) and the number
    of chunks simulated (0 -> the loss is an exact zero attached to the graph).
    """
    chunks = make_trajectory_chunks(batch, chunk=loss_cfg.traj_chunk, dt=model.dt,
                                    max_chunks=loss_cfg.traj_max_chunks)
    zero = sum(m.sum() for m in maps.values()) * 0.0
    if chunks is None:
        return zero, 0
    dtype = maps["height_terrain"].dtype
    chunks = to_device(chunks, maps["height_terrain"].device, dtype)
    terrain = model.terrain({k: v.index_select(0, chunks.sample) for k, v in maps.items()})
    state = state_from_pose(model, terrain, chunks.x0, chunks.R0, chunks.v0, chunks.omega0)
    traj = model.simulate(terrain, chunks.controls, state=state)
    xp, Rp = interpolate_rollout(chunks.x0, chunks.R0, traj.x, traj.R, model.dt, chunks.times)
    trans, rot = trajectory_loss_terms(xp, Rp, chunks.x, chunks.R, chunks.mask)
    return trans + loss_cfg.traj_rot_weight * rot + zero, len(chunks)


def compute_losses(model, batch, loss_cfg, encoder=None, with_trajectory: bool | None = None,
                   encoder_kwargs: dict | None = None) -> dict:
    """All losses of one batch: ``loss`` (optimised), ``L``, ``L_t``, ``L_g``, and ``L_tau`` when used.

    ``encoder_kwargs``: extra encoder arguments, e.g. ``trunk_features`` / ``splat_index`` from
    :class:`monoforce.learn.feature_cache.TrunkFeatureCache` (the trunk is then skipped).
    """
    call = encoder
    kwargs = dict(encoder_kwargs or {})
    use_depth = getattr(loss_cfg, "depth_weight", 0.0) > 0 and batch_field(batch, "cloud") is not None
    if use_depth:
        kwargs["return_aux"] = True  # the depth distributions, for L_depth
    if kwargs:
        base = encoder if encoder is not None else model.encoder

        def call(**inputs):
            return base(**inputs, **kwargs)
    maps = model.predict_terrain(batch, encoder=call)
    dev = maps["height_geom"].device

    def field_on(name):
        v = batch_field(batch, name)
        return v.to(dev) if isinstance(v, torch.Tensor) else v

    l_g = geometric_loss(maps["height_geom"], field_on("hm_geom"), field_on("hm_geom_mask"))
    hm_t = field_on("hm_terrain")
    l_t = terrain_loss(maps["height_terrain"], maps["height_diff"], hm_t,
                       field_on("hm_terrain_mask") if hm_t is not None else None, loss_cfg.lambda_d)
    L = model_selection_loss(l_t, l_g, loss_cfg.lambda_g)
    # every head takes part in the graph (DDP needs all parameters to receive a gradient)
    loss = loss_cfg.terrain_weight * l_t + loss_cfg.lambda_g * l_g + 0.0 * sum(m.sum() for m in maps.values())
    out = {"L": L, "L_t": l_t, "L_g": l_g}
    if getattr(loss_cfg, "footprint_weight", 0.0) > 0 and batch_field(batch, "traj_x") is not None:
        valid = batch_field(batch, "has_trajectory")
        fh, fm = footprint_targets(model.robot, field_on("traj_x")[:, 0].to(maps["height_geom"].dtype),
                                   field_on("traj_R")[:, 0].to(maps["height_geom"].dtype), model.grid,
                                   valid=valid)
        out["L_f"] = footprint_loss(maps, fh, fm)
        loss = loss + loss_cfg.footprint_weight * out["L_f"]
    if getattr(loss_cfg, "smooth_weight", 0.0) > 0:
        out["L_s"] = smoothness_loss(maps)
        loss = loss + loss_cfg.smooth_weight * out["L_s"]
    if use_depth and "depth" in maps:
        from ..model import encoder_inputs

        enc_cfg = getattr(model.encoder, "config", None)
        inp = encoder_inputs(batch, device=dev, dtype=maps["height_geom"].dtype)
        target = lidar_depth_targets(batch_field(batch, "cloud"), inp["intrinsics"], inp["distortion"],
                                     field_on("cam_to_base").to(maps["height_geom"].dtype), inp["post_rot"],
                                     inp["post_tran"], tuple(maps["depth"].shape[-2:]), enc_cfg.feature_stride,
                                     enc_cfg.depth_min, enc_cfg.depth_step, maps["depth"].shape[2])
        out["L_depth"] = depth_loss(maps["depth"], target)
        loss = loss + loss_cfg.depth_weight * out["L_depth"]
    use_traj = loss_cfg.traj_weight > 0 if with_trajectory is None else with_trajectory
    if use_traj:
        l_tau, n = trajectory_loss(model, maps, batch, loss_cfg)
        out["L_tau"] = l_tau
        out["traj_chunks"] = n
        loss = loss + loss_cfg.traj_weight * l_tau
    out["loss"] = loss
    return out
