import math

import torch

from monoforce.evaluate.metrics import trajectory_errors
from monoforce.geometry import GridSpec, exp_so3, rpy_to_matrix


def _straight(B=2, T=10):
    t = torch.linspace(0, 1, T)
    x = torch.zeros(B, T, 3)
    x[..., 0] = t
    R = torch.eye(3).expand(B, T, 3, 3).clone()
    return x, R


def test_zero_error_for_identical_trajectories():
    x, R = _straight()
    e = trajectory_errors(x, R, x.clone(), R.clone())
    assert e.dx_m == 0.0 and abs(e.dR_deg) < 1e-5
    assert not e.flipped.any()


def test_known_translation_and_rotation_error():
    x, R = _straight()
    x_pred = x + torch.tensor([0.3, 0.4, 0.0])  # 0.5 m everywhere
    R_pred = exp_so3(torch.tensor([0.0, 0.0, math.radians(10.0)])).expand_as(R)
    e = trajectory_errors(x_pred, R_pred, x, R)
    assert abs(e.dx_m - 0.5) < 1e-6
    assert abs(e.dR_deg - 10.0) < 1e-3
    assert torch.allclose(e.final_dx, torch.full((2,), 0.5))


def test_poses_outside_map_and_padding_are_ignored():
    x, R = _straight(B=1, T=4)
    x_true = x.clone()
    x_true[0, 3, 0] = 100.0  # far outside a 12.8 m map
    x_pred = x.clone()
    x_pred[0, 2, 1] = 1.0  # 1 m error at a padded stamp
    valid = torch.tensor([[True, True, False, True]])
    e = trajectory_errors(x_pred, R, x_true, R, valid=valid, grid=GridSpec())
    assert int(e.n_poses[0]) == 2
    assert e.dx_m == 0.0


def test_pooled_mean_weights_by_pose_count():
    x, R = _straight(B=2, T=4)
    x_pred = x.clone()
    x_pred[0] += torch.tensor([1.0, 0, 0])  # sample 0: 1 m over 4 poses
    valid = torch.tensor([[True] * 4, [True, False, False, False]])  # sample 1: 0 m over 1 pose
    e = trajectory_errors(x_pred, R, x, R, valid=valid)
    assert abs(e.dx_m - 4.0 / 5.0) < 1e-6


def test_flip_over_detected():
    x, R = _straight(B=1, T=3)
    R_pred = R.clone()
    R_pred[0, 2] = rpy_to_matrix(torch.tensor(math.radians(100.0)), torch.tensor(0.0), torch.tensor(0.0))
    e = trajectory_errors(x, R_pred, x, R)
    assert bool(e.flipped[0])
    assert e.summary()["flip_rate"] == 1.0


def test_far_off_share_counts_samples_whose_mean_error_exceeds_0_2_m():
    x, R = _straight(B=4, T=5)
    x_pred = x.clone()
    x_pred[0] += torch.tensor([0.1, 0.0, 0.0])  # 0.1 m: close
    x_pred[1] += torch.tensor([0.0, 0.25, 0.0])  # 0.25 m: far off
    x_pred[2, 2:] += torch.tensor([0.0, 0.0, 0.45])  # mean 0.27 m: far off
    x_pred[3, 4:] += torch.tensor([0.0, 0.0, 0.9])  # mean 0.18 m (one bad pose): close
    s = trajectory_errors(x_pred, R, x, R).summary()
    assert s["far_off_share"] == 0.5 and s["n"] == 4
