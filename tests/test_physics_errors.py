"""Clear errors for bad inputs: shapes, NaN, unstable dt, unknown options; substeps='auto'."""
import math

import pytest
import torch

import monoforce as mf
from monoforce.errors import ConfigError, NonFiniteError, ShapeError, UnstableTimeStepError
from monoforce.physics import PROPERTY_RANGES, State, max_stable_dt


R = mf.Robot.preset("husky")
TERR = mf.Terrain.flat(size=16)


def test_bad_shapes_name_the_argument():
    with pytest.raises(ShapeError, match="controls"):
        mf.simulate(R, TERR, torch.zeros(1, 10, 3))
    with pytest.raises(ShapeError, match="controls"):
        mf.simulate(R, TERR, torch.zeros(10, 2))
    with pytest.raises(ShapeError, match="terrain batch"):
        mf.simulate(R, mf.Terrain.flat(batch=3, size=16), torch.zeros(2, 10, 2))
    with pytest.raises(ShapeError, match="H == W"):
        mf.Terrain(torch.zeros(1, 16, 12))
    with pytest.raises(ShapeError, match="friction"):
        mf.Terrain(torch.zeros(1, 16, 16), friction=torch.zeros(1, 8, 8))
    with pytest.raises(ShapeError, match="state"):
        mf.simulate(R, TERR, torch.zeros(2, 10, 2), state=State.at_rest(torch.zeros(3, 3)))
    with pytest.raises(ShapeError, match="flippers"):
        mf.simulate(mf.Robot.preset("marv"), TERR, torch.zeros(1, 10, 2), flippers=torch.zeros(1, 10, 3))
    with pytest.raises(ShapeError, match="flippers"):
        mf.simulate(R, TERR, torch.zeros(1, 10, 2), flippers=torch.zeros(4))
    with pytest.raises(ShapeError, match="mass"):
        R.replace(mass=torch.ones(2))


def test_nan_inputs_are_rejected():
    c = torch.zeros(1, 10, 2)
    c[0, 3, 1] = float("nan")
    with pytest.raises(NonFiniteError, match="controls"):
        mf.simulate(R, TERR, c)
    h = torch.zeros(1, 16, 16)
    h[0, 2, 2] = float("inf")
    with pytest.raises(NonFiniteError, match="height"):
        mf.Terrain(h)
    st = State.at_rest(torch.tensor([[0.0, 0.0, float("nan")]]))
    with pytest.raises(NonFiniteError, match="state.x"):
        mf.simulate(R, TERR, torch.zeros(1, 10, 2), state=st)
    with pytest.raises(ConfigError, match="stiffness"):
        mf.Terrain(torch.zeros(1, 16, 16), stiffness=-1.0)


def test_unstable_dt_names_the_largest_stable_dt_and_auto_substeps():
    k, d = PROPERTY_RANGES["stiffness"][1], PROPERTY_RANGES["damping"][1]  # the stiffest terrain allowed
    stiff = mf.Terrain.flat(size=16, stiffness=k, damping=d)
    dt_max = max_stable_dt(R, stiff)
    assert dt_max ** 2 * k + 2 * dt_max * d == pytest.approx(4 * 0.6, rel=1e-6)
    DT = 4 * dt_max  # every allowed terrain is stable at the default dt: a longer step is not
    with pytest.raises(UnstableTimeStepError, match=f"{dt_max:.4g}"):
        mf.simulate(R, stiff, torch.zeros(1, 10, 2), dt=DT, substeps=1)
    tr = mf.simulate(R, stiff, torch.zeros(1, 30, 2), dt=DT, substeps="auto")
    assert torch.isfinite(tr.x).all() and tr.x.shape == (1, 30, 3)
    n = math.ceil(DT / dt_max)
    fine = mf.simulate(R, stiff, torch.zeros(1, 30 * n, 2), dt=DT / n)
    assert torch.allclose(tr.x[0, -1], fine.x[0, -1], atol=1e-5)
    # a robot with a replaced, much smaller inertia has stiffer rotational contact modes
    light = R.replace(inertia=R.inertia * 0.01)
    assert max_stable_dt(light, TERR) < 0.5 * max_stable_dt(R, TERR)


def test_unknown_options_and_presets():
    with pytest.raises(ConfigError, match="preset"):
        mf.Robot.preset("spot")
    with pytest.raises(ConfigError, match="method"):
        mf.simulate(R, TERR, torch.zeros(1, 5, 2), method="rk45")
    with pytest.raises(ConfigError, match="control_mode"):
        mf.simulate(R, TERR, torch.zeros(1, 5, 2), control_mode="wheels")
    with pytest.raises(ConfigError, match="dt"):
        mf.simulate(R, TERR, torch.zeros(1, 5, 2), dt=-0.01)


def test_track_speed_control_mode_matches_twist():
    c = torch.tensor([[[0.6, 0.4]]]).repeat(1, 60, 1)
    tw = mf.simulate(R, TERR, c)
    w = R.track_width
    left, right = 0.6 - 0.4 * w / 2, 0.6 + 0.4 * w / 2
    speeds = torch.tensor([left, right, left, right])  # husky parts: fl, fr, rl, rr wheels
    sides = R.part_side
    speeds = torch.where(sides > 0, torch.tensor(left), torch.tensor(right))
    tk = mf.simulate(R, TERR, speeds.repeat(1, 60, 1), control_mode="tracks")
    assert torch.allclose(tw.x, tk.x, atol=1e-6)


def test_robot_yaml_unknown_key_and_bad_syntax_are_clear(tmp_path):
    import pytest

    from monoforce import Robot
    from monoforce.errors import ConfigError

    p = tmp_path / "r.yaml"
    p.write_text("name: r\nmasss: 3\nbody: {size: [0.5, 0.4, 0.2]}\n")
    with pytest.raises(ConfigError, match="unknown key"):
        Robot.from_yaml(p)
    p.write_text("name: r\nbody: {size: [0.5, 0.4, 0.2]}\n")
    with pytest.raises(ConfigError, match="mass"):
        Robot.from_yaml(p)
    p.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        Robot.from_yaml(p)


def test_simulate_cli_rejects_truncated_heightmap_and_bad_options(tmp_path):
    import numpy as np
    from click.testing import CliRunner

    from monoforce.cli import main

    good = tmp_path / "h.npz"
    np.savez(good, height=np.zeros((32, 32), np.float32))
    bad = tmp_path / "t.npz"
    bad.write_bytes(good.read_bytes()[:40])
    r = CliRunner().invoke(main, ["simulate", "--heightmap", str(bad), "--out", str(tmp_path / "o")])
    assert r.exit_code != 0 and "cannot read heightmap" in r.output
    r = CliRunner().invoke(main, ["simulate", "--duration", "-1", "--out", str(tmp_path / "o")])
    assert r.exit_code != 0 and "--duration" in r.output
    r = CliRunner().invoke(main, ["simulate", "--start", "1,2", "--out", str(tmp_path / "o")])
    assert r.exit_code != 0 and "x,y,yaw" in r.output
