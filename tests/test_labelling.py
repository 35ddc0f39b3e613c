"""``monoforce.learn.label_dataset``: the labelling loop behind ``monoforce fit-terrain``, as a library call."""
from __future__ import annotations

import json

import pytest

from monoforce.data import read_label_status
from monoforce.data.testing import write_toy_sequence
from monoforce.errors import DataFormatError
from monoforce.geometry import GridSpec
from monoforce.learn import FitConfig
from monoforce.learn.labelling import SUMMARY_FILE, label_dataset


def test_label_dataset_writes_labels_returns_a_summary_and_resumes(tmp_path):
    root = tmp_path / "dataset"
    seq = write_toy_sequence(root / "seq0", frames=3, image_wh=(16, 10))
    lines = []
    kw = dict(grid=GridSpec(0.1, 32), horizon=0.5, progress=False, log=lines.append)
    s = label_dataset(root, FitConfig(iterations=0), limit=2, **kw)
    assert (s.sequences, s.to_fit, s.skipped, s.retried, s.n_failed) == (1, 2, 0, 0, 0)
    assert len(s.reports) == 2 and all(r["status"] in ("ok", "not_converged") for r in s.reports)
    labels = sorted((seq / "labels").glob("*.npz"))
    assert len(labels) == 2 and all(read_label_status(p) == r["status"] for p, r in zip(labels, s.reports))
    assert "1 sequence(s), 2 sample(s) to fit, 0 already labelled (skipped)" in lines[0]
    assert "samples fitted" in s.table() and json.loads((root / SUMMARY_FILE).read_text())["fitted"] == 2
    s2 = label_dataset(root, FitConfig(iterations=0), **kw)  # resume: only the third sample is left
    assert (s2.to_fit, s2.skipped) == (1, 2) and len(list((seq / "labels").glob("*.npz"))) == 3


def test_label_dataset_refuses_a_folder_without_sequences(tmp_path):
    with pytest.raises(DataFormatError, match="no sequence folder"):
        label_dataset(tmp_path, progress=False, log=lambda m: None)
