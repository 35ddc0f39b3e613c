"""The loader names every damaged file: binary YAML, a CSV cut inside its last row; a damaged heightmap
cache file is rebuilt with a warning; a damaged training checkpoint is a clear error."""
from __future__ import annotations

import shutil

import pytest
import torch

from monoforce.data import MonoforceDataset, load_sequence
from monoforce.data.testing import write_toy_sequence
from monoforce.errors import CalibrationError, DataFormatError

BINARY = bytes(range(128, 256)) * 8


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return write_toy_sequence(tmp_path_factory.mktemp("corrupt") / "seq", frames=2)


def copy(seq, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(seq, dst)
    return dst


@pytest.mark.parametrize("rel", ["meta.yaml", "calibration/transformations.yaml",
                                 "calibration/cameras/camera_left.yaml", "terrain/meta.yaml"])
def test_binary_yaml_is_named(seq, tmp_path, rel):
    bad = copy(seq, tmp_path)
    (bad / rel).write_bytes(BINARY)
    with pytest.raises((DataFormatError, CalibrationError)) as info:
        load_sequence(bad, validate=True)
    assert str(bad / rel) in str(info.value) and "not a text" in str(info.value)


@pytest.mark.parametrize("rel", ["controls/cmd_vel.csv", "poses/lidar_poses.csv"])
@pytest.mark.parametrize("where", [0.5, 0.999])
def test_csv_cut_inside_its_last_row_is_named(seq, tmp_path, rel, where):
    bad = copy(seq, tmp_path)
    raw = (bad / rel).read_bytes()
    cut = int(len(raw) * where)
    while raw[cut - 1:cut] in (b"\n", b",", b" "):  # inside a number, so the cut row still parses
        cut -= 1
    (bad / rel).write_bytes(raw[:cut])
    with pytest.raises(DataFormatError, match="truncated") as info:
        load_sequence(bad, validate=True)
    assert str(bad / rel) in str(info.value)


def test_csv_without_final_newline_but_cut_at_a_row_end_is_still_a_clear_error_and_a_fixed_one_loads(seq, tmp_path):
    bad = copy(seq, tmp_path)
    f = bad / "controls" / "cmd_vel.csv"
    f.write_bytes(f.read_bytes().rstrip(b"\n"))
    with pytest.raises(DataFormatError, match="end the file with a newline"):
        load_sequence(bad)
    f.write_bytes(f.read_bytes() + b"\n")
    assert load_sequence(bad, validate=True).controls is not None


@pytest.mark.parametrize("damage", ["truncated", "garbage", "wrong shape"])
def test_a_damaged_heightmap_cache_is_rebuilt_with_a_warning(seq, tmp_path, damage):
    cache = tmp_path / "cache"
    ds = MonoforceDataset(seq, load_images=False, cache_dir=cache)
    good = ds[0].hm_geom
    (f,) = list(cache.rglob("*.pt"))  # frame 0's cache file
    if damage == "truncated":
        f.write_bytes(f.read_bytes()[:100])
    elif damage == "garbage":
        f.write_bytes(BINARY)
    else:
        torch.save({"height": torch.zeros(3, 3), "mask": torch.zeros(3, 3, dtype=torch.bool)}, f)
    with pytest.warns(RuntimeWarning, match=f"{f.name}.*rebuilding"):
        again = ds[0].hm_geom
    assert torch.equal(again, good)
    # rebuilt on disk: the next read is silent and equal
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert torch.equal(ds[0].hm_geom, good)


def test_a_damaged_training_checkpoint_names_the_file(tmp_path):
    from monoforce.utils.torchfile import load_torch_file

    f = tmp_path / "last.pt"
    torch.save({"step": 3, "model": {"w": torch.ones(100)}}, f)
    f.write_bytes(f.read_bytes()[:-200])
    with pytest.raises(DataFormatError, match=r"training checkpoint .*last\.pt.* damaged"):
        load_torch_file(f, "training checkpoint")


def test_numpy_rng_state_in_a_checkpoint_still_loads(tmp_path):
    import random

    import numpy as np

    from monoforce.utils.torchfile import load_torch_file

    f = tmp_path / "rng.pt"
    torch.save({"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}, f)
    d = load_torch_file(f)
    np.random.set_state(d["numpy"])
    random.setstate(d["python"])
