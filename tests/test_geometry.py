"""The one grid convention, rotations and camera projection."""
import math

import numpy as np
import pytest
import torch

from monoforce.geometry import (
    GridSpec, exp_so3, invert_transform, log_so3, matrix_to_rpy, orthonormalize, pixel_rays,
    project_points, rotation_angle, rpy_to_matrix, skew, transform_points,
)


def test_grid_cell_centres_and_extent():
    g = GridSpec(0.1, 128)
    c = g.cell_centers(dtype=torch.float64)
    assert c[0].item() == pytest.approx(-6.35) and c[-1].item() == pytest.approx(6.35)
    assert g.extent == (-6.4, 6.4, -6.4, 6.4)
    x, y = g.meshgrid(dtype=torch.float64)
    # first index along +x, second along +y
    assert x[10, 0] > x[9, 0] and torch.all(x[10] == x[10, 0])
    assert y[0, 10] > y[0, 9] and torch.all(y[:, 10] == y[0, 10])


def test_grid_round_trip_and_binning():
    g = GridSpec(0.25, 40)
    xs = torch.tensor([-4.9, -0.01, 0.0, 0.124, 4.99], dtype=torch.float64)
    i, j = g.xy_to_ij(xs, -xs)
    x2, y2 = g.ij_to_xy(i, j)
    assert torch.allclose(x2, xs) and torch.allclose(y2, -xs)
    ci, cj = g.xy_to_cell(xs, -xs)
    assert ci.tolist() == [0, 19, 20, 20, 39]
    # the cell containing a point has that point within half a cell of its centre
    cx, _ = g.ij_to_xy(ci.double(), cj.double())
    assert torch.all((cx - xs).abs() <= 0.125 + 1e-9)
    ni, nj = g.xy_to_cell(xs.numpy(), xs.numpy())
    assert ni.tolist() == ci.tolist()
    assert g.contains(torch.tensor(4.99), torch.tensor(0.0)) and not g.contains(torch.tensor(5.0), torch.tensor(0.0))


def test_grid_rejects_bad_spec():
    with pytest.raises(ValueError):
        GridSpec(0.0, 10)
    with pytest.raises(ValueError):
        GridSpec(0.1, 1)


def test_rotations():
    torch.manual_seed(0)
    phi = torch.randn(100, 3, dtype=torch.float64)
    R = exp_so3(phi)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(R @ R.transpose(-1, -2), eye.expand_as(R), atol=1e-12)
    assert torch.allclose(torch.det(R), torch.ones(100, dtype=torch.float64))
    small = phi / phi.norm(dim=-1, keepdim=True) * torch.rand(100, 1, dtype=torch.float64) * 3.0
    assert torch.allclose(log_so3(exp_so3(small)), small, atol=1e-8)
    assert torch.allclose(rotation_angle(exp_so3(small)), small.norm(dim=-1), atol=1e-8)
    v = torch.randn(100, 3, dtype=torch.float64)
    assert torch.allclose((skew(phi) @ v[..., None])[..., 0], torch.linalg.cross(phi, v))
    rpy = torch.tensor([0.1, -0.3, 2.5], dtype=torch.float64)
    assert torch.allclose(matrix_to_rpy(rpy_to_matrix(*rpy)), rpy)
    # yaw turns +x toward +y (left), pitch > 0 turns +x downward (nose down, z-y-x convention)
    Rz = rpy_to_matrix(0.0, 0.0, math.pi / 2).double()
    assert torch.allclose(Rz @ torch.tensor([1.0, 0, 0]).double(), torch.tensor([0, 1.0, 0]).double(), atol=1e-6)
    noisy = R + 1e-3 * torch.randn_like(R)
    Q = orthonormalize(noisy)
    assert torch.allclose(Q @ Q.transpose(-1, -2), eye.expand_as(Q), atol=1e-12)


def test_exp_so3_gradient_at_zero_is_finite():
    phi = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    exp_so3(phi).sum().backward()
    assert torch.isfinite(phi.grad).all()


def test_transform_inverse():
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = rpy_to_matrix(0.2, 0.1, -1.0)
    T[:3, 3] = torch.tensor([1.0, -2.0, 0.5])
    p = torch.randn(7, 3, dtype=torch.float64)
    assert torch.allclose(transform_points(invert_transform(T), transform_points(T, p)), p)


def test_known_point_projects_to_known_pixel_and_back():
    K = torch.tensor([[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1]])
    # a point 2 m ahead, 0.4 m right, 0.2 m down (optical frame) -> u = 320 + 500*0.2, v = 240 + 500*0.1
    uv, depth, valid = project_points(torch.tensor([[0.4, 0.2, 2.0]]), K)
    assert torch.allclose(uv, torch.tensor([[420.0, 290.0]])) and bool(valid[0])
    behind = project_points(torch.tensor([[0.0, 0.0, -1.0]]), K)[2]
    assert not bool(behind[0])
    dist = torch.tensor([-0.23, 0.07, -7e-5, 7e-5, 0.0])
    pts = torch.tensor([[0.8, 0.5, 1.5], [-0.3, 0.1, 3.0]])
    uv_d, depth, _ = project_points(pts, K, dist)
    # barrel distortion pulls off-centre points toward the principal point
    assert (uv_d[0] - K[:2, 2]).norm() < (project_points(pts, K)[0][0] - K[:2, 2]).norm()
    back = pixel_rays(uv_d, K, dist) * depth[:, None]
    assert torch.allclose(back, pts, atol=1e-5)


def test_real_camera_model_matches_opencv_formula():
    """Independent numpy implementation of the plumb_bob model."""
    k1, k2, p1, p2, k3 = -0.226817, 0.071594, -0.00007, 0.000069, 0.0
    K = np.array([[1179.41625, 0, 983.9155], [0, 1178.90431, 596.74537], [0, 0, 1]])
    p = np.array([1.2, -0.4, 2.0])
    x, y = p[0] / p[2], p[1] / p[2]
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    expected = np.array([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]])
    uv, _, _ = project_points(torch.from_numpy(p[None]), torch.tensor(K), torch.tensor([k1, k2, p1, p2, k3], dtype=torch.float64))
    assert np.allclose(uv[0].numpy(), expected, atol=1e-9)


def test_one_quaternion_convention_w_first_and_ros_order_at_the_boundary():
    """monoforce quaternions put w first; monoforce.ros speaks ROS order (x, y, z, w) for the same rotation."""
    from monoforce.geometry import matrix_to_quaternion, quaternion_from_xyzw, quaternion_to_matrix, quaternion_to_xyzw
    from monoforce.geometry import yaw_matrix
    from monoforce.ros.transforms import matrix_to_quat, quat_to_matrix

    R = yaw_matrix(torch.tensor(1.0, dtype=torch.float64))
    q = matrix_to_quaternion(R)  # yaw 1 rad about z: (cos 0.5, 0, 0, sin 0.5), w first
    assert torch.allclose(q, torch.tensor([math.cos(0.5), 0.0, 0.0, math.sin(0.5)], dtype=torch.float64), atol=1e-12)
    ros = matrix_to_quat(R.numpy())
    assert np.allclose(ros, [0.0, 0.0, math.sin(0.5), math.cos(0.5)], atol=1e-12)  # the wire order
    assert np.allclose(quaternion_to_xyzw(q).numpy(), ros) and torch.allclose(quaternion_from_xyzw(torch.from_numpy(ros)), q)
    assert np.allclose(quat_to_matrix(ros), quaternion_to_matrix(q).numpy(), atol=1e-12)
    half = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))  # 180 deg about x: w = 0
    assert torch.allclose(quaternion_to_matrix(matrix_to_quaternion(half)), half, atol=1e-12)


def test_rotation_error_is_the_geodesic_angle_between_rotations():
    from monoforce.geometry import rotation_error, yaw_matrix

    R = yaw_matrix(torch.tensor([0.0, 0.3, 3.0]))
    R_ref = yaw_matrix(torch.tensor([0.5, 0.3, -3.0]))
    assert torch.allclose(rotation_error(R, R_ref), torch.tensor([0.5, 0.0, 2 * math.pi - 6.0]), atol=1e-5)
