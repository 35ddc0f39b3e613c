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
