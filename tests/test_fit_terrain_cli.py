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


def test_cli_counts_failures_exits_nonzero_and_retries_failed_labels(tmp_path):
    """A horizon with one pose gives ``no_trajectory`` labels: exit 1 with a hint; a rerun after the
    'fix' (a longer horizon) refits them by default, while successful labels stay skipped."""
    root = tmp_path / "dataset"
    seq = write_toy_sequence(root / "seq0", frames=2, image_wh=(16, 10))
    base = ["fit-terrain", str(root), "--grid-size", "32", "--iterations", "0"]
    r = CliRunner().invoke(main, base + ["--horizon", "0.05"], catch_exceptions=False)
    assert r.exit_code == 1, r.output
    assert "hint: 2 no_trajectory" in r.output and "2 sample(s) or sequence(s) failed" in r.output
    labels = sorted((seq / "labels").glob("*.npz"))
    assert len(labels) == 2 and all(str(np.load(p)["status"]) == "no_trajectory" for p in labels)
    import json

    summary = json.loads((root / "fit_terrain_summary.json").read_text())
    assert summary["statuses"] == {"no_trajectory": 2} and summary["failures"] == 2 and "no_trajectory" in summary["hints"]
    # --keep-failed skips them like successful labels
    r = CliRunner().invoke(main, base + ["--horizon", "0.5", "--keep-failed"], catch_exceptions=False)
    assert r.exit_code == 0 and "0 sample(s) to fit, 2 already labelled" in r.output, r.output
    # default: failed labels are fitted again
    r = CliRunner().invoke(main, base + ["--horizon", "0.5"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "2 sample(s) to fit, 0 already labelled (skipped), 2 failed or unreadable label(s) retried" in r.output
    assert all(str(np.load(p)["status"]) in ("ok", "not_converged") for p in labels)
    r = CliRunner().invoke(main, base + ["--horizon", "0.5"], catch_exceptions=False)
    assert r.exit_code == 0 and "0 sample(s) to fit, 2 already labelled" in r.output


def test_cli_counts_a_sequence_that_fails_to_load(tmp_path):
    root = tmp_path / "dataset"
    write_toy_sequence(root / "good", frames=1, image_wh=(16, 10))
    bad = write_toy_sequence(root / "bad", frames=1, image_wh=(16, 10))
    for p in (bad / "poses").glob("*"):
        p.write_bytes(b"\x00\xff garbage")
    r = CliRunner().invoke(main, ["fit-terrain", str(root), "--grid-size", "32", "--horizon", "0.5",
                                  "--iterations", "0"], catch_exceptions=False)
    assert r.exit_code == 1, r.output
    assert "skipping sequence" in r.output and "bad: sequence failed to load" in r.output
    lines = {ln.split("  ")[0]: ln.split()[-1] for ln in r.output.splitlines() if "  " in ln}
    assert lines["failed to load or fit (no label written)"] == "1"
    assert len(list((root / "good" / "labels").glob("*.npz"))) == 1


def test_cli_help_shows_every_default_and_agrees_with_the_docs():
    from monoforce.learn import FitConfig

    r = CliRunner().invoke(main, ["fit-terrain", "--help"])
    text = " ".join(r.output.split())
    assert f"[default: {FitConfig().iterations}]" in text and f"[default: {FitConfig().strategy}]" in text
    assert "measured best" not in text and "single shooting is slightly more accurate" in text
    opts = [ln.split()[0] for ln in r.output.splitlines() if ln.strip().startswith("--")]
    for opt in opts:
        if opt in ("--overwrite", "--figures", "--help", "-h,"):
            continue
        block = r.output.split(opt, 1)[1].split("\n  -", 1)[0]
        assert "default" in block, opt
