"""The evaluation replays recorded drives through the physics on each terrain source.

The recorded drive here is itself produced by the physics on a known world (a ramp along +x), so
the oracle source must reproduce it almost exactly, and a wrong terrain must not.
"""
import numpy as np
import pytest
import torch

from monoforce import Robot, Terrain, simulate
from monoforce.data import MonoforceDataset, collate_samples
from monoforce.data.format import SequenceWriter
from monoforce.data.testing import T_BASE_LIDAR, ground_height, toy_cameras, toy_cloud, toy_truth
from monoforce.evaluate.run import (
    EvalConfig, evaluate_sources, flat_ground_height, flat_ground_source, geometric_terrain, lidar_interp_source,
    oracle_source, replay,
)
from monoforce.geometry import GridSpec
from monoforce.physics import initial_state

WORLD = GridSpec(0.1, 200)
GRID = GridSpec(0.1, 64)


def _record(path, seconds=4.0, slope=0.2, x0=-2.0):
    robot = Robot.preset("marv")
    truth = toy_truth(size=WORLD.size, resolution=WORLD.resolution, slope=slope)
    height = torch.tensor(truth["support_height"], dtype=torch.float32)[None]
    world = Terrain(height, resolution=WORLD.resolution)  # default firm properties, as the oracle maps below
    truth["stiffness"] = np.full_like(truth["support_height"], float(world.stiffness.mean()))
    truth["damping"] = np.full_like(truth["support_height"], float(world.damping.mean()))
    truth["friction"] = np.full_like(truth["support_height"], float(world.friction.mean()))
    dt, steps = 0.01, int(seconds / 0.01)
    ctrl = torch.tensor([0.6, 0.15]).expand(1, steps, 2)
    st = initial_state(robot, world, x=x0, y=0.3, yaw=0.0)
    traj = simulate(robot, world, ctrl, dt=dt, state=st)
    stamps = 50.0 + np.arange(0, int(seconds * 10) + 1) / 10.0
    x, R = traj.interpolate(torch.tensor(stamps - stamps[0], dtype=torch.float32))
    T = np.tile(np.eye(4), (len(stamps), 1, 1))
    T[:, :3, :3] = R[0].double().numpy()
    T[:, :3, 3] = x[0].double().numpy()
    cams = toy_cameras(32, 20)
    w = SequenceWriter(path, robot="marv", source="synthetic", cameras=cams, T_base_lidar=T_BASE_LIDAR)
    for k in range(3):
        w.add_frame(stamps[k], {c.name: np.zeros((c.height, c.width, 3), np.uint8) for c in cams},
                    toy_cloud(T[k], slope, n=6000, seed=k))
    w.write_base_poses(stamps, T)
    w.write_controls(stamps, np.full(len(stamps), 0.6), np.full(len(stamps), 0.15))
    w.write_truth(truth, WORLD.resolution, ["ground", "grass"])
    w.close()
    return robot


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("eval") / "seq"
    robot = _record(path, seconds=2.5)
    ds = MonoforceDataset([path], horizon=1.5, grid=GRID, load_images=False)
    return robot, ds


def test_oracle_reproduces_the_recorded_drive_and_wrong_terrain_does_not(recorded):
    robot, ds = recorded

    def raised(batch):  # a 0.4 m step 1 m ahead of the robot: the robot must climb it
        x, _ = GRID.meshgrid()
        truth = batch["truth"]["support_height"]
        return geometric_terrain(truth + 0.4 * (x > 1.0).float(), GRID)

    sources = {"oracle": oracle_source(GRID), "lidar_interp": lidar_interp_source(GRID), "raised": raised}
    summaries, records = evaluate_sources(ds, robot, sources, EvalConfig(batch_size=3), grid=GRID)
    assert summaries["oracle"]["n"] == len(ds) == 3
    assert summaries["oracle"]["dx_m"] < 0.03, summaries
    assert summaries["oracle"]["dR_deg"] < 1.0, summaries
    # the lidar sees this rigid ramp as it is: close to the oracle
    assert summaries["lidar_interp"]["dx_m"] < 0.08, summaries
    assert summaries["raised"]["dx_m"] > 3 * summaries["oracle"]["dx_m"] + 0.03, summaries
    assert {r["method"] for r in records} == set(sources)


def test_replay_starts_at_the_recorded_pose(recorded):
    robot, ds = recorded
    from monoforce.data import collate_samples

    batch = collate_samples([ds[0]])
    x, R, valid = replay(robot, oracle_source(GRID)(batch), batch, EvalConfig())
    assert torch.allclose(x[0, 0], batch["traj_x"][0, 0].float(), atol=1e-4)
    assert valid[0].sum() == 16  # 1.5 s at 10 Hz, both ends included


def test_evaluate_splits_writes_records_and_figure(recorded, tmp_path):
    from monoforce.evaluate.pipeline import Models, evaluate_splits

    robot, ds = recorded
    seq = ds.sequences[0].path
    res = evaluate_splits({"rigid": [seq]}, Models(robot=robot), tmp_path, grid=GRID,
                          config=EvalConfig(horizon=1.5))
    assert set(res["rigid"]) == {"lidar_interp", "flat_ground", "oracle"}
    assert (tmp_path / "per_sample.json").exists()
    assert (tmp_path / "figures" / "qualitative_rigid.png").stat().st_size > 10_000


def test_flat_ground_height_is_the_lowest_robot_point_at_the_recorded_pose():
    from monoforce.geometry import exp_so3

    robot = Robot.preset("marv")
    pts = robot.points.double()
    R = exp_so3(torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.3, 0.0], [0.25, 0.0, 0.4]], dtype=torch.float64))
    x = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.5], [1.0, -2.0, -0.2]], dtype=torch.float64)
    batch = {"traj_x": x[:, None].expand(3, 4, 3), "traj_R": R[:, None].expand(3, 4, 3, 3)}
    h = flat_ground_height(robot, batch)
    expected = torch.tensor([min(float((R[b] @ p + x[b])[2]) for p in pts) for b in range(3)], dtype=torch.float64)
    assert torch.allclose(h.double(), expected, atol=1e-5)
    assert abs(float(h[0]) - float(pts[:, 2].min())) < 1e-6  # level pose: the lowest point in base_link
    assert float(h[1]) < float(h[0]) + 0.5 - 1e-3  # pitched: one end of the tracks dips below


def test_flat_ground_is_right_on_flat_ground_and_wrong_on_a_ramp(recorded, tmp_path):
    robot, flat = recorded  # starts 2 m before the ramp: flat for the whole 1.5 s horizon
    _record(tmp_path / "ramp", seconds=2.5, slope=0.3, x0=0.0)  # starts at the foot of a 0.3 m/m ramp
    ramp = MonoforceDataset([tmp_path / "ramp"], horizon=1.5, grid=GRID, load_images=False)
    sources = {"oracle": oracle_source(GRID), "flat_ground": flat_ground_source(robot, GRID)}
    on_flat, _ = evaluate_sources(flat, robot, sources, EvalConfig(batch_size=3), grid=GRID)
    on_ramp, _ = evaluate_sources(ramp, robot, sources, EvalConfig(batch_size=3), grid=GRID)
    # a plane at the robot's level is the truth on a flat world, less the robot's static sinkage (~1.5 cm:
    # the plane sits at the lowest point of the settled robot, which is pressed into the ground)
    assert on_flat["flat_ground"]["dx_m"] < 0.03, on_flat
    assert on_flat["flat_ground"]["dR_deg"] < 0.5, on_flat
    # on the 0.3 m/m ramp it misses the climb
    assert on_ramp["flat_ground"]["dx_m"] > 2 * on_ramp["oracle"]["dx_m"] + 0.03, on_ramp
    # the terrain view of the same: the support along the path leaves the plane by 0.6 m/s x 1.5 s x 0.3 m/m
    assert on_flat["flat_ground"]["terrain_off_share"] == 0.0 and on_flat["flat_ground"]["path_relief_m"] < 0.03
    assert on_ramp["flat_ground"]["terrain_off_share"] == 1.0
    assert 0.2 < on_ramp["flat_ground"]["path_relief_m"] < 0.35, on_ramp
    assert "terrain_off_share" not in on_ramp["oracle"]
    terrain = flat_ground_source(robot, GRID)(collate_samples([flat[0]]))
    assert terrain.height.shape == (1, GRID.size, GRID.size)
    assert bool((terrain.height == terrain.height[0, 0, 0]).all())  # one plane
    assert torch.allclose(terrain.stiffness, Terrain(terrain.height, resolution=0.1).stiffness)


def test_evaluate_cli_with_the_shipped_model(recorded, tmp_path):
    import json

    from click.testing import CliRunner

    from monoforce.cli import main
    from monoforce.model import shipped_checkpoint_path

    if not shipped_checkpoint_path("synthetic").exists():
        pytest.skip("no shipped checkpoint")
    robot, ds = recorded
    r = CliRunner().invoke(main, ["evaluate", "--rigid", str(ds.sequences[0].path), "--horizon", "1.5",
                                  "--no-figures", "--out", str(tmp_path)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert {"lidar_interp", "monoforce", "flat_ground", "oracle"} <= set(metrics["rigid"])
    assert "MonoForce H_t vs flat ground" in r.output
    assert "flat ground at the robot's level" in (tmp_path / "tables.md").read_text()
    assert "Table I" in (tmp_path / "tables.md").read_text()
