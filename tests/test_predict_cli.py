"""monoforce predict: files, physical sanity of the rollout, controls input, the real MARV sample."""
from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from monoforce.cli import main
from monoforce.data.testing import real_marv_sample, write_toy_sequence

from tiny_model import tiny_checkpoint


REAL = real_marv_sample()


@pytest.fixture(scope="module")
def toy_and_ckpt(tmp_path_factory):
    root = tmp_path_factory.mktemp("pred")
    seq = write_toy_sequence(root / "seq", frames=2, pose_frames=30)
    # an untrained tiny model is enough to exercise prediction (training is tested in test_train_*)
    return seq, tiny_checkpoint(seq, root / "tiny.pt")


def test_predict_writes_terrain_trajectory_forces_and_figures(toy_and_ckpt, tmp_path):
    seq, ckpt = toy_and_ckpt
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["predict", str(seq), "--checkpoint", str(ckpt), "--duration", "1.5",
                                    "--v", "0.5", "--out", str(out)])
    assert res.exit_code == 0, res.output + repr(res.exception)
    for name in ("terrain.npz", "trajectory.npz", "trajectory.csv", "contact_forces.npz", "controls.csv",
                 "front.png", "view3d.png", "summary.json"):
        assert (out / name).is_file(), name
    terrain = np.load(out / "terrain.npz")
    assert terrain["height_terrain"].shape == (32, 32)
    assert np.all(terrain["height_diff"] >= 0)
    assert np.allclose(terrain["height_terrain"], terrain["height_geom"] - terrain["height_diff"], atol=1e-5)
    traj = np.load(out / "trajectory.npz")
    assert traj["x"].shape == (150, 3) and traj["t"][-1] == pytest.approx(1.5)
    # driving at 0.5 m/s for 1.5 s on near-flat predicted ground goes forward 0.45..0.8 m, straight
    assert 0.45 < traj["x"][-1, 0] < 0.8 and abs(traj["x"][-1, 1]) < 0.1
    forces = np.load(out / "contact_forces.npz")["forces"]
    assert forces.shape[0] == 150 and forces.shape[-1] == 3
    # at the end the terrain carries the robot's weight (robot mass from the preset)
    from monoforce.physics import Robot

    mass = float(Robot.preset("marv").mass)
    assert forces[-20:, :, 2].sum(1).mean() == pytest.approx(mass * 9.81, rel=0.15)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["robot"] == "marv" and summary["frame_index"] == 0


def test_predict_controls_from_csv_and_clear_errors(toy_and_ckpt, tmp_path):
    seq, ckpt = toy_and_ckpt
    csv = tmp_path / "u.csv"
    csv.write_text("t,v,w\n0.0,0.0,0.0\n0.5,0.4,0.5\n")
    out = tmp_path / "o"
    res = CliRunner().invoke(main, ["predict", str(seq), "--checkpoint", str(ckpt), "--controls", str(csv),
                                    "--duration", "1.0", "--out", str(out), "--no-figures"])
    assert res.exit_code == 0, res.output + repr(res.exception)
    u = np.genfromtxt(out / "controls.csv", delimiter=",", names=True)
    assert u["v"][0] == 0.0 and u["v"][-1] == pytest.approx(0.4) and u["w"][60] == pytest.approx(0.5)
    traj = np.genfromtxt(out / "trajectory.csv", delimiter=",", names=True)
    assert traj["yaw"][-1] > 0.1  # turned left
    assert not (out / "front.png").exists()
    res = CliRunner().invoke(main, ["predict", str(seq), "--checkpoint", str(ckpt), "--index", "7", "--out", str(out)])
    assert res.exit_code != 0 and "out of range" in res.output
    res = CliRunner().invoke(main, ["predict", str(seq), "--checkpoint", str(tmp_path / "nope.pt"), "--out", str(out)])
    assert res.exit_code != 0 and "does not exist" in res.output


@pytest.mark.skipif(not REAL.is_dir(), reason="real MARV sample not available")
def test_predict_on_the_real_marv_sample(toy_and_ckpt, tmp_path):
    _, ckpt = toy_and_ckpt
    out = tmp_path / "real"
    res = CliRunner().invoke(main, ["predict", str(REAL), "--stamp", "1727353472_601360559", "--checkpoint", str(ckpt),
                                    "--duration", "0.5", "--out", str(out)])
    assert res.exit_code == 0, res.output + repr(res.exception)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cameras"] == ["camera_front", "camera_left", "camera_rear", "camera_right"]
    assert (out / "front.png").stat().st_size > 10_000
    assert np.isfinite(np.load(out / "trajectory.npz")["x"]).all()
