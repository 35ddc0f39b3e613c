"""``monoforce simulate`` writes a trajectory (npz + csv) and a figure."""
import numpy as np
from click.testing import CliRunner

from monoforce.cli.simulate import simulate


def test_simulate_cli_scene_and_heightmap(tmp_path):
    runner = CliRunner()
    res = runner.invoke(simulate, ["--robot", "husky", "--scene", "bumps", "--duration", "0.5", "--size", "64",
                                   "--out", str(tmp_path / "a")])
    assert res.exit_code == 0, res.output
    z = np.load(tmp_path / "a" / "trajectory.npz")
    assert z["x"].shape == (50, 3) and z["contact_forces"].shape[0] == 50
    csv = np.genfromtxt(tmp_path / "a" / "trajectory.csv", delimiter=",", names=True)
    assert csv["x"][-1] > 0.2 and len(csv) == 50  # drove forward at the default 0.8 m/s
    assert (tmp_path / "a" / "figure.png").stat().st_size > 1000
    # heightmap file + controls file (turn left)
    np.save(tmp_path / "h.npy", np.zeros((48, 48), np.float32))
    (tmp_path / "c.csv").write_text("t,v,w\n0,0.5,0.5\n0.2,0.5,0.8\n")
    res = runner.invoke(simulate, ["--robot", "tradr", "--heightmap", str(tmp_path / "h.npy"), "--controls",
                                   str(tmp_path / "c.csv"), "--duration", "0.6", "--no-figure", "--out", str(tmp_path / "b")])
    assert res.exit_code == 0, res.output
    z = np.load(tmp_path / "b" / "trajectory.npz")
    assert np.allclose(z["controls"][-1], [0.5, 0.8]) and z["x"][-1, 1] > 0
    assert not (tmp_path / "b" / "figure.png").exists()
    res = runner.invoke(simulate, ["--robot", "spot", "--out", str(tmp_path / "c")])
    assert res.exit_code != 0 and "preset" in res.output
