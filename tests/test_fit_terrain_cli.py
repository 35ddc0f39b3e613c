"""``monoforce fit-terrain``: label files, resumability, summary."""
from __future__ import annotations

import numpy as np
from click.testing import CliRunner

from monoforce.cli import main
from monoforce.data.testing import write_toy_sequence


def test_cli_writes_labels_resumes_and_summarises(tmp_path):
    root = tmp_path / "dataset"
    seq = write_toy_sequence(root / "seq0", frames=3, image_wh=(16, 10))
    args = ["fit-terrain", str(root), "--grid-size", "32", "--horizon", "0.5", "--iterations", "0"]
    r = CliRunner().invoke(main, args + ["--limit", "1"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    labels = sorted((seq / "labels").glob("*.npz"))
    assert len(labels) == 1 and "samples fitted" in r.output and "median dx before -> after" in r.output
    first = labels[0].stat().st_mtime_ns
    # resume: the labelled sample is skipped, the other two are fitted, nothing is lost
    r = CliRunner().invoke(main, args + ["--figures"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "2 sample(s) to fit, 1 already labelled" in r.output
    labels = sorted((seq / "labels").glob("*.npz"))
    assert len(labels) == 3 and labels[0].stat().st_mtime_ns == first
    assert len(list((seq / "labels" / "figures").glob("*.png"))) == 2
    assert not list((seq / "labels").glob(".*.tmp"))  # atomic writes leave no temporary files
    with np.load(labels[1]) as z:
        assert z["height"].shape == (32, 32) and z["height"].dtype == np.float32
        assert z["mask"].shape == (32, 32) and z["mask"].any()
        assert abs(float(z["grid_resolution"]) - 0.1) < 1e-9 and int(z["grid_size"]) == 32
        for k in ("stiffness", "damping", "friction", "dx_before", "dx_after", "dR_before_deg", "dR_after_deg",
                  "iterations", "converged", "seconds", "status"):
            assert k in z.files, k
    # everything labelled: nothing to do
    r = CliRunner().invoke(main, args, catch_exceptions=False)
    assert "0 sample(s) to fit, 3 already labelled" in r.output


def test_cli_every_fits_every_kth_frame(tmp_path):
    seq = write_toy_sequence(tmp_path / "seq0", frames=4, image_wh=(16, 10))
    args = ["fit-terrain", str(seq), "--grid-size", "32", "--horizon", "0.5", "--iterations", "0", "--every", "2"]
    r = CliRunner().invoke(main, args, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "2 sample(s) to fit" in r.output
    assert len(list((seq / "labels").glob("*.npz"))) == 2
