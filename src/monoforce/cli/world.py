"""``monoforce world``: generate and inspect the synthetic off-road world."""
from __future__ import annotations

import time
from pathlib import Path

import click


def _parse_size(text: str):
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise click.BadParameter(f"expected HxW, e.g. 256x416, got {text!r}") from exc
    if h < 8 or w < 8:
        raise click.BadParameter(f"image size must be at least 8x8, got {text!r}")
    return h, w


@click.group("world")
def world():
    """Generate and inspect the synthetic off-road world (docs/world.md)."""


@world.command("generate")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Output folder (one sub-folder per sequence).")
@click.option("--sequences", default=2, show_default=True, type=click.IntRange(1), help="Number of sequences (one world each).")
@click.option("--scene", default="mixed", show_default=True, type=click.Choice(["vegetation", "rigid", "mixed"]))
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--frames", default=100, show_default=True, type=click.IntRange(1), help="Sensor frames per sequence (10 Hz).")
@click.option("--robot", default="marv", show_default=True, help="Robot preset (marv, tradr, husky).")
@click.option("--image-size", default="256x416", show_default=True, help="Camera image size HxW px.")
@click.option("--difficulty", default=0.5, show_default=True, type=click.FloatRange(0.0, 1.0))
@click.option("--duration", default=None, type=float, help="Seconds of driving (default frames/10 + 5).")
@click.option("--image-every", default=1, show_default=True, type=click.IntRange(1), help="Render images every k-th frame.")
@click.option("--world-size", default=512, show_default=True, type=click.IntRange(32), help="World cells per side (0.1 m).")
@click.option("--support-mesh", default=None, type=click.Path(dir_okay=False, exists=True),
              help="OBJ mesh used as the rigid ground shape (e.g. terrain-mesh/terrain.obj of the data sample).")
@click.option("--lidar-beams", default=32, show_default=True, type=click.IntRange(1))
@click.option("--lidar-azimuths", default=1024, show_default=True, type=click.IntRange(8))
@click.option("--min-rise", default=0.0, show_default=True, type=click.FloatRange(0.0),
              help="Drives that meet relief: redraw each drive until its base height changes by this many m "
                   "within 3 s (DriveConfig.min_rise; 0 = off).")
def generate(out, sequences, scene, seed, frames, robot, image_size, difficulty, duration, image_every, world_size,
             support_mesh, lidar_beams, lidar_azimuths, min_rise):
    """Generate sequences in the ROUGH layout with true terrain maps."""
    from ..world import DriveConfig, LidarConfig, generate_dataset

    hw = _parse_size(image_size)
    t0 = time.perf_counter()
    paths = generate_dataset(out, sequences=sequences, scene=scene, seed=seed, frames=frames, robot=robot,
                             image_size=hw, progress=True, difficulty=difficulty, duration=duration,
                             image_every=image_every, world_size=world_size, support_mesh=support_mesh,
                             lidar=LidarConfig(beams=lidar_beams, azimuths=lidar_azimuths),
                             drive_config=DriveConfig(min_rise=min_rise))
    dt = time.perf_counter() - t0
    for p in paths:
        click.echo(str(p))
    from ..utils.io import write_summary

    write_summary(out, {
        "sequences": [Path(p).name for p in paths], "scene": scene, "seed": seed, "frames": frames, "robot": robot,
        "image_size": list(hw), "difficulty": difficulty, "world_size": world_size, "min_rise": min_rise,
        "seconds": dt})
    click.echo(f"{len(paths)} sequence(s) x {frames} frames in {dt:.1f} s ({dt / (len(paths) * frames):.2f} s/frame); "
               f"summary in {Path(out) / 'summary.json'}")


@world.command("show")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False))
@click.option("--out", "out", default=None, type=click.Path(file_okay=False),
              help="Figure folder. [default: DATASET_figures beside DATASET, so the dataset stays untouched]")
@click.option("--frames", "frame_list", default=None, help="Comma-separated frame indices (default first and middle).")
@click.option("--horizon", default=5.0, show_default=True, type=float, help="Seconds of future trajectory drawn.")
def show(dataset, out, frame_list, horizon):
    """Figures of a generated dataset (a sequence folder or a folder of sequences):
    camera images with lidar points (colour bar: depth) and the future trajectory projected, and the
    true maps; a summary.json lists the figures."""
    from ..data import load_sequence
    from ..data.sequence import find_sequences

    root = Path(dataset)
    seqs = find_sequences(root)
    if not seqs:
        raise click.ClickException(f"no sequence (meta.yaml) found under {root}")
    out = Path(out) if out else root.resolve().parent / f"{root.resolve().name}_figures"
    out.mkdir(parents=True, exist_ok=True)
    written, notes = [], []
    for sp in seqs:
        seq = load_sequence(sp)
        ks = [int(k) for k in frame_list.split(",")] if frame_list else sorted({0, len(seq) // 2})
        for k in ks:
            if not 0 <= k < len(seq):
                raise click.ClickException(f"{sp.name}: frame {k} out of range 0..{len(seq) - 1}")
            f = out / f"{sp.name}_frame{k:04d}_cameras.png"
            note = plot_cameras(seq, k, f, horizon)
            click.echo(str(f) + (f"  ({note})" if note else ""))
            written.append(f.name)
            if note:
                notes.append(f"{f.name}: {note}")
        if seq.truth is not None:
            f = out / f"{sp.name}_maps.png"
            plot_maps(seq, f)
            click.echo(str(f))
            written.append(f.name)
    from ..utils.io import write_summary

    write_summary(out, {"dataset": str(root), "sequences": [p.name for p in seqs], "horizon_s": horizon,
                        "figures": written, "notes": notes})
    click.echo(f"wrote {len(written)} figure(s) and summary.json into {out}")


def plot_cameras(seq, k: int, path, horizon: float = 5.0) -> str | None:
    """Camera images of frame ``k`` with the lidar points (coloured by depth, with a colour bar) and
    the future base_link trajectory (recorded poses, next ``horizon`` s, drawn at ground level under
    the robot) projected. Returns why the path is missing (no pose at the frame, no future poses,
    outside every image), or None when it is drawn; the title says the same."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = seq.camera_names
    imgs = [seq.load_images(k, [c])[0] if (seq.image_path(k, c)).exists() else None for c in names]
    cloud = seq.cloud_base(k)
    has_pose, fut = _future_ground_path(seq, k, horizon)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names) + 0.8, 3.4), squeeze=False)
    axes = axes[0]
    sc = None
    drawn = False
    for ax, name, img in zip(axes, names, imgs):
        cal = seq.cameras[name]
        if img is None:
            ax.set_title(f"{name} (no image this frame)")
            ax.axis("off")
            continue
        ax.imshow(img)
        sc_k, drawn_k = _draw_projected(ax, cal, cloud, fut)
        sc = sc if sc_k is None else sc_k
        drawn = drawn or drawn_k
        ax.set_xlim(0, cal.width)
        ax.set_ylim(cal.height, 0)
        ax.set_title(name, fontsize=9)
        ax.axis("off")
    if not has_pose:
        note = "no recorded pose at this frame: no future path"
    elif fut is None:
        note = f"no recorded pose in the next {horizon:g} s: no future path"
    elif not drawn:
        note = f"the future {horizon:g} s path is outside every image"
    else:
        note = None
    path_text = f"future {horizon:g} s path (magenta)" if note is None else note
    fig.suptitle(f"{Path(seq.path).name} frame {k}: lidar points coloured by depth; {path_text}", fontsize=9)
    if sc is not None:
        fig.colorbar(sc, ax=list(axes), fraction=0.02, pad=0.01, label="lidar depth along the optical axis [m]")
    from ..viz.figures import save_figure

    save_figure(fig, path)
    return note


def _future_ground_path(seq, k: int, horizon: float):
    """``(has a pose at frame k, future path [P, 3] or None)``: the recorded poses of the next ``horizon`` s
    as the point under base_link at the track bottom (lowest robot point), in frame k's base frame."""
    import numpy as np

    T_wb, ok = seq.pose_at([seq.stamps[k]])
    fut_t = seq.pose_stamps[(seq.pose_stamps > seq.stamps[k]) & (seq.pose_stamps <= seq.stamps[k] + horizon)] \
        if seq.pose_stamps is not None else np.zeros(0)
    if not (ok[0] and len(fut_t)):
        return bool(ok[0]), None
    T_f, okf = seq.pose_at(fut_t)
    try:
        from ..physics import Robot

        drop = -float(Robot.preset(seq.robot).points[:, 2].min())
    except Exception:  # unknown robot name: a typical track bottom
        drop = 0.1
    p_w = T_f[okf, :3, 3] - T_f[okf, :3, 2] * drop
    Tinv = np.linalg.inv(T_wb[0])
    return True, p_w @ Tinv[:3, :3].T + Tinv[:3, 3]


def _draw_projected(ax, cal, cloud, fut):
    """Project the lidar points (coloured by depth, up to 30 m) and the future path (magenta) of base-frame
    coordinates into one camera's image axes; returns ``(scatter or None, whether the path was drawn)``."""
    import numpy as np
    import torch

    from ..geometry import project_points

    Tcb = np.linalg.inv(cal.T_base_camera)
    K = torch.as_tensor(cal.K, dtype=torch.float64)
    dist = torch.as_tensor(cal.dist, dtype=torch.float64)
    sc, drawn = None, False
    if cloud is not None and len(cloud):
        pc = torch.as_tensor(cloud.astype(np.float64) @ Tcb[:3, :3].T + Tcb[:3, 3])
        uv, z, val = project_points(pc, K, dist)
        uv, z, val = uv.numpy(), z.numpy(), val.numpy()
        val &= (uv[:, 0] >= 0) & (uv[:, 0] < cal.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cal.height) & (z < 30)
        sc = ax.scatter(uv[val, 0], uv[val, 1], c=z[val], s=0.4, cmap="turbo", vmin=0, vmax=15, alpha=0.7)
    if fut is not None:
        pc = torch.as_tensor(fut @ Tcb[:3, :3].T + Tcb[:3, 3])
        uv, z, val = project_points(pc, K, dist)
        uv, val = uv.numpy(), val.numpy()
        val &= (uv[:, 0] > -cal.width) & (uv[:, 0] < 2 * cal.width) & (uv[:, 1] > -cal.height) & (uv[:, 1] < 2 * cal.height)
        if val.any():
            ax.plot(uv[val, 0], uv[val, 1], "-", color="magenta", lw=2)
            drawn = True
    return sc, drawn


def plot_maps(seq, path):
    """Visible height, support height, vegetation height (visible − support) and material, with the drive."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import ListedColormap

    from ..geometry import GridSpec

    tr = seq.truth
    S = tr.size
    grid = GridSpec(tr.resolution, S)
    vis, sup, mat = tr.maps["visible_height"], tr.maps["support_height"], tr.maps["material"]
    names = tr.material_names or [str(i) for i in range(int(mat.max()) + 1)]
    try:
        from ..world.materials import MATERIALS

        colours = [m.color for m in MATERIALS][:len(names)]
    except Exception:  # pragma: no cover
        colours = plt.cm.tab10.colors[:len(names)]
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.6))
    lo, hi = float(np.percentile(sup, 1)), float(np.percentile(vis, 99.5))
    panels = [(vis, "visible height (m)", "terrain", (lo, hi)), (sup, "support height (m)", "terrain", (lo, hi)),
              (vis - sup, "vegetation height visible − support (m)", "Greens", (0, max(float((vis - sup).max()), 0.1)))]
    for ax, (m, title, cmap, (a, b)) in zip(axes, panels):
        im = ax.imshow(m.T, origin="lower", extent=grid.extent, cmap=cmap, vmin=a, vmax=b)
        fig.colorbar(im, ax=ax, shrink=0.8)
        ax.set_title(title, fontsize=9)
    im = axes[3].imshow(mat.T, origin="lower", extent=grid.extent, cmap=ListedColormap(colours),
                        vmin=-0.5, vmax=len(names) - 0.5, interpolation="nearest")
    cb = fig.colorbar(im, ax=axes[3], shrink=0.8, ticks=range(len(names)))
    cb.ax.set_yticklabels(names, fontsize=8)
    axes[3].set_title("material", fontsize=9)
    if seq.T_world_base is not None:
        p = seq.T_world_base[:, :3, 3]
        for ax in axes:
            ax.plot(p[:, 0], p[:, 1], "-", color="magenta", lw=1.2)
            ax.plot(p[:1, 0], p[:1, 1], "o", color="magenta", ms=4)
    for ax in axes:
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.suptitle(f"{Path(seq.path).name}: true maps (world frame), recorded drive (magenta)", fontsize=10)
    fig.tight_layout()
    from ..viz.figures import save_figure

    save_figure(fig, path)
