"""On-disk format: writer -> loader round trip, and validation errors for each kind of bad input."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
import yaml

from monoforce.data import MonoforceDataset, SequenceWriter, label_path, load_sequence, stamp_to_str, str_to_stamp
from monoforce.data.format import (CameraCalibration, read_camera_info, read_cmd_vel_csv, read_poses_csv,
                                   read_transformations)
from monoforce.data.testing import T_BASE_LIDAR, toy_cameras, toy_poses, toy_truth, write_toy_sequence
from monoforce.errors import CalibrationError, DataFormatError, NonFiniteError, ShapeError


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_sequence(tmp_path_factory.mktemp("data") / "seq0", frames=4)


def copy_of(toy, tmp_path):
    dst = tmp_path / "seq"
    shutil.copytree(toy, dst)
    return dst


def test_stamp_names_round_trip():
    assert stamp_to_str(1727353472.601360559) == "1727353472_601360559"
    assert stamp_to_str(0.3) == "0_300000000"
    assert stamp_to_str(100.1) == "100_100000000"
    assert abs(str_to_stamp("1727353472_601360559") - 1727353472.601360559) < 1e-6
    with pytest.raises(DataFormatError):
        str_to_stamp("1727353472.6")


def test_round_trip_everything(toy):
    seq = load_sequence(toy)
    assert seq.source == "synthetic" and seq.robot == "marv" and seq.meta["seed"] == 0
    assert seq.camera_names == ["camera_front", "camera_left"]
    assert len(seq) == 4
    np.testing.assert_allclose(seq.stamps, 100.0 + np.arange(4) / 10.0, atol=1e-9)
    # calibration
    for cal in toy_cameras():
        got = seq.cameras[cal.name]
        np.testing.assert_allclose(got.K, cal.K)
        np.testing.assert_allclose(got.dist, cal.dist)
        np.testing.assert_allclose(got.T_base_camera, cal.T_base_camera, atol=1e-12)
        assert (got.width, got.height) == (cal.width, cal.height)
    np.testing.assert_allclose(seq.T_base_lidar, T_BASE_LIDAR, atol=1e-8)
    assert "base_footprint" in seq.transforms
    # poses: base poses come back (stored as lidar poses)
    ps = 100.0 + np.arange(24) / 10.0
    np.testing.assert_allclose(seq.pose_stamps, ps, atol=1e-9)
    np.testing.assert_allclose(seq.T_world_base, toy_poses(ps), atol=1e-9)
    # controls
    assert seq.controls.shape == (48, 2)
    np.testing.assert_allclose(seq.controls[:3, 0], [0.5, 0.51, 0.52])
    # truth
    t = toy_truth()
    assert seq.truth.resolution == 0.1 and seq.truth.material_names == ["ground", "grass"]
    for k, v in t.items():
        np.testing.assert_allclose(seq.truth.maps[k], v, atol=1e-6)
    assert seq.truth.maps["material"].dtype.kind == "i"
    # images and clouds bit-exact
    rng = np.random.default_rng(0)
    for k in range(4):
        want = {c.name: rng.integers(0, 256, size=(c.height, c.width, 3), dtype=np.uint8) for c in toy_cameras()}
        got = seq.load_images(k)
        np.testing.assert_array_equal(got[0], want["camera_front"])
        np.testing.assert_array_equal(got[1], want["camera_left"])
        cloud = seq.load_cloud(k)
        assert cloud.dtype.names == ("x", "y", "z", "intensity") and len(cloud) == 4000
    seq.validate(full=True)


def test_labels_round_trip(toy, tmp_path):
    p = copy_of(toy, tmp_path)
    seq = load_sequence(p)
    H = 128
    lab = {"height": np.random.default_rng(1).normal(size=(H, H)).astype(np.float32),
           "mask": np.ones((H, H), np.float32), "stiffness": np.full((H, H), 1e4, np.float32),
           "damping": np.full((H, H), 100.0, np.float32), "friction": np.full((H, H), 0.7, np.float32),
           "grid_resolution": np.float32(0.1), "grid_size": np.int64(128), "loss_final": np.float32(0.01)}
    lp = label_path(p, seq.stamps[2])  # a float stamp finds the frame's file name
    assert lp == p / "labels" / f"{seq.frame_names[2]}.npz"
    assert label_path(p, seq.frame_names[2]) == lp
    lp.parent.mkdir(exist_ok=True)
    np.savez(lp, **lab)
    ds = MonoforceDataset(p, load_images=False)
    s = ds[2]
    assert s.has_labels and not ds[1].has_labels
    np.testing.assert_allclose(s.hm_terrain.numpy(), lab["height"], atol=1e-6)
    assert s.hm_terrain_mask.dtype == __import__("torch").bool and bool(s.hm_terrain_mask.all())
    assert abs(s.terrain_labels["friction"][0, 0].item() - 0.7) < 1e-6
    assert abs(s.terrain_labels["loss_final"] - 0.01) < 1e-6
    # a label on another grid is refused, naming the file
    np.savez(lp, **{**lab, "grid_resolution": np.float32(0.2)})
    with pytest.raises(DataFormatError, match=lp.name):
        ds[2]


def test_camera_info_and_transformations_readers_accept_ros_files():
    from monoforce.data.testing import real_marv_sample

    root = real_marv_sample() / "calibration"
    if not root.is_dir():
        pytest.skip(f"real sample not available at {root} (set MONOFORCE_REAL_DATA)")
    cal = read_camera_info(f"{root}/cameras/camera_front.yaml")
    assert (cal.width, cal.height) == (1920, 1200) and abs(cal.dist[0] + 0.226817) < 1e-9
    tr = read_transformations(f"{root}/transformations.yaml")  # values are strings there
    assert abs(tr["os_sensor"][2, 3] - 0.408) < 1e-9 and abs(tr["camera_front"][0, 2] - 1.0) < 1e-9
    R = tr["os_sensor"][:3, :3]  # 0.707 in the file -> a proper rotation
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12 and abs(R[0, 0] + 0.5 ** 0.5) < 1e-9


def test_resized_intrinsics_map_pixels_consistently():
    cal = toy_cameras(64, 40)[0]
    small = cal.resized(32, 20)
    # the pixel centre (u, v) of the big image lies at ((u + 0.5)/2 - 0.5) in the small one
    for u in (0.0, 31.5, 63.0):
        x = (u - cal.K[0, 2]) / cal.K[0, 0]
        u_small = small.K[0, 0] * x + small.K[0, 2]
        assert abs(u_small - ((u + 0.5) / 2 - 0.5)) < 1e-9


# ---------------------------------------------------------------------------------- validation errors
def test_missing_camera_file_for_an_image(toy, tmp_path):
    p = copy_of(toy, tmp_path)
    (p / "calibration/cameras/camera_left.yaml").unlink()
    with pytest.raises(CalibrationError, match="camera_left"):
        load_sequence(p)


def test_missing_image_of_one_frame(toy, tmp_path):
    p = copy_of(toy, tmp_path)
    victim = sorted((p / "images").glob("*_camera_front.png"))[1]
    victim.unlink()
    with pytest.raises(DataFormatError, match=victim.name):
        load_sequence(p)


def test_bad_calibration_shape(toy, tmp_path):
    p = copy_of(toy, tmp_path)
    f = p / "calibration/cameras/camera_front.yaml"
    d = yaml.safe_load(f.read_text())
    d["camera_matrix"] = {"rows": 2, "cols": 3, "data": d["camera_matrix"]["data"][:6]}
    f.write_text(yaml.safe_dump(d))
    with pytest.raises(CalibrationError, match=r"camera_front.yaml.*shape \[3, 3\]"):
        load_sequence(p)
    p2 = copy_of(toy, tmp_path / "b")
    f = p2 / "calibration/transformations.yaml"
    d = yaml.safe_load(f.read_text())
    d["T_base_link__camera_left"]["data"] = d["T_base_link__camera_left"]["data"][:12]
    f.write_text(yaml.safe_dump(d))
    with pytest.raises(CalibrationError, match="T_base_link__camera_left"):
        load_sequence(p2)
    with pytest.raises(CalibrationError, match="K must have shape"):
        CameraCalibration("c", 10, 10, np.eye(2))


def test_missing_extrinsics(toy, tmp_path):
    p = copy_of(toy, tmp_path)
    f = p / "calibration/transformations.yaml"
    d = yaml.safe_load(f.read_text())
    del d["T_base_link__camera_front"]
    f.write_text(yaml.safe_dump(d))
    with pytest.raises(CalibrationError, match="T_base_link__camera_front"):
        load_sequence(p)


def _edit_line(f, lineno, fn):
    lines = f.read_text().splitlines()
    lines[lineno] = fn(lines[lineno])
    f.write_text("\n".join(lines) + "\n")


def test_nan_poses(toy, tmp_path):
    p = copy_of(toy, tmp_path)
    _edit_line(p / "poses/lidar_poses.csv", 3, lambda ln: ln.rsplit(",", 1)[0] + ", nan")
    with pytest.raises(NonFiniteError, match=r"lidar_poses.csv.*line 4"):
        load_sequence(p)


def test_stamps_out_of_order(toy, tmp_path):
    p = copy_of(toy, tmp_path)
    f = p / "poses/lidar_poses.csv"
    lines = f.read_text().splitlines()
    lines[3], lines[4] = lines[4], lines[3]
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match="strictly increasing"):
        load_sequence(p)
    p2 = copy_of(toy, tmp_path / "b")
    f = p2 / "controls/cmd_vel.csv"
    lines = f.read_text().splitlines()
    lines[5] = lines[2]
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match="cmd_vel.csv.*strictly increasing"):
        load_sequence(p2)


def test_truncated_csv_row(toy, tmp_path):
    p = copy_of(toy, tmp_path)
    f = p / "controls/cmd_vel.csv"
    f.write_text(f.read_text()[:-30])  # cut the last line mid-row (a cut inside the last number is undetectable)
    with pytest.raises(DataFormatError, match="cmd_vel.csv"):
        load_sequence(p)


def test_truncated_npz_and_corrupt_png(toy, tmp_path):
    p = copy_of(toy, tmp_path)
    cloud = sorted((p / "clouds").glob("*.npz"))[1]
    cloud.write_bytes(cloud.read_bytes()[: cloud.stat().st_size // 2])
    ds = MonoforceDataset(p, load_images=False)  # lazy: the listing is fine
    ds[0]
    with pytest.raises(DataFormatError, match=cloud.name):
        ds[1]
    with pytest.raises(DataFormatError, match=cloud.name):
        load_sequence(p, validate=True)
    p2 = copy_of(toy, tmp_path / "b")
    img = sorted((p2 / "images").glob("*_camera_left.png"))[2]
    img.write_bytes(img.read_bytes()[:200])
    ds = MonoforceDataset(p2)
    with pytest.raises(DataFormatError, match=img.name):
        ds[2]
    img.write_bytes(b"not a png at all")
    with pytest.raises(DataFormatError, match=img.name):
        ds[2]


def test_incomplete_sequence_is_refused(tmp_path):
    w = SequenceWriter(tmp_path / "s", robot="marv", cameras=toy_cameras(), T_base_lidar=T_BASE_LIDAR)
    w.add_frame(1.0, {c.name: np.zeros((c.height, c.width, 3), np.uint8) for c in toy_cameras()})
    with pytest.raises(DataFormatError, match="incomplete"):
        load_sequence(tmp_path / "s")
    w.close()
    assert load_sequence(tmp_path / "s").source == "synthetic"


def test_writer_rejects_bad_input(tmp_path):
    w = SequenceWriter(tmp_path / "s", robot="marv", cameras=toy_cameras(), T_base_lidar=T_BASE_LIDAR)
    with pytest.raises(ShapeError, match="camera_front"):
        w.add_frame(1.0, {"camera_front": np.zeros((10, 10, 3), np.uint8)})
    with pytest.raises(CalibrationError, match="camera_rear"):
        w.add_frame(1.0, {"camera_rear": np.zeros((40, 64, 3), np.uint8)})
    w.add_frame(1.0, cloud=np.zeros((5, 3), np.float32))
    with pytest.raises(DataFormatError, match="increase"):
        w.add_frame(0.5, cloud=np.zeros((5, 3), np.float32))
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, 0, 3] = np.nan
    with pytest.raises(NonFiniteError):
        w.write_base_poses([0, 1, 2], T)
    with pytest.raises(DataFormatError, match="increasing"):
        w.write_controls([0, 2, 1], [0, 0, 0], [0, 0, 0])
    with pytest.raises(ShapeError):
        w.write_truth({"a": np.zeros((3, 4))}, 0.1)
    with pytest.raises(CalibrationError, match="rotation"):
        SequenceWriter(tmp_path / "t", robot="marv", T_base_lidar=np.diag([2.0, 1, 1, 1]))


def test_csv_readers_direct(toy):
    s, T = read_poses_csv(toy / "poses/lidar_poses.csv")
    assert T.shape == (24, 4, 4) and np.allclose(T[:, 3], [0, 0, 0, 1])
    s, c = read_cmd_vel_csv(toy / "controls/cmd_vel.csv")
    assert c.shape == (48, 2)


def test_read_map_file_one_reader_for_heightmap_files(tmp_path):
    """The one reader of .npy/.npz map files (``monoforce plan`` and ``monoforce simulate``)."""
    from monoforce.data.format import read_map_file
    from monoforce.errors import DataFormatError

    h = np.arange(16, dtype=np.float64).reshape(4, 4)
    np.savez(tmp_path / "m.npz", height=h, friction=np.full((4, 4), 0.7), resolution=0.2)
    arr, extras = read_map_file(tmp_path / "m.npz", "--heightmap")
    assert arr.dtype == np.float32 and np.array_equal(arr, h) and sorted(extras) == ["friction", "resolution"]
    np.save(tmp_path / "m.npy", h)
    assert np.array_equal(read_map_file(tmp_path / "m.npy")[0], h)
    np.savez(tmp_path / "two.npz", a=h, b=h)  # which one is the height? refused, not guessed
    with pytest.raises(DataFormatError, match="'height' array or a single array"):
        read_map_file(tmp_path / "two.npz", "--heightmap")
    np.save(tmp_path / "rect.npy", np.zeros((4, 5)))
    with pytest.raises(DataFormatError, match="square"):
        read_map_file(tmp_path / "rect.npy", "--heightmap")
    (tmp_path / "cut.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(DataFormatError, match="cut.npz is not a readable .npz"):
        read_map_file(tmp_path / "cut.npz", "--heightmap")
