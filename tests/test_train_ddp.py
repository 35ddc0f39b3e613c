"""A 2-process DDP smoke run (gloo, CPU) under torchrun."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

TESTS = Path(__file__).resolve().parent

SCRIPT = textwrap.dedent('''
    import os, sys, torch
    from test_train_fakes import FakeDataset, tiny_config, tiny_encoder_factory
    from monoforce.learn.train import train
    out = sys.argv[1]
    res = train(tiny_config(out, optim={"epochs": 2, "lr": 3e-3, "scheduler": "constant", "grad_clip": None}),
                train_dataset=FakeDataset(8), val_dataset=FakeDataset(3, seed=1),
                encoder_factory=tiny_encoder_factory)
    # test-only dump of each rank's weights (the trainer itself writes from rank 0 only)
    import monoforce.learn.train as T
    torch.save({"step": res.step, "best": res.best_val}, os.path.join(out, "..", f"rank{os.environ['RANK']}.pt"))
''')


def _torchrun():
    exe = Path(sys.executable).with_name("torchrun")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "torch.distributed.run"]


@pytest.mark.timeout(180)
def test_two_process_gloo_ddp(tmp_path):
    script = tmp_path / "ddp_train.py"
    script.write_text(SCRIPT)
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]),
               OMP_NUM_THREADS="1")
    cmd = _torchrun() + ["--nproc_per_node", "2", "--master_port", "0", "--rdzv_backend", "c10d",
                         "--rdzv_endpoint", "localhost:0", str(script), str(out)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=170)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1))
    # 8 samples, 2 ranks, batch 2 -> 2 steps per epoch per rank, 2 epochs
    assert r0["step"] == r1["step"] == 4
    # validation is all-reduced: both ranks see the same L
    assert r0["best"] == pytest.approx(r1["best"], rel=0, abs=0)
    ck = torch.load(out / "last.pt", weights_only=False)
    assert ck["world_size"] == 2 and isinstance(ck["rng"], list) and len(ck["rng"]) == 2
    with open(out / "train.csv") as f:
        assert len(f.read().strip().splitlines()) == 1 + 4  # header + one row per step, rank 0 only
