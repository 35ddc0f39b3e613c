import pytest
import torch

from monoforce.evaluate.completion import CompletionTrainConfig, LidarCompletionNet, hide_blocks, train_completion
from monoforce.geometry import GridSpec


def _maps(n=16, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    x, y = GridSpec(0.1, size).meshgrid()
    heights, masks = [], []
    for _ in range(n):
        a, b, c = (torch.rand(3, generator=g) - 0.5).tolist()
        h = a * x + b * y + 0.3 * c * torch.sin(2 * x)
        m = torch.rand(size, size, generator=g) < 0.6
        m[: size // 3, : size // 3] = False  # a lidar shadow
        heights.append(torch.where(m, h, torch.zeros_like(h)))
        masks.append(m)
    return torch.stack(heights), torch.stack(masks)


def test_measured_cells_pass_through():
    net = LidarCompletionNet(8)
    h, m = _maps(2)
    out = net(h, m)
    assert torch.equal(out[m], h[m])


def test_hide_blocks_only_hides_measured_cells():
    m = torch.rand(3, 32, 32) < 0.5
    hidden = hide_blocks(m, 0.5, 4, torch.Generator().manual_seed(1))
    assert not (hidden & ~m).any() and hidden.any()


def test_training_reduces_the_masked_reconstruction_loss():
    torch.set_num_threads(1)
    h, m = _maps(8, 16)
    net, losses = train_completion(h, m, CompletionTrainConfig(steps=60, batch_size=4, width=4, block=4))
    assert sum(losses[-10:]) < 0.6 * sum(losses[:10])


def test_training_learns_to_fill_holes_better_than_zero():
    h, m = _maps(24, 32)
    net, losses = train_completion(h, m, CompletionTrainConfig(steps=250, batch_size=8, width=8, lr=3e-3))
    assert losses[-1] < 0.5 * losses[0]
    # on fresh planes: the filled shadow is closer to the truth than a zero fill
    x, y = GridSpec(0.1, 32).meshgrid()
    truth = 0.3 * x - 0.2 * y
    mask = torch.ones(32, 32, dtype=torch.bool)
    mask[:10, :10] = False
    with torch.no_grad():
        pred = net(torch.where(mask, truth, torch.zeros_like(truth))[None], mask[None])[0]
    hole = ~mask
    assert (pred[hole] - truth[hole]).abs().mean() < 0.8 * truth[hole].abs().mean()
