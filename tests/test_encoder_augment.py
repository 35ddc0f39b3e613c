"""Image augmentation: the returned post-transform matches where pixels actually move."""
import math

import pytest
import torch

from monoforce.encoder import AugmentationConfig, ImageAugmentation, apply_augmentation, augment_images, post_transform


def dot_image(H, W, u, v, sigma=2.0):
    """[3, H, W] with a Gaussian blob at pixel (u, v) (pixel-centre coordinates)."""
    vv, uu = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    blob = torch.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * sigma**2))
    return blob.expand(3, H, W).clone()


def centroid(img):
    m = img[0]
    vv, uu = torch.meshgrid(torch.arange(m.shape[0], dtype=m.dtype), torch.arange(m.shape[1], dtype=m.dtype),
                            indexing="ij")
    return float((m * uu).sum() / m.sum()), float((m * vv).sum() / m.sum())


@pytest.mark.parametrize("aug", [
    ImageAugmentation(resized=(150, 240), crop=(40, 20)),
    ImageAugmentation(resized=(160, 256), crop=(60, 40), flip=True),
    ImageAugmentation(resized=(150, 240), crop=(50, 30), angle=math.radians(8.0)),
    ImageAugmentation(resized=(140, 224), crop=(-6, 10), flip=True, angle=math.radians(-5.0)),  # pads on the left
])
def test_post_transform_tracks_pixels(aug):
    H, W, out = 300, 480, (96, 160)
    post_rot, post_tran = post_transform((H, W), out, aug, dtype=torch.float64)
    assert torch.equal(post_rot[2], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    assert post_tran[2] == 0
    for u, v in [(200.0, 120.0), (230.5, 140.25)]:
        img = dot_image(H, W, u, v, sigma=6.0)
        warped = apply_augmentation(img, out, aug)
        assert warped.shape == (3, *out)
        want = post_rot @ torch.tensor([u, v, 1.0], dtype=torch.float64) + post_tran
        got = centroid(warped)
        assert got[0] == pytest.approx(float(want[0]), abs=0.15)
        assert got[1] == pytest.approx(float(want[1]), abs=0.15)


def test_eval_is_deterministic_nominal_crop_and_train_is_seeded():
    imgs = torch.rand(2, 3, 3, 150, 192)
    a, ra, ta = augment_images(imgs, (64, 96))
    b, rb, tb = augment_images(imgs, (64, 96))
    assert a.shape == (2, 3, 3, 64, 96) and ra.shape == (2, 3, 3, 3) and ta.shape == (2, 3, 3)
    assert torch.equal(a, b) and torch.equal(ra, rb)
    # nominal: scale to the width (0.5), keep the bottom rows (crop_bottom)
    torch.testing.assert_close(ra[0, 0], torch.diag(torch.tensor([0.5, 0.5, 1.0])))
    assert float(ta[0, 0, 1]) == pytest.approx(0.5 * 0.5 - 0.5 - (75 - 64))
    cfg = AugmentationConfig(rotation_deg=10.0, flip_prob=0.5)
    c = augment_images(imgs, (64, 96), cfg, train=True, generator=torch.Generator().manual_seed(3))
    d = augment_images(imgs, (64, 96), cfg, train=True, generator=torch.Generator().manual_seed(3))
    e = augment_images(imgs, (64, 96), cfg, train=True, generator=torch.Generator().manual_seed(4))
    for x, y in zip(c, d):
        assert torch.equal(x, y)
    assert not torch.equal(c[1], e[1])
    assert not torch.equal(c[1][0, 0], c[1][0, 1])  # every camera draws its own augmentation
