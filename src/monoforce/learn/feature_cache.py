"""Frozen-trunk feature cache: compute the image trunk once per image and augmentation.

With a frozen trunk (``model.encoder.freeze_backbone: true``) the EfficientNet features of an image
never change during training (the trunk also stays in eval mode, see
:meth:`monoforce.encoder.TerrainEncoder.train`), yet the trunk is most of a training step's forward
pass. :class:`TrunkFeatureCache` keeps, per sample (sequence, frame) and *augmentation variant*:

* the trunk features (``f16 [N, 112, h/16, w/16]``, ``f32 [N, 320, h/32, w/32]``, and ``f8`` at feature stride 8) of the augmented images;
* the composed pixel post-transforms ``post_rot [N, 3, 3]``, ``post_tran [N, 3]`` of that augmentation;
* the sample's :class:`monoforce.encoder.SplatIndex` (the point -> voxel assignment, also fixed).

A training step then runs only the camera head (fuse + depth/feature conv), lift/splat (a gather and
an ``index_add``), the BEV net and the heads.

**[choice] a finite set of augmentations.** Uncached training draws a fresh random augmentation at
every step, which no cache can serve. Here every image has ``variants`` fixed augmentations (drawn
from a generator seeded by the run seed, the sample and the variant number); each step picks one of
them per sample (seeded by the run seed, the step and the position in the batch, so a resumed run
picks the same ones). ``variants`` = 4 already gives each image four different crops/scales/rotations;
validation uses the deterministic eval transform (variant ``-1``).
"""
from __future__ import annotations

import zlib

import torch

from ..errors import ConfigError
from ..utils.batch import batch_field
from .train import _replace_fields, derived_seed, prepare_images

__all__ = ["TrunkFeatureCache", "shared_cache", "clear_shared_caches"]

_SHARED: dict = {}


def trunk_fingerprint(encoder) -> tuple:
    """Identifies a trunk's weights cheaply (sums of every trunk tensor, float64): two encoders with
    the same frozen trunk (e.g. the ImageNet one) share cached features."""
    trunk = encoder.cam_encoder.trunk
    with torch.no_grad():
        sums = torch.stack([t.detach().double().sum() for t in trunk.state_dict().values() if t.is_floating_point()])
    return (tuple(encoder.config.image_size), tuple(float(v) for v in sums[::7]), float(sums.sum()),
            str(next(trunk.parameters()).device))


def shared_cache(model, variants: int = 4, seed: int = 0, augment: bool = True) -> "TrunkFeatureCache":
    """The process-wide cache for this frozen trunk and augmentation setting: successive trainings
    (the demo's three image models, pretraining and fine-tuning) compute each image's features once."""
    key = (trunk_fingerprint(model.encoder), int(variants), int(seed), bool(augment))
    if key not in _SHARED:
        _SHARED[key] = TrunkFeatureCache(variants, seed, augment)
    return _SHARED[key]


def clear_shared_caches() -> None:
    """Free every cache made by :func:`shared_cache`."""
    _SHARED.clear()


def _sample_keys(batch) -> list[tuple]:
    """``(sequence, frame index, camera names)`` of every sample in the batch."""
    seqs, frames = batch_field(batch, "sequence"), batch_field(batch, "frame_index")
    if seqs is None or frames is None:
        raise ConfigError("data.feature_cache needs batches with 'sequence' and 'frame_index' (MonoforceDataset "
                          "samples) to key the cache; switch it off for this dataset")
    frames = frames.tolist() if isinstance(frames, torch.Tensor) else list(frames)
    cams = batch_field(batch, "camera_names") or [()] * len(frames)
    return [(str(s), int(f), tuple(c)) for s, f, c in zip(seqs, frames, cams)]


class TrunkFeatureCache:
    """Per-(sample, augmentation) trunk features, post-transforms and splat indices (see module docs).

    Args:
        variants: fixed augmentations per image (>= 1) used in training when ``augment`` is True.
        seed: the run seed (augmentations and the per-step choice derive from it).
        augment: False: every training step uses the eval transform (one entry per image).
        max_bytes: stop adding entries beyond this many bytes of features (later misses are computed
            every time, not stored).
    """

    def __init__(self, variants: int = 4, seed: int = 0, augment: bool = True, max_bytes: float = 4e9):
        if int(variants) < 1:
            raise ConfigError(f"data.augment_variants must be an integer >= 1, got {variants!r}")
        self.variants, self.seed, self.augment, self.max_bytes = int(variants), int(seed), bool(augment), max_bytes
        self._store: dict = {}
        self.bytes = 0
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._store)

    def variant_for(self, step: int, rank: int, position: int) -> int:
        """The augmentation variant a training step uses for the sample at ``position`` in its batch."""
        if not self.augment:
            return -1
        g = torch.Generator().manual_seed(derived_seed(self.seed, step, rank, position, 5))
        return int(torch.randint(self.variants, (1,), generator=g))

    def augment_sample(self, model, sample_batch: dict, key: tuple, variant: int) -> dict:
        """One sample's batch (``[1, ...]`` tensors) with the images and post-transforms of augmentation
        ``variant`` (-1: the eval transform) — what the cache stores the trunk features of."""
        gen = None
        if variant >= 0:
            gen = torch.Generator().manual_seed(
                derived_seed(self.seed, zlib.crc32(key[0].encode()), key[1], variant, 11))
        return prepare_images(model, sample_batch, train=variant >= 0, generator=gen)

    def augment_batch(self, model, batch, step: int = 0, rank: int = 0, train: bool = True):
        """The uncached equivalent of :meth:`prepare`: the batch with the same per-sample augmented
        images and post-transforms, for a full encoder forward (tests, checks)."""
        keys = _sample_keys(batch)
        parts = [self.augment_sample(model, self._sample(batch, b), key,
                                     self.variant_for(step, rank, b) if train else -1) for b, key in enumerate(keys)]
        out = {}
        for f in ("images", "post_rot", "post_tran"):
            vals = [batch_field(q, f) for q in parts]
            if all(isinstance(v, torch.Tensor) for v in vals):
                out[f] = torch.cat(vals)
        return _replace_fields(batch, **out)

    _FIELDS = ("images", "intrinsics", "distortion", "cam_to_base", "base_to_map", "cam_to_map", "post_rot",
               "post_tran")

    @classmethod
    def _sample(cls, batch, b: int) -> dict:
        return {f: batch_field(batch, f)[b:b + 1] for f in cls._FIELDS if isinstance(batch_field(batch, f), torch.Tensor)}

    def _entry(self, model, sample_batch: dict, key: tuple, variant: int):
        hit = self._store.get((key, variant))
        if hit is not None:
            self.hits += 1
            return hit
        self.misses += 1
        aug = self.augment_sample(model, sample_batch, key, variant)
        from ..model import encoder_inputs

        enc = model.encoder
        p = next(enc.parameters())
        inputs = encoder_inputs(aug, device=p.device, dtype=p.dtype)
        with torch.no_grad():
            maps = enc.trunk_features(inputs["images"])
            index = enc.build_splat_index(inputs["intrinsics"], inputs["distortion"], inputs["cam_to_map"],
                                          inputs["post_rot"], inputs["post_tran"])
        entry = (tuple(f[0] for f in maps), inputs["post_rot"][0], inputs["post_tran"][0], index)
        size = sum(f.numel() * f.element_size() for f in maps)
        if self.bytes + size <= self.max_bytes:
            self._store[(key, variant)] = entry
            self.bytes += size
        return entry

    def prepare(self, model, batch, step: int = 0, rank: int = 0, train: bool = True):
        """The batch with the cached augmentation's ``post_rot``/``post_tran`` and the encoder's extra
        arguments ``{"trunk_features": (the trunk's maps [B, N, ...]), "splat_index": SplatIndex}``.

        ``batch``: a collated batch whose images have the encoder input size (MonoforceDataset with
        ``image_size``). ``train=False``: the eval transform (validation).
        """
        from ..encoder.splat import concat_splat_indices

        enc = model.encoder
        if not getattr(getattr(enc, "config", None), "freeze_backbone", False):
            raise ConfigError("data.feature_cache needs a frozen trunk (model.encoder.freeze_backbone: true): "
                              "a trained trunk's features change every step")
        images = batch_field(batch, "images")
        keys = _sample_keys(batch)
        entries = []
        for b, key in enumerate(keys):
            variant = self.variant_for(step, rank, b) if train else -1
            entries.append(self._entry(model, self._sample(batch, b), key, variant))
        maps = tuple(torch.stack([e[0][k] for e in entries]) for k in range(len(entries[0][0])))
        post_rot = torch.stack([e[1] for e in entries]).to(images.dtype)
        post_tran = torch.stack([e[2] for e in entries]).to(images.dtype)
        index = concat_splat_indices([e[3] for e in entries])
        batch = _replace_fields(batch, post_rot=post_rot, post_tran=post_tran)
        return batch, {"trunk_features": maps, "splat_index": index}
