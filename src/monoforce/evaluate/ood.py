"""The paper's out-of-distribution case (Fig. 6): the robot drives straight into a rigid wall.

Training drives rarely (here: never on purpose) push into walls, so the terrain labels H_t* never
show one. A model that also learned geometry from lidar (L_g) should still represent the wall as
rigid and predict the crash (the robot stops); a model trained without L_g may predict that the
robot drives through. The true outcome comes from the world's own physics.
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ..geometry import GridSpec
from ..physics import Robot, State, simulate
from ..physics import initial_state


def add_wall(world, x: float, y: float, length: float = 5.0, thickness: float = 0.5, height: float = 1.2):
    """A copy of ``world`` with a wall perpendicular to +x centred at ``(x, y)`` m
    (:func:`monoforce.world.terrain.add_box`: rigid, visible, edges bevelled like the world's own walls)."""
    from ..world.terrain import add_box

    return add_box(world, x - thickness / 2, x + thickness / 2, y - length / 2, y + length / 2, height)


def _outcome(x: torch.Tensor, R: torch.Tensor, wall_distance: float, thickness: float = 0.5) -> dict:
    """``blocked``: the base never got past the wall; ``flipped``: tilted more than 70 degrees."""
    from .metrics import FLIP_ANGLE_RAD

    return {"final_x_m": float(x[-1, 0]), "max_x_m": float(x[:, 0].max()),
            "blocked": bool(float(x[:, 0].max()) < wall_distance + thickness / 2),
            "flipped": bool((R[:, 2, 2] < math.cos(FLIP_ANGLE_RAD)).any())}


def _batch_from_render(images: dict, rig, base_to_map: torch.Tensor) -> dict:
    names = [c.name for c in rig.cameras]
    ims = torch.stack([torch.from_numpy(images[n]).permute(2, 0, 1).float() / 255.0 for n in names])
    return {
        "images": ims[None],
        "intrinsics": torch.stack([c.K.float() for c in rig.cameras])[None],
        "distortion": torch.stack([c.dist.float() for c in rig.cameras])[None],
        "cam_to_base": torch.stack([c.T_base_camera.float() for c in rig.cameras])[None],
        "base_to_map": base_to_map.float()[None],
        "camera_names": [names],
    }


def gentle_scene(scene: str):
    """The scene with gentle relief (few rocks/logs, one ditch, 6 % slopes, no terraces, nothing hidden
    in the grass): in the wall case the wall is to be the only thing on the way that matters."""
    from dataclasses import replace

    from ..world.terrain import SCENE_CONFIGS

    return replace(SCENE_CONFIGS[scene], rock_density=0.15, log_density=0.06, ditches=1, slope=0.06,
                   hill_amplitude=min(SCENE_CONFIGS[scene].hill_amplitude, 0.5), step_density=0.0,
                   hidden_obstacles=False)


def wall_case(models: dict, robot: Robot, out_path, image_size, grid: GridSpec = GridSpec(), scene: str = "vegetation",
              seed: int = 7, wall_distance: float = 3.0, speed: float = 0.6, seconds: float = 8.0, dt: float = 0.01,
              geometry_only: tuple = ("lss_geom",)) -> dict:
    """Drive straight at a wall; compare each model's predicted path with the true one.

    Args:
        models: ``{name: MonoForce}``.
        geometry_only: names whose H_g (with default properties) is simulated, as in the evaluation.
    Returns:
        ``{name: {"final_x_m", "max_x_m", "blocked", "flipped"}}`` including ``"truth"``; also writes a figure.
    """
    import matplotlib.pyplot as plt

    from ..viz.figures import plot_map, plot_paths, project_paths_on_image, save_figure
    from ..world.terrain import make_world
    from ..world.sensors import default_rig, render_cameras

    world = make_world(scene, seed=seed, size=256, clear_radius=2.0, config=gentle_scene(scene))
    world = add_wall(world, wall_distance, 0.0)
    true_terrain = world.to_terrain()
    st = initial_state(robot, true_terrain, x=0.0, y=0.0, yaw=0.0)
    T_world_base = torch.eye(4)
    T_world_base[:3, :3] = st.R[0] if st.R.dim() == 3 else st.R
    T_world_base[:3, 3] = st.x.reshape(-1, 3)[0]
    rig = default_rig(tuple(image_size))
    images = render_cameras(world, T_world_base, rig)
    # map frame = base_link without roll/pitch (yaw is 0 here), origin at the base
    R = T_world_base[:3, :3]
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    base_to_map = torch.eye(4)
    base_to_map[:3, :3] = Rz.T @ R
    batch = _batch_from_render(images, rig, base_to_map)
    steps = int(round(seconds / dt))
    controls = torch.tensor([speed, 0.0]).expand(1, steps, 2)
    truth = simulate(robot, true_terrain, controls, dt=dt, state=st, substeps="auto")
    origin = T_world_base[:3, 3]
    paths = {"recorded": (truth.x[0] - origin) @ Rz}
    results = {"truth": _outcome(paths["recorded"], truth.R[0], wall_distance)}
    maps = {}
    st_map = State(torch.zeros(1, 3), base_to_map[:3, :3][None], torch.zeros(1, 3), torch.zeros(1, 3))
    for name, model in models.items():
        with torch.no_grad():
            pm = model.predict_terrain(batch)
        if name in geometry_only:
            from .run import geometric_terrain

            terrain = geometric_terrain(pm["height_geom"].float(), grid)
        else:
            terrain = model.terrain({k: v.float() for k, v in pm.items()})
        traj = simulate(robot, terrain, controls, dt=dt, state=st_map, substeps="auto")
        paths[name] = traj.x[0]
        maps[name] = terrain.height[0]
        results[name] = _outcome(traj.x[0], traj.R[0], wall_distance)
    fig = plt.figure(figsize=(4.2 * (len(maps) + 1), 3.8))
    ax = fig.add_subplot(1, len(maps) + 1, 1)
    names = batch["camera_names"][0]
    k = names.index("camera_front") if "camera_front" in names else 0
    project_paths_on_image(ax, batch["images"][0, k], paths, batch["intrinsics"][0, k], batch["distortion"][0, k],
                           base_to_map.double() @ batch["cam_to_base"][0, k].double())
    ax.set_title(f"wall {wall_distance} m ahead (true path dashed)", fontsize=9)
    for i, (name, m) in enumerate(maps.items()):
        a = fig.add_subplot(1, len(maps) + 1, i + 2)
        kind = "H_g" if name in geometry_only else "H_t"
        plot_map(a, m, grid, f"{name}: predicted {kind}; blocked={results[name]['blocked']}")
        plot_paths(a, {"recorded": paths["recorded"], name: paths[name]})
    save_figure(fig, out_path)
    return results
