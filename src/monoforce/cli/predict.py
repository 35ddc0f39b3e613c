"""``monoforce predict SEQUENCE``: terrain, trajectory and contact forces from one frame's camera images.

Reads the frame's images and calibration through :mod:`monoforce.data` (a
synthetic sequence or a real ROUGH folder such as the MARV sample), runs the
grey-box model (default: the checkpoint shipped with the package), drives the
robot with the given controls on the predicted terrain and writes, atomically:

* ``terrain.npz`` — ``height_geom``, ``height_diff``, ``height_terrain`` (m), ``stiffness`` (s^-2),
  ``damping`` (s^-1), ``friction`` as ``[H, W]`` maps in the map frame (first index +x, second +y),
  ``visible`` ``[H, W]`` bool (a camera sees the cell), plus ``resolution``, ``size``, ``extent``;
* ``trajectory.npz`` (``t [T]``, ``x [T,3]``, ``R [T,3,3]``, ``v``, ``omega``, ``left_map``) and
  ``trajectory.csv`` (t, x, y, z, roll, pitch, yaw, vx, vy, vz, wx, wy, wz);
* ``contact_forces.npz`` — ``forces [T,N,3]`` N and ``points [T,N,3]`` m (map frame) per robot point;
* ``controls.csv`` — the commands simulated (t, v, w);
* ``front.png`` — the front image with the predicted terrain and the trajectory projected onto it
  (plumb_bob distortion), ``view3d.png`` — a 3D view of the cells a camera sees; ``summary.json``.

With ``--controls recorded`` the recorded path is drawn in both figures and scored (``dx``, ``dR``
at the recorded stamps, as in ``monoforce evaluate``). A warning goes to stderr when the input is
far from what the checkpoint was trained on (image size, synthetic checkpoint on real images).
"""
from __future__ import annotations

import math
from pathlib import Path

import click
import numpy as np


def _load_controls(controls, v, w, duration, dt, sample):
    """``[T, 2]`` commands per physics step and a description."""
    import torch

    T = max(1, int(round(duration / dt)))
    times = dt * np.arange(T)  # control k is held during step k: [k dt, (k+1) dt)
    if controls is None:
        return np.tile([[v, w]], (T, 1)).astype(np.float32), f"constant v={v} m/s, w={w} rad/s"
    if controls == "recorded":
        if sample.controls is None or not sample.has_controls:
            raise click.ClickException("--controls recorded: this frame has no recorded controls "
                                       "(real samples without cmd_vel); give --v/--w or a CSV")
        ct, cu = sample.control_t.numpy(), sample.controls.numpy()
        src = "recorded cmd_vel"
    else:
        path = Path(controls)
        if not path.is_file():
            raise click.ClickException(f"--controls {controls!r}: no such file (give a CSV t,v,w or 'recorded')")
        try:
            data = np.genfromtxt(path, delimiter=",", names=True, dtype=float)
            names = [n.lower() for n in data.dtype.names]
            cols = {n: data[o] for n, o in zip(names, data.dtype.names)}
            ct = np.atleast_1d(cols.get("t", cols.get("time", cols.get("stamp"))))
            cu = np.stack([np.atleast_1d(cols["v"]), np.atleast_1d(cols["w"])], -1)
        except Exception as exc:
            raise click.ClickException(f"--controls {path}: expected a CSV with header t,v,w ({exc})") from None
        ct = ct - ct[0]
        src = f"csv {path}"
    from ..learn.replay import hold_controls  # the zero-order hold of the evaluation and the trainer

    f64 = dict(dtype=torch.float64)
    held = hold_controls(torch.as_tensor(ct, **f64), torch.as_tensor(cu, **f64), torch.as_tensor(times, **f64))
    return held.numpy().astype(np.float32), src


def _pick_frame(ds, stamp, index):
    seq = ds.sequences[0]
    if stamp is not None:
        if stamp in seq.frame_names:
            return seq.frame_names.index(stamp)
        try:
            s = float(stamp.replace("_", ".", 1)) if "_" in stamp else float(stamp)
        except ValueError:
            raise click.ClickException(f"--stamp {stamp!r} is not a frame of {seq.path} "
                                       f"(frames: {', '.join(seq.frame_names[:5])}...)") from None
        k = int(np.argmin(np.abs(seq.stamps - s)))
        if abs(seq.stamps[k] - s) > 0.05:
            raise click.ClickException(f"--stamp {stamp}: no frame within 50 ms (nearest {seq.frame_names[k]})")
        return k
    if not (-len(seq) <= index < len(seq)):
        raise click.ClickException(f"--index {index} out of range: the sequence has {len(seq)} frames")
    return index % len(seq)


def _write_csv(path, header, rows):
    from ..utils.io import atomic_write_text

    atomic_write_text(path, ",".join(header) + "\n" + "".join(",".join(f"{v:.6g}" for v in r) + "\n" for r in rows))


def _savez(path, **arrays):
    from ..utils.io import atomic_write

    with atomic_write(path) as f:
        np.savez_compressed(f, **arrays)


#: input images smaller than the checkpoint's training size (or of another aspect ratio) by more than
#: this factor get a warning; larger ones are simply downsampled
IMAGE_SIZE_TOLERANCE = 1.25
#: cells nearer than this to a camera (m) do not count as seen (behind or at the lens)
MIN_VISIBLE_DEPTH = 0.3


def visible_cells(sample, height, grid):
    """``[H, W]`` bool: the cell centre at ``height`` projects into at least one camera's image."""
    import torch

    from ..geometry import invert_transform, project_points, transform_points

    gx, gy = grid.meshgrid(dtype=torch.float64)
    pts = torch.stack([gx, gy, torch.as_tensor(height, dtype=torch.float64)], -1).reshape(-1, 3)
    seen = torch.zeros(pts.shape[0], dtype=torch.bool)
    H, W = sample.images.shape[-2:] if sample.images is not None else sample.image_hw
    for c in range(len(sample.camera_names)):
        T_cam_map = invert_transform(sample.base_to_map.double() @ sample.cam_to_base[c].double())
        uv, depth, ok = project_points(transform_points(T_cam_map, pts), sample.intrinsics[c].double(),
                                       sample.distortion[c].double())
        seen |= ok & (depth > MIN_VISIBLE_DEPTH) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    return seen.reshape(grid.size, grid.size).numpy()


def distribution_warnings(model, checkpoint, sample, source) -> list[str]:
    """Why the input may be far from the checkpoint's training data (image size, real vs synthetic)."""
    out = []
    h, w = (int(a) for a in sample.images.shape[-2:])
    if model.image_size:
        th, tw = model.image_size
        aspect = (w / h) / (tw / th)
        if max(th / h, tw / w) > IMAGE_SIZE_TOLERANCE:
            out.append(f"the images are {h}x{w} px, smaller than the checkpoint's training size {th}x{tw}: they "
                       "are upsampled, and predictions from images this far from the training data are unreliable")
        elif max(aspect, 1 / aspect) > IMAGE_SIZE_TOLERANCE:
            out.append(f"the images are {h}x{w} px, the checkpoint was trained on {th}x{tw}: the aspect ratio differs "
                       f"by {max(aspect, 1 / aspect):.2f}x, so the resized images are cropped or stretched")
    if str(checkpoint) == "synthetic" and source == "real":
        out.append("the shipped 'synthetic' checkpoint was trained on the synthetic world only; on real images "
                   "expect large errors (train or fine-tune on real data, docs/training.md)")
    return out


def score_recorded(traj, sample, grid):
    """dx, dR of the rollout against the recorded poses at their stamps (None without a recording)."""
    import torch

    from ..evaluate.metrics import trajectory_errors

    if not sample.has_trajectory or sample.traj_x is None:
        return None
    t = sample.traj_t.to(traj.x)
    keep = t <= float(traj.t[-1]) + 1e-6
    if int(keep.sum()) < 2:
        return None
    xp, Rp = traj.interpolate(t[keep])
    err = trajectory_errors(xp[:1], Rp[:1], sample.traj_x[keep].to(xp)[None], sample.traj_R[keep].to(Rp)[None],
                            grid=grid)
    return {"dx_m": float(err.dx_per_sample[0]), "dR_deg": math.degrees(float(err.dR_per_sample[0])),
            "final_dx_m": float(err.final_dx[0]), "recorded_poses": int(err.n_poses[0])}


def front_figure(path, sample, maps, traj_x, grid, camera=None, recorded_x=None):
    """Front image with the predicted support height (colour) and the trajectory projected onto it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from ..geometry import invert_transform, project_points, transform_points
    from ..utils.io import atomic_write

    names = list(sample.camera_names)
    c = names.index(camera) if camera in names else next((i for i, n in enumerate(names) if "front" in n), 0)
    img = sample.images[c].permute(1, 2, 0).numpy()
    H, W = img.shape[:2]
    K, dist = sample.intrinsics[c].double(), sample.distortion[c].double()
    T_cam_map = invert_transform(sample.base_to_map.double() @ sample.cam_to_base[c].double())
    gx, gy = grid.meshgrid(dtype=torch.float64)
    ht = torch.as_tensor(maps["height_terrain"], dtype=torch.float64)
    pts = torch.stack([gx, gy, ht], -1).reshape(-1, 3)  # every cell centre
    uv, depth, ok = project_points(transform_points(T_cam_map, pts), K, dist)
    inside = ok & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H) & (depth < 15)
    fig, ax = plt.subplots(figsize=(8, 8 * H / W + 0.6))
    ax.imshow(img)
    hv = pts[inside, 2].numpy()
    # marker area ~ the cell's footprint in the image (near cells are large, far ones small)
    # (cell edge in image px) * (figure px per image px, 8 in at 100 dpi) * (points per figure px), squared
    edge_pt = grid.resolution * float(K[0, 0]) / depth[inside].numpy() * (800.0 / W) * 0.72
    size = np.clip(edge_pt**2, 0.3, 60.0)
    sc = ax.scatter(uv[inside, 0], uv[inside, 1], c=hv, s=size, cmap="viridis", alpha=0.45, linewidths=0)
    fig.colorbar(sc, ax=ax, fraction=0.03, label="predicted support height H_t [m]")
    tx = torch.as_tensor(traj_x, dtype=torch.float64)
    uv_t, d_t, ok_t = project_points(transform_points(T_cam_map, tx), K, dist)
    in_t = ok_t & (uv_t[:, 0] >= -W) & (uv_t[:, 0] < 2 * W) & (uv_t[:, 1] >= -H) & (uv_t[:, 1] < 2 * H)
    ax.plot(uv_t[in_t, 0], uv_t[in_t, 1], "r-", lw=2.5, label="predicted trajectory")
    if recorded_x is not None:
        rx = torch.as_tensor(recorded_x, dtype=torch.float64)
        uv_r, _, ok_r = project_points(transform_points(T_cam_map, rx), K, dist)
        in_r = ok_r & (uv_r[:, 0] >= -W) & (uv_r[:, 0] < 2 * W) & (uv_r[:, 1] >= -H) & (uv_r[:, 1] < 2 * H)
        ax.plot(uv_r[in_r, 0], uv_r[in_r, 1], "w--", lw=2.0, label="recorded trajectory")
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.set_title(f"{names[c]}: terrain and trajectory (plumb_bob projection)")
    ax.legend(loc="lower right")
    ax.axis("off")
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)


def view3d_figure(path, maps, traj_x, grid, forces=None, points=None, visible=None, recorded_x=None):
    """3D surface of H_t coloured by friction, with the trajectory and the final contact forces;
    cells no camera sees (``visible`` False) are left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import cm

    from ..utils.io import atomic_write

    gx, gy = (a.numpy() for a in grid.meshgrid())
    ht = np.asarray(maps["height_terrain"], dtype=float)
    mu = np.asarray(maps["friction"])
    if visible is not None and visible.any():
        ht = np.where(visible, ht, np.nan)  # plot_surface leaves NaN cells out
    step = max(1, grid.size // 64)
    fig = plt.figure(figsize=(9, 7))
    ax = fig.add_subplot(111, projection="3d")
    seen_mu = mu[visible] if visible is not None and visible.any() else mu
    norm = plt.Normalize(float(seen_mu.min()), float(seen_mu.max()) + 1e-9)
    ax.plot_surface(gx[::step, ::step], gy[::step, ::step], ht[::step, ::step], facecolors=cm.YlGn(norm(mu[::step, ::step])),
                    rstride=1, cstride=1, linewidth=0, antialiased=False, shade=False, alpha=0.85)
    ax.plot(traj_x[:, 0], traj_x[:, 1], traj_x[:, 2], "r-", lw=2.5, label="trajectory (base_link)", zorder=10)
    if recorded_x is not None:
        ax.plot(recorded_x[:, 0], recorded_x[:, 1], recorded_x[:, 2], "k--", lw=2.0, label="recorded", zorder=10)
    if forces is not None and points is not None:
        f, p = forces[-1], points[-1]
        s = 0.3 / max(float(np.linalg.norm(f, axis=-1).max()), 1e-6)  # longest arrow 0.3 m
        ax.quiver(p[:, 0], p[:, 1], p[:, 2], s * f[:, 0], s * f[:, 1], s * f[:, 2], color="m", lw=0.6,
                  label="contact forces (final step)")
    ax.set_box_aspect((1, 1, 0.35))
    m = fig.colorbar(cm.ScalarMappable(norm=norm, cmap="YlGn"), ax=ax, shrink=0.6)
    m.set_label("friction μ")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("H_t [m]")
    ax.set_title("predicted terrain (support height H_t) where a camera sees it, and trajectory, map frame"
                 if visible is not None else "predicted terrain (support height H_t) and trajectory, map frame")
    ax.legend(loc="upper left")
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)


@click.command("predict")
@click.argument("sequence", type=click.Path(exists=True, file_okay=False))
@click.option("--stamp", default=None, help="Frame stamp ('<sec>_<nsec>' file stem or seconds). Default: --index.")
@click.option("--index", default=0, show_default=True, help="Frame index in the sequence (negative from the end).")
@click.option("--checkpoint", default="synthetic", show_default=True,
              help="Checkpoint path, or 'synthetic' for the one shipped with monoforce.")
@click.option("--v", "v", default=0.5, show_default=True, help="Constant forward speed command, m/s.")
@click.option("--w", "w", default=0.0, show_default=True, help="Constant yaw-rate command, rad/s.")
@click.option("--controls", default=None, help="CSV with header t,v,w (held between rows), or 'recorded'.")
@click.option("--duration", default=5.0, show_default=True, type=click.FloatRange(0.0, min_open=True),
              help="Seconds to simulate (> 0).")
@click.option("--robot", default=None, help="Robot of sequences without meta.yaml (default: the checkpoint's).")
@click.option("--cameras", default=None, help="Comma-separated camera names (default: all of the sequence).")
@click.option("--device", default="cpu", show_default=True, help="cpu | cuda | auto")
@click.option("--out", "out_dir", default="predict_out", show_default=True, type=click.Path(file_okay=False))
@click.option("--no-figures", is_flag=True, help="Skip the PNG figures.")
def predict(sequence, stamp, index, checkpoint, v, w, controls, duration, robot, cameras, device, out_dir,
            no_figures):
    """Predict terrain maps, the robot trajectory and contact forces from the camera images of one
    frame of SEQUENCE (a synthetic sequence or a real ROUGH folder, e.g. the MARV sample)."""
    from ..utils.io import write_summary

    out = Path(out_dir)
    model, sample, k, ctrl, ctrl_desc, pred = _run_model(sequence, stamp, index, checkpoint, v, w, controls, duration,
                                                         robot, cameras, device)
    traj, g = pred.trajectory, model.grid
    maps, t, x, rpy, visible, forces, points = _write_arrays(out, model, sample, pred, ctrl)
    recorded = score = None
    if controls == "recorded":
        score = score_recorded(traj, sample, g)
        if score is not None:
            recorded = sample.traj_x[sample.traj_t <= float(t[-1]) + 1e-6].double().numpy()
    if not no_figures:
        traj_full = np.concatenate([traj.initial.x[0].cpu().numpy()[None], x], 0)
        front_figure(out / "front.png", sample, maps, traj_full, g, recorded_x=recorded)
        view3d_figure(out / "view3d.png", maps, traj_full, g, forces, points, visible=visible, recorded_x=recorded)
    summary = {
        "sequence": str(sequence), "frame": sample.stamp_name, "frame_index": k, "cameras": list(sample.camera_names),
        "checkpoint": str(checkpoint), "robot": model.robot_name,
        "grid": {"resolution": g.resolution, "size": g.size}, "controls": ctrl_desc, "duration_s": float(t[-1]),
        "final_position_m": [float(a) for a in x[-1]],
        "max_abs_roll_deg": float(np.degrees(np.abs(rpy[:, 0]).max())),
        "max_abs_pitch_deg": float(np.degrees(np.abs(rpy[:, 1]).max())),
        "left_map": bool(traj.left_map[0].any()),
        "visible_cells_fraction": float(visible.mean()),
        "recorded_path_errors": score,
        "files": sorted(p.name for p in out.iterdir() if not p.name.startswith(".")),
    }
    write_summary(out, summary)
    click.echo(f"frame {sample.stamp_name} of {sequence}: final position "
               f"({x[-1, 0]:.2f}, {x[-1, 1]:.2f}, {x[-1, 2]:.2f}) m after {t[-1]:.1f} s; "
               f"max |roll| {summary['max_abs_roll_deg']:.1f}°, max |pitch| {summary['max_abs_pitch_deg']:.1f}°"
               + (f"; vs recorded: dx {score['dx_m']:.3f} m, dR {score['dR_deg']:.1f}°" if score else "")
               + f"; outputs in {out}")


def _run_model(sequence, stamp, index, checkpoint, v, w, controls, duration, robot, cameras, device):
    """Load the checkpoint and the frame, warn about inputs unlike the training data, and predict.

    Returns ``(model, sample, frame index, controls [T, 2], controls description, prediction)``; any
    library error becomes a one-line ClickException."""
    import torch

    from ..data import MonoforceDataset
    from ..errors import MonoforceError
    from ..learn.train import prepare_images, resolve_device
    from ..model import MonoForce

    try:
        dev = resolve_device(device)
        model = MonoForce.from_checkpoint(checkpoint, device=dev)
        ds = MonoforceDataset([sequence], horizon=max(duration, 0.1), grid=model.grid, image_size=None,
                              cameras=cameras.split(",") if cameras else None, robot=robot or model.robot_name,
                              heightmap=None)
        k = _pick_frame(ds, stamp, index)
        sample = ds[k]
        for msg in distribution_warnings(model, checkpoint, sample, ds.sequences[0].source):
            click.echo(f"warning: {msg}", err=True)
        if sample.robot != model.robot_name:
            click.echo(f"warning: the sequence is for robot {sample.robot!r}, the checkpoint for "
                       f"{model.robot_name!r}; simulating {model.robot_name!r}", err=True)
        ctrl, ctrl_desc = _load_controls(controls, v, w, duration, model.dt, sample)
        batch = {name: (getattr(sample, name)[None] if isinstance(getattr(sample, name), torch.Tensor) else None)
                 for name in ("images", "intrinsics", "distortion", "cam_to_base", "base_to_map")}
        batch = prepare_images(model, batch, train=False, generator=None)
        with torch.no_grad():
            pred = model.predict(batch, torch.as_tensor(ctrl, device=dev)[None])
    except MonoforceError as exc:
        raise click.ClickException(str(exc)) from None
    return model, sample, k, ctrl, ctrl_desc, pred


def _write_arrays(out: Path, model, sample, pred, ctrl):
    """Write terrain.npz, trajectory.npz/.csv, contact_forces.npz (when predicted) and controls.csv.

    Returns ``(maps, t [T], x [T, 3], rpy [T, 3] rad, visible [H, W], forces or None, points or None)``."""
    from ..geometry import matrix_to_rpy

    maps = {k2: v2[0].detach().cpu().numpy() for k2, v2 in pred.maps.items()}
    traj = pred.trajectory
    t = traj.t.cpu().numpy()
    x, R = traj.x[0].cpu().numpy(), traj.R[0].cpu().numpy()
    vel, om = traj.v[0].cpu().numpy(), traj.omega[0].cpu().numpy()
    rpy = matrix_to_rpy(traj.R[0].double()).cpu().numpy()
    out.mkdir(parents=True, exist_ok=True)
    g = model.grid
    visible = visible_cells(sample, maps["height_terrain"], g)
    _savez(out / "terrain.npz", **maps, visible=visible, resolution=g.resolution, size=g.size,
           extent=np.array(g.extent))
    _savez(out / "trajectory.npz", t=t, x=x, R=R, v=vel, omega=om, left_map=traj.left_map[0].cpu().numpy(),
           x0=traj.initial.x[0].cpu().numpy(), R0=traj.initial.R[0].cpu().numpy())
    _write_csv(out / "trajectory.csv", ["t", "x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "wx", "wy", "wz"],
               np.concatenate([t[:, None], x, rpy, vel, om], 1))
    forces = points = None
    if pred.contact_forces is not None:
        forces = pred.contact_forces[0].cpu().numpy()
        points = traj.points[0].cpu().numpy() if getattr(traj, "points", None) is not None else None
        arrays = {"forces": forces, "t": t}
        if points is not None:
            arrays["points"] = points
        _savez(out / "contact_forces.npz", **arrays)
    _write_csv(out / "controls.csv", ["t", "v", "w"], np.concatenate([model.dt * np.arange(len(ctrl))[:, None], ctrl], 1))
    return maps, t, x, rpy, visible, forces, points
