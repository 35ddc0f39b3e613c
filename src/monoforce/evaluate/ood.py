"""The paper's out-of-distribution case (Fig. 6): the robot drives straight into a rigid wall.

Training drives rarely (here: never on purpose) push into walls, so the terrain labels H_t* never
show one. A model that also learned geometry from lidar (L_g) should still represent the wall as
rigid and predict the crash (the robot stops); a model trained without L_g may predict that the
robot drives through. The true outcome comes from the world's own physics.
"""
from __future__ import annotations

import math

import torch

from ..geometry import GridSpec
from ..physics import Robot, State, simulate
from ..physics import initial_state


def add_wall(world, x: float, y: float, length: float = 5.0, thickness: float = 0.5, height: float = 1.2):
    """A copy of ``world`` with a wall perpendicular to +x centred at ``(x, y)`` m
    (:func:`monoforce.world.terrain.add_box`: rigid, visible, edges bevelled like the world's own walls)."""
    from ..world.terrain import add_box

    return add_box(world, x - thickness / 2, x + thickness / 2, y - length / 2, y + length / 2, height)


#: A model "predicts the wall" when its height over the wall's cells stands at least this far above the ground
#: (issue 14's criterion; the wall is 1.2 m, the robots' running gear at most 0.3 m).
WALL_SEEN_M = 0.6


def _cells_in_world(grid: GridSpec, map_to_world: torch.Tensor):
    """World-frame ``x, y`` ``[S, S]`` m of the map's cell centres."""
    X, Y = grid.meshgrid(dtype=torch.float64)
    pts = torch.stack([X, Y, torch.zeros_like(X), torch.ones_like(X)], -1) @ map_to_world.double().T
    return pts[..., 0], pts[..., 1]


def wall_height_above_ground(height: torch.Tensor, grid: GridSpec, map_to_world: torch.Tensor, ground: torch.Tensor,
                             ground_grid: GridSpec, x: float, y: float, length: float, thickness: float) -> float:
    """Median height of a predicted map over the wall's cells, above the true ground there (m).

    Args:
        height: ``[S, S]`` m, the map frame (base_link at the origin, yaw-aligned).
        grid: the map's :class:`GridSpec`.
        map_to_world: ``[4, 4]`` map frame -> world frame.
        ground: ``[W, W]`` m, the world's support height *without* the wall, on ``ground_grid``.
        x, y, length, thickness: the wall as given to :func:`add_wall` (world frame, m).
    Cells within one map cell of the wall's edges (bevelled) are left out; NaN when none is in the map.
    """
    wx, wy = _cells_in_world(grid, map_to_world)
    inside = ((wx - x).abs() < thickness / 2 - grid.resolution) & ((wy - y).abs() < length / 2 - grid.resolution)
    i, j = ground_grid.xy_to_cell(wx[inside], wy[inside])
    ok = (i >= 0) & (i < ground_grid.size) & (j >= 0) & (j < ground_grid.size)
    if not bool(ok.any()):
        return float("nan")
    # a map-frame height h is at world z = h + the map origin's z (the map frame has no roll or pitch)
    world_z = height.double()[inside][ok] + float(map_to_world[2, 3])
    return float((world_z - ground.double()[i[ok], j[ok]]).median())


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
        ``{name: {"final_x_m", "max_x_m", "blocked", "flipped", "wall_height_m", "wall_seen"}}`` including
        ``"truth"``; ``wall_height_m`` is the median height of the simulated map (H_t, or H_g for
        ``geometry_only``) over the wall's cells above the true ground (:func:`wall_height_above_ground`),
        ``wall_seen`` whether it is at least ``WALL_SEEN_M``. Also writes a figure.
    """
    import matplotlib.pyplot as plt

    from ..viz.figures import plot_map, plot_paths, project_paths_on_image, save_figure
    from ..world.terrain import make_world
    from ..world.sensors import default_rig, render_cameras

    world = make_world(scene, seed=seed, size=256, clear_radius=2.0, config=gentle_scene(scene))
    ground = world.support_height
    wall = dict(x=wall_distance, y=0.0, length=5.0, thickness=0.5)
    world = add_wall(world, wall["x"], wall["y"], wall["length"], wall["thickness"])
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
    map_to_world = torch.eye(4)
    map_to_world[:3, :3] = Rz
    map_to_world[:3, 3] = origin

    def wall_height(height_map):
        h = wall_height_above_ground(height_map, grid, map_to_world, ground, world.grid, **wall)
        return {"wall_height_m": h, "wall_seen": bool(h >= WALL_SEEN_M)}

    # the truth's map: the world's support in the map frame, sampled at the map's cells
    ti, tj = world.grid.xy_to_cell(*_cells_in_world(grid, map_to_world))
    truth_map = world.support_height[ti.clamp(0, world.grid.size - 1), tj.clamp(0, world.grid.size - 1)] - origin[2]
    results["truth"].update(wall_height(truth_map))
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
        results[name] = {**_outcome(traj.x[0], traj.R[0], wall_distance), **wall_height(terrain.height[0])}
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
