"""``monoforce simulate``: a preset robot over a built-in scene or a heightmap file."""
from __future__ import annotations

import io
from pathlib import Path

import click

#: tilt (body z vs vertical), degrees, beyond which a rollout counts as tipped over
TIP_OVER_DEG = 70.0


@click.command("simulate", context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--robot", "robot_name", default="marv", show_default=True,
              help="Preset robot (marv, tradr, husky) or a robot YAML file.")
@click.option("--scene", default="flat", show_default=True,
              type=click.Choice(["flat", "slope", "step", "wall", "bumps", "soft"]),
              help="Built-in terrain scene (ignored with --heightmap): flat; slope = 15 deg ramp from x = 1 m; "
                   "step = 0.1 m step at x = 1.5 m; wall = 0.6 m ledge (a step up, not a thin wall) at x = 2 m; "
                   "bumps = +-0.1 m bumps; soft = mud patch from x = 1 m.")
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
              help="Output folder: trajectory.npz, trajectory.csv, figure.png, summary.json.")
@click.option("--no-figure", is_flag=True, help="Skip the PNG figure.")
def simulate(robot_name, scene, heightmap, resolution, size, speed, yaw_rate, controls_file, duration, dt, flippers,
             start, out_dir, no_figure):
    """Simulate a robot driving over terrain with the differentiable physics engine.

    Writes OUT/trajectory.npz (t, x, R, v, omega, left_map, contact_forces, points, height),
    OUT/trajectory.csv (t, x, y, z, roll, pitch, yaw, vx, vy, vz, wx, wy, wz; map frame, SI units,
    angles in rad), OUT/figure.png (top view with contact forces, side view along the path with the
    terrain profile, roll/pitch/tilt over time) and OUT/summary.json (angles in degrees).

    Example: monoforce simulate --robot tradr --scene step --v 1.0 --duration 4 --out step_run
    """
    import torch

    from monoforce.physics import initial_state, simulate as run_sim
    from monoforce.utils.io import write_summary

    if not duration > 0:
        raise click.BadParameter(f"--duration must be > 0 s, got {duration}")
    if not dt > 0:
        raise click.BadParameter(f"--dt must be > 0 s, got {dt}")
    robot, terrain, scene_name, ctrl, fl, (sx, sy, syaw) = _inputs(
        robot_name, scene, heightmap, resolution, size, speed, yaw_rate, controls_file, duration, dt, flippers, start)
    st = initial_state(robot, terrain, x=sx, y=sy, yaw=syaw, settle=True, dt=dt, flippers=fl)
    with torch.no_grad():
        tr = run_sim(robot, terrain, ctrl, dt=dt, state=st, flippers=fl, return_contacts=True, substeps="auto")
    out = Path(out_dir)
    rpy = _write_trajectory(out, tr, ctrl, terrain, robot)
    if not no_figure:
        from monoforce.viz.figures import trajectory_figure

        trajectory_figure(out / "figure.png", terrain.height[0], terrain.grid, tr.t, tr.x[0], tr.R[0],
                          points=tr.points[0], forces=tr.contact_forces[0], flip_deg=TIP_OVER_DEG,
                          title=f"{robot.name} on {scene_name}: {duration:g} s at v={speed:g} m/s, w={yaw_rate:g} rad/s"
                          if controls_file is None else f"{robot.name} on {scene_name}: controls {controls_file}")
    summary = _summary(tr, rpy, ctrl, robot, scene_name, dt, controls_file, speed, yaw_rate, (sx, sy, syaw), no_figure)
    write_summary(out, summary)
    fin, tipped = summary["final_position_m"], summary["tipped_over"]
    click.echo(f"{robot.name} on {scene_name}: {summary['steps']} steps of {dt} s; final position "
               f"({fin[0]:.2f}, {fin[1]:.2f}, {fin[2]:.2f}) m; max |roll| {summary['max_abs_roll_deg']:.1f}°, "
               f"max |pitch| {summary['max_abs_pitch_deg']:.1f}°; "
               f"{'TIPPED OVER at t=%.2f s; ' % summary['tipped_over_at_s'] if tipped else ''}"
               f"left map: {summary['left_map']}; wrote {out}/")


def _inputs(robot_name, scene, heightmap, resolution, size, speed, yaw_rate, controls_file, duration, dt, flippers,
            start):
    """``(robot, terrain, scene name, controls [1, T, 2], flipper angles or None, (x, y, yaw))`` from the
    options; a malformed value is a BadParameter, a bad file or preset a one-line error."""
    import torch

    from monoforce.errors import ConfigError
    from monoforce.physics import Robot
    from monoforce.physics.scenes import scene as make_scene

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
        pose = tuple(float(a) for a in parts)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from exc
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from exc
    return robot, terrain, scene_name, ctrl, fl, pose


def _write_trajectory(out: Path, tr, ctrl, terrain, robot):
    """Write trajectory.npz and trajectory.csv (atomically) into ``out``; returns roll, pitch, yaw ``[T, 3]`` rad."""
    import numpy as np

    from monoforce.geometry import matrix_to_rpy
    from monoforce.utils.io import atomic_write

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
    return rpy


def _summary(tr, rpy, ctrl, robot, scene_name, dt, controls_file, speed, yaw_rate, start, no_figure) -> dict:
    """The summary.json of a run (angles in degrees; tipped over = tilt beyond TIP_OVER_DEG)."""
    import numpy as np

    from monoforce.viz.figures import tilt_deg

    sx, sy, syaw = start
    fin = tr.x[0, -1].numpy()
    tilt = tilt_deg(tr.R[0].numpy())
    tipped = bool(tilt.max() > TIP_OVER_DEG)
    return {
        "robot": robot.name, "scene": scene_name, "steps": int(ctrl.shape[1]), "dt_s": dt, "duration_s": float(tr.t[-1]),
        "controls": str(controls_file) if controls_file else {"v_mps": speed, "w_radps": yaw_rate},
        "start": {"x_m": sx, "y_m": sy, "yaw_deg": float(np.degrees(syaw))},
        "final_position_m": [float(a) for a in fin],
        "distance_m": float(np.linalg.norm(np.diff(tr.x[0, :, :2].numpy(), axis=0), axis=1).sum()),
        "max_abs_roll_deg": float(np.degrees(np.abs(rpy[:, 0]).max())),
        "max_abs_pitch_deg": float(np.degrees(np.abs(rpy[:, 1]).max())),
        "max_tilt_deg": float(tilt.max()), "tipped_over": tipped,
        "tipped_over_at_s": float(tr.t[int(np.argmax(tilt > TIP_OVER_DEG))]) if tipped else None,
        "left_map": bool(tr.left_map[0].any()),
        "files": ["trajectory.npz", "trajectory.csv"] + ([] if no_figure else ["figure.png"]) + ["summary.json"],
    }


def _load_heightmap(path, resolution):
    """Terrain from a heightmap file (:func:`monoforce.data.format.read_map_file`): ``height`` plus optional
    ``stiffness``/``damping``/``friction`` maps and ``resolution`` (which overrides ``--resolution``)."""
    import numpy as np
    import torch

    from monoforce.data.format import read_map_file
    from monoforce.physics import Terrain

    height, extras = read_map_file(path, "--heightmap")
    props = {k: torch.as_tensor(np.asarray(v, dtype=np.float32)) for k, v in extras.items()
             if k in ("stiffness", "damping", "friction")}
    if "resolution" in extras:
        resolution = float(extras["resolution"])
    return Terrain(torch.as_tensor(height), resolution=resolution, **props)


def _load_controls(path, T, dt):
    import numpy as np
    import torch

    from monoforce.errors import ConfigError

    try:
        arr = np.genfromtxt(path, delimiter=",", names=True)
        t, v, w = (np.atleast_1d(arr[n]) for n in ("t", "v", "w"))
    except (ValueError, KeyError) as exc:
        raise ConfigError(f"{path}: controls CSV needs a header with columns t,v,w ({exc})") from exc
    from monoforce.learn.replay import hold_controls

    held = hold_controls(torch.as_tensor(t, dtype=torch.float64), torch.as_tensor(np.stack([v, w], -1), dtype=torch.float64),
                         torch.as_tensor(np.arange(T) * dt, dtype=torch.float64))  # after the last row, the last
    return held.float()[None]
