"""Every sub-command turns bad data into one clear line on stderr and a non-zero exit, never a traceback
(unless --debug or MONOFORCE_DEBUG=1 asks for it); damaged or code-carrying checkpoints are refused."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from monoforce.cli import main
from monoforce.data.testing import write_toy_sequence

from tiny_model import tiny_checkpoint

BINARY = bytes(range(256)) * 4  # not UTF-8 (0x80.. are continuation bytes without a lead)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("clierr")
    seq = write_toy_sequence(root / "seq", frames=2, pose_frames=30)
    return root, seq, tiny_checkpoint(seq, root / "tiny.pt")


def corrupt_copy(seq: Path, dst: Path, rel: str, how: str) -> Path:
    shutil.copytree(seq, dst)
    f = dst / rel
    if how == "binary":
        f.write_bytes(BINARY)
    elif how == "truncate":  # cut inside a number, halfway through the file
        raw = f.read_bytes()
        cut = len(raw) // 2
        while raw[cut - 1:cut] in (b"\n", b",", b" "):
            cut += 1
        f.write_bytes(raw[:cut])
    return dst


def run(args, **env):
    runner = CliRunner(mix_stderr=False) if "mix_stderr" in CliRunner.__init__.__code__.co_varnames else CliRunner()
    return runner.invoke(main, args, env=env or None)


def assert_one_line_error(res, *fragments):
    err = res.stderr if res.stderr_bytes is not None else res.output
    assert res.exit_code not in (0, None), res.output
    assert "Traceback" not in err and "Traceback" not in res.output, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("Error:"), err
    for frag in fragments:
        assert frag in lines[0], lines[0]
    # click reports an error it handled, not an exception that escaped
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)


CORRUPTIONS = [  # (file in the sequence, how, fragment of the message)
    ("meta.yaml", "binary", "not a text"),
    ("calibration/cameras/camera_front.yaml", "binary", "not a text"),
    ("calibration/transformations.yaml", "binary", "not a text"),
    ("controls/cmd_vel.csv", "truncate", "truncated"),
    ("poses/lidar_poses.csv", "truncate", "truncated"),
    ("terrain/meta.yaml", "binary", "not a text"),
]


@pytest.mark.parametrize("rel, how, fragment", CORRUPTIONS, ids=[f"{r}-{h}" for r, h, _ in CORRUPTIONS])
def test_world_show_and_predict_on_corrupt_data(data, tmp_path, rel, how, fragment):
    _, seq, ckpt = data
    bad = corrupt_copy(seq, tmp_path / "bad", rel, how)
    name = Path(rel).name
    assert_one_line_error(run(["world", "show", str(bad), "--out", str(tmp_path / "fig")]), name, fragment)
    assert_one_line_error(run(["predict", str(bad), "--checkpoint", str(ckpt), "--duration", "0.3",
                               "--out", str(tmp_path / "pred")]), name, fragment)


def test_truncated_controls_are_detected_by_the_loader(data, tmp_path):
    from monoforce.data import load_sequence
    from monoforce.errors import DataFormatError

    _, seq, _ = data
    bad = corrupt_copy(seq, tmp_path / "bad", "controls/cmd_vel.csv", "truncate")
    with pytest.raises(DataFormatError, match=r"cmd_vel\.csv.*truncated"):
        load_sequence(bad, validate=True)
    # a complete file written by any tool that ends its rows with a newline still loads
    assert load_sequence(seq, validate=True).controls.shape[1] == 2


@pytest.mark.parametrize("damage", ["truncated", "garbage", "pickled code"])
def test_damaged_or_code_carrying_checkpoints_are_refused(data, tmp_path, damage):
    _, seq, ckpt = data
    marker = tmp_path / "CODE_RAN"
    bad = tmp_path / "model.pt"
    if damage == "truncated":
        bad.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    elif damage == "garbage":
        bad.write_bytes(os.urandom(4096))
    else:
        class Exploit:  # unpickling calls os.system(...): would write the marker
            def __reduce__(self):
                return os.system, (f"touch {marker}",)

        payload = torch.load(ckpt, weights_only=True)
        payload["encoder_config"] = Exploit()
        torch.save(payload, bad)
    expect = "refused" if damage == "pickled code" else "damaged"
    assert_one_line_error(run(["predict", str(seq), "--checkpoint", str(bad), "--duration", "0.3",
                               "--out", str(tmp_path / "p")]), "model.pt", expect)
    assert_one_line_error(run(["evaluate", "--rigid", str(seq), "--model", str(bad), "--out", str(tmp_path / "e")]),
                          "model.pt", expect)
    assert_one_line_error(run(["evaluate", "--rigid", str(seq), "--model", str(ckpt), "--completion", str(bad),
                               "--out", str(tmp_path / "e")]), "model.pt", expect)
    assert not marker.exists(), "code from the checkpoint ran"


def test_a_crafted_checkpoint_cannot_run_code_through_the_python_api(data, tmp_path):
    from monoforce.errors import DataFormatError
    from monoforce.model import MonoForce, load_checkpoint

    marker = tmp_path / "CODE_RAN"

    class Exploit:
        def __reduce__(self):
            return os.system, (f"touch {marker}",)

    bad = tmp_path / "shared_weights.pt"
    torch.save({"format": "monoforce", "model": {}, "x": Exploit()}, bad)
    for call in (lambda: load_checkpoint(bad), lambda: MonoForce.from_checkpoint(bad)):
        with pytest.raises(DataFormatError, match="shared_weights.pt.*refused"):
            call()
    assert not marker.exists()


def test_the_shipped_and_trained_checkpoints_load_with_weights_only(data):
    from monoforce.model import MonoForce

    _, _, ckpt = data
    assert MonoForce.from_checkpoint("synthetic").grid.size > 0
    assert MonoForce.from_checkpoint(ckpt).grid.size == 32


def test_train_with_a_binary_config(tmp_path):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_bytes(BINARY)
    assert_one_line_error(run(["train", str(cfg)]), "cfg.yaml", "UTF-8")


def test_simulate_with_out_of_range_terrain_files(tmp_path):
    import numpy as np

    np.savez(tmp_path / "map.npz", height=np.zeros((32, 32), np.float32), friction=np.full((32, 32), 100.0, np.float32))
    res = run(["simulate", "--heightmap", str(tmp_path / "map.npz"), "--duration", "0.2", "--out", str(tmp_path / "o"),
               "--no-figure"])
    assert_one_line_error(res, "friction", "PROPERTY_RANGES")


def test_debug_shows_the_traceback(data, tmp_path):
    _, seq, ckpt = data
    bad = corrupt_copy(seq, tmp_path / "bad", "meta.yaml", "binary")
    for res in (run(["--debug", "world", "show", str(bad)]), run(["world", "show", str(bad)], MONOFORCE_DEBUG="1")):
        assert res.exit_code != 0
        assert res.exception is not None and not isinstance(res.exception, SystemExit)
        assert "meta.yaml" in str(res.exception)


def test_an_unexpected_error_is_one_line_that_says_how_to_get_the_traceback(monkeypatch, tmp_path):
    import monoforce.data

    def broken(*a, **k):
        raise TypeError("something deep went wrong")

    monkeypatch.setattr(monoforce.data, "load_sequence", broken)
    seq = write_toy_sequence(tmp_path / "s", frames=1)
    res = run(["world", "show", str(seq)])
    assert_one_line_error(res, "unexpected TypeError", "something deep went wrong", "--debug")
