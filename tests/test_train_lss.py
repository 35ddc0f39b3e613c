"""Training with the real pieces: LSS encoder (tiny), MonoforceDataset on a toy sequence, the physics."""
from __future__ import annotations

import math

import pytest
import torch
import yaml
from click.testing import CliRunner

from monoforce.data import MonoforceDataset, collate_samples
from monoforce.data.testing import write_toy_sequence
from monoforce.learn.config import config_from_dict
from monoforce.learn.train import build_model, compute_losses, prepare_images


GRID = {"resolution": 0.2, "size": 32}
IMAGE = [32, 64]
TINY_ENCODER = {"pretrained": False, "fuse_channels": 16, "feature_channels": 8, "bev_width": 8, "head_width": 8,
                "depth_step": 1.0, "drop_connect_rate": 0.0}


@pytest.fixture(scope="module")
def toy_seqs(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    return [write_toy_sequence(root / f"seq{i}", frames=3, pose_frames=30, seed=i) for i in range(2)]


def _cfg(**over):
    d = {"seed": 0, "device": "cpu", "grid": GRID, "data": {"train": ["unused"], "image_size": IMAGE, "horizon": 2.0},
         "model": {"encoder": TINY_ENCODER}, "loss": {"traj_weight": 1.0, "traj_chunk": 0.2, "traj_max_chunks": 1}}
    d.update(over)
    return config_from_dict(d)


def test_trajectory_loss_gradient_reaches_the_first_backbone_layer(toy_seqs):
    torch.manual_seed(0)
    cfg = _cfg()
    model = build_model(cfg)
    ds = MonoforceDataset([str(toy_seqs[0])], horizon=2.0, grid=cfg.grid.spec(), image_size=IMAGE)
    batch = prepare_images(model, collate_samples([ds[0]]), train=False, generator=None)
    out = compute_losses(model, batch, cfg.loss)
    assert out["traj_chunks"] == 1 and float(out["L_tau"].detach()) > 0
    model.encoder.zero_grad()
    out["L_tau"].backward()  # the physics loss alone
    stem = model.encoder.cam_encoder.trunk.conv_stem.weight.grad
    assert stem is not None and torch.isfinite(stem).all() and float(stem.abs().sum()) > 0
    # and the terrain heads that only the physics sees (stiffness/damping/friction) get gradient too
    grads = [p.grad for n, p in model.encoder.heads.named_parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_monoforce_train_cli_on_sequences_from_disk(toy_seqs, tmp_path):
    from monoforce.cli import main

    cfg = {"seed": 0, "device": "cpu", "out_dir": str(tmp_path / "run"), "grid": GRID,
           "data": {"train": [str(toy_seqs[0].parent)], "val_fraction": 0.5, "image_size": IMAGE, "batch_size": 2,
                    "horizon": 2.0},
           "model": {"encoder": TINY_ENCODER}, "optim": {"epochs": 1}, "log": {"progress": False}}
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    res = CliRunner().invoke(main, ["train", str(path)])
    assert res.exit_code == 0, res.output + repr(res.exception)
    assert "best validation L" in res.output
    assert (tmp_path / "run" / "best.pt").is_file()
    from monoforce.model import MonoForce

    model = MonoForce.from_checkpoint(tmp_path / "run" / "best.pt")
    assert model.grid.size == 32 and model.robot_name == "marv" and model.image_size == tuple(IMAGE)
    # unknown keys fail with the key named, through the CLI too
    path.write_text(yaml.safe_dump({**cfg, "optim": {"epochz": 1}}))
    res = CliRunner().invoke(main, ["train", str(path)])
    assert res.exit_code != 0 and "optim.epochz" in res.output


def _losses_with(toy_seqs, loss: dict):
    """compute_losses of an untrained model on two toy samples with ``loss`` settings and with the defaults."""
    torch.manual_seed(0)
    cfg = _cfg(loss=loss)
    model = build_model(cfg).eval()
    ds = MonoforceDataset([str(toy_seqs[0])], horizon=2.0, grid=cfg.grid.spec(), image_size=IMAGE)
    batch = prepare_images(model, collate_samples([ds[0], ds[1]]), train=False, generator=None)
    with torch.no_grad():
        return compute_losses(model, batch, cfg.loss), compute_losses(model, batch, _cfg(loss={}).loss)


def test_footprint_loss_enters_the_optimised_loss(toy_seqs):
    out, base = _losses_with(toy_seqs, {"footprint_weight": 2.0})
    assert float(out["L_f"]) > 0 and "L_f" not in base
    assert float(out["loss"] - base["loss"]) == pytest.approx(2.0 * float(out["L_f"]), rel=1e-5)
    assert float(out["L"]) == pytest.approx(float(base["L"]))  # model selection stays L_t + λ_g L_g


def test_smoothness_prior_enters_the_optimised_loss_but_not_model_selection(toy_seqs):
    out, base = _losses_with(toy_seqs, {"smooth_weight": 0.5})
    assert float(out["L_s"]) > 0 and "L_s" not in base
    assert float(out["loss"] - base["loss"]) == pytest.approx(0.5 * float(out["L_s"]), rel=1e-4)
    assert float(out["L"]) == pytest.approx(float(base["L"]))


def test_lidar_depth_loss_supervises_the_depth_distributions(toy_seqs):
    torch.manual_seed(0)
    cfg = _cfg(loss={"depth_weight": 1.0})
    model = build_model(cfg).eval()
    ds = MonoforceDataset([str(toy_seqs[0])], horizon=2.0, grid=cfg.grid.spec(), image_size=IMAGE)
    batch = prepare_images(model, collate_samples([ds[0], ds[1]]), train=False, generator=None)
    out = compute_losses(model, batch, cfg.loss)
    base = compute_losses(model, batch, _cfg(loss={}).loss)
    D = model.encoder.config.num_depth_bins
    assert "L_depth" in out and "L_depth" not in base
    assert 0.5 * math.log(D) < float(out["L_depth"].detach()) < 2 * math.log(D)  # untrained: about uniform
    assert float((out["loss"] - base["loss"]).detach()) == pytest.approx(float(out["L_depth"].detach()), rel=1e-4)
    model.zero_grad()
    out["L_depth"].backward()
    g = model.encoder.cam_encoder.depthnet.weight.grad
    assert g is not None and float(g.abs().sum()) > 0
    assert model.encoder.bev.parameters().__next__().grad is None  # only the camera side learns from it
