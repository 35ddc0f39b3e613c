"""`monoforce plan` on a heightmap file writes a cost map, a path and a figure."""
import json

import numpy as np
from click.testing import CliRunner

from monoforce.cli import main


def test_plan_cli_on_a_heightmap_file(tmp_path):
    size = 48
    h = np.zeros((size, size), np.float32)
    h[22:26, :20] = 0.6  # a wall across x = 0 for y < -0.4 (first index along +x)
    np.save(tmp_path / "hm.npy", h)
    np.save(tmp_path / "mu.npy", np.full((size, size), 0.7, np.float32))
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["plan", "--heightmap", str(tmp_path / "hm.npy"), "--friction", str(tmp_path / "mu.npy"),
                                  "--goal", "1.6", "-1.2", "--start", "-1.6", "-1.2", "0", "--stride", "0",
                                  "--max-expansions", "150", "--out", str(out)])
    assert r.exit_code == 0, r.output
    for name in ("costmap.npz", "path.csv", "path.npz", "plan.png", "summary.json"):
        assert (out / name).stat().st_size > 0
    s = json.loads((out / "summary.json").read_text())
    assert s["reached"]
    path = np.loadtxt(out / "path.csv", delimiter=",", skiprows=1)
    # it went around the wall's end (y > -0.4 when crossing x = 0), never over it
    k = np.argmin(np.abs(path[:, 1]))
    assert path[k, 2] > -0.45
    assert path[:, 3].max() < 0.2
    with np.load(out / "costmap.npz") as z:
        assert z["expected"].shape == (size, size) and np.isnan(z["expected"]).any()
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporaries


def test_plan_cli_rejects_bad_input(tmp_path):
    np.save(tmp_path / "bad.npy", np.zeros((4, 5), np.float32))
    r = CliRunner().invoke(main, ["plan", "--heightmap", str(tmp_path / "bad.npy"), "--goal", "0", "0"])
    assert r.exit_code != 0 and "square" in str(r.exception) + r.output
    r = CliRunner().invoke(main, ["plan", "--scene", "flat", "--goal", "50", "0", "--out", str(tmp_path / "o")])
    assert r.exit_code != 0 and "outside the map" in r.output


def test_plan_cli_bad_input_gives_one_line_errors(tmp_path):
    """Unknown names, unreadable files and out-of-range options end in a one-line error, never a traceback."""
    (tmp_path / "cut.npz").write_bytes(b"PK\x03\x04 truncated")
    np.save(tmp_path / "hm.npy", np.zeros((16, 16), np.float32))
    cases = [
        (["--scene", "bogus"], "unknown scene 'bogus'"),
        (["--scene", "flat", "--robot", "bogus"], "unknown robot preset 'bogus'"),
        (["--heightmap", str(tmp_path / "cut.npz"), "--goal", "0.5", "0"], "cut.npz is not a readable .npz"),
        (["--heightmap", str(tmp_path / "hm.npy"), "--goal", "0.5", "0", "--points", "-3"], "--points"),
        (["--scene", "flat", "--headings", "0"], "--headings"),
    ]
    for args, expected in cases:
        r = CliRunner().invoke(main, ["plan", *args, "--out", str(tmp_path / "o")])
        assert r.exit_code != 0 and isinstance(r.exception, SystemExit), (args, r.exception)
        assert expected in r.output, (args, r.output)
    r = CliRunner().invoke(main, ["plan", "--scene", "flat", "--goal", "50", "0", "--out", str(tmp_path / "o")])
    assert "(50, 0)" in r.output and "0000000" not in r.output  # no float noise in the message
    assert not (tmp_path / "o").exists()
