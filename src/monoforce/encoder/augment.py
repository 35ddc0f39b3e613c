"""Image resize / crop / flip / rotation with the matching post-transform (LSS convention).

Every augmentation is an affine map of pixel coordinates (pixel-centre
convention, top-left pixel centre at ``(0, 0)``)::

    [u', v']^T = A [u, v]^T + a        (original pixel -> network pixel)

returned as ``post_rot [3, 3] = [[A, 0], [0, 1]]`` and ``post_tran [3] = [a, 0]``
so that :func:`monoforce.encoder.frustum_to_map` can undo it exactly; the
intrinsics and distortion stay those of the original image. The image is
resampled with an anti-aliased resize followed by one bilinear
``grid_sample`` for crop, flip and rotation (pixels from outside the source
are zero).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..geometry.camera import resize_matrix
from ..errors import ShapeError
from .config import AugmentationConfig


@dataclass(frozen=True)
class ImageAugmentation:
    """Parameters of one image's augmentation.

    Args:
        resized: (H', W') pixels of the image after the resize step.
        crop: (x0, y0) pixels, top-left corner of the crop in the resized image (may be negative = padding).
        flip: horizontal flip after the crop.
        angle: rotation about the output image centre, rad.
    """

    resized: tuple[int, int]
    crop: tuple[int, int]
    flip: bool = False
    angle: float = 0.0


def _rand(generator, lo=0.0, hi=1.0) -> float:
    return lo + (hi - lo) * float(torch.rand((), generator=generator))


def sample_augmentation(src_size: tuple[int, int], out_size: tuple[int, int], cfg: AugmentationConfig | None = None,
                        train: bool = False, generator: torch.Generator | None = None) -> ImageAugmentation:
    """Draw augmentation parameters (``train=False``: the deterministic nominal resize + crop).

    Nominal: scale so that the output width (or height, whichever needs more)
    is covered, centre horizontally, crop vertically keeping the bottom (or centre).

    Args:
        src_size: (H, W) pixels of the original image.
        out_size: (h, w) pixels of the network input.
        cfg: ranges; defaults to :class:`AugmentationConfig()`.
        generator: random source (same seed, same augmentation).
    """
    cfg = cfg or AugmentationConfig()
    H, W = src_size
    h, w = out_size
    s = max(w / W, h / H)
    if train:
        s *= _rand(generator, *cfg.scale_range)
    newH, newW = max(1, int(round(H * s))), max(1, int(round(W * s)))
    mx, my = newW - w, newH - h
    x0 = mx / 2.0
    y0 = float(my) if cfg.crop_bottom else my / 2.0
    flip, angle = False, 0.0
    if train:
        x0 += cfg.crop_jitter * _rand(generator, -0.5, 0.5) * abs(mx)
        y0 += cfg.crop_jitter * _rand(generator, -0.5, 0.5) * abs(my)
        lo_y, hi_y = min(0, my), max(0, my)
        y0 = min(max(y0, lo_y), hi_y)
        flip = _rand(generator) < cfg.flip_prob
        angle = math.radians(_rand(generator, -cfg.rotation_deg, cfg.rotation_deg))
    return ImageAugmentation(resized=(newH, newW), crop=(int(round(x0)), int(round(y0))), flip=flip, angle=angle)


def _crop_flip_rotate_matrix(aug: ImageAugmentation, out_size, dtype=torch.float64) -> torch.Tensor:
    """3x3 homogeneous pixel map resized image -> output image."""
    h, w = out_size
    x0, y0 = aug.crop
    M = torch.tensor([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]], dtype=dtype)
    if aug.flip:
        M = torch.tensor([[-1.0, 0.0, w - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=dtype) @ M
    if aug.angle != 0.0:
        c, s = math.cos(aug.angle), math.sin(aug.angle)
        cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        T1 = torch.tensor([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [0.0, 0.0, 1.0]], dtype=dtype)
        Rm = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)
        T2 = torch.tensor([[1.0, 0.0, cx], [0.0, 1.0, cy], [0.0, 0.0, 1.0]], dtype=dtype)
        M = T2 @ Rm @ T1 @ M
    return M


def _resize_matrix(src_size, resized, dtype=torch.float64) -> torch.Tensor:
    """Pixel-centre map of resizing ``src_size (H, W)`` to ``resized (H', W')`` (``align_corners=False``)."""
    return resize_matrix(resized[1] / src_size[1], resized[0] / src_size[0], dtype)


def augmentation_matrix(src_size: tuple[int, int], out_size: tuple[int, int], aug: ImageAugmentation,
                        dtype=torch.float64) -> torch.Tensor:
    """``[3, 3]`` homogeneous 2D map original pixel -> network pixel for ``aug``."""
    return _crop_flip_rotate_matrix(aug, out_size, dtype) @ _resize_matrix(src_size, aug.resized, dtype)


def post_transform(src_size, out_size, aug: ImageAugmentation, dtype=torch.float32, device=None):
    """``post_rot [3, 3]``, ``post_tran [3]`` (pixels) of ``aug``, LSS convention (depth untouched)."""
    A = augmentation_matrix(src_size, out_size, aug)
    post_rot = torch.eye(3, dtype=torch.float64)
    post_rot[:2, :2] = A[:2, :2]
    post_tran = torch.zeros(3, dtype=torch.float64)
    post_tran[:2] = A[:2, 2]
    return post_rot.to(device=device, dtype=dtype), post_tran.to(device=device, dtype=dtype)


def apply_augmentation(image: torch.Tensor, out_size: tuple[int, int], aug: ImageAugmentation) -> torch.Tensor:
    """Warp one image ``[3, H, W]`` (or ``[C, H, W]``) to ``[C, h, w]`` with ``aug``."""
    C, H, W = image.shape
    h, w = out_size
    x = image[None]
    if (H, W) != tuple(aug.resized):
        x = F.interpolate(x, size=aug.resized, mode="bilinear", align_corners=False, antialias=True)
    M = _crop_flip_rotate_matrix(aug, out_size)
    if torch.equal(M, torch.eye(3, dtype=M.dtype)) and tuple(aug.resized) == (h, w):
        return x[0]
    Minv = torch.linalg.inv(M).to(image.dtype).to(image.device)
    Hr, Wr = aug.resized
    v, u = torch.meshgrid(torch.arange(h, device=image.device, dtype=image.dtype),
                          torch.arange(w, device=image.device, dtype=image.dtype), indexing="ij")
    src = torch.stack([u, v, torch.ones_like(u)], -1) @ Minv.T  # [h, w, 3] pixels of the resized image
    gx = (src[..., 0] + 0.5) * (2.0 / Wr) - 1.0  # align_corners=False normalisation
    gy = (src[..., 1] + 0.5) * (2.0 / Hr) - 1.0
    grid = torch.stack([gx, gy], -1)[None]
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0]


def augment_images(images: torch.Tensor, out_size: tuple[int, int], cfg: AugmentationConfig | None = None,
                   train: bool = False, generator: torch.Generator | None = None):
    """Resize / crop (/ flip / rotate when ``train``) a set of images, each independently.

    Args:
        images: ``[..., 3, H, W]`` (e.g. ``[Ncam, 3, H, W]`` of one sample), any value range.
        out_size: (h, w) of the network input (``EncoderConfig.image_size``).
        cfg: augmentation ranges (train only).
        train: random augmentation; False gives the deterministic nominal resize + crop.
        generator: random source.

    Returns:
        ``images [..., 3, h, w]``, ``post_rot [..., 3, 3]``, ``post_tran [..., 3]`` pixels
        (in ``images.dtype`` / device); pass the post-transforms to the encoder with the
        *original* intrinsics.
    """
    if images.dim() < 3:
        raise ShapeError(f"images must have shape [..., 3, H, W], got {list(images.shape)}")
    lead = images.shape[:-3]
    C, H, W = images.shape[-3:]
    flat = images.reshape(-1, C, H, W)
    outs, rots, trans = [], [], []
    for img in flat:
        aug = sample_augmentation((H, W), out_size, cfg, train=train, generator=generator)
        outs.append(apply_augmentation(img, out_size, aug))
        r, t = post_transform((H, W), out_size, aug, dtype=images.dtype, device=images.device)
        rots.append(r)
        trans.append(t)
    h, w = out_size
    return (torch.stack(outs).reshape(*lead, C, h, w), torch.stack(rots).reshape(*lead, 3, 3),
            torch.stack(trans).reshape(*lead, 3))
