"""The frozen-trunk feature cache: same losses and gradients as the full forward, the trunk runs once
per image and augmentation, and cached training equals uncached training."""
from __future__ import annotations

import pytest
import torch

from monoforce.model import build_encoder  # fills in the physics' property ranges

from monoforce.data import MonoforceDataset, collate_samples
from monoforce.data.testing import write_toy_sequence
from monoforce.errors import ConfigError
from monoforce.learn.config import config_from_dict
from monoforce.learn.feature_cache import TrunkFeatureCache
from monoforce.learn.train import build_model, compute_losses, train

GRID = {"resolution": 0.2, "size": 32}
IMAGE = [32, 64]
FROZEN = {"pretrained": False, "fuse_channels": 16, "feature_channels": 8, "bev_width": 8, "head_width": 8,
          "depth_step": 1.0, "drop_connect_rate": 0.2, "freeze_backbone": True}


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def toy_seqs(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    return [write_toy_sequence(root / f"seq{i}", frames=4, pose_frames=30, seed=i) for i in range(2)]


def _cfg(encoder=None, **data):
    return config_from_dict({"seed": 0, "device": "cpu", "grid": GRID,
                             "data": {"train": ["unused"], "image_size": IMAGE, "horizon": 2.0, **data},
                             "model": {"encoder": {**FROZEN, **(encoder or {})}}})


def _batch(seqs, cfg, n=3):
    ds = MonoforceDataset([str(s) for s in seqs], horizon=2.0, grid=cfg.grid.spec(), image_size=IMAGE)
    return collate_samples([ds[i] for i in range(n)])


def _grads(model):
    return {n: p.grad.clone() for n, p in model.encoder.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("feature_stride", [16, 8])
def test_cached_and_uncached_forward_give_the_same_loss_and_gradients(toy_seqs, feature_stride):
    torch.manual_seed(0)
    cfg = _cfg(encoder={"feature_stride": feature_stride})
    model = build_model(cfg).train()
    assert not model.encoder.cam_encoder.trunk.training  # a frozen trunk stays in eval mode (BN stats, no drop)
    batch = _batch(toy_seqs, cfg)
    cache = TrunkFeatureCache(variants=3, seed=0)
    for step in (0, 1):
        cached, extra = cache.prepare(model, batch, step=step, train=True)
        full = cache.augment_batch(model, batch, step=step, train=True)
        assert torch.equal(cached["post_rot"], full["post_rot"])
        assert not torch.allclose(full["post_rot"][0], torch.eye(3).expand_as(full["post_rot"][0]))  # augmented
        model.zero_grad()
        a = compute_losses(model, cached, cfg.loss, encoder_kwargs=extra)
        a["loss"].backward()
        ga = _grads(model)
        model.zero_grad()
        b = compute_losses(model, full, cfg.loss)
        b["loss"].backward()
        gb = _grads(model)
        for k in ("loss", "L_t", "L_g"):
            assert torch.allclose(a[k], b[k], rtol=1e-6, atol=1e-9), (k, a[k], b[k])
        assert ga.keys() == gb.keys() and not any("trunk" in n for n in ga)  # the trunk gets no gradient
        for n in ga:
            assert torch.allclose(ga[n], gb[n], rtol=1e-4, atol=1e-7), n
    # validation entries: the eval transform
    cached, extra = cache.prepare(model, batch, train=False)
    full = cache.augment_batch(model, batch, train=False)
    with torch.no_grad():
        a = compute_losses(model, cached, cfg.loss, encoder_kwargs=extra)["L"]
        b = compute_losses(model, full, cfg.loss)["L"]
    assert torch.allclose(a, b, rtol=1e-6)


def test_the_trunk_runs_once_per_image_and_variant(toy_seqs):
    cfg = _cfg()
    model = build_model(cfg).train()
    calls = []
    model.encoder.cam_encoder.trunk.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    batch = _batch(toy_seqs, cfg)
    cache = TrunkFeatureCache(variants=2, seed=0)
    used = set()
    for step in range(12):
        cache.prepare(model, batch, step=step, train=True)
        used |= {(b, cache.variant_for(step, 0, b)) for b in range(3)}
    assert len(calls) == len(used) == len(cache) == cache.misses  # one trunk call per (sample, variant)
    assert len(used) == 6 and cache.hits == 12 * 3 - 6
    assert cache.variant_for(5, 0, 1) == TrunkFeatureCache(variants=2, seed=0).variant_for(5, 0, 1)  # reproducible
    # without augmentation: one entry per image
    plain = TrunkFeatureCache(variants=2, seed=0, augment=False)
    for step in range(3):
        plain.prepare(model, batch, step=step, train=True)
    assert len(plain) == 3 and plain.hits == 6


def test_cached_training_equals_uncached_training(toy_seqs, tmp_path):
    def run(cache_on, out):
        conf = {"seed": 0, "device": "cpu", "out_dir": str(tmp_path / out), "grid": GRID,
                "data": {"train": [str(toy_seqs[0].parent)], "val_fraction": 0.5, "image_size": IMAGE,
                         "batch_size": 2, "horizon": 2.0, "augment": False, "feature_cache": cache_on},
                "model": {"encoder": FROZEN}, "optim": {"epochs": 2, "scheduler": "constant"},
                "log": {"progress": False, "every_steps": 1}}
        res = train(conf)
        return res, torch.load(tmp_path / out / "last.pt", weights_only=False)["model"]

    res_a, wa = run(False, "plain")
    res_b, wb = run(True, "cached")
    assert res_a.step == res_b.step == 4
    assert [h["L"] for h in res_a.history] == pytest.approx([h["L"] for h in res_b.history], rel=1e-5)
    for k in wa:
        if wa[k].is_floating_point():
            assert torch.allclose(wa[k], wb[k], rtol=1e-4, atol=1e-6), k


def test_feature_cache_needs_a_frozen_trunk():
    with pytest.raises(ConfigError, match="freeze_backbone"):
        config_from_dict({"data": {"train": ["x"], "feature_cache": True}, "model": {"encoder": {}}})
    with pytest.raises(ConfigError, match="augment_variants"):
        config_from_dict({"data": {"train": ["x"], "augment_variants": 0}})
    model = build_model(config_from_dict({"seed": 0, "device": "cpu", "grid": GRID,
                                          "data": {"train": ["x"], "image_size": IMAGE},
                                          "model": {"encoder": {**FROZEN, "freeze_backbone": False}}}))
    with pytest.raises(ConfigError, match="frozen trunk"):
        TrunkFeatureCache().prepare(model, {"images": torch.zeros(1, 1, 3, *IMAGE)})


def test_concatenated_per_sample_splat_indices_equal_the_batch_index():
    from monoforce.encoder import EncoderConfig, concat_splat_indices

    enc = build_encoder(EncoderConfig(pretrained=False, image_size=(32, 64), grid_resolution=0.2, grid_size=32,
                                       depth_step=1.0))
    g = torch.Generator().manual_seed(0)
    B, N = 3, 2
    K = torch.tensor([[40.0, 0, 32], [0, 40.0, 16], [0, 0, 1]]).expand(B, N, 3, 3)
    cam_to_map = torch.eye(4).repeat(B, N, 1, 1)
    cam_to_map[..., :3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # optical -> x forward
    cam_to_map[..., :3, 3] = torch.randn(B, N, 3, generator=g) * 0.3 + torch.tensor([0, 0, 1.0])
    whole = enc.build_splat_index(K, None, cam_to_map)
    parts = concat_splat_indices([enc.build_splat_index(K[b:b + 1], None, cam_to_map[b:b + 1]) for b in range(B)])
    assert whole.num_points > 100
    for f in ("point_index", "pixel_index", "voxel_index", "point_z"):
        assert torch.equal(getattr(whole, f), getattr(parts, f)), f
    assert parts.batch == B


def test_successive_trainings_share_the_features_of_one_frozen_trunk(toy_seqs):
    from monoforce.learn.feature_cache import clear_shared_caches, shared_cache

    clear_shared_caches()
    cfg = _cfg()
    torch.manual_seed(0)
    a = build_model(cfg)
    b = build_model(cfg)
    b.encoder.cam_encoder.trunk.load_state_dict(a.encoder.cam_encoder.trunk.state_dict())
    assert not torch.equal(next(a.encoder.bev.parameters()), next(b.encoder.bev.parameters()))
    assert shared_cache(a) is shared_cache(b)  # same trunk weights: one cache (the rest differs)
    torch.manual_seed(1)
    c = build_model(cfg)  # another random trunk
    assert shared_cache(c) is not shared_cache(a)
    assert shared_cache(a, variants=2) is not shared_cache(a)
    clear_shared_caches()
