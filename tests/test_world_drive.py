"""Drives: physically sane, stopped by walls, pass through grass; dataset round trip."""
import numpy as np
import pytest
import torch

from monoforce.world import DriveConfig, add_box, drive, generate_dataset, uniform_world, vegetation_force
from monoforce.world.materials import GRASS, SOIL, WALL

CFG = DriveConfig(duration=4.0, drift_rate=0.0, jitter=(0.0, 0.0))


def _straight(world, v=0.8, duration=4.0, **kw):
    n = int(duration * 10)
    ctrl = np.stack([np.full(n, v), np.zeros(n)], -1)
    return drive(world, "marv", seed=0, config=DriveConfig(**{**CFG.__dict__, "duration": duration, **kw}),
                 start=(-3.0, 0.0, 0.0), controls=ctrl)


@pytest.fixture(scope="module")
def bare():
    return _straight(uniform_world(SOIL, size=128))


def test_drive_is_sane_on_bare_soil(bare):
    T = bare.T_world_base_true
    assert np.isfinite(T).all() and np.isfinite(bare.T_world_base).all()
    assert bare.stamps[1] - bare.stamps[0] == pytest.approx(0.1)
    z = T[:, 2, 3]
    assert 0.0 < z.min() and z.max() < 0.6  # on the ground, not flying, not sunk
    assert np.ptp(z[5:]) < 0.03
    dx = T[-1, 0, 3] - T[0, 0, 3]
    assert 2.0 < dx < 0.8 * 4.0 + 0.1  # drives forward at most at the commanded speed
    assert abs(T[-1, 1, 3]) < 0.2  # straight


def test_drive_stops_at_a_wall():
    w = add_box(uniform_world(SOIL, size=128), 0.0, 0.5, -3.0, 3.0, height=1.0, material=WALL)
    d = _straight(w, v=1.0, duration=5.0)
    x = d.T_world_base_true[:, 0, 3]
    assert np.isfinite(d.T_world_base_true).all()
    assert x.max() < 0.0  # base_link never reaches the wall face
    assert x[-1] - x[-10] < 0.1  # and it has stopped
    assert d.T_world_base_true[:, 2, 3].max() < 0.6  # did not climb a 1 m wall


def test_drive_passes_through_grass_with_drag(bare):
    w = uniform_world(GRASS, size=128, vegetation_height=0.5)
    d = _straight(w)
    T = d.T_world_base_true
    assert np.isfinite(T).all()
    dx_grass = T[-1, 0, 3] - T[0, 0, 3]
    dx_bare = bare.T_world_base_true[-1, 0, 3] - bare.T_world_base_true[0, 0, 3]
    assert dx_grass > 0.6 * dx_bare  # grass is traversable ...
    assert dx_grass < dx_bare - 0.01  # ... but it drags
    # the robot rides on the support (z ~ bare soil), not on the visible grass top 0.5 m higher
    assert abs(T[10:, 2, 3].mean() - bare.T_world_base_true[10:, 2, 3].mean()) < 0.1


def test_vegetation_force_only_inside_the_layer():
    from monoforce.physics import Robot

    w = uniform_world(GRASS, size=64, vegetation_height=0.5)
    rob = Robot.preset("marv")
    f = vegetation_force(w, rob)
    N = rob.points.shape[0]
    q = torch.zeros(1, N, 3)
    q[0, :, 2] = torch.linspace(-0.2, 1.0, N)
    qd = torch.zeros(1, N, 3)
    qd[..., 0] = 1.0
    F = f(q, qd, 0.0)
    inside = (q[0, :, 2] > 0.0) & (q[0, :, 2] < 0.38)  # below the lowest blade top (0.8 * 0.5 m)
    above = q[0, :, 2] > 0.62
    assert bool((F[0, inside, 0] < 0).all()) and bool((F[0, inside, 2] > 0).all())  # drag back, spring up
    assert bool((F[0, above] == 0).all())
    bare = vegetation_force(uniform_world(SOIL, size=64), rob)(q, qd, 0.0)
    assert bool((bare == 0).all())


def test_generated_sequence_round_trips_through_the_loader(tmp_path):
    from monoforce.data import load_sequence

    paths = generate_dataset(tmp_path, sequences=1, scene="vegetation", seed=2, frames=3, image_size=(32, 52),
                             world_size=96, duration=1.0, progress=False,
                             drive_config=DriveConfig(start_margin=2.0))
    seq = load_sequence(paths[0], validate=True)
    assert seq.source == "synthetic" and seq.robot == "marv" and len(seq) == 3
    assert seq.camera_names == ["camera_left", "camera_front", "camera_right", "camera_rear"]
    assert seq.cameras["camera_front"].width == 52
    assert seq.T_world_base.shape == (10, 4, 4) and seq.controls.shape == (10, 2)
    assert np.isfinite(seq.T_world_base).all()
    assert set(seq.truth.maps) >= {"support_height", "visible_height", "stiffness", "damping", "friction", "material"}
    assert seq.truth.material_names[1] == "grass"
    assert (seq.truth.maps["visible_height"] >= seq.truth.maps["support_height"]).all()
    c = seq.load_cloud(0)
    assert {"x", "y", "z", "intensity"} <= set(c.dtype.names) and len(c) > 100
    assert seq.load_images(0).shape == (4, 32, 52, 3)
    # same arguments, same dataset
    again = generate_dataset(tmp_path / "b", sequences=1, scene="vegetation", seed=2, frames=3, image_size=(32, 52),
                             world_size=96, duration=1.0, progress=False, drive_config=DriveConfig(start_margin=2.0))
    seq2 = load_sequence(again[0])
    assert np.array_equal(seq.T_world_base, seq2.T_world_base)
    assert np.array_equal(seq.load_images(1), seq2.load_images(1))


def test_drives_aim_at_a_close_obstacle():
    from monoforce.world import make_world
    from monoforce.world.driving import _is_free

    w = make_world("rigid", seed=5, size=256)
    cfg = DriveConfig(duration=2.0, aim_probability=1.0, start_margin=4.0)
    for s in range(4):
        d = drive(w, "marv", seed=s, config=cfg)
        assert d.aimed_at is not None and d.info["aimed_at"] == d.aimed_at["type"]
        x, y, yaw = d.start
        o = d.aimed_at
        dist = np.hypot(o["x"] - x, o["y"] - y)
        far = (o["size"] if o["type"] in ("step", "ditch") else 1.5) + cfg.aim_distance[1]
        assert cfg.aim_distance[0] <= dist <= far + 1e-6, (o, dist)
        assert abs(np.angle(np.exp(1j * (np.arctan2(o["y"] - y, o["x"] - x) - yaw)))) < 0.3  # heading at it
        assert _is_free(w, x, y)  # the start itself is clear


def test_drives_that_meet_relief_are_redrawn_until_the_base_rises():
    """``min_rise``: the start and controls are drawn again until the true base height changes by at
    least ``min_rise`` within ``rise_within`` s (else the largest change is kept); 0 keeps the first draw,
    so the same seed gives the same drive as without the option."""
    from monoforce.world import make_world

    w = make_world("rigid", seed=3, size=256)
    cfg = DriveConfig(duration=4.0, start_margin=4.0)
    plain = drive(w, "marv", seed=0, config=cfg)
    assert plain.info["draw"] == 0 and plain.info["draws"] == 1

    def rise(d):  # from the 10 Hz true poses, within the first 3 s
        z = d.T_world_base_true[:31, 2, 3]
        return float(np.abs(z - z[0]).max())

    assert rise(plain) == pytest.approx(plain.info["rise_m"], abs=0.03)
    # met at once: the first draw is kept, the same drive as without the option
    met = drive(w, "marv", seed=0, config=DriveConfig(**{**cfg.__dict__, "min_rise": 0.5 * plain.info["rise_m"]}))
    assert met.info["draws"] == 1 and np.array_equal(plain.T_world_base, met.T_world_base)
    # out of reach: every draw is tried and the one that rises most is kept
    d = drive(w, "marv", seed=0, config=DriveConfig(**{**cfg.__dict__, "min_rise": 5.0, "redraws": 6}))
    assert d.info["draws"] == 7 and d.info["draw"] > 0
    assert rise(d) == pytest.approx(d.info["rise_m"], abs=0.03) and rise(d) > rise(plain) + 0.05
    assert np.isfinite(d.T_world_base_true).all()
    # reachable: redrawn until a draw rises by min_rise
    need = 0.5 * (plain.info["rise_m"] + d.info["rise_m"])
    r = drive(w, "marv", seed=0, config=DriveConfig(**{**cfg.__dict__, "min_rise": need, "redraws": 6}))
    assert 1 < r.info["draws"] <= 7 and r.info["draw"] == r.info["draws"] - 1 and r.info["rise_m"] >= need


@pytest.mark.parametrize("bad", [{"min_rise": -0.1}, {"rise_within": 0.0}, {"redraws": -1}, {"min_rise": float("nan")}])
def test_drive_rejects_bad_relief_settings(bad):
    from monoforce.errors import ConfigError

    with pytest.raises(ConfigError, match="min_rise"):
        drive(uniform_world(SOIL, size=64), "marv", seed=0, config=DriveConfig(duration=1.0, start_margin=1.0, **bad))
