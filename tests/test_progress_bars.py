"""Progress bars say what the run will really do: the training bar counts the epochs a step budget allows
(not cfg.optim.epochs), and `monoforce evaluate` shows one over the samples."""
from __future__ import annotations

import contextlib
import io

from monoforce.learn.train import train

from test_train_fakes import FakeDataset, tiny_config, tiny_encoder_factory


def _train_bars(tmp_path, **optim):
    cfg = tiny_config(tmp_path, optim={"lr": 1e-3, "scheduler": "constant", "grad_clip": None, **optim},
                      log={"progress": True, "every_steps": 1})
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        res = train(cfg, train_dataset=FakeDataset(6), val_dataset=FakeDataset(2, seed=1),
                    encoder_factory=tiny_encoder_factory)
    return res, err.getvalue()


def test_training_bar_shows_the_epochs_the_step_budget_allows(tmp_path):
    # 3 steps per epoch, 1000 epochs configured, but a budget of 5 steps: 2 epochs, the second of 2 steps
    res, text = _train_bars(tmp_path, epochs=1000, max_steps=5)
    assert res.step == 5
    assert "epoch 1/2, step budget 5" in text and "epoch 2/2, step budget 5" in text
    assert "/1000" not in text
    assert "2/2 [" in text  # the last epoch's bar ends full at the budget, not at 2/3


def test_training_bar_without_a_budget_counts_the_configured_epochs(tmp_path):
    res, text = _train_bars(tmp_path / "b", epochs=2)
    assert res.step == 6
    assert "epoch 2/2" in text and "budget" not in text


def test_evaluate_shows_a_bar_over_the_samples(tmp_path):
    from click.testing import CliRunner

    from monoforce.cli import main
    from monoforce.data.testing import write_toy_sequence
    from tiny_model import tiny_checkpoint

    seq = write_toy_sequence(tmp_path / "seq", frames=3, pose_frames=40)
    ckpt = tiny_checkpoint(seq, tmp_path / "tiny.pt")
    res = CliRunner().invoke(main, ["evaluate", "--rigid", str(seq), "--model", str(ckpt), "--horizon", "1.0",
                                    "--no-figures", "--out", str(tmp_path / "ev")])
    assert res.exit_code == 0, res.output + res.stderr
    assert "evaluate: 100%" in res.stderr and "sample" in res.stderr, res.stderr
