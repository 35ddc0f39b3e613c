"""BEV network (small residual U-Net) and the terrain heads.

Shapes: input ``[B, Cin, H, W]`` on the physics grid, output maps ``[B, H, W]``.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .backbone import ConvBNReLU


class ResBlock(nn.Module):
    """Two 3x3 conv-BN with an identity skip (ResNet basic block)."""

    def __init__(self, ch: int):
        super().__init__()
        self.c1 = nn.Conv2d(ch, ch, 3, 1, 1, bias=False)
        self.b1 = nn.BatchNorm2d(ch)
        self.c2 = nn.Conv2d(ch, ch, 3, 1, 1, bias=False)
        self.b2 = nn.BatchNorm2d(ch)

    def forward(self, x):
        y = F.relu(self.b1(self.c1(x)), inplace=True)
        return F.relu(x + self.b2(self.c2(y)), inplace=True)


class BEVNet(nn.Module):
    """Residual U-Net over the BEV grid: full, 1/2 and 1/4 resolution with widths w, 2w, 4w.

    ``forward(x [B, Cin, H, W]) -> [B, w, H, W]`` (H, W divisible by 4).
    """

    def __init__(self, in_channels: int, width: int = 32):
        super().__init__()
        w = width
        self.stem = nn.Sequential(ConvBNReLU(in_channels, w), ResBlock(w))
        self.down1 = nn.Sequential(ConvBNReLU(w, 2 * w, stride=2), ResBlock(2 * w))
        self.down2 = nn.Sequential(ConvBNReLU(2 * w, 4 * w, stride=2), ResBlock(4 * w), ResBlock(4 * w))
        self.up1 = nn.Sequential(ConvBNReLU(4 * w + 2 * w, 2 * w), ResBlock(2 * w))
        self.up0 = nn.Sequential(ConvBNReLU(2 * w + w, w), ResBlock(w))
        self.out_channels = w

    def forward(self, x):
        x0 = self.stem(x)
        x1 = self.down1(x0)
        x2 = self.down2(x1)
        y = F.interpolate(x2, size=x1.shape[-2:], mode="bilinear", align_corners=False)
        y = self.up1(torch.cat([y, x1], 1))
        y = F.interpolate(y, size=x0.shape[-2:], mode="bilinear", align_corners=False)
        return self.up0(torch.cat([y, x0], 1))


class Head(nn.Module):
    """3x3 conv-BN-ReLU then 1x1 conv to ``out`` raw channels (last layer's bias set by the caller)."""

    def __init__(self, cin: int, hidden: int, out: int):
        super().__init__()
        self.hidden = ConvBNReLU(cin, hidden)
        self.out = nn.Conv2d(hidden, out, 1)

    def forward(self, x):
        return self.out(self.hidden(x))


def softplus_inverse(y: float) -> float:
    """x with softplus(x) == y (> 0)."""
    return y + math.log(-math.expm1(-y))


class TerrainHeads(nn.Module):
    """Heads on the BEV features: H_g, H_d, H_t = H_g - H_d, stiffness, damping, friction.

    * ``height_geom`` H_g (m): linear output (unbounded; the lidar target fixes its scale).
    * ``height_diff`` H_d >= 0 (m): ``softplus(β x) / β`` (β = ``height_diff_beta``), initialised to
      ``height_diff_init``.
    * ``height_terrain`` H_t = H_g - H_d (m), never above H_g.
    * ``stiffness`` / ``damping`` / ``friction``: ``lo + sigmoid(x) (hi - lo)``, or the same in
      log space (``exp(log lo + sigmoid(x) (log hi - log lo))``) for properties in ``log_scale``;
      inside [lo, hi] and strictly positive (a range with lo = 0 is floored at 1e-3 hi). Zero hidden activation gives ``property_init`` (else the
      (geometric) mid-range). ``height_init``: the H_g bias (m); ``zero_init``: zero last-layer
      weights, so an untrained head outputs its biases (flat ground) everywhere.

    The terrain head sees the BEV features and H_g (paper: H_t refines H_g).
    ``forward(feats [B, w, H, W]) -> dict of [B, H, W]``.
    """

    def __init__(self, cin: int, hidden: int, ranges: dict[str, tuple[float, float]], log_scale=("stiffness", "damping"),
                 height_diff_init: float = 0.05, property_init: dict[str, float] | None = None,
                 height_init: float = 0.0, zero_init: bool = False, height_diff_beta: float = 1.0):
        super().__init__()
        self.height_diff_beta = float(height_diff_beta)
        self.geom = Head(cin, hidden, 1)
        self.terrain = Head(cin + 1, hidden, 4)  # H_d, stiffness, damping, friction
        nn.init.constant_(self.geom.out.bias, float(height_init))
        if zero_init:
            # the output starts at the biases everywhere; the weights still get gradients (the hidden
            # activations are not zero), so the heads leave the flat start after the first step
            nn.init.zeros_(self.geom.out.weight)
            nn.init.zeros_(self.terrain.out.weight)
        with torch.no_grad():
            self.terrain.out.bias.zero_()
            beta = self.height_diff_beta
            self.terrain.out.bias[0] = softplus_inverse(beta * max(height_diff_init, 1e-4)) / beta
        self.names = ("stiffness", "damping", "friction")
        hi = torch.tensor([ranges[n][1] for n in self.names], dtype=torch.float64)
        # A range starting at 0 gets the floor 1e-3 * hi so every property stays strictly positive
        # (a saturated sigmoid would otherwise return exactly 0).
        lo = torch.tensor([ranges[n][0] for n in self.names], dtype=torch.float64)
        lo = torch.where(lo > 0, lo, 1e-3 * hi)
        is_log = torch.tensor([n in log_scale and ranges[n][0] > 0 for n in self.names])  # log of a floored 0 would be a poor scale
        # Stored as buffers so the ranges travel with the checkpoint and the model's dtype/device.
        self.register_buffer("range_lo", lo.float())
        self.register_buffer("range_hi", hi.float())
        self.register_buffer("range_log", is_log, persistent=True)
        # Bias of the property logits so that a zero hidden activation gives property_init (the
        # physics defaults, e.g. firm ground) instead of the mid-range.
        with torch.no_grad():
            for idx, name in enumerate(self.names):
                if property_init and name in property_init:
                    lo_, hi_ = float(lo[idx]), float(hi[idx])
                    v = min(max(float(property_init[name]), lo_), hi_)
                    if bool(is_log[idx]):
                        frac = (math.log(v) - math.log(lo_)) / (math.log(hi_) - math.log(lo_))
                    else:
                        frac = (v - lo_) / (hi_ - lo_)
                    frac = min(max(frac, 1e-3), 1 - 1e-3)
                    self.terrain.out.bias[1 + idx] = math.log(frac / (1 - frac))

    def squash(self, raw: torch.Tensor) -> torch.Tensor:
        """``raw [B, 3, H, W]`` -> properties ``[B, 3, H, W]`` strictly inside their ranges."""
        lo = self.range_lo.to(raw.dtype).view(1, -1, 1, 1)
        hi = self.range_hi.to(raw.dtype).view(1, -1, 1, 1)
        s = torch.sigmoid(raw)
        lin = lo + s * (hi - lo)
        log = torch.exp(torch.log(lo) + s * (torch.log(hi) - torch.log(lo)))
        out = torch.where(self.range_log.view(1, -1, 1, 1), log, lin)
        return torch.minimum(torch.maximum(out, lo), hi)  # exp/log round-off must not leave the range

    def forward(self, feats: torch.Tensor) -> dict[str, torch.Tensor]:
        h_g = self.geom(feats)  # [B, 1, H, W]
        t = self.terrain(torch.cat([feats, h_g], 1))
        h_d = F.softplus(t[:, :1], beta=self.height_diff_beta)
        props = self.squash(t[:, 1:])
        return {
            "height_geom": h_g[:, 0],
            "height_diff": h_d[:, 0],
            "height_terrain": (h_g - h_d)[:, 0],
            "stiffness": props[:, 0],
            "damping": props[:, 1],
            "friction": props[:, 2],
        }
