"""Figures: heightmaps with trajectories, trajectories projected into camera images, 3D views.

Maps are ``[H, W]`` in the map frame with the first index along +x (monoforce.geometry.grid); they
are drawn with x to the right and y up (``imshow(map.T, origin="lower")``).
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from ..geometry import GridSpec, invert_transform, project_points, transform_points  # noqa: E402
from ..utils.io import atomic_write  # noqa: E402

PATH_COLORS = {
    "recorded": "k", "lidar_interp": "tab:orange", "lidar_completion": "tab:brown", "lss_geom": "tab:blue",
    "monoforce": "tab:red", "monoforce_no_geom": "tab:pink", "oracle": "tab:green",
}


def _np(x):
    return x.detach().cpu().double().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def save_figure(fig, path) -> Path:
    """Save a matplotlib figure atomically as PNG and close it."""
    path = Path(path)
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_map(ax, values, grid: GridSpec, title: str = "", cmap: str = "terrain", vmin=None, vmax=None,
             colorbar: bool = True, label: str = "m"):
    """Draw a map ``[H, W]`` with x right, y up (metres)."""
    im = ax.imshow(_np(values).T, origin="lower", extent=grid.extent, cmap=cmap, vmin=vmin, vmax=vmax)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x [m]", fontsize=8)
    ax.set_ylabel("y [m]", fontsize=8)
    ax.tick_params(labelsize=7)
    if colorbar:
        cb = plt.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
        cb.set_label(label, fontsize=7)
        cb.ax.tick_params(labelsize=6)
    return im


def plot_paths(ax, paths: dict, valid=None, lw: float = 1.5):
    """Draw ``{name: x [T, 3]}`` paths (map frame) on a map axis."""
    for name, x in paths.items():
        x = _np(x)
        if valid is not None:
            x = x[_np(valid).astype(bool)]
        style = "--" if name == "recorded" else "-"
        ax.plot(x[:, 0], x[:, 1], style, color=PATH_COLORS.get(name), lw=lw, label=name)
    ax.legend(fontsize=6, loc="upper left")


def project_paths_on_image(ax, image, paths: dict, K, dist, cam_to_map, valid=None):
    """Show ``image [3, h, w]`` (0..1) or ``[h, w, 3]`` with map-frame paths projected into it.

    Args:
        K: ``[3, 3]``; dist: ``[5]`` or None; cam_to_map: ``[4, 4]`` camera optical -> map.
    """
    img = _np(image)
    if img.shape[0] == 3:
        img = img.transpose(1, 2, 0)
    ax.imshow(np.clip(img, 0, 1))
    h, w = img.shape[:2]
    map_to_cam = invert_transform(torch.as_tensor(cam_to_map, dtype=torch.float64))
    for name, x in paths.items():
        pts = torch.as_tensor(_np(x), dtype=torch.float64)
        if valid is not None:
            pts = pts[torch.as_tensor(_np(valid)).bool()]
        pc = transform_points(map_to_cam, pts)
        uv, depth, ok = project_points(pc, torch.as_tensor(_np(K)), None if dist is None else torch.as_tensor(_np(dist)))
        uv, ok = _np(uv), _np(ok).astype(bool)
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        if ok.any():
            style = "--" if name == "recorded" else "-"
            ax.plot(uv[ok, 0], uv[ok, 1], style, color=PATH_COLORS.get(name), lw=1.5, label=name)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.axis("off")


def plot_terrain_3d(ax, height, grid: GridSpec, paths: dict | None = None, forces=None, points=None,
                    stride: int = 2, zlim=None):
    """3D surface of ``height [H, W]`` with paths and optional contact-force arrows.

    Args:
        forces: ``[N, 3]`` N at ``points [N, 3]`` m (drawn scaled, only non-zero ones).
    """
    x, y = grid.meshgrid(dtype=torch.float64)
    hz = _np(height)
    ax.plot_surface(_np(x)[::stride, ::stride], _np(y)[::stride, ::stride], hz[::stride, ::stride], cmap="terrain",
                    linewidth=0, antialiased=False, alpha=0.8)
    for name, p in (paths or {}).items():
        p = _np(p)
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=PATH_COLORS.get(name), lw=2, label=name)
    if forces is not None and points is not None:
        f, q = _np(forces), _np(points)
        mag = np.linalg.norm(f, axis=-1)
        on = mag > 1e-3
        if on.any():
            scale = 0.3 / max(mag[on].max(), 1e-9)
            ax.quiver(q[on, 0], q[on, 1], q[on, 2], f[on, 0] * scale, f[on, 1] * scale, f[on, 2] * scale,
                      color="r", linewidth=0.8)
    if zlim is not None:
        ax.set_zlim(*zlim)
    ax.set_xlabel("x [m]", fontsize=7)
    ax.set_ylabel("y [m]", fontsize=7)
    ax.tick_params(labelsize=6)


def height_under(height, grid: GridSpec, xy) -> np.ndarray:
    """``height [H, W]`` at the points ``xy [..., 2]`` (bilinear; NaN outside the map)."""
    h = _np(height).astype(np.float64)
    xy = _np(xy).astype(np.float64)
    res, n = grid.resolution, grid.size
    # cell centres at (i + 0.5) res - L/2: fractional index of a point
    fi = (xy[..., 0] + grid.half_length) / res - 0.5
    fj = (xy[..., 1] + grid.half_length) / res - 0.5
    out = np.full(fi.shape, np.nan)
    ok = (fi >= -0.5) & (fi <= n - 0.5) & (fj >= -0.5) & (fj <= n - 0.5)
    fi, fj = np.clip(fi, 0, n - 1), np.clip(fj, 0, n - 1)
    i0, j0 = np.minimum(np.floor(fi).astype(int), n - 2), np.minimum(np.floor(fj).astype(int), n - 2)
    a, b = fi - i0, fj - j0
    v = (h[i0, j0] * (1 - a) * (1 - b) + h[i0 + 1, j0] * a * (1 - b) + h[i0, j0 + 1] * (1 - a) * b
         + h[i0 + 1, j0 + 1] * a * b)
    out[ok] = v[ok]
    return out


def tilt_deg(R) -> np.ndarray:
    """Angle between the body z axis and the world z axis, degrees (0 upright, 180 upside down)."""
    R = _np(R)
    return np.degrees(np.arccos(np.clip(R[..., 2, 2], -1.0, 1.0)))


def _cross2(a, b) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _hull(pts: np.ndarray) -> np.ndarray:
    """Convex hull of 2-D points ``[N, 2]`` (monotone chain), closed polygon ``[M + 1, 2]``."""
    p = np.unique(pts, axis=0)
    if len(p) < 3:
        return np.concatenate([p, p[:1]])
    p = p[np.lexsort((p[:, 1], p[:, 0]))]

    def half(points):
        out = []
        for q in points:
            while len(out) >= 2 and _cross2(out[-1] - out[-2], q - out[-2]) <= 0:
                out.pop()
            out.append(q)
        return out

    lower, upper = half(p), half(p[::-1])
    h = np.array(lower[:-1] + upper[:-1])
    return np.concatenate([h, h[:1]])


def trajectory_figure(path, height, grid: GridSpec, t, x, R, points=None, forces=None, title: str = "",
                      other_paths: dict | None = None, snapshots: int = 6, flip_deg: float = 70.0) -> Path:
    """Top view, side view and attitude over time of one rollout, so that a climb, a flip or a
    sinkage is visible.

    * top: the map with the path, start/end and horizontal contact forces (arrows scaled so the
      largest is 0.4 m);
    * side: along the progress in the heading direction (signed: sliding back goes back), the
      terrain profile under the path, the base height and
      the robot's points at ``snapshots`` instants (an upside-down robot shows as such), normal
      contact forces as arrows;
    * attitude: roll, pitch and tilt (body z vs world z) in degrees over time, the base height
      above the terrain under it on a second axis; the first step beyond ``flip_deg`` of tilt is
      marked.

    Args:
        height: ``[H, W]`` m; t ``[T]`` s; x ``[T, 3]``; R ``[T, 3, 3]``; points, forces ``[T, N, 3]``
            (map frame); other_paths: ``{name: x [T', 3]}`` drawn in the top and side views.
    """
    from ..geometry import matrix_to_rpy

    t, x, R = _np(t), _np(x), _np(R)
    rpy = np.degrees(_np(matrix_to_rpy(torch.as_tensor(R))))
    tilt = tilt_deg(R)
    heading = np.stack([np.cos(np.radians(rpy[:, 2])), np.sin(np.radians(rpy[:, 2]))], -1)
    # signed progress along the heading: a robot pushed back by an obstacle goes back in the side view
    seg = (np.diff(x[:, :2], axis=0) * heading[:-1]).sum(-1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    fig = plt.figure(figsize=(13, 8.5), constrained_layout=True)
    gs = fig.add_gridspec(2, 2, width_ratios=[1.0, 1.25])
    ax_top, ax_side, ax_att = fig.add_subplot(gs[:, 0]), fig.add_subplot(gs[0, 1]), fig.add_subplot(gs[1, 1])
    snap = np.unique(np.linspace(0, len(x) - 1, max(2, snapshots)).round().astype(int))
    _top_view(ax_top, height, grid, x, points, forces, other_paths, snap)
    _side_view(ax_side, height, grid, t, x, R, s, heading, points, forces, other_paths, snap)
    _attitude_view(ax_att, t, rpy, tilt, x[:, 2] - height_under(height, grid, x[:, :2]), flip_deg)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def _top_view(ax, height, grid: GridSpec, x, points, forces, other_paths, snap):
    """:func:`trajectory_figure`'s top view: the map, the paths, start and end, and the horizontal contact
    forces at the ``snap`` steps (the longest arrow 0.4 m), zoomed on the path."""
    plot_map(ax, height, grid, title="top view: support height, path, horizontal contact forces (red)",
             label="support height [m]", cmap="viridis")
    ax.plot(x[:, 0], x[:, 1], "k-", lw=1.5, label="base_link path")
    for name, p in (other_paths or {}).items():
        p = _np(p)
        ax.plot(p[:, 0], p[:, 1], "--", color=PATH_COLORS.get(name, "tab:blue"), lw=1.5, label=name)
    ax.plot(x[0, 0], x[0, 1], "go", label="start")
    ax.plot(x[-1, 0], x[-1, 1], "rs", label="end")
    if points is not None and forces is not None:
        p, f = _np(points), _np(forces)
        fmax = float(np.abs(f[..., :2]).max()) if f.size else 0.0
        if fmax > 0:
            sc = 0.4 / fmax
            for k in snap:
                on = np.abs(f[k]).sum(-1) > 0
                if on.any():
                    ax.quiver(p[k, on, 0], p[k, on, 1], f[k, on, 0] * sc, f[k, on, 1] * sc, color="tab:red",
                              angles="xy", scale_units="xy", scale=1.0, width=0.004)
            ax.plot([], [], color="tab:red", label=f"contact force xy (longest {fmax:.0f} N = 0.4 m)")
    span = np.ptp(x[:, :2], axis=0).max() if len(x) > 1 else 0.0
    cx, cy = (x[:, 0].max() + x[:, 0].min()) / 2, (x[:, 1].max() + x[:, 1].min()) / 2
    half = max(1.5, span / 2 + 1.0)
    e = grid.extent
    ax.set_xlim(max(e[0], cx - half), min(e[1], cx + half))
    ax.set_ylim(max(e[2], cy - half), min(e[3], cy + half))
    ax.set_aspect("equal")
    ax.legend(loc="upper left", fontsize=7)


def _side_view(ax, height, grid: GridSpec, t, x, R, s, heading, points, forces, other_paths, snap):
    """:func:`trajectory_figure`'s side view along the signed progress ``s``: the terrain profile under the
    path (1 m beyond both ends), base z, the robot outline and up axis at the ``snap`` steps, normal forces."""
    lo, hi = int(np.argmin(s)), int(np.argmax(s))
    ext = np.linspace(0.0, 1.0, 40)
    prof_s = np.concatenate([s[lo] - ext[::-1], s, s[hi] + ext])
    prof_xy = np.concatenate([x[lo, :2] - heading[lo] * ext[::-1, None], x[:, :2], x[hi, :2] + heading[hi] * ext[:, None]])
    order = np.argsort(prof_s, kind="stable")
    prof_h = height_under(height, grid, prof_xy)
    ax.fill_between(prof_s[order], prof_h[order], np.nanmin(prof_h) - 0.3 if np.isfinite(prof_h).any() else -0.3,
                    color="tan", alpha=0.6, label="terrain under the path")
    ax.plot(s, x[:, 2], "k-", lw=1.5, label="base_link z")
    if points is not None:
        p = _np(points)
        cmap = plt.get_cmap("plasma")
        for n_, k in enumerate(snap):
            rel = p[k, :, :2] - x[k, :2]
            sp = s[k] + rel @ heading[k]
            c = cmap(0.85 * n_ / max(1, len(snap) - 1))
            hull = _hull(np.stack([sp, p[k, :, 2]], -1))
            ax.plot(hull[:, 0], hull[:, 1], "-", color=c, lw=1.2, label=f"robot outline t={t[k]:.1f} s")
            # the body's up direction: a short stick from the base, so upside down reads at a glance
            up = R[k, :, 2]
            ax.plot([s[k], s[k] + 0.25 * float(up[:2] @ heading[k])], [x[k, 2], x[k, 2] + 0.25 * up[2]],
                    "-", color=c, lw=2.5)
            if forces is not None:
                f = _np(forces)[k]
                fz = f[:, 2]
                on = np.abs(fz) > 0
                if on.any():
                    sc = 0.3 / max(float(np.abs(_np(forces)[..., 2]).max()), 1e-9)
                    ax.quiver(sp[on], p[k, on, 2], np.zeros(on.sum()), fz[on] * sc, color="tab:red",
                              angles="xy", scale_units="xy", scale=1.0, width=0.003)
    for name, q in (other_paths or {}).items():
        q = _np(q)
        sq = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q[:, :2], axis=0), axis=1))])
        ax.plot(sq, q[:, 2], "--", color=PATH_COLORS.get(name, "tab:blue"), lw=1.2, label=f"{name} z")
    ax.set_xlabel("progress along the heading [m]")
    ax.set_ylabel("z [m]")
    ax.set_title("side view along the path: robot outline and its up axis (thick), normal contact "
                 "forces (red)", fontsize=9)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="upper left", fontsize=6, ncol=2)


def _attitude_view(ax, t, rpy, tilt, above, flip_deg: float):
    """:func:`trajectory_figure`'s attitude panel: roll, pitch, tilt (deg) over time with the first step
    beyond ``flip_deg`` marked, and the base height ``above`` the terrain on a second axis."""
    ax.plot(t, rpy[:, 0], color="tab:blue", label="roll")
    ax.plot(t, rpy[:, 1], color="tab:orange", label="pitch")
    ax.plot(t, tilt, color="tab:red", lw=1.8, label="tilt (body z vs vertical)")
    ax.axhline(flip_deg, color="tab:red", ls=":", lw=0.8, label=f"tip-over threshold {flip_deg:g}°")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("angle [deg]")
    flips = np.nonzero(tilt > flip_deg)[0]
    if len(flips):
        ax.axvline(t[flips[0]], color="tab:red", ls="--")
        ax.annotate(f"tipped over at t={t[flips[0]]:.2f} s", (t[flips[0]], flip_deg), fontsize=8,
                    color="tab:red", xytext=(5, 5), textcoords="offset points")
    ax2 = ax.twinx()
    ax2.plot(t, above, color="k", ls="--", lw=1.0, label="base height above terrain")
    ax2.set_ylabel("base above terrain [m]")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper left", fontsize=7)
    ax.set_title("attitude (degrees) and height above the terrain over time", fontsize=9)


def plot_fit(res, b: int, out: Path, title: str = "") -> None:
    """PNG of one fitted sample ``b`` of a ``FitResult``: start (lidar) map, fitted map, truth (if known)
    inside W_t with the recorded path, and z over time recorded / on the lidar map / on the fitted map
    (``monoforce fit-terrain --figures``)."""
    g = res.grid
    m = res.mask[b].cpu().numpy()
    start = (res.lidar_height if res.lidar_height is not None else res.start_height)[b].cpu().numpy()
    fitted = res.height[b].detach().cpu().numpy()
    truth = None if res.truth is None else res.truth[b].cpu().numpy()
    panels = [("lidar map", start), ("fitted H_t*", fitted)]
    if truth is not None:
        panels.append(("true support", truth))
    vals = np.concatenate([p[m] for _, p in panels if m.any()]) if m.any() else start.ravel()
    vmin, vmax = np.nanpercentile(vals, 2), np.nanpercentile(vals, 98)
    n = len(panels) + 1
    fig, axes = plt.subplots(1, n, figsize=(4 * n, 4), constrained_layout=True)
    rec = res.recorded[b]
    for ax, (name, img) in zip(axes, panels):
        shown = np.where(m, img, np.nan)
        im = ax.imshow(shown.T, origin="lower", extent=g.extent, vmin=vmin, vmax=vmax, cmap="terrain")
        ax.contour(np.linspace(g.extent[0], g.extent[1], g.size), np.linspace(g.extent[2], g.extent[3], g.size),
                   m.T.astype(float), levels=[0.5], colors="k", linewidths=0.5)
        ax.plot(rec[:, 0], rec[:, 1], "b-", lw=1)
        ax.set_title(f"{name} in W_t")
        if m.any():  # zoom on W_t
            ii, jj = np.nonzero(m)
            xs, ys = g.cell_centers().numpy()[ii], g.cell_centers().numpy()[jj]
            ax.set_xlim(xs.min() - 0.5, xs.max() + 0.5)
            ax.set_ylim(ys.min() - 0.5, ys.max() + 0.5)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    fig.colorbar(im, ax=axes[:-1], shrink=0.8, label="height [m]")
    ax = axes[-1]
    t = res.sim_after["t"][b].cpu().numpy()
    v = res.sim_after["valid"][b].cpu().numpy()
    xb = res.sim_before["x"][b].cpu().numpy()
    xa = res.sim_after["x"][b].cpu().numpy()
    ax.plot(t[v], rec[v, 2], "b-", label="recorded z")
    ax.plot(t[v], xb[v, 2], "g--", label="lidar map z")
    ax.plot(t[v], xa[v, 2], "r-", label="fitted map z")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("z [m]")
    r = res.report[b]
    ax.set_title(f"dx {r['dx_before']:.3f}->{r['dx_after']:.3f} m, dR {r['dR_before_deg']:.1f}->{r['dR_after_deg']:.1f} deg",
                 fontsize=8)
    ax.legend(fontsize=7)
    fig.suptitle(f"{title}  [{r['status']}]")
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out) as f:
        fig.savefig(f, format="png", dpi=80)
    plt.close(fig)
