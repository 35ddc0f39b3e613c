"""Import of ROS 1 / ROS 2 bags written by the tests themselves into the dataset layout."""
import copy

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from monoforce.data import load_sequence
from monoforce.errors import CalibrationError, ConfigError
from monoforce.ros import DEFAULT_IMPORT_CONFIG, ImportConfig, import_bag, load_import_config
from monoforce.ros.importer import TFTree, parse_extrinsic
from monoforce.ros.synthetic import SYNTHETIC_CONFIG, write_synthetic_bag
from monoforce.ros.transforms import invert, make_transform, ns_to_seconds


def _bag(tmp_path, version, poses="odometry", storage="sqlite3", **kw):
    path = tmp_path / ("rec.bag" if version == 1 else "rec")
    truth = write_synthetic_bag(path, version=version, poses=poses, storage=storage, **kw)
    return path, truth


@pytest.mark.parametrize("version,poses,storage", [(2, "odometry", "sqlite3"), (1, "tf", "sqlite3"),
                                                    (2, "tf", "mcap"), (1, "odometry", "sqlite3")])
def test_import_round_trip(tmp_path, version, poses, storage):
    bag, truth = _bag(tmp_path, version, poses, storage)
    report = import_bag(bag, tmp_path / "seq", SYNTHETIC_CONFIG)
    assert report.num_frames == 5 and report.num_scans == 6 and report.skipped_frames == 1  # last scan: no images
    seq = load_sequence(tmp_path / "seq", validate=True)
    assert seq.robot == "marv" and seq.source == "real" and seq.lidar_frame == "os_sensor"
    assert seq.meta["import"]["ros_version"] == version
    # frames at the lidar header stamps (float64 s: ~120 ns)
    assert np.allclose(seq.stamps, ns_to_seconds(truth["scan_ns"]), rtol=0, atol=1e-6)
    # calibration: intrinsics from CameraInfo, extrinsics from /tf_static
    assert seq.camera_names == ["camera_front", "camera_left"]
    for cam, frame in truth["frames"].items():
        cal = seq.cameras[cam]
        assert (cal.width, cal.height) == (32, 24)
        assert np.allclose(cal.K, truth["K"][cam]) and np.allclose(cal.dist, truth["dist"][cam])
        assert np.allclose(cal.T_base_camera, truth["T_base"][frame], atol=1e-12)
    assert np.allclose(seq.T_base_lidar, truth["T_base"]["os_sensor"], atol=1e-12)
    assert np.allclose(seq.transforms["base_footprint"], truth["T_base"]["base_footprint"])
    # images (rgb8 / bgr8 / png CompressedImage) and clouds are bit-exact
    for k in range(5):
        imgs = seq.load_images(k)
        for c, cam in enumerate(seq.camera_names):
            assert np.array_equal(imgs[c], truth["images"][cam][1][k]), (k, cam)
        cloud, want = seq.load_cloud(k), truth["clouds"][k]
        assert set(cloud.dtype.names) == {"x", "y", "z", "intensity", "ring"}
        for f in want.dtype.names:
            assert np.array_equal(cloud[f], want[f]), (k, f)
    # base poses: every odometry / TF sample, T_world_base exact up to the csv's float repr
    assert np.allclose(seq.pose_stamps, ns_to_seconds(truth["pose_ns"]), rtol=0, atol=1e-6)
    assert np.allclose(seq.T_world_base, truth["T_world_base"], atol=1e-9)
    # cmd_vel (TwistStamped header stamps on ROS 2, bag stamps of Twist on ROS 1)
    assert np.allclose(seq.control_stamps, ns_to_seconds(truth["cmd_ns"]), rtol=0, atol=1e-6)
    assert np.allclose(seq.controls, truth["cmd"])


@pytest.mark.parametrize("version,compressed", [(2, True), (1, False)])
def test_sequence_to_bag_and_back(tmp_path, version, compressed):
    from monoforce.cli import main
    from monoforce.ros import sequence_bag_config, sequence_to_bag

    bag, truth = _bag(tmp_path, 2, num_scans=3)
    import_bag(bag, tmp_path / "seq", SYNTHETIC_CONFIG)
    seq = load_sequence(tmp_path / "seq")
    out = tmp_path / ("again.bag" if version == 1 else "again")
    args = ["ros", "export-sequence", str(tmp_path / "seq"), str(out), "--version", str(version), "--no-progress"]
    r = CliRunner().invoke(main, args + (["--compressed"] if compressed else []))
    assert r.exit_code == 0, r.output
    rep = import_bag(out, tmp_path / "seq2")  # the bag carries sequence_bag_config(seq)
    assert rep.num_frames == 3 and rep.skipped_frames == 0
    s2 = load_sequence(tmp_path / "seq2", validate=True)
    assert s2.frame_names == seq.frame_names  # stamps exact (ns from the file names)
    for k in range(3):
        assert np.array_equal(s2.load_images(k), seq.load_images(k))
        assert np.array_equal(s2.load_cloud(k), seq.load_cloud(k))
    for name, T in seq.transforms.items():
        assert np.allclose(s2.transforms[name], T, atol=1e-12)
    assert np.allclose(s2.T_world_base, seq.T_world_base, atol=1e-9) and np.allclose(s2.controls, seq.controls)
    with pytest.raises(FileExistsError):
        sequence_to_bag(tmp_path / "seq", out, version=version)


def test_sync_period_and_time_window(tmp_path):
    bag, truth = _bag(tmp_path, 2)
    cfg = copy.deepcopy(SYNTHETIC_CONFIG)
    cfg["sync"] = {"max_image_offset": 0.03, "min_frame_period": 0.15}
    rep = import_bag(bag, tmp_path / "a", cfg)
    seq = load_sequence(tmp_path / "a")
    assert np.allclose(seq.stamps, ns_to_seconds(truth["scan_ns"][[0, 2, 4]]), atol=1e-6)
    # a tolerance below the left camera's 20 ms offset: with require_all_cameras every frame is dropped ...
    cfg = copy.deepcopy(SYNTHETIC_CONFIG)
    cfg["sync"] = {"max_image_offset": 0.015, "require_all_cameras": False}
    cfg["start"], cfg["end"] = 0.15, 0.45  # ... without it, frames keep the front camera only; window 0.15..0.45 s
    rep = import_bag(bag, tmp_path / "b", cfg)
    assert rep.num_frames == 3
    names = sorted(p.name for p in (tmp_path / "b" / "images").iterdir())
    assert len(names) == 3 and all(n.endswith("_camera_front.png") for n in names)
    cfg["sync"]["require_all_cameras"] = True
    assert import_bag(bag, tmp_path / "c", cfg).num_frames == 0
    # receive (bag) stamps instead of header stamps: the synthetic lidar is recorded 5 ms late
    cfg = copy.deepcopy(SYNTHETIC_CONFIG)
    cfg["sync"]["use_header_stamps"] = False
    assert import_bag(bag, tmp_path / "d", cfg).num_frames == 5
    assert np.allclose(load_sequence(tmp_path / "d").stamps, ns_to_seconds(truth["scan_ns"] + 5_000_000), atol=1e-6)


def test_config_extrinsics_fill_missing_tf_static(tmp_path):
    bag, truth = _bag(tmp_path, 1)
    cfg = copy.deepcopy(SYNTHETIC_CONFIG)
    cfg["tf_static"] = None
    with pytest.raises(CalibrationError, match="camera_front_optical_frame"):
        import_bag(bag, tmp_path / "a", cfg)
    T_lidar = make_transform(np.eye(3), [0.0, 0.0, 0.7])
    cfg["extrinsics"] = {
        "os_sensor": {"matrix": T_lidar.tolist()},
        "camera_front_optical_frame": {"xyz": [0.3, 0, 0.2], "rpy": [-np.pi / 2, 0, -np.pi / 2]},
        "camera_left_optical_frame": {"xyz": [0.0, 0.15, 0.2], "quaternion": [-0.5, 0.5, -0.5, 0.5]},
    }
    import_bag(bag, tmp_path / "b", cfg)
    seq = load_sequence(tmp_path / "b")
    assert np.allclose(seq.T_base_lidar, T_lidar)
    # the ROS optical-frame rotation rpy = (-pi/2, 0, -pi/2) is the front camera of the synthetic robot
    assert np.allclose(seq.cameras["camera_front"].T_base_camera, truth["T_base"]["camera_front_optical_frame"], atol=1e-12)
    # (-0.5, 0.5, -0.5, 0.5) (x, y, z, w) is the same optical rotation as a quaternion
    T_left = seq.cameras["camera_left"].T_base_camera
    assert np.allclose(T_left[:3, :3], truth["T_base"]["camera_front_optical_frame"][:3, :3], atol=1e-12)
    assert np.allclose(T_left[:3, 3], [0.0, 0.15, 0.2])


def test_config_errors(tmp_path):
    bag, _ = _bag(tmp_path, 2, num_scans=2)
    cfg = copy.deepcopy(SYNTHETIC_CONFIG)
    cfg["cameras"][0]["image"] = "/nope"
    with pytest.raises(ConfigError, match="/nope"):
        import_bag(bag, tmp_path / "a", cfg)
    cfg = copy.deepcopy(SYNTHETIC_CONFIG)
    cfg["cloud"] = "/odom"
    with pytest.raises(ConfigError, match="PointCloud2"):
        import_bag(bag, tmp_path / "a", cfg)
    cfg = copy.deepcopy(SYNTHETIC_CONFIG)
    cfg["start"] = 100.0
    with pytest.raises(ConfigError, match="time range"):
        import_bag(bag, tmp_path / "a", cfg)
    cfg = copy.deepcopy(SYNTHETIC_CONFIG)
    cfg["cameras"] = []
    with pytest.raises(ConfigError, match="names no camera"):  # a sequence without images is useless
        import_bag(bag, tmp_path / "a", cfg)
    with pytest.raises(ConfigError, match="unknown keys \\['topics'\\]"):
        ImportConfig.from_dict({"topics": {}})
    with pytest.raises(ConfigError, match="extrinsics"):
        ImportConfig.from_dict({"extrinsics": {"os_sensor": {"xyz": [1, 2]}}})
    # the shipped example config parses
    assert load_import_config(yaml.safe_load(DEFAULT_IMPORT_CONFIG)).cameras[0].name == "camera_front"


def test_tf_tree_chain_and_interpolation():
    tf = TFTree()
    Ta = make_transform(np.eye(3), [1.0, 0, 0])
    tf.add("map", "odom", Ta, 0, static=True)
    for ns, x in [(0, 0.0), (10, 1.0)]:
        tf.add("odom", "base_link", make_transform(np.eye(3), [x, 0, 0]), ns, static=False)
    tf.add("base_link", "os_sensor", make_transform(np.eye(3), [0, 0, 0.5]), 0, static=True)
    tf.finalize()
    T, valid = tf.lookup("map", "os_sensor", [5, 20])
    assert np.allclose(T[0, :3, 3], [1.5, 0, 0.5]) and valid.tolist() == [True, False]
    T, _ = tf.lookup("os_sensor", "map", [5])
    assert np.allclose(T[0], invert(make_transform(np.eye(3), [1.5, 0, 0.5])))
    assert tf.is_static_path("base_link", "os_sensor") and not tf.is_static_path("map", "base_link")
    assert tf.lookup("base_link", "elsewhere", [0]) is None
    assert np.allclose(parse_extrinsic("x", {"xyz": [1, 2, 3], "rpy": [0, 0, np.pi / 2]})[:3, :2],
                       [[0, -1], [1, 0], [0, 0]], atol=1e-12)


def test_cli_import_export_info(tmp_path):
    from monoforce.cli import main

    bag, _ = _bag(tmp_path, 2, num_scans=2)
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(yaml.safe_dump(SYNTHETIC_CONFIG))
    r = CliRunner().invoke(main, ["ros", "import-bag", str(bag), str(tmp_path / "seq"), "--config", str(cfg),
                                  "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "2 frames" in r.output and len(load_sequence(tmp_path / "seq")) == 2
    r = CliRunner().invoke(main, ["ros", "info", str(bag)])
    assert r.exit_code == 0 and "/points" in r.output and "sensor_msgs/msg/PointCloud2" in r.output
    # no config and not a bag of export-sequence: no camera, refused
    r = CliRunner().invoke(main, ["ros", "import-bag", str(bag), str(tmp_path / "seq2"), "--no-progress"])
    assert r.exit_code == 1 and "names no camera" in r.output, r.output
    assert not (tmp_path / "seq2").exists()
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**SYNTHETIC_CONFIG, "cloud": "/velodyne_points"}))
    r = CliRunner().invoke(main, ["ros", "import-bag", str(bag), str(tmp_path / "seq3"), "--config", str(bad)])
    assert r.exit_code == 1 and "Error: import config cloud: topic '/velodyne_points'" in r.output  # no traceback
    # export
    h = np.random.default_rng(0).normal(size=(2, 8, 8)).astype(np.float32)
    np.savez(tmp_path / "maps.npz", hm_geom=h, friction=np.abs(h), stamps=np.array([1.0, 2.0]), resolution=0.25)
    x = np.cumsum(np.ones((5, 3)) * 0.1, axis=0)
    np.savez(tmp_path / "traj.npz", x=x, R=np.tile(np.eye(3), (5, 1, 1)), t=0.1 * np.arange(5))
    out = tmp_path / "export"
    r = CliRunner().invoke(main, ["ros", "export", str(out), "--maps", str(tmp_path / "maps.npz"),
                                  "--traj", str(tmp_path / "traj.npz"), "--frame-id", "map", "--stamp", "1.0"])
    assert r.exit_code == 0, r.output
    from monoforce.ros import gridmap_to_arrays, path_to_arrays, read_bag

    back = read_bag(out)
    maps, res, _ = gridmap_to_arrays(back["/monoforce/terrain"][1][1])
    assert res == 0.25 and np.array_equal(maps["geometric_height"], h[1])
    px, _, pns, frame = path_to_arrays(back["/monoforce/path"][0][1])
    assert frame == "map" and np.allclose(px, x) and pns[-1] == 1_400_000_000
    r = CliRunner().invoke(main, ["ros", "example-config"])
    assert r.exit_code == 0 and yaml.safe_load(r.output)["cloud"] == "/points"


def test_cli_bad_input_gives_one_line_errors(tmp_path):
    """Something that is not a bag, an unreadable or incomplete npz: a one-line error naming it, no traceback."""
    from monoforce.cli import main

    (tmp_path / "empty_folder").mkdir()
    np.save(tmp_path / "map.npy", np.zeros((4, 4), np.float32))
    (tmp_path / "cut.npz").write_bytes(b"PK\x03\x04 truncated")
    np.savez(tmp_path / "no_layers.npz", resolution=0.1)
    np.savez(tmp_path / "no_rotation.npz", x=np.zeros((5, 3)))
    cases = [
        (["info", str(tmp_path / "map.npy")], "cannot read"),
        (["info", str(tmp_path / "empty_folder")], "cannot read"),
        (["import-bag", str(tmp_path / "empty_folder"), str(tmp_path / "seq"), "--no-progress"], "cannot read"),
        (["import-bag", str(tmp_path / "map.npy"), str(tmp_path / "seq"), "--no-progress"], "as a ROS 1 .bag file"),
        (["export", str(tmp_path / "b1"), "--maps", str(tmp_path / "cut.npz")], "cut.npz is not a readable .npz"),
        (["export", str(tmp_path / "b2"), "--maps", str(tmp_path / "map.npy")], "must be an .npz file"),
        (["export", str(tmp_path / "b3"), "--maps", str(tmp_path / "no_layers.npz")], "holds no [H, W]"),
        (["export", str(tmp_path / "b4"), "--traj", str(tmp_path / "no_rotation.npz")], "'R' [T, 3, 3] or 'q' [T, 4]"),
    ]
    for args, expected in cases:
        r = CliRunner().invoke(main, ["ros", *args])
        assert r.exit_code == 1 and isinstance(r.exception, SystemExit), (args, r.exception)
        assert expected in r.output and len(r.output.strip().splitlines()) == 1, (args, r.output)
    assert not (tmp_path / "seq").exists()
