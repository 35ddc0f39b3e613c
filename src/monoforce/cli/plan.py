"""``monoforce plan``: physics-based traversability cost map and best path to a goal.

Examples::

    monoforce plan --scene wall_gap --out plan_out
    monoforce plan --heightmap hm.npy --resolution 0.1 --goal 4 1 --friction mu.npy --out plan_out

Writes (each file atomically) into ``--out``: ``costmap.npz`` (expected, worst,
untraversable, count, height, resolution), ``path.csv`` (t, x, y, z, roll,
pitch, yaw), ``path.npz`` (positions, rotations, control knots),
``plan.png`` (height, cost map, path) and ``summary.json``.
"""
from __future__ import annotations

import io
import json
import math
from pathlib import Path

import click


def _load_map(path, name):
    """``(map float32 [H, W], other arrays)`` of a map file (:func:`monoforce.data.format.read_map_file`)."""
    from monoforce.data.format import read_map_file

    return read_map_file(path, name)


@click.command("plan")
@click.option("--scene", default=None,
              help="Built-in planning scene: flat, wall_gap (0.6 m wall with a gap), rocks, ridge (0.8 m, 30 deg "
                   "flanks), high_step (0.35 m), vegetation (0.5 m tall soft patch), rocks_vegetation. "
                   "(`monoforce simulate`'s scenes are other terrains with other names.)")
@click.option("--heightmap", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Support heightmap [H, W] m (.npy, or .npz with key 'height' and optional stiffness/damping/friction/resolution).")
@click.option("--resolution", type=float, default=None, help="m per cell of --heightmap (default 0.1 or the .npz value).")
@click.option("--stiffness", type=click.Path(exists=True, dir_okay=False), default=None, help="Stiffness map .npy (s^-2).")
@click.option("--damping", type=click.Path(exists=True, dir_okay=False), default=None, help="Damping map .npy (s^-1).")
@click.option("--friction", type=click.Path(exists=True, dir_okay=False), default=None, help="Friction map .npy (mu).")
@click.option("--goal", nargs=2, type=float, default=None, help="Goal x y, m (map frame). Default: the scene's goal.")
@click.option("--start", nargs=3, type=float, default=None, help="Start x y yaw (m, m, rad). Default: scene start / origin.")
@click.option("--robot", "robot_name", default="marv", show_default=True, help="Robot preset (marv, tradr, husky).")
@click.option("--points", type=click.IntRange(min=0), default=32, show_default=True, help="Contact points of the planning robot (0 = all).")
@click.option("--scene-size", type=click.IntRange(min=8), default=96, show_default=True, help="Cells per side of a built-in scene.")
@click.option("--stride", type=click.FloatRange(min=0.0), default=0.5, show_default=True,
              help="Spacing of cost-map start poses, m (0 = no dense map). 0.5 m knows ~90 % of a built-in "
                   "scene's cells, 1 m about half, in half the time.")
@click.option("--headings", type=click.IntRange(min=1), default=4, show_default=True, help="Start headings per cost-map position.")
@click.option("--max-expansions", type=click.IntRange(min=1), default=400, show_default=True, help="Search budget (nodes).")
@click.option("--threads", type=click.IntRange(min=0), default=0, show_default=True,
              help="torch intra-op threads (0 = torch's default). On a busy shared machine 1 is often much faster.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="plan_out", show_default=True)
@click.option("--progress/--no-progress", default=True, show_default=True, help="tqdm bars for the cost map and the search.")
def plan(scene, heightmap, resolution, stiffness, damping, friction, goal, start, robot_name, points, scene_size,
         stride, headings, max_expansions, threads, out_dir, progress):
    """Roll out motion primitives on a terrain, write a traversability cost map and the best path to a goal."""
    from monoforce.errors import MonoforceError

    try:
        _plan(scene, heightmap, resolution, stiffness, damping, friction, goal, start, robot_name, points, scene_size,
              stride, headings, max_expansions, threads, out_dir, progress)
    except MonoforceError as exc:  # bad scene/robot name, unreadable map, ...: one line, no traceback
        raise click.ClickException(f"{type(exc).__name__}: {exc}") from None


def _fmt(values):
    """(x, y[, yaw]) as '(-3.6, 0)' rather than '(-3.6000000000000005, 0.0)'."""
    return "(" + ", ".join(f"{float(v):.4g}" for v in values) + ")"


def _bar(enabled, desc, unit):
    """A tqdm bar driven by ``progress(done, total)`` callbacks (None when disabled)."""
    if not enabled:
        return None, None
    from tqdm import tqdm

    bar = tqdm(desc=desc, unit=unit, dynamic_ncols=True, leave=False)

    def update(done, total):
        bar.total = total
        bar.n = min(done, total)
        bar.refresh()

    return bar, update


def _plan(scene, heightmap, resolution, stiffness, damping, friction, goal, start, robot_name, points, scene_size,
          stride, headings, max_expansions, threads, out_dir, progress=True):
    """The ``monoforce plan`` run: the map (scene or heightmap files), an optional dense cost map, the path
    search, and the outputs (costmap.npz, path.csv, path.npz, summary.json, plan.png)."""
    import torch

    from monoforce.physics import Robot
    from monoforce.plan import MapConfig, PhysicsModel, SearchConfig, plan_path, reduced_robot, traversability_map
    from monoforce.plan.traversability import CostMapAccumulator

    if threads > 0:
        torch.set_num_threads(threads)
    if (scene is None) == (heightmap is None):
        raise click.UsageError("give exactly one of --scene NAME or --heightmap FILE")
    if scene is not None:
        terrain, vegetation, goal, start, source = _scene_map(scene, scene_size, goal, start)
    else:
        terrain, goal, start = _heightmap_terrain(heightmap, resolution, stiffness, damping, friction, goal, start)
        vegetation, source = None, str(heightmap)
    grid = terrain.grid
    if not bool(grid.contains(torch.tensor(goal[0]), torch.tensor(goal[1]))):
        raise click.UsageError(f"--goal {_fmt(goal)} lies outside the map: x and y in {_fmt(grid.extent[:2])} m")
    robot = Robot.preset(robot_name)
    if points:
        robot = reduced_robot(robot, points)
    model = PhysicsModel(robot, terrain)
    st = model.states_at(torch.tensor([start[:2]]), torch.tensor([start[2]]))
    acc = CostMapAccumulator(grid)
    if stride > 0:
        click.echo(f"cost map: rollouts from start poses every {stride} m x {headings} headings ...")
        bar, update = _bar(progress, "cost map", "start")
        traversability_map(model, MapConfig(stride=stride, n_headings=headings), accumulator=acc, progress=update)
        if bar is not None:
            bar.close()
    click.echo(f"searching a path from {_fmt(start[:2])} to {_fmt(goal)} ...")
    bar, update = _bar(progress, "search", "node")
    path = plan_path(model, goal, st, SearchConfig(max_expansions=max_expansions), progress=update)
    if bar is not None:
        bar.close()
    # the cost map combines the dense lattice and every segment the search simulated
    acc.merge(path.search_accumulator)
    cm = acc.result()
    out = Path(out_dir)
    summary = _write_plan(out, terrain, cm, path, model.sim_dt, goal, start, source, robot_name, robot.num_points)
    _figure(out / "plan.png", terrain, cm, path, grid, goal, start, vegetation,
            title=f"{robot_name} on {source}: {'reached' if path.reached else 'NOT reached'}, "
                  f"known cells {summary['known_cells_fraction']:.0%}")
    click.echo(json.dumps(summary, indent=2))
    click.echo(f"wrote {out}/costmap.npz, path.csv, path.npz, plan.png, summary.json")


def _scene_map(scene, scene_size, goal, start):
    """``(terrain, vegetation or None, goal, start, source)`` of a named scene (its own goal and start
    unless given)."""
    from monoforce.plan import make_scene

    sc = make_scene(scene, size=scene_size)
    vegetation = sc.vegetation if bool(sc.vegetation.any()) else None
    return (sc.terrain, vegetation, tuple(goal) if goal else sc.goal, tuple(start) if start else sc.start,
            f"scene:{scene}")


def _heightmap_terrain(heightmap, resolution, stiffness, damping, friction, goal, start):
    """``(terrain, goal, start)`` from ``--heightmap`` and the optional property maps (files, else the
    heightmap file's own entries); ``--goal`` is required, the start defaults to the origin heading +x."""
    import numpy as np
    import torch

    from monoforce.physics import Terrain

    h, meta = _load_map(heightmap, "--heightmap")
    res = resolution or float(meta.get("resolution", 0.1))
    props = {}
    for name, path in (("stiffness", stiffness), ("damping", damping), ("friction", friction)):
        if path is not None:
            arr, _ = _load_map(path, f"--{name}")
            if arr.shape != h.shape:
                raise click.UsageError(f"--{name} has shape {list(arr.shape)}, the heightmap {list(h.shape)}")
            props[name] = torch.from_numpy(arr)[None]
        elif name in meta:
            props[name] = torch.from_numpy(np.asarray(meta[name], dtype="float32"))[None]
    terrain = Terrain(torch.from_numpy(h)[None], resolution=res, **props)
    if goal is None:
        raise click.UsageError("--goal X Y is required with --heightmap")
    return terrain, tuple(goal), tuple(start) if start else (0.0, 0.0, 0.0)


def _write_plan(out: Path, terrain, cm, path, sim_dt, goal, start, source, robot_name, contact_points) -> dict:
    """Write costmap.npz, path.csv, path.npz and summary.json (atomically) into ``out``; returns the summary."""
    import numpy as np
    import torch

    from monoforce.geometry import matrix_to_rpy
    from monoforce.utils.io import atomic_write, atomic_write_text, write_summary

    out.mkdir(parents=True, exist_ok=True)
    with atomic_write(out / "costmap.npz") as f:
        np.savez(f, expected=cm.expected.numpy(), worst=cm.worst.numpy(), untraversable=cm.untraversable.numpy(),
                 count=cm.count.numpy(), height=terrain.height[0].detach().numpy(), resolution=terrain.grid.resolution)
    rpy = matrix_to_rpy(path.R)
    t = np.arange(path.x.shape[0]) * sim_dt
    buf = io.StringIO()
    buf.write("t,x,y,z,roll,pitch,yaw\n")
    for k in range(path.x.shape[0]):
        x, y, z = path.x[k].tolist()
        r, p, yw = rpy[k].tolist()
        buf.write(f"{t[k]:.4f},{x:.4f},{y:.4f},{z:.4f},{r:.5f},{p:.5f},{yw:.5f}\n")
    atomic_write_text(out / "path.csv", buf.getvalue())
    with atomic_write(out / "path.npz") as f:
        np.savez(f, t=t, x=path.x.numpy(), R=path.R.numpy(), knots=path.knots.numpy(), control_dt=path.control_dt,
                 goal=np.asarray(goal), reached=path.reached)
    summary = {
        "source": source, "robot": robot_name, "contact_points": contact_points, "goal": list(goal), "start": list(start),
        "reached": bool(path.reached), "final_distance_m": path.final_distance, "path_cost": path.cost,
        "path_length_m": float(torch.linalg.vector_norm(path.xy[1:] - path.xy[:-1], dim=-1).sum()),
        "duration_s": float(t[-1]) if len(t) else 0.0, "max_roll_deg": math.degrees(path.max_roll),
        "max_pitch_deg": math.degrees(path.max_pitch), "expanded_nodes": path.n_expanded,
        "search_rollouts": path.n_rollouts, "search_s": path.latency,
        "known_cells_fraction": float(cm.known.float().mean()),
    }
    write_summary(out, summary)
    return summary


def _figure(path, terrain, cm, plan_res, grid, goal, start, vegetation=None, title=""):
    """Terrain (support height, vegetation hatched, soft ground outlined) and cost map, both with the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Patch

    from monoforce.physics.terrain import DEFAULT_STIFFNESS
    from monoforce.utils.io import atomic_write

    height = terrain.height[0].detach().numpy()
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.4), constrained_layout=True)
    ext = grid.extent
    im = axes[0].imshow(height.T, origin="lower", extent=ext, cmap="viridis")
    fig.colorbar(im, ax=axes[0], label="support height [m]")
    xs = grid.cell_centers().numpy()
    handles = []
    if vegetation is not None:
        veg = vegetation.numpy().astype(float).T
        axes[0].contourf(xs, xs, veg, levels=[0.5, 1.5], colors="none", hatches=["///"])
        axes[0].contour(xs, xs, veg, levels=[0.5], colors="limegreen", linewidths=1.5)
        handles.append(Patch(facecolor="none", edgecolor="limegreen", hatch="///", label="vegetation (visible tops "
                                                                                       "above the support)"))
    stiff = terrain.stiffness[0].detach().numpy() if terrain.stiffness.dim() == 3 else None
    if stiff is not None and stiff.shape == height.shape:
        soft = (stiff < 0.75 * DEFAULT_STIFFNESS).astype(float).T
        if soft.any() and (vegetation is None or not np.array_equal(soft, vegetation.numpy().astype(float).T)):
            axes[0].contour(xs, xs, soft, levels=[0.5], colors="tab:orange", linewidths=1.5, linestyles="--")
            handles.append(Patch(facecolor="none", edgecolor="tab:orange", ls="--",
                                 label=f"soft ground (stiffness < {0.75 * DEFAULT_STIFFNESS:.0f} s^-2)"))
        elif soft.any():
            handles[-1].set_label(handles[-1].get_label() + ", soft")
    axes[0].set_title("terrain")
    cost = cm.expected.numpy().T
    cmap = plt.get_cmap("magma_r").with_extremes(bad="lightgrey")
    im = axes[1].imshow(np.ma.masked_invalid(cost), origin="lower", extent=ext, cmap=cmap, vmin=0.0, vmax=2.0)
    fig.colorbar(im, ax=axes[1], label="expected danger (1 = at a roll/pitch/force limit)")
    axes[1].legend(handles=[Patch(facecolor="lightgrey", label="unknown: no rollout reached or touched the cell")],
                   loc="lower left", fontsize=7)
    axes[1].set_title("traversability cost and best path")
    for ax in axes:
        xy = plan_res.xy.numpy()
        ax.plot(xy[:, 0], xy[:, 1], "c-", lw=2, label="path")
        ax.plot([start[0]], [start[1]], "go", label="start")
        ax.plot([goal[0]], [goal[1]], "r*", ms=12, label="goal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    h0, _ = axes[0].get_legend_handles_labels()
    axes[0].legend(handles=h0 + handles, loc="upper left", fontsize=7)
    if title:
        fig.suptitle(title)
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=100)
    plt.close(fig)
