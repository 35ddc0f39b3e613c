"""simulate's figure and summary: side view helpers are exact, printed/summary angles in degrees."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from monoforce.cli.simulate import simulate
from monoforce.geometry import GridSpec, rpy_to_matrix
from monoforce.viz.figures import _hull, height_under, tilt_deg, trajectory_figure


def test_height_under_is_bilinear_and_nan_outside():
    grid = GridSpec(0.1, 32)
    X, Y = grid.meshgrid(dtype=torch.float64)
    h = 0.3 * X - 0.2 * Y + 0.05
    xy = np.array([[0.123, -0.456], [1.0, 1.0], [-1.49, 0.77]])
    assert np.allclose(height_under(h, grid, xy), 0.3 * xy[:, 0] - 0.2 * xy[:, 1] + 0.05, atol=1e-12)
    assert np.isnan(height_under(h, grid, np.array([[5.0, 0.0]]))).all()


def test_tilt_and_hull():
    R = rpy_to_matrix(torch.tensor([0.0, np.pi]), torch.tensor([0.3, 0.0]), torch.tensor([1.0, 2.0])).numpy()
    assert np.allclose(tilt_deg(R), [np.degrees(0.3), 180.0])
    pts = np.array([[0, 0], [2, 0], [2, 1], [0, 1], [1, 0.5], [0.5, 0.2]], float)
    hull = _hull(pts)
    assert len(hull) == 5 and np.array_equal(hull[0], hull[-1])
    assert {tuple(p) for p in hull[:-1]} == {(0, 0), (2, 0), (2, 1), (0, 1)}


def test_trajectory_figure_of_a_flip(tmp_path):
    """A hand-made rollout that rolls over: the figure is written (and the flip marked, by construction)."""
    grid = GridSpec(0.1, 40)
    T = 30
    t = np.linspace(0.01, 3.0, T)
    x = np.stack([np.linspace(0, 1.5, T), np.zeros(T), np.full(T, 0.2)], -1)
    R = rpy_to_matrix(torch.linspace(0, np.pi, T), torch.zeros(T), torch.zeros(T)).numpy()
    pts = x[:, None] + np.einsum("tij,nj->tni", R, np.array([[0.3, 0.2, -0.1], [-0.3, -0.2, -0.1], [0.3, -0.2, 0.1]]))
    f = np.zeros_like(pts)
    f[:10, :, 2] = 100.0
    out = trajectory_figure(tmp_path / "f.png", np.zeros((40, 40)), grid, t, x, R, pts, f, title="flip")
    assert out.stat().st_size > 10_000


def test_simulate_summary_in_degrees_matches_the_csv_in_radians(tmp_path):
    r = CliRunner().invoke(simulate, ["--scene", "slope", "--w", "0.4", "--duration", "1.5", "--size", "64",
                                      "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "summary.json").read_text())
    csv = np.genfromtxt(tmp_path / "trajectory.csv", delimiter=",", names=True)
    assert s["robot"] == "marv" and s["scene"] == "slope"
    assert s["max_abs_pitch_deg"] == pytest.approx(np.degrees(np.abs(csv["pitch"]).max()), abs=1e-3)
    assert s["max_abs_roll_deg"] == pytest.approx(np.degrees(np.abs(csv["roll"]).max()), abs=1e-3)
    assert f"max |pitch| {s['max_abs_pitch_deg']:.1f}°" in r.output and " rad" not in r.output
    assert s["tipped_over"] is False and s["max_tilt_deg"] < 70 and (tmp_path / "figure.png").is_file()
