"""Robots from YAML, from points and from a mesh; to()/replace()."""
from pathlib import Path

import pytest
import torch

import monoforce as mf
from monoforce.data.testing import shared_path
from monoforce.errors import ConfigError

MESH = shared_path("robots", "tradr.obj")


def test_from_yaml_roundtrip(tmp_path):
    y = tmp_path / "r.yaml"
    y.write_text("""
name: cube
mass: 20.0
track_width: 0.4
body: {size: [0.4, 0.4, 0.2], center: [0, 0, 0.1], spacing: 0.2}
tracks:
  - {name: left_track, side: 1, center: [0, 0.2, 0], length: 0.3, radius: 0.05, n_along: 10, mass_fraction: 0.25}
  - {name: right_track, side: -1, center: [0, -0.2, 0], length: 0.3, radius: 0.05, n_along: 10, mass_fraction: 0.25}
""")
    with pytest.raises(ConfigError):
        mf.Robot.from_yaml(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nbody: {size: [1, 1, 1]}\n")  # no mass
    with pytest.raises(ConfigError, match="mass"):
        mf.Robot.from_yaml(bad)
    y2 = tmp_path / "r2.yaml"
    y2.write_text(y.read_text().replace("spacing: 0.2}", "spacing: 0.2, mass_fraction: 0.5}"))
    r = mf.Robot.from_yaml(y2)
    assert r.part_names == ("left_track", "right_track") and float(r.mass) == pytest.approx(20.0)
    on_left = r.part == 0
    assert float(r.point_masses[on_left].sum()) == pytest.approx(5.0, rel=1e-5)
    # inertia about the CoG equals the point formula
    d = r.points - r.cog
    J = (r.point_masses[:, None, None] * ((d * d).sum(-1)[:, None, None] * torch.eye(3) - d[:, :, None] * d[:, None, :])).sum(0)
    assert torch.allclose(r.inertia, J, atol=1e-4)


def test_replace_and_to():
    r = mf.Robot.preset("tradr")
    r2 = r.replace(mass=torch.tensor(50.0), cog=torch.tensor([0.05, 0.0, 0.1]))
    assert float(r2.mass) == 50.0 and float(r.mass) == pytest.approx(40.0)
    assert torch.equal(r2.points, r.points)
    r64 = r2.to(torch.float64)
    assert r64.cog.dtype == torch.float64 and r64.part.dtype == torch.long
    # heavier robot on the same terrain sinks deeper
    terr = mf.Terrain.flat(size=32)
    z = [float(mf.simulate(rr, terr, torch.zeros(1, 200, 2)).x[0, -1, 2]) for rr in (r, r.replace(mass=80.0))]
    assert z[1] < z[0] - 0.005


@pytest.mark.skipif(not MESH.exists(), reason="../shared/robots/tradr.obj not available")
@pytest.mark.parametrize("method", ["surface", "voxel"])
def test_from_mesh(method):
    r = mf.Robot.from_mesh(MESH, n_points=150, mass=40.0, method=method)
    assert abs(r.num_points - 150) <= 10
    ext = r.points.max(0).values - r.points.min(0).values
    assert abs(float(ext[0]) - 1.2) < 0.1 and abs(float(ext[1]) - 0.59) < 0.1
    assert (r.part == 0).any() and (r.part == 1).any() and (r.part == -1).any()
    assert float(r.mass) == pytest.approx(40.0)
    again = mf.Robot.from_mesh(MESH, n_points=150, mass=40.0, method=method)
    assert torch.equal(r.points, again.points)  # same seed, same robot
