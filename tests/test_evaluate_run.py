"""The evaluation replays recorded drives through the physics on each terrain source.

The recorded drive here is itself produced by the physics on a known world (a ramp along +x), so
the oracle source must reproduce it almost exactly, and a wrong terrain must not.
"""
import numpy as np
import pytest
import torch

from monoforce import Robot, Terrain, simulate
from monoforce.data import MonoforceDataset
from monoforce.data.format import SequenceWriter
from monoforce.data.testing import T_BASE_LIDAR, ground_height, toy_cameras, toy_cloud, toy_truth
from monoforce.evaluate.run import (
    EvalConfig, evaluate_sources, geometric_terrain, lidar_interp_source, oracle_source, replay,
)
from monoforce.geometry import GridSpec
from monoforce.physics import initial_state

WORLD = GridSpec(0.1, 200)
GRID = GridSpec(0.1, 64)


def _record(path, seconds=4.0, slope=0.2):
    robot = Robot.preset("marv")
    truth = toy_truth(size=WORLD.size, resolution=WORLD.resolution, slope=slope)
    height = torch.tensor(truth["support_height"], dtype=torch.float32)[None]
    world = Terrain(height, resolution=WORLD.resolution)  # default firm properties, as the oracle maps below
    truth["stiffness"] = np.full_like(truth["support_height"], float(world.stiffness.mean()))
    truth["damping"] = np.full_like(truth["support_height"], float(world.damping.mean()))
    truth["friction"] = np.full_like(truth["support_height"], float(world.friction.mean()))
    dt, steps = 0.01, int(seconds / 0.01)
    ctrl = torch.tensor([0.6, 0.15]).expand(1, steps, 2)
    st = initial_state(robot, world, x=-2.0, y=0.3, yaw=0.0)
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
    assert set(res["rigid"]) == {"lidar_interp", "oracle"}
    assert (tmp_path / "per_sample.json").exists()
    assert (tmp_path / "figures" / "qualitative_rigid.png").stat().st_size > 10_000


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
    assert {"lidar_interp", "monoforce", "oracle"} <= set(metrics["rigid"])
    assert "Table I" in (tmp_path / "tables.md").read_text()
