"""Trainer behaviour with tiny stand-ins: overfitting, exact resume, determinism, logs, checkpoints, configs."""
from __future__ import annotations

import csv

import pytest
import torch

from monoforce.errors import ConfigError
from monoforce.learn.config import load_config
from monoforce.learn.train import compute_losses, train
from monoforce.model import MonoForce, load_checkpoint

from test_train_fakes import FakeDataset, TinyEncoder, tiny_config, tiny_encoder_factory


def _weights(path):
    return load_checkpoint(path)["model"]


def test_overfits_a_tiny_batch(tmp_path):
    ds = FakeDataset(2)
    cfg = tiny_config(tmp_path, optim={"lr": 1e-2, "epochs": 150, "scheduler": "constant", "grad_clip": None},
                      loss={"lambda_d": 0.0})
    res = train(cfg, train_dataset=ds, val_dataset=ds, encoder_factory=tiny_encoder_factory)
    first, last = res.history[0]["L"], res.history[-1]["L"]
    assert last < first / 20, (first, last)
    assert res.best_val == pytest.approx(min(h["L"] for h in res.history))


def test_resume_equals_uninterrupted(tmp_path):
    ds, val = FakeDataset(6), FakeDataset(2, seed=1)
    over = dict(optim={"lr": 3e-3, "epochs": 3, "scheduler": "cosine", "warmup_steps": 2, "grad_clip": 1.0})
    full = train(tiny_config(tmp_path / "full", **over), train_dataset=ds, val_dataset=val,
                 encoder_factory=tiny_encoder_factory)
    # interrupted in the middle of epoch 2 (3 steps per epoch), then resumed with the same config
    part = train(tiny_config(tmp_path / "part", **over), train_dataset=ds, val_dataset=val,
                 encoder_factory=tiny_encoder_factory, stop_after_steps=4)
    assert part.stopped_early and part.step == 4
    ck = load_checkpoint(tmp_path / "part" / "last.pt")
    assert (ck["epoch"], ck["batch_in_epoch"], ck["step"]) == (1, 1, 4)
    resumed = train(tiny_config(tmp_path / "part", **over), train_dataset=ds, val_dataset=val,
                    encoder_factory=tiny_encoder_factory)
    assert resumed.step == full.step == 9
    a, b = _weights(tmp_path / "full" / "last.pt"), _weights(tmp_path / "part" / "last.pt")
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert [h["L"] for h in resumed.history] == [h["L"] for h in full.history]
    # the resumed log has each step once
    with open(tmp_path / "part" / "train.csv") as f:
        steps = [int(r["step"]) for r in csv.DictReader(f)]
    assert steps == list(range(1, 10))


def test_same_seed_same_weights_other_seed_differs(tmp_path):
    ds = FakeDataset(4)
    kw = dict(train_dataset=ds, val_dataset=None, encoder_factory=tiny_encoder_factory)
    train(tiny_config(tmp_path / "a", optim={"epochs": 1}), **kw)
    train(tiny_config(tmp_path / "b", optim={"epochs": 1}), **kw)
    train(tiny_config(tmp_path / "c", seed=1, optim={"epochs": 1}), **kw)
    a, b, c = (_weights(tmp_path / n / "last.pt") for n in "abc")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_checkpoint_contents_and_reload(tmp_path):
    ds = FakeDataset(4)
    train(tiny_config(tmp_path, optim={"epochs": 1}), train_dataset=ds, val_dataset=ds,
          encoder_factory=tiny_encoder_factory)
    ck = load_checkpoint(tmp_path / "last.pt")
    for key in ("model", "optimizer", "scheduler", "rng", "epoch", "step", "config", "robot", "grid",
                "encoder_config", "best_val"):
        assert key in ck, key
    assert ck["robot"] == "marv" and ck["grid"] == {"resolution": 0.25, "size": 16}
    assert set(ck["rng"]) >= {"python", "numpy", "torch"}
    assert (tmp_path / "best.pt").is_file() and (tmp_path / "config.yaml").is_file()
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*.tmp"))
    model = MonoForce.from_checkpoint(tmp_path / "best.pt", encoder_factory=tiny_encoder_factory)
    batch = FakeDataset.collate_fn([ds[0], ds[1]])
    maps = model.predict_terrain(batch)
    assert maps["height_terrain"].shape == (2, 16, 16)
    assert torch.all(maps["height_diff"] >= 0)


def test_init_from_fine_tunes_from_pretrained_weights(tmp_path):
    ds = FakeDataset(4)
    train(tiny_config(tmp_path / "pre", optim={"epochs": 1}), train_dataset=ds, val_dataset=None,
          encoder_factory=tiny_encoder_factory)
    pre = _weights(tmp_path / "pre" / "last.pt")
    cfg = tiny_config(tmp_path / "fine", init_from=str(tmp_path / "pre" / "last.pt"),
                      optim={"epochs": 1, "lr": 1e-12, "scheduler": "constant", "grad_clip": None})
    train(cfg, train_dataset=ds, val_dataset=None, encoder_factory=tiny_encoder_factory)
    fine = _weights(tmp_path / "fine" / "last.pt")
    assert all(torch.allclose(pre[k].float(), fine[k].float(), atol=1e-6) for k in pre)
    # a checkpoint for another grid is refused with a clear message
    cfg_bad = tiny_config(tmp_path / "bad", init_from=str(tmp_path / "pre" / "last.pt"),
                          grid={"resolution": 0.1, "size": 16})
    with pytest.raises(ConfigError, match="grid"):
        train(cfg_bad, train_dataset=ds, val_dataset=None, encoder_factory=tiny_encoder_factory)


def test_losses_ignore_unmeasured_cells_and_missing_labels():
    ds = FakeDataset(2)
    batch = FakeDataset.collate_fn([ds[0], ds[1]])
    from monoforce.learn.config import LossConfig
    from monoforce.geometry import GridSpec

    model = MonoForce(TinyEncoder(), "marv", GridSpec(0.25, 16))
    out = compute_losses(model, batch, LossConfig())
    batch2 = dict(batch)
    batch2["hm_geom"] = torch.where(batch["hm_geom_mask"], batch["hm_geom"], torch.full_like(batch["hm_geom"], float("nan")))
    out2 = compute_losses(model, batch2, LossConfig())
    assert torch.isfinite(out2["loss"]) and torch.allclose(out["L_g"], out2["L_g"])
    batch3 = dict(batch, hm_terrain=None, hm_terrain_mask=None)
    out3 = compute_losses(model, batch3, LossConfig(lambda_d=0.0))
    assert float(out3["L_t"].detach()) == 0.0


def test_config_errors_are_clear(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("optim:\n  lr: 1e-3\n  epoch: 3\n")
    with pytest.raises(ConfigError, match=r"unknown key 'optim.epoch'.*did you mean 'optim.epochs'"):
        load_config(bad)
    bad.write_text("data:\n  batch_size: two\n")
    with pytest.raises(ConfigError, match=r"'data.batch_size' must be an integer, got str 'two'"):
        load_config(bad)
    bad.write_text("device: tpu\n")
    with pytest.raises(ConfigError, match="device"):
        load_config(bad)
    bad.write_text("loss: 3\n")
    with pytest.raises(ConfigError, match="'loss' must be a mapping"):
        load_config(bad)
    bad.write_text("optim: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="neither a file nor a shipped config"):
        load_config("no_such_config")
    with pytest.raises(ConfigError, match="disagrees with data.image_size"):
        train(tiny_config(tmp_path / "x", model={"encoder": {"image_size": [64, 64]}}),
              train_dataset=FakeDataset(2), encoder_factory=tiny_encoder_factory)


def test_shipped_configs_load_and_override():
    for name in ("default", "pretrain_rigid", "finetune_vegetation"):
        cfg = load_config(name)
        assert cfg.data.train
    cfg = load_config("default", overrides=["optim.lr=1e-4", "data.batch_size=3"])
    assert cfg.optim.lr == 1e-4 and cfg.data.batch_size == 3
    assert load_config("finetune_vegetation").init_from


def test_resuming_a_finished_run_is_a_no_op(tmp_path):
    ds = FakeDataset(4)
    kw = dict(train_dataset=ds, val_dataset=ds, encoder_factory=tiny_encoder_factory)
    first = train(tiny_config(tmp_path, optim={"epochs": 1}), **kw)
    again = train(tiny_config(tmp_path, optim={"epochs": 1}), **kw)
    assert again.step == first.step and again.best_val == first.best_val
    # a different model config in the same out_dir is refused instead of silently mixing runs
    with pytest.raises(ConfigError, match="different model"):
        train(tiny_config(tmp_path, optim={"epochs": 1}, model={"robot": "husky"}), **kw)


def test_resume_reads_an_encoder_key_the_run_left_out_as_its_default():
    """A run written before an encoder option existed (the key absent from its saved config) matches a config
    that sets the option to its default, and not one that sets another value."""
    from monoforce.learn.train import _with_encoder_defaults

    saved = {"robot": "marv", "encoder": {"bev_width": 16}}
    assert _with_encoder_defaults(saved) == _with_encoder_defaults(
        {"robot": "marv", "encoder": {"bev_width": 16, "height_diff_beta": 1.0}})
    assert _with_encoder_defaults(saved) != _with_encoder_defaults(
        {"robot": "marv", "encoder": {"bev_width": 16, "height_diff_beta": 50.0}})
    assert _with_encoder_defaults(saved) != _with_encoder_defaults({"robot": "husky", "encoder": {"bev_width": 16}})


def test_a_trained_trunk_learns_at_its_own_rate_and_a_frozen_one_not_at_all(tmp_path):
    """optim.trunk_lr_scale: the ImageNet trunk's parameters in a group of their own at lr x scale; a frozen
    trunk contributes none; at scale 1 (the default) one plain list, as before the option."""
    from monoforce.learn.config import OptimConfig
    from monoforce.learn.train import _make_optimizer, _param_groups
    from monoforce.model import build_encoder
    from test_encoder_model import tiny_config as tiny_encoder_config

    enc = build_encoder(tiny_encoder_config())
    trunk = {id(p) for p in enc.cam_encoder.trunk.parameters()}
    opt = _make_optimizer(_param_groups(enc, OptimConfig(lr=1e-3, trunk_lr_scale=0.1)), OptimConfig())
    assert [g["lr"] for g in opt.param_groups] == [1e-3, pytest.approx(1e-4)]
    assert {id(p) for p in opt.param_groups[1]["params"]} == trunk
    assert not trunk & {id(p) for p in opt.param_groups[0]["params"]}
    frozen = build_encoder(tiny_encoder_config(freeze_backbone=True))
    groups = _param_groups(frozen, OptimConfig(trunk_lr_scale=0.1))
    assert len(groups) == 1 and len(groups[0]["params"]) == sum(p.requires_grad for p in frozen.parameters())
    assert isinstance(_param_groups(enc, OptimConfig()), list) and len(_make_optimizer(
        _param_groups(enc, OptimConfig()), OptimConfig()).param_groups) == 1
    with pytest.raises(ConfigError, match="trunk_lr_scale"):
        train(tiny_config(tmp_path / "x", optim={"trunk_lr_scale": 0.0}), train_dataset=FakeDataset(2),
              encoder_factory=tiny_encoder_factory)
