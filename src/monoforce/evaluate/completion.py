"""The paper's second lidar baseline: a geometric heightmap *completed* from a lidar scan by a
small learned network (the role of Salansky et al. in Tables I-II).

The network sees the sparse lidar heightmap ``H_g*`` with its mask ``W_g`` and predicts a dense
geometric heightmap. It is trained self-supervised, with no ground truth beyond the lidar itself
**[choice]**: measured cells are hidden at random in blocks (as lidar shadows are) and the network
is trained to predict the hidden measured heights from the rest (masked reconstruction). At test
time it sees every measured cell and fills the holes.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1), nn.GroupNorm(4, cout), nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1), nn.GroupNorm(4, cout), nn.ReLU(inplace=True),
    )


class LidarCompletionNet(nn.Module):
    """U-Net: ``(height [B,H,W] m, mask [B,H,W] bool) -> dense height [B,H,W] m``.

    Measured cells are passed through unchanged (the network only fills holes), so on a fully
    measured map it is the identity.
    """

    def __init__(self, width: int = 16, height_scale: float = 1.0):
        super().__init__()
        self.height_scale = height_scale
        w = width
        self.enc1, self.enc2, self.enc3 = _block(2, w), _block(w, 2 * w), _block(2 * w, 4 * w)
        self.dec2, self.dec1 = _block(6 * w, 2 * w), _block(3 * w, w)
        self.out = nn.Conv2d(w, 1, 1)

    def forward(self, height: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        m = mask.to(height.dtype)
        h = torch.nan_to_num(height) * m / self.height_scale
        x = torch.stack([h, m], 1)
        e1 = self.enc1(x)
        e2 = self.enc2(F.max_pool2d(e1, 2))
        e3 = self.enc3(F.max_pool2d(e2, 2))
        d2 = self.dec2(torch.cat([F.interpolate(e3, scale_factor=2.0), e2], 1))
        d1 = self.dec1(torch.cat([F.interpolate(d2, scale_factor=2.0), e1], 1))
        dense = self.out(d1)[:, 0] * self.height_scale
        return torch.where(mask.bool(), torch.nan_to_num(height), dense)


def hide_blocks(mask: torch.Tensor, fraction: float, block: int, generator: torch.Generator) -> torch.Tensor:
    """Randomly hide square blocks of measured cells: ``mask [B,H,W] -> hidden [B,H,W]`` bool."""
    B, H, W = mask.shape
    coarse = torch.rand(B, 1, (H + block - 1) // block, (W + block - 1) // block, generator=generator,
                        device=mask.device) < fraction
    hidden = F.interpolate(coarse.float(), scale_factor=float(block))[:, 0, :H, :W].bool()
    return hidden & mask.bool()


@dataclass
class CompletionTrainConfig:
    steps: int = 300
    batch_size: int = 8
    lr: float = 3e-3
    hide_fraction: float = 0.3
    block: int = 8
    width: int = 16
    seed: int = 0


def train_completion(heights: torch.Tensor, masks: torch.Tensor, config: CompletionTrainConfig = CompletionTrainConfig(),
                     device="cpu", progress=None) -> tuple[LidarCompletionNet, list[float]]:
    """Train :class:`LidarCompletionNet` on lidar heightmaps ``heights, masks [N,H,W]`` (self-supervised).

    Returns the network (eval mode, on ``device``) and the loss per step.
    """
    if heights.dim() != 3 or heights.shape != masks.shape:
        raise ValueError(f"heights and masks must both be [N,H,W], got {list(heights.shape)} and {list(masks.shape)}")
    H, W = heights.shape[-2:]
    if H % 4 or W % 4:
        raise ValueError(f"map size must be divisible by 4 for the completion U-Net, got {H}x{W}")
    g = torch.Generator().manual_seed(config.seed)
    torch.manual_seed(config.seed)
    valid_h = heights[masks.bool()]
    scale = float(valid_h.abs().quantile(0.95).clamp_min(0.1)) if valid_h.numel() else 1.0
    net = LidarCompletionNet(config.width, height_scale=scale).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    losses = []
    heights, masks = heights.to(device), masks.to(device).bool()
    for step in range(config.steps):
        idx = torch.randint(0, heights.shape[0], (config.batch_size,), generator=g).to(device)
        h, m = heights[idx], masks[idx]
        hidden = hide_blocks(m.cpu(), config.hide_fraction, config.block, g).to(device)
        pred = net(h, m & ~hidden)
        denom = hidden.sum().clamp_min(1)
        loss = (F.smooth_l1_loss(pred, torch.nan_to_num(h), reduction="none", beta=0.05) * hidden).sum() / denom
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if progress is not None:
            progress(step, losses[-1])
    net.eval()
    return net, losses
