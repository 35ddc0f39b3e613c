"""``monoforce simulate``: a preset robot over a built-in scene or a heightmap file."""
from __future__ import annotations

import io
from pathlib import Path

import click


@click.command("simulate", context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--robot", "robot_name", default="marv", show_default=True,
              help="Preset robot (marv, tradr, husky) or a robot YAML file.")
@click.option("--scene", default="flat", show_default=True,
              type=click.Choice(["flat", "slope", "step", "wall", "bumps", "soft"]),
              help="Built-in terrain scene (ignored with --heightmap).")
@click.option("--heightmap", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Support heights [H, W] m (.npy, or .npz with key 'height' and optional 'stiffness', "
                   "'damping', 'friction'); first index along +x, map centred on the start.")
@click.option("--resolution", default=0.1, show_default=True, type=float, help="Map resolution, m per cell.")
@click.option("--size", default=128, show_default=True, type=int, help="Cells per side of built-in scenes.")
@click.option("--v", "speed", default=0.8, show_default=True, type=float, help="Constant forward speed, m/s.")
@click.option("--w", "yaw_rate", default=0.0, show_default=True, type=float, help="Constant yaw rate, rad/s (+ = left).")
@click.option("--controls", "controls_file", type=click.Path(exists=True, dir_okay=False), default=None,
              help="CSV with columns t,v,w (s, m/s, rad/s), held piecewise constant; overrides --v/--w.")
@click.option("--duration", default=5.0, show_default=True, type=float, help="Simulated time, s.")
@click.option("--dt", default=0.01, show_default=True, type=float, help="Time step, s.")
@click.option("--flippers", default=None, help="marv flipper angles, rad, 'fl,fr,rl,rr' (+ raises the tip).")
@click.option("--start", default="0,0,0", show_default=True, help="Start pose 'x,y,yaw' (m, m, rad).")
@click.option("--out", "out_dir", default="simulate_out", show_default=True, type=click.Path(file_okay=False),
              help="Output folder: trajectory.npz, trajectory.csv, figure.png.")
@click.option("--no-figure", is_flag=True, help="Skip the PNG figure.")
def simulate(robot_name, scene, heightmap, resolution, size, speed, yaw_rate, controls_file, duration, dt, flippers,
             start, out_dir, no_figure):
    """Simulate a robot driving over terrain with the differentiable physics engine.

    Writes OUT/trajectory.npz (t, x, R, v, omega, left_map, contact_forces, points, height),
    OUT/trajectory.csv (t, x, y, z, roll, pitch, yaw, vx, vy, vz, wx, wy, wz; map frame, SI units)
    and OUT/figure.png (terrain, path and contact forces as arrows).

    Example: monoforce simulate --robot tradr --scene step --v 1.0 --duration 4 --out step_run
    """
    import numpy as np
    import torch

    from monoforce.errors import ConfigError
    from monoforce.physics import Robot, Terrain, initial_state, simulate as run_sim
    from monoforce.physics.scenes import scene as make_scene
    from monoforce.geometry import matrix_to_rpy
    from monoforce.utils.io import atomic_write

    if not duration > 0:
        raise click.BadParameter(f"--duration must be > 0 s, got {duration}")
    if not dt > 0:
        raise click.BadParameter(f"--dt must be > 0 s, got {dt}")
    try:
        robot = Robot.from_yaml(robot_name) if robot_name.endswith((".yaml", ".yml")) else Robot.preset(robot_name)
        if heightmap is not None:
            terrain = _load_heightmap(heightmap, resolution)
            scene_name = Path(heightmap).name
        else:
            terrain = make_scene(scene, size=size, resolution=resolution)
            scene_name = scene
        T = max(1, int(round(duration / dt)))
        if controls_file is not None:
            ctrl = _load_controls(controls_file, T, dt)
        else:
            ctrl = torch.tensor([speed, yaw_rate], dtype=torch.float32).repeat(1, T, 1)
        fl = None
        if flippers is not None:
            fl = torch.tensor([float(a) for a in flippers.split(",")])
        parts = start.split(",")
        if len(parts) != 3:
            raise ValueError(f"--start must be 'x,y,yaw' (three numbers), got {start!r}")
        sx, sy, syaw = (float(a) for a in parts)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from exc
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from exc
    st = initial_state(robot, terrain, x=sx, y=sy, yaw=syaw, settle=True, dt=dt, flippers=fl)
    with torch.no_grad():
        tr = run_sim(robot, terrain, ctrl, dt=dt, state=st, flippers=fl, return_contacts=True, substeps="auto")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arrays = {"t": tr.t.numpy(), "x": tr.x[0].numpy(), "R": tr.R[0].numpy(), "v": tr.v[0].numpy(),
              "omega": tr.omega[0].numpy(), "left_map": tr.left_map[0].numpy(),
              "contact_forces": tr.contact_forces[0].numpy(), "points": tr.points[0].numpy(),
              "controls": ctrl[0].numpy(), "height": terrain.height[0].numpy(),
              "resolution": np.array(terrain.resolution), "robot": np.array(robot.name)}
    with atomic_write(out / "trajectory.npz") as f:
        np.savez(f, **arrays)
    rpy = matrix_to_rpy(tr.R[0]).numpy()
    rows = np.concatenate([tr.t.numpy()[:, None], tr.x[0].numpy(), rpy, tr.v[0].numpy(), tr.omega[0].numpy()], 1)
    buf = io.StringIO()
    np.savetxt(buf, rows, delimiter=",", fmt="%.6f", header="t,x,y,z,roll,pitch,yaw,vx,vy,vz,wx,wy,wz", comments="")
    with atomic_write(out / "trajectory.csv", "w") as f:
        f.write(buf.getvalue())
    if not no_figure:
        png = _figure(terrain, tr, robot.name, scene_name)
        with atomic_write(out / "figure.png") as f:
            f.write(png)
    fin = tr.x[0, -1].numpy()
    tilt = float(np.degrees(np.arccos(np.clip(tr.R[0, :, 2, 2].numpy(), -1, 1))).max())
    click.echo(f"{robot.name} on {scene_name}: {T} steps of {dt} s; final position "
               f"({fin[0]:.2f}, {fin[1]:.2f}, {fin[2]:.2f}) m; max |roll| {np.abs(rpy[:, 0]).max():.2f} rad, "
               f"max |pitch| {np.abs(rpy[:, 1]).max():.2f} rad; {'TIPPED OVER; ' if tilt > 70 else ''}"
               f"left map: {bool(tr.left_map[0].any())}; wrote {out}/")


def _load_heightmap(path, resolution):
    import numpy as np
    import torch

    from monoforce.errors import ConfigError
    from monoforce.physics import Terrain

    path = Path(path)
    if path.suffix not in (".npy", ".npz"):
        raise ConfigError(f"{path}: heightmap must be .npy or .npz")
    try:
        if path.suffix == ".npy":
            data = {"height": np.load(path)}
        else:
            with np.load(path) as z:
                data = {k: z[k] for k in z.files}
    except Exception as exc:  # truncated/corrupt files: zipfile.BadZipFile, EOFError, ValueError, ...
        raise ConfigError(f"{path}: cannot read heightmap ({type(exc).__name__}: {exc})") from None
    if path.suffix == ".npz":
        if "height" not in data:
            if len(data) != 1:
                raise ConfigError(f"{path}: .npz must contain a 'height' array (has {sorted(data)})")
            data = {"height": next(iter(data.values()))}
    props = {k: torch.as_tensor(np.asarray(v, dtype=np.float32)) for k, v in data.items()
             if k in ("height", "stiffness", "damping", "friction")}
    if "resolution" in data:
        resolution = float(data["resolution"])
    return Terrain(props.pop("height"), resolution=resolution, **props)


def _load_controls(path, T, dt):
    import numpy as np
    import torch

    from monoforce.errors import ConfigError

    try:
        arr = np.genfromtxt(path, delimiter=",", names=True)
        t, v, w = (np.atleast_1d(arr[n]) for n in ("t", "v", "w"))
    except (ValueError, KeyError) as exc:
        raise ConfigError(f"{path}: controls CSV needs a header with columns t,v,w ({exc})") from exc
    steps = np.arange(T) * dt
    idx = np.clip(np.searchsorted(t, steps, side="right") - 1, 0, len(t) - 1)  # hold the last command
    return torch.tensor(np.stack([v[idx], w[idx]], -1), dtype=torch.float32)[None]


def _figure(terrain, tr, robot_name, scene_name) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = terrain.grid
    fig, ax = plt.subplots(figsize=(7, 6))
    im = ax.imshow(terrain.height[0].T.numpy(), origin="lower", extent=grid.extent, cmap="terrain")
    fig.colorbar(im, ax=ax, label="support height [m]")
    x = tr.x[0].numpy()
    ax.plot(x[:, 0], x[:, 1], "k-", lw=1.5, label="base_link path")
    ax.plot(x[0, 0], x[0, 1], "go", label="start")
    ax.plot(x[-1, 0], x[-1, 1], "rs", label="end")
    T = x.shape[0]
    f = tr.contact_forces[0].numpy()
    p = tr.points[0].numpy()
    scale = 1.0 / max(1e-6, float(abs(f[..., :2]).max()))
    for k in range(0, T, max(1, T // 8)):
        on = (abs(f[k]).sum(-1) > 0)
        if on.any():
            ax.quiver(p[k, on, 0], p[k, on, 1], f[k, on, 0] * scale, f[k, on, 1] * scale, color="tab:red",
                      angles="xy", scale_units="xy", scale=3.0, width=0.003)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    lim = max(2.0, float(abs(x[:, :2]).max()) + 1.0)
    ax.set_xlim(max(grid.extent[0], -lim), min(grid.extent[1], lim))
    ax.set_ylim(max(grid.extent[2], -lim), min(grid.extent[3], lim))
    ax.set_title(f"{robot_name} on {scene_name}: path and horizontal contact forces (red)")
    ax.legend(loc="upper left", fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()
