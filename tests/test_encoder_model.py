"""TerrainEncoder: bounds, pretrained trunk, any number of cameras, gradients, dtype, checkpoints."""
import math

import pytest
import torch

from monoforce.model import build_encoder  # fills in the physics' property ranges

from monoforce.encoder import (
    OUTPUT_KEYS,
    EfficientNetLite0Trunk,
    EncoderConfig,
    TerrainEncoder,
    augment_images,
    efficientnet_lite0_weights_path,
)
from monoforce.encoder.splat import splat_geometry
from monoforce.errors import ConfigError, ShapeError

from test_encoder_splat import rig


def tiny_config(**kw):
    base = dict(image_size=(64, 96), pretrained=False, feature_channels=6, fuse_channels=8, depth_min=1.0,
                depth_max=6.0, depth_step=0.5, grid_resolution=0.2, grid_size=32, bev_width=4, head_width=4,
                drop_connect_rate=0.0)
    base.update(kw)
    return EncoderConfig(**base)


def inputs(n_cams, B=2, dtype=torch.float32, seed=0, size=(64, 96)):
    g = torch.Generator().manual_seed(seed)
    h, w = size
    K = torch.tensor([[60.0, 0, (w - 1) / 2], [0, 60.0, (h - 1) / 2], [0, 0, 1]], dtype=dtype).expand(B, n_cams, 3, 3)
    dist = torch.tensor([-0.2, 0.05, 0.0, 0.0, 0.0], dtype=dtype).expand(B, n_cams, 5)
    T = rig(n_cams, height=1.0, dtype=dtype, pitch_down=0.25).expand(B, n_cams, 4, 4)
    images = torch.rand(B, n_cams, 3, h, w, generator=g, dtype=dtype)
    return images, K, dist, T


def assert_rebuilt_from_checkpoint(model, expected, *inputs):
    """``model``'s checkpoint rebuilds a model whose outputs on ``inputs`` equal ``expected``; -> the rebuilt one."""
    again = TerrainEncoder.from_checkpoint(model.checkpoint()).eval()
    with torch.no_grad():
        got = again(*inputs)
    for k in OUTPUT_KEYS:
        assert torch.equal(expected[k], got[k]), k
    return again


def check_outputs(out, model, B, S):
    assert set(OUTPUT_KEYS) <= set(out)
    for k in OUTPUT_KEYS:
        assert out[k].shape == (B, S, S), k
        assert torch.isfinite(out[k]).all(), k
    assert (out["height_diff"] >= 0).all()
    torch.testing.assert_close(out["height_terrain"], out["height_geom"] - out["height_diff"])
    for name in ("stiffness", "damping", "friction"):
        lo, hi = model.property_ranges[name]
        assert (out[name] >= lo).all() and (out[name] <= hi).all(), name
        assert (out[name] > 0).all(), name


@pytest.mark.parametrize("n_cams", [1, 4])
def test_any_number_of_cameras(n_cams):
    torch.manual_seed(0)
    model = build_encoder(tiny_config()).eval()
    images, K, dist, T = inputs(n_cams)
    with torch.no_grad():
        out = model(images, K, dist, T, return_aux=True)
    check_outputs(out, model, 2, 32)
    assert out["depth"].shape == (2, n_cams, model.config.num_depth_bins, 4, 6)
    torch.testing.assert_close(out["depth"].sum(2), torch.ones(2, n_cams, 4, 6))
    # the cameras see the ground around the robot: some BEV cells receive depth mass
    assert (out["bev_mass"] > 0).sum() > 10


def test_cameras_see_their_own_side():
    """One forward camera fills cells ahead (+x) of the robot only; four cameras cover all sides."""
    model = build_encoder(tiny_config()).eval()
    for n_cams in (1, 4):
        images, K, dist, T = inputs(n_cams, B=1)
        with torch.no_grad():
            mass = model(images, K, dist, T, return_aux=True)["bev_mass"][0, 0]
        x, y = model.grid.meshgrid()
        hit = mass > 0
        if n_cams == 1:
            assert bool((x[hit] > 0).all())
        else:
            assert bool((x[hit] < 0).any() and (y[hit] > 0).any() and (y[hit] < 0).any())


def test_outputs_respect_bounds_even_when_saturated():
    model = build_encoder(tiny_config()).eval()
    images, K, dist, T = inputs(2)
    for bias in (-80.0, 80.0):
        with torch.no_grad():
            model.heads.terrain.out.bias.fill_(bias)
            model.heads.geom.out.bias.fill_(bias)
            out = model(images, K, dist, T)
        check_outputs(out, model, 2, 32)


def test_property_ranges_come_from_physics_or_config():
    model = build_encoder(tiny_config())
    try:
        from monoforce.physics.terrain import PROPERTY_RANGES
    except ImportError:
        PROPERTY_RANGES = None
    if PROPERTY_RANGES is not None:
        for k in ("stiffness", "damping", "friction"):
            assert model.property_ranges[k] == tuple(float(v) for v in PROPERTY_RANGES[k])
    custom = {"stiffness": (50.0, 500.0), "damping": (1.0, 9.0), "friction": (0.2, 0.9)}
    model = build_encoder(tiny_config(property_ranges=custom)).eval()
    assert model.property_ranges == custom
    images, K, dist, T = inputs(1, B=1)
    with torch.no_grad():
        check_outputs(model(images, K, dist, T), model, 1, 32)
    with pytest.raises(ConfigError, match="property_ranges"):
        tiny_config(property_ranges={"stiffness": (5.0, 1.0), "damping": (1.0, 2.0), "friction": (0.1, 1.0)})


def test_pretrained_trunk_loads_offline_and_differs_from_random_init():
    state = torch.load(efficientnet_lite0_weights_path(), map_location="cpu", weights_only=True)
    pre = EfficientNetLite0Trunk(pretrained=True)
    torch.manual_seed(0)
    rnd = EfficientNetLite0Trunk(pretrained=False)
    torch.testing.assert_close(pre.conv_stem.weight, state["_conv_stem.weight"])
    torch.testing.assert_close(pre.blocks[5]._project_conv.weight, state["_blocks.5._project_conv.weight"])
    assert not torch.allclose(rnd.conv_stem.weight, pre.conv_stem.weight)
    assert not torch.allclose(rnd.bn0.running_mean, pre.bn0.running_mean)
    f16, f32 = pre.eval()(torch.rand(1, 3, 64, 96))
    assert f16.shape == (1, 112, 4, 6) and f32.shape == (1, 320, 2, 3)
    # the default config uses it
    assert EncoderConfig().pretrained


def test_gradients_reach_the_backbone():
    torch.manual_seed(0)
    model = build_encoder(tiny_config()).train()
    images, K, dist, T = inputs(2)
    out = model(images, K, dist, T)
    loss = (out["height_terrain"] ** 2).mean() + out["stiffness"].mean() * 1e-3 + out["friction"].mean()
    loss.backward()
    g_stem = model.cam_encoder.trunk.conv_stem.weight.grad
    g_depth = model.cam_encoder.depthnet.weight.grad
    assert g_stem is not None and g_stem.abs().sum() > 0
    D = model.config.num_depth_bins
    assert g_depth[:D].abs().sum() > 0  # the depth logits are trained through the splat
    assert g_depth[D:].abs().sum() > 0  # and the features


def test_freeze_backbone():
    model = build_encoder(tiny_config(freeze_backbone=True))
    assert not any(p.requires_grad for p in model.cam_encoder.trunk.parameters())
    assert all(p.requires_grad for p in model.bev.parameters())


def test_float64_and_device_agnostic():
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        torch.manual_seed(0)
        model = build_encoder(tiny_config()).to(device=device, dtype=torch.float64).eval()
        images, K, dist, T = (t.to(device) for t in inputs(1, B=1, dtype=torch.float64))
        with torch.no_grad():
            out = model(images, K, dist, T)
        for k in OUTPUT_KEYS:
            assert out[k].dtype == torch.float64 and out[k].device.type == device
        check_outputs({k: v.cpu() for k, v in out.items()}, model, 1, 32)


def test_augmented_inputs_end_to_end():
    """Full-size images through augment_images -> encoder (the training path)."""
    model = build_encoder(tiny_config()).eval()
    _, K, dist, T = inputs(2, B=1)
    big = torch.rand(1, 2, 3, 120, 192)
    K = K.clone()
    K[..., 0, 2], K[..., 1, 2] = 95.5, 59.5
    imgs, post_rot, post_tran = augment_images(big, (64, 96), train=True, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        out = model(imgs, K, dist, T, post_rot, post_tran)
    check_outputs(out, model, 1, 32)


def test_bad_inputs_raise_named_errors():
    model = build_encoder(tiny_config())
    images, K, dist, T = inputs(2)
    with pytest.raises(ShapeError, match="images"):
        model(images[:, :, :, :32], K, dist, T)
    with pytest.raises(ShapeError, match="cam_to_map"):
        model(images, K, dist, T[:, :1])
    with pytest.raises(ShapeError, match="distortion"):
        model(images, K, dist[..., :4], T)
    with pytest.raises(ConfigError, match="image_size"):
        EncoderConfig(image_size=(100, 96))


def test_checkpoint_round_trip(tmp_path):
    from monoforce.utils.io import atomic_save_torch

    torch.manual_seed(0)
    model = build_encoder(tiny_config(z_bins=2)).eval()
    path = tmp_path / "enc.pt"
    atomic_save_torch(model.checkpoint(), path)
    again = TerrainEncoder.from_checkpoint(str(path)).eval()
    assert again.config.z_bins == 2 and again.property_ranges == model.property_ranges
    images, K, dist, T = inputs(2)
    with torch.no_grad():
        a, b = model(images, K, dist, T), again(images, K, dist, T)
    for k in OUTPUT_KEYS:
        torch.testing.assert_close(a[k], b[k])
    # config dicts round-trip (what trainer checkpoints store)
    cfg = EncoderConfig.from_dict(model.config.to_dict())
    assert cfg == model.config
    with pytest.raises(ConfigError, match="unknown"):
        EncoderConfig.from_dict({"bogus": 1})


def test_default_model_is_small():
    cfg = EncoderConfig(pretrained=False)
    model = build_encoder(cfg)
    n = sum(p.numel() for p in model.parameters())
    assert n < 8e6  # ~4.7 M parameters, ~19 MB float32 checkpoint
    assert cfg.grid.resolution == 0.1 and cfg.grid.size == 128


def test_channels_last_gives_the_same_result():
    torch.manual_seed(0)
    a = build_encoder(tiny_config(channels_last=True)).eval()
    b = build_encoder(tiny_config(channels_last=False)).eval()
    b.load_state_dict(a.state_dict())
    images, K, dist, T = inputs(2)
    with torch.no_grad():
        oa, ob = a(images, K, dist, T), b(images, K, dist, T)
    for k in OUTPUT_KEYS:
        torch.testing.assert_close(oa[k], ob[k], rtol=1e-4, atol=1e-4)


def test_fused_for_inference_equals_eval_model():
    torch.manual_seed(0)
    model = build_encoder(tiny_config()).train()
    images, K, dist, T = inputs(2)
    with torch.no_grad():
        model(images, K, dist, T)  # move the BN running statistics away from their init
    model.eval()
    fused = model.fused_for_inference()
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())  # original untouched
    with torch.no_grad():
        a, b = model(images, K, dist, T), fused(images, K, dist, T)
    for k in OUTPUT_KEYS:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-4)


def test_flat_start_outputs_flat_ground_and_still_learns():
    """zero_init_heads + height_init: an untrained encoder predicts exactly the flat-ground baseline
    (H_g = height_init, H_d = height_diff_init, firm-ground properties everywhere), and one optimiser
    step moves it off that start (the zeroed weights receive gradients)."""
    model = build_encoder(tiny_config(height_init=-0.09, zero_init_heads=True, height_diff_init=0.02)).eval()
    images, K, dist, T = inputs(2)
    out = model(images, K, dist, T)
    assert torch.allclose(out["height_geom"], torch.full_like(out["height_geom"], -0.09), atol=1e-7)
    assert torch.allclose(out["height_diff"], torch.full_like(out["height_diff"], 0.02), atol=1e-6)
    from monoforce.physics import terrain as pt
    for name, value in (("stiffness", pt.DEFAULT_STIFFNESS), ("damping", pt.DEFAULT_DAMPING),
                        ("friction", pt.DEFAULT_FRICTION)):
        assert torch.allclose(out[name], torch.full_like(out[name], float(value)), rtol=2e-3), name
    model.train()
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    target = torch.linspace(-0.5, 0.5, 32).view(1, 32, 1).expand(2, 32, 32)
    losses = []
    for _ in range(5):
        loss = ((model(images, K, dist, T)["height_geom"] - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        assert model.heads.geom.out.weight.grad.abs().sum() > 0
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0]
    after = model.eval()(images, K, dist, T)["height_geom"]
    assert after.std() > 1e-6  # no longer a plane



@pytest.mark.parametrize("beta", [1.0, 50.0])
def test_height_diff_starts_at_its_init_with_the_slope_its_sharpness_gives(beta):
    """H_d = softplus(beta x) / beta: an untrained zero-init head outputs height_diff_init for any beta,
    and the slope of H_d in its logit there is 1 - exp(-beta height_diff_init) (the plain softplus: about
    height_diff_init itself, so a small H_d barely learns)."""
    v = 0.01
    model = build_encoder(tiny_config(zero_init_heads=True, height_diff_init=v, height_diff_beta=beta)).eval()
    images, K, dist, T = inputs(1)
    out = model(images, K, dist, T)
    assert torch.allclose(out["height_diff"], torch.full_like(out["height_diff"], v), atol=1e-6)
    out["height_diff"].mean().backward()
    slope = float(model.heads.terrain.out.bias.grad[0])  # d mean(H_d) / d logit bias
    assert slope == pytest.approx(1.0 - math.exp(-beta * v), rel=1e-3)


def test_height_diff_beta_one_is_the_plain_softplus_and_bad_values_are_refused():
    torch.manual_seed(0)
    a = build_encoder(tiny_config()).eval()
    torch.manual_seed(0)
    b = build_encoder(tiny_config(height_diff_beta=1.0)).eval()
    images, K, dist, T = inputs(1)
    ha, hb = a(images, K, dist, T)["height_diff"], b(images, K, dist, T)["height_diff"]
    assert torch.equal(ha, hb)
    for bad in (0.0, -1.0, float("nan"), float("inf"), "steep"):
        with pytest.raises(ConfigError, match="height_diff_beta"):
            tiny_config(height_diff_beta=bad)

def test_trainer_starts_the_height_head_at_the_robots_ground_level():
    from monoforce.learn.config import config_from_dict
    from monoforce.learn.train import build_model
    from monoforce.physics import Robot

    enc = {"pretrained": False, "fuse_channels": 8, "feature_channels": 6, "bev_width": 4, "head_width": 4}
    for robot in ("marv", "husky"):
        cfg = config_from_dict({"model": {"robot": robot, "encoder": enc}, "data": {"image_size": [64, 96]},
                                "grid": {"resolution": 0.2, "size": 32}})
        model = build_model(cfg)
        ground = float(Robot.preset(robot).points[:, 2].min())
        assert model.encoder_config["height_init"] == pytest.approx(ground)
        assert float(model.encoder.heads.geom.out.bias.detach()) == pytest.approx(ground)
    cfg = config_from_dict({"model": {"encoder": {**enc, "height_init": 0.0}}, "data": {"image_size": [64, 96]},
                            "grid": {"resolution": 0.2, "size": 32}})
    assert float(build_model(cfg).encoder.heads.geom.out.bias.detach()) == 0.0  # an explicit value wins


def test_lift_upsample_fills_more_bev_cells_and_keeps_paths_equal():
    """lift_upsample = u: u x u more rays through the same distributions; the index and the LSS cumsum
    splat agree, L_depth's depth stays at the feature cells, and a bad factor is a ConfigError."""
    images, K, dist, T = inputs(2)
    base = build_encoder(tiny_config()).eval()
    up = build_encoder(tiny_config(lift_upsample=4)).eval()
    up.load_state_dict(base.state_dict())
    with torch.no_grad():
        a = base(images, K, dist, T, return_aux=True)
        b = up(images, K, dist, T, return_aux=True)
        c = up(images, K, dist, T, return_aux=True, splat_method="cumsum")
    covered = lambda out: int((out["bev_mass"].sum(1) > 1e-6).sum())  # noqa: E731
    assert covered(b) > 2 * covered(a)
    # same total depth mass per ray (interpolated distributions sum to 1), u^2 as many rays
    assert b["bev_mass"].sum() > 8 * a["bev_mass"].sum()
    assert b["depth"].shape == a["depth"].shape  # the feature cells' distributions
    for k in OUTPUT_KEYS:
        assert torch.allclose(b[k], c[k], atol=1e-5), k
    with pytest.raises(ConfigError, match="lift_upsample"):
        tiny_config(lift_upsample=3)


def test_stride_8_predicts_a_depth_distribution_per_8_pixels():
    """feature_stride = 8: the trunk's stride-8 map is fused in, so there are 4x the depth distributions
    (and rays) of stride 16 over the same image; the cached-trunk path equals the image path, a
    checkpoint rebuilds the extra fusion block, and bad strides or mismatched features are named errors."""
    images, K, dist, T = inputs(2)
    s16 = build_encoder(tiny_config(freeze_backbone=True)).eval()
    s8 = build_encoder(tiny_config(feature_stride=8, freeze_backbone=True)).eval()
    with torch.no_grad():
        a = s16(images, K, dist, T, return_aux=True)
        b = s8(images, K, dist, T, return_aux=True)
        maps = s8.trunk_features(images)
        c = s8(None, K, dist, T, trunk_features=maps, return_aux=True)
    assert a["depth"].shape[-2:] == (4, 6) and b["depth"].shape[-2:] == (8, 12)
    assert [tuple(f.shape[2:]) for f in maps] == [(40, 8, 12), (112, 4, 6), (320, 2, 3)]
    # the stride-16 and stride-32 maps are the same trunk's: stride 8 only adds a map
    for f, g in zip(maps[1:], s16.trunk_features(images)):
        assert f.shape == g.shape
    assert s8.frustum_points(K, dist, T).shape[3:5] == (8, 12)
    assert b["bev_mass"].sum() > 3.5 * a["bev_mass"].sum()  # one unit of depth mass per ray, 4x the rays
    for k in OUTPUT_KEYS:
        assert torch.equal(b[k], c[k]), k
    check_outputs(b, s8, 2, 32)
    assert_rebuilt_from_checkpoint(s8, b, images, K, dist, T)
    with pytest.raises(ConfigError, match="feature_stride"):
        tiny_config(feature_stride=4)
    with pytest.raises(ConfigError, match="lift_upsample"):
        tiny_config(feature_stride=8, lift_upsample=16)
    with pytest.raises(ShapeError, match="feature_stride 8"):
        s8(None, K, dist, T, trunk_features=s16.trunk_features(images))
    with pytest.raises(ShapeError, match=r"trunk_features\[0\]"):
        s8(None, K, dist, T, trunk_features=(maps[1], maps[1], maps[2]))


def test_a_coarser_bev_grid_splats_the_same_mass_and_predicts_on_the_physics_grid():
    """bev_stride = 2: the splat on 2x2-cell blocks holds exactly the mass of the fine splat's blocks (same rays,
    same depths), the index and cumsum paths agree, the outputs stay on the physics grid, the checkpoint keeps the
    stride, and a stride that does not divide the grid is a named error."""
    images, K, dist, T = inputs(2)
    fine = build_encoder(tiny_config()).eval()
    coarse = build_encoder(tiny_config(bev_stride=2)).eval()
    assert coarse.bev_grid.size == 16 and coarse.bev_grid.resolution == pytest.approx(0.4)
    assert coarse.bev_grid.half_length == pytest.approx(fine.grid.half_length)
    with torch.no_grad():
        a = fine(images, K, dist, T, return_aux=True)
        b = coarse(images, K, dist, T, return_aux=True)
        c = coarse(images, K, dist, T, return_aux=True, splat_method="cumsum")
    assert b["bev_mass"].shape == (2, 1, 16, 16)
    blocks = a["bev_mass"].reshape(2, 1, 16, 2, 16, 2).sum((-1, -3))
    # the two encoders' depth heads differ (separately initialised): splat the fine model's depth distributions
    # with the coarse model's index
    with torch.no_grad():
        depth, _ = fine.encode_images(images)
        g_coarse = splat_geometry(depth, coarse.build_splat_index(K, dist, T))
    torch.testing.assert_close(g_coarse[:, :, 0], blocks, rtol=1e-5, atol=1e-5)
    assert float(blocks.sum()) > 10.0  # rays land on the map
    for k in OUTPUT_KEYS:
        torch.testing.assert_close(b[k], c[k], rtol=1e-4, atol=1e-4)
    check_outputs(b, coarse, 2, 32)
    assert assert_rebuilt_from_checkpoint(coarse, b, images, K, dist, T).config.bev_stride == 2
    with pytest.raises(ConfigError, match="bev_stride"):
        tiny_config(bev_stride=3)
    with pytest.raises(ConfigError, match="bev_stride"):
        tiny_config(bev_stride=4, grid_size=24)
