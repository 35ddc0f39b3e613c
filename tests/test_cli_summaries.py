"""Every command that writes results writes OUT/summary.json (one vocabulary across commands)."""
from __future__ import annotations

import json

import torch
from click.testing import CliRunner

from monoforce.cli import main
from monoforce.data.testing import write_toy_sequence
from monoforce.learn.config import dump_config

from tiny_model import tiny_config


def test_train_and_evaluate_write_a_summary(tmp_path):
    seq = write_toy_sequence(tmp_path / "seq", frames=3, pose_frames=40)
    cfg_path = tmp_path / "tiny.yaml"
    cfg = tiny_config(seq, out_dir=str(tmp_path / "run"))
    cfg.data.val = [str(seq)]
    cfg_path.write_text(dump_config(cfg))
    torch.manual_seed(0)
    res = CliRunner().invoke(main, ["train", str(cfg_path), "--set", "optim.max_steps=1", "--set", "optim.epochs=1"])
    assert res.exit_code == 0, res.output + res.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["command"] == "train" and summary["steps"] == 1 and "last.pt" in summary["files"]
    assert (tmp_path / "run" / "last.pt").exists()

    res = CliRunner().invoke(main, ["evaluate", "--rigid", str(seq), "--model", str(tmp_path / "run" / "last.pt"),
                                    "--horizon", "1.0", "--no-figures", "--out", str(tmp_path / "ev")])
    assert res.exit_code == 0, res.output + res.stderr
    summary = json.loads((tmp_path / "ev" / "summary.json").read_text())
    assert summary["command"] == "evaluate" and "metrics.json" in summary["files"]
    assert all((tmp_path / "ev" / f).exists() for f in summary["files"] if not f.endswith("/"))


def test_ros_import_bag_writes_a_summary(tmp_path):
    seq = write_toy_sequence(tmp_path / "seq", frames=3, pose_frames=40)
    assert CliRunner().invoke(main, ["ros", "export-sequence", str(seq), str(tmp_path / "bag")]).exit_code == 0
    res = CliRunner().invoke(main, ["ros", "import-bag", str(tmp_path / "bag"), str(tmp_path / "imp")])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "imp" / "summary.json").read_text())
    assert summary["command"] == "ros import-bag" and summary["num_frames"] == 3
