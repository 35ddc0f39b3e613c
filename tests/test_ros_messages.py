"""grid_map_msgs/GridMap and nav_msgs/Path conversions, incl. grid_map's storage convention."""
import numpy as np
import pytest

from monoforce.errors import ConfigError, ShapeError
from monoforce.geometry import GridSpec
from monoforce.ros import (
    gridmap_header, gridmap_message, gridmap_to_arrays, path_message, path_to_arrays, read_bag, typestore, write_bag,
)
from monoforce.ros.transforms import matrix_to_quat, quat_to_matrix


def _grid_map_position(r, c, msg):
    """grid_map's getPositionFromIndex (start index 0): index (0, 0) is the (+x, +y) corner, indices grow to -x, -y."""
    res, info = msg.info.resolution, msg.info
    x = info.pose.position.x + info.length_x / 2 - (r + 0.5) * res
    y = info.pose.position.y + info.length_y / 2 - (c + 0.5) * res
    return x, y


def _grid_map_matrix(msg, layer):
    """Decode one layer exactly as grid_map_ros does for column-major data (independent of our decoder)."""
    arr = msg.data[msg.layers.index(layer)]
    assert [d.label for d in arr.layout.dim] == ["column_index", "row_index"]
    cols, rows = arr.layout.dim[0].size, arr.layout.dim[1].size
    assert arr.layout.dim[0].stride == rows * cols and arr.layout.dim[1].stride == rows
    M = np.empty((rows, cols), np.float32)
    for c in range(cols):
        for r in range(rows):
            M[r, c] = arr.data[c * rows + r]  # Eigen column-major storage
    return M


def test_gridmap_known_asymmetric_cell_lands_at_grid_map_index():
    grid = GridSpec(resolution=0.5, size=8)
    h = np.zeros((8, 8), np.float32)
    i, j = grid.xy_to_cell(np.array(1.25), np.array(0.25))  # 1.25 m ahead, 0.25 m left of the robot
    h[i, j] = 7.0
    h[0, 7] = -3.0  # the (-x, +y) corner: behind and left
    msg = gridmap_message({"hm_geom": h}, grid.resolution, "base_link", stamp=12.5)
    assert msg.layers == ["geometric_height"]
    M = _grid_map_matrix(msg, "geometric_height")
    r, c = np.argwhere(M == 7.0)[0]
    assert (r, c) == (1, 3)  # rows count down from +x, columns down from +y
    assert np.allclose(_grid_map_position(r, c, msg), (1.25, 0.25))
    r, c = np.argwhere(M == -3.0)[0]
    assert (r, c) == (7, 0)
    assert np.allclose(_grid_map_position(r, c, msg), (-1.75, 1.75))
    assert msg.data[0].data[3 * 8 + 1] == 7.0


def test_gridmap_every_cell_at_its_position_and_round_trip():
    rng = np.random.default_rng(0)
    grid = GridSpec(resolution=0.2, size=10)
    layers = {k: rng.normal(size=(10, 10)).astype(np.float32)
              for k in ("hm_geom", "height", "stiffness", "damping", "friction")}
    msg = gridmap_message(layers, grid.resolution, "map", stamp=3.0, center_xy=(1.0, -2.0))  # float: s
    assert msg.layers == ["geometric_height", "support_height", "stiffness", "damping", "friction"]
    info = msg.info
    assert info.resolution == 0.2 and info.length_x == pytest.approx(2.0) and info.length_y == pytest.approx(2.0)
    assert (info.pose.position.x, info.pose.position.y) == (1.0, -2.0)
    assert info.pose.orientation.w == 1.0
    assert msg.outer_start_index == 0 and msg.inner_start_index == 0
    assert gridmap_header(msg).frame_id == "map" and gridmap_header(msg).stamp.sec == 3
    M = _grid_map_matrix(msg, "support_height")
    for r in range(10):
        for c in range(10):
            x, y = _grid_map_position(r, c, msg)
            i, j = grid.xy_to_cell(np.array(x - 1.0), np.array(y + 2.0))
            assert M[r, c] == layers["height"][i, j]
    assert gridmap_header(gridmap_message(layers, 0.2, stamp=3_000_000_001)).stamp.nanosec == 1  # int: ns
    maps, res, center = gridmap_to_arrays(msg)
    assert res == 0.2 and center == (1.0, -2.0)
    assert np.array_equal(maps["support_height"], layers["height"])
    assert np.array_equal(maps["friction"], layers["friction"])


def test_gridmap_rectangular_mask_start_index_and_row_major():
    a = np.arange(12, dtype=np.float32).reshape(3, 4)  # 3 cells along x, 4 along y
    mask = np.ones((3, 4), bool)
    mask[2, 0] = False
    msg = gridmap_message({"elevation": a}, 0.5, mask=mask, basic_layers=["elevation"])
    assert msg.info.length_x == 1.5 and msg.info.length_y == 2.0
    assert msg.basic_layers == ["geometric_height"]
    out = gridmap_to_arrays(msg)[0]["geometric_height"]
    assert np.isnan(out[2, 0]) and np.array_equal(out[mask], a[mask])
    # a circular buffer shifted by grid_map's start indices decodes to the same map
    M = a[::-1, ::-1]
    buf = np.empty_like(M)
    o, n = 2, 1
    for r in range(3):
        for c in range(4):
            buf[(r + o) % 3, (c + n) % 4] = M[r, c]
    shifted = gridmap_message({"x": a}, 0.5)
    shifted.data[0].data = buf.ravel(order="F").copy()
    shifted.outer_start_index, shifted.inner_start_index = o, n
    assert np.array_equal(gridmap_to_arrays(shifted)[0]["x"], a)
    # a row-major layer (labels swapped) is read too
    T = typestore(2).types
    rm = gridmap_message({"x": a}, 0.5)
    Dim = T["std_msgs/msg/MultiArrayDimension"]
    rm.data[0].layout.dim = [Dim(label="row_index", size=3, stride=12), Dim(label="column_index", size=4, stride=4)]
    rm.data[0].data = M.ravel(order="C").copy()
    assert np.array_equal(gridmap_to_arrays(rm)[0]["x"], a)


def test_gridmap_rejects_bad_input():
    with pytest.raises(ShapeError, match="maps\\['b'\\]"):
        gridmap_message({"a": np.zeros((4, 4)), "b": np.zeros((4, 5))}, 0.1)
    with pytest.raises(ShapeError, match="\\[H, W\\]"):
        gridmap_message({"a": np.zeros((1, 4, 4))}, 0.1)
    with pytest.raises(ShapeError, match="resolution"):
        gridmap_message({"a": np.zeros((4, 4))}, 0.0)
    with pytest.raises(ShapeError, match="same layer"):
        gridmap_message({"hm_geom": np.zeros((4, 4)), "geom": np.zeros((4, 4))}, 0.1)


def _traj(n=7, seed=1):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3))
    q = rng.normal(size=(n, 4))
    return x, quat_to_matrix(q)


def test_quaternion_matrix_round_trip_incl_half_turns():
    R = quat_to_matrix(np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0.3, -0.2, 0.9, 0.1]], float))
    assert np.allclose(quat_to_matrix(matrix_to_quat(R)), R, atol=1e-12)


def test_path_round_trip_matrix_and_quaternion_input():
    x, R = _traj()
    stamps = 1_700_000_000.25 + 0.1 * np.arange(7)
    msg = path_message(x, R, stamps, frame_id="map")
    assert len(msg.poses) == 7 and msg.header.frame_id == "map"
    x2, R2, ns, frame = path_to_arrays(msg)
    assert frame == "map"
    assert np.allclose(x2, x) and np.allclose(R2, R, atol=1e-12)
    # float seconds at epoch scale resolve ~240 ns; int ns stamps are exact (below)
    assert np.all(np.abs(ns - (1_700_000_000_250_000_000 + 100_000_000 * np.arange(7))) < 500)
    exact = 1_700_000_000_250_000_001 + 100_000_000 * np.arange(7)
    msg_q = path_message(x, matrix_to_quat(R), exact, frame_id="map")
    assert np.allclose(path_to_arrays(msg_q)[1], R, atol=1e-12)
    assert np.array_equal(path_to_arrays(msg_q)[2], exact)
    with pytest.raises(ShapeError, match="R must have shape"):
        path_message(x, R[:3])
    with pytest.raises(ShapeError, match="stamps"):
        path_message(x, R, stamps[:3])


@pytest.mark.parametrize("version,storage", [(2, "sqlite3"), (2, "mcap"), (1, "sqlite3")])
def test_gridmap_and_path_through_a_bag(tmp_path, version, storage):
    rng = np.random.default_rng(2)
    maps = {k: rng.normal(size=(16, 16)).astype(np.float32) for k in ("geometric_height", "support_height", "friction")}
    x, R = _traj()
    stamps = [10.0, 10.5]
    gms = [gridmap_message(maps, 0.1, "map", stamp=s, ros_version=version) for s in stamps]
    paths = [path_message(x + k, R, s + 0.1 * np.arange(7), "map", ros_version=version) for k, s in enumerate(stamps)]
    path = tmp_path / ("out.bag" if version == 1 else "out")
    write_bag(path, {"/monoforce/terrain": gms, "/monoforce/path": paths}, version=version, storage=storage)
    assert path.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp left
    back = read_bag(path)
    assert [ns for ns, _ in back["/monoforce/terrain"]] == [10_000_000_000, 10_500_000_000]
    for k, (_, m) in enumerate(back["/monoforce/terrain"]):
        got, res, center = gridmap_to_arrays(m)
        assert res == pytest.approx(0.1) and center == (0.0, 0.0)
        assert set(got) == set(maps) and all(np.array_equal(got[n], maps[n]) for n in maps)
        assert gridmap_header(m).frame_id == "map"
    for k, (_, m) in enumerate(back["/monoforce/path"]):
        x2, R2, ns, _ = path_to_arrays(m)
        assert np.allclose(x2, x + k) and np.allclose(R2, R, atol=1e-12)
    with pytest.raises(FileExistsError):
        write_bag(path, {"/t": gms}, version=version)
    write_bag(path, {"/t": gms[:1]}, version=version, storage=storage, overwrite=True)
    assert list(read_bag(path)) == ["/t"]
    other = tmp_path / ("other" if version == 1 else "other.bag")
    with pytest.raises(ConfigError, match=f"ros_version={3 - version}"):
        write_bag(other, {"/t": gms}, version=3 - version)
    assert not other.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
