"""monoforce predict for a newcomer: unseen cells masked, the recorded path drawn and scored,
warnings when the input is far from the checkpoint's training data."""
from __future__ import annotations

import json
import types

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from monoforce.cli import main
from monoforce.cli.predict import distribution_warnings
from monoforce.data.testing import write_toy_sequence

from tiny_model import tiny_checkpoint



@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("pred_fig")
    seq = write_toy_sequence(root / "seq", frames=2, pose_frames=30)  # 64x40 px images
    return seq, tiny_checkpoint(seq, root / "tiny.pt", image_size=(96, 160))


def test_recorded_controls_draw_and_score_the_recorded_path_and_mask_unseen_cells(toy, tmp_path):
    seq, ckpt = toy
    out = tmp_path / "o"
    r = CliRunner().invoke(main, ["predict", str(seq), "--checkpoint", str(ckpt), "--controls", "recorded",
                                  "--duration", "2", "--out", str(out)])
    assert r.exit_code == 0, r.output + repr(r.exception)
    s = json.loads((out / "summary.json").read_text())
    err = s["recorded_path_errors"]
    assert err["recorded_poses"] == 21 and 0 <= err["dx_m"] < 2 and np.isfinite(err["dR_deg"])
    assert "vs recorded: dx" in r.output
    # smaller images than the training size: a warning names both sizes
    assert "40x64 px, smaller than the checkpoint's training size 96x160" in r.output
    vis = np.load(out / "terrain.npz")["visible"]
    # two forward/left cameras: the cells behind the robot are unseen, those ahead seen
    assert vis.dtype == bool and vis.any() and not vis.all()
    assert s["visible_cells_fraction"] == pytest.approx(vis.mean())
    g = np.arange(32) * 0.2 + 0.1 - 3.2
    assert vis[g > 1.0][:, np.abs(g) < 0.5].all() and not vis[g < -1.0][:, np.abs(g) < 0.5].any()
    # without recorded controls nothing is scored
    r = CliRunner().invoke(main, ["predict", str(seq), "--checkpoint", str(ckpt), "--duration", "1",
                                  "--no-figures", "--out", str(tmp_path / "p")])
    assert json.loads((tmp_path / "p" / "summary.json").read_text())["recorded_path_errors"] is None


def test_distribution_warnings():
    sample = types.SimpleNamespace(images=torch.zeros(1, 3, 96, 160))
    model = types.SimpleNamespace(image_size=(96, 160))
    assert distribution_warnings(model, "synthetic", sample, "synthetic") == []
    big = types.SimpleNamespace(images=torch.zeros(1, 3, 1200, 1920))  # downsampled: fine
    assert distribution_warnings(model, "my.pt", big, "real") == []
    (w,) = distribution_warnings(model, "synthetic", big, "real")
    assert "synthetic world only" in w
    wide = types.SimpleNamespace(images=torch.zeros(1, 3, 96, 320))
    (w,) = distribution_warnings(model, "my.pt", wide, "synthetic")
    assert "aspect ratio" in w
