"""A newcomer's ROS round trip with default options, and the export CLI on the library's own files."""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from monoforce.cli import main
from monoforce.data import load_sequence
from monoforce.data.testing import write_toy_sequence
from monoforce.ros import gridmap_header, gridmap_to_arrays, path_to_arrays, read_bag
from monoforce.ros.synthetic import write_synthetic_bag


def _run(*args):
    r = CliRunner().invoke(main, [str(a) for a in args])
    return r


def test_export_sequence_import_bag_predict_with_default_options(tmp_path):
    """export-sequence -> import-bag -> predict, no option but the paths: the bag carries its config."""
    seq = write_toy_sequence(tmp_path / "seq", frames=2, pose_frames=30)
    r = _run("ros", "export-sequence", seq, tmp_path / "bag")
    assert r.exit_code == 0, r.output
    r = _run("ros", "import-bag", tmp_path / "bag", tmp_path / "seq2")
    assert r.exit_code == 0, r.output
    s1, s2 = load_sequence(seq), load_sequence(tmp_path / "seq2", validate=True)
    assert s2.camera_names == s1.camera_names and s2.frame_names == s1.frame_names and s2.robot == s1.robot
    for k in range(len(s1)):
        assert np.array_equal(s2.load_images(k), s1.load_images(k))
    r = _run("predict", tmp_path / "seq2", "--out", tmp_path / "pred")
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "pred" / "summary.json").read_text())
    assert summary["cameras"] == s1.camera_names and summary["duration_s"] == pytest.approx(5.0, abs=0.05)
    # the same frame of the original sequence gives the same prediction
    r = _run("predict", seq, "--out", tmp_path / "pred0")
    assert r.exit_code == 0, r.output
    a, b = np.load(tmp_path / "pred" / "terrain.npz"), np.load(tmp_path / "pred0" / "terrain.npz")
    assert np.allclose(a["height_terrain"], b["height_terrain"], atol=1e-5)


def test_import_refuses_a_bag_without_cameras_and_names_the_image_topics(tmp_path):
    bag = tmp_path / "rec"
    write_synthetic_bag(bag, version=2, num_scans=2)
    r = _run("ros", "import-bag", bag, tmp_path / "seq", "--no-progress")
    assert r.exit_code == 1 and "names no camera" in r.output and "/camera_front/image" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1 and not (tmp_path / "seq").exists()


def test_ros1_export_gets_its_bag_name_and_overwrite_flag_is_named(tmp_path):
    seq = write_toy_sequence(tmp_path / "seq", frames=1, pose_frames=10)
    r = _run("ros", "export-sequence", seq, tmp_path / "b1", "--version", "1", "--no-progress")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "b1.bag").is_file() and not (tmp_path / "b1").exists()
    r = _run("ros", "info", tmp_path / "b1.bag")
    assert r.exit_code == 0 and "ROS 1" in r.output and "/monoforce/sequence" in r.output
    r = _run("ros", "import-bag", tmp_path / "b1.bag", tmp_path / "seq2", "--no-progress")
    assert r.exit_code == 0, r.output
    r = _run("ros", "export-sequence", seq, tmp_path / "b1", "--version", "1", "--no-progress")
    assert r.exit_code == 1 and "--overwrite" in r.output and "overwrite=True" not in r.output
    r = _run("ros", "import-bag", tmp_path / "b1.bag", tmp_path / "seq2", "--no-progress")
    assert r.exit_code == 1 and "already exists; pass --overwrite" in r.output
    r = _run("ros", "export-sequence", seq, tmp_path / "b2.bag", "--no-progress")  # ROS 2 named like ROS 1
    assert r.exit_code == 1 and "ROS 1 bag file" in r.output


@pytest.mark.parametrize("metadata_version", ["8", "9"])
def test_ros2_metadata_version_is_a_choice(tmp_path, metadata_version):
    np.savez(tmp_path / "m.npz", geometric_height=np.zeros((4, 4)))
    r = _run("ros", "export", tmp_path / "b", "--maps", tmp_path / "m.npz", "--metadata-version", metadata_version)
    assert r.exit_code == 0, r.output
    meta = yaml.safe_load((tmp_path / "b" / "metadata.yaml").read_text())
    assert meta["rosbag2_bagfile_information"]["version"] == int(metadata_version)
    assert "/monoforce/terrain" in read_bag(tmp_path / "b")


def test_export_paths_take_their_maps_stamps_and_default_frame(tmp_path):
    """The issue's repro: batched maps with stamps, a trajectory file without."""
    np.savez(tmp_path / "m.npz", geometric_height=np.zeros((3, 8, 8)), stamps=1.7e9 + np.arange(3))
    np.savez(tmp_path / "t.npz", x=np.zeros((3, 4, 3)), q=np.tile([0, 0, 0, 1.0], (3, 4, 1)), t=np.arange(4.0))
    r = _run("ros", "export", tmp_path / "b", "--maps", tmp_path / "m.npz", "--traj", tmp_path / "t.npz")
    assert r.exit_code == 0, r.output
    back = read_bag(tmp_path / "b")
    map_ns = [ns for ns, _ in back["/monoforce/terrain"]]
    path_ns = [ns for ns, _ in back["/monoforce/path"]]
    assert map_ns == path_ns == [int(1.7e9 + k) * 1_000_000_000 for k in range(3)]
    for _, m in back["/monoforce/path"]:
        _, _, pose_ns, frame = path_to_arrays(m)
        assert frame == "monoforce_map" and pose_ns[-1] - pose_ns[0] == 3_000_000_000
    assert gridmap_header(back["/monoforce/terrain"][0][1]).frame_id == "monoforce_map"
    # paths and maps that cannot be paired: a clear error
    np.savez(tmp_path / "t2.npz", x=np.zeros((2, 4, 3)), q=np.tile([0, 0, 0, 1.0], (2, 4, 1)))
    r = _run("ros", "export", tmp_path / "c", "--maps", tmp_path / "m.npz", "--traj", tmp_path / "t2.npz")
    assert r.exit_code == 1 and "add 'stamps' [2]" in r.output


def test_export_knows_predict_terrain_and_label_files(tmp_path):
    rng = np.random.default_rng(0)
    hg, ht = rng.normal(size=(2, 6, 6)).astype(np.float32)
    # predict's terrain.npz
    np.savez(tmp_path / "terrain.npz", height_geom=hg, height_terrain=ht, height_diff=ht - hg,
             friction=np.full((6, 6), 0.7, np.float32), resolution=0.2, size=6, extent=np.array([-0.6, 0.6, -0.6, 0.6]))
    r = _run("ros", "export", tmp_path / "p", "--maps", tmp_path / "terrain.npz")
    assert r.exit_code == 0, r.output
    maps, res, _ = gridmap_to_arrays(read_bag(tmp_path / "p")["/monoforce/terrain"][0][1])
    assert res == pytest.approx(0.2)
    assert set(maps) == {"geometric_height", "support_height", "height_diff", "friction"}
    assert np.array_equal(maps["geometric_height"], hg) and np.array_equal(maps["support_height"], ht)
    # a fit-terrain label: mask blanks cells, it is not a layer; grid_resolution is the cell size
    mask = np.zeros((6, 6), bool)
    mask[1:4, 2:5] = True
    np.savez(tmp_path / "label.npz", height=ht, mask=mask, stiffness=np.full((6, 6), 2000.0), grid_resolution=0.1,
             grid_size=6, status=np.array("ok"), dx_after=0.01)
    r = _run("ros", "export", tmp_path / "l", "--maps", tmp_path / "label.npz")
    assert r.exit_code == 0, r.output
    maps, res, _ = gridmap_to_arrays(read_bag(tmp_path / "l")["/monoforce/terrain"][0][1])
    assert res == pytest.approx(0.1) and set(maps) == {"support_height", "stiffness"}
    assert np.array_equal(np.isfinite(maps["support_height"]), mask)
    assert np.array_equal(maps["support_height"][mask], ht[mask])
    # simulate's trajectory.npz as --maps: the height map, per-step arrays left out with a note
    np.savez(tmp_path / "sim.npz", height=ht, resolution=0.1, t=np.arange(5.0), x=np.zeros((5, 3)),
             contact_forces=np.zeros((5, 8, 3)), points=np.zeros((5, 8, 3)))
    r = _run("ros", "export", tmp_path / "s", "--maps", tmp_path / "sim.npz")
    assert r.exit_code == 0 and "left out: contact_forces, points, t, x" in r.output, r.output
    maps, _, _ = gridmap_to_arrays(read_bag(tmp_path / "s")["/monoforce/terrain"][0][1])
    assert list(maps) == ["support_height"]


def test_example_config_uses_the_topics_export_sequence_writes(tmp_path):
    seq = write_toy_sequence(tmp_path / "seq", frames=1, pose_frames=10)
    r = _run("ros", "export-sequence", seq, tmp_path / "bag", "--no-progress")
    assert r.exit_code == 0, r.output
    topics = set(read_bag(tmp_path / "bag"))
    cfg = yaml.safe_load(_run("ros", "example-config").output)
    written = {cfg["cloud"], cfg["odometry"], cfg["tf_static"], cfg["cmd_vel"]}
    written |= {c["image"] for c in cfg["cameras"]} | {c["info"] for c in cfg["cameras"]}
    assert written <= topics, written - topics
    # and it imports our bag
    (tmp_path / "cfg.yaml").write_text(_run("ros", "example-config").output)
    r = _run("ros", "import-bag", tmp_path / "bag", tmp_path / "seq2", "--config", tmp_path / "cfg.yaml",
             "--no-progress")
    assert r.exit_code == 0 and "cameras ['camera_front']" in r.output, r.output


def test_bag_writer_checks_the_name_against_the_ros_version(tmp_path):
    from monoforce.errors import ConfigError
    from monoforce.ros import gridmap_message, write_bag

    msg1 = gridmap_message({"geometric_height": np.zeros((4, 4))}, 0.1, ros_version=1)
    with pytest.raises(ConfigError, match=r"must be named \*\.bag"):
        write_bag(tmp_path / "x", {"/t": [msg1]}, version=1)
    msg2 = gridmap_message({"geometric_height": np.zeros((4, 4))}, 0.1)
    with pytest.raises(ConfigError, match="ROS 2 bag is a folder"):
        write_bag(tmp_path / "y.bag", {"/t": [msg2]}, version=2)
    with pytest.raises(ConfigError, match="metadata_version"):
        write_bag(tmp_path / "z", {"/t": [msg2]}, metadata_version=5)
    assert not list(tmp_path.iterdir())
