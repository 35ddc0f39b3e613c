"""The terrain encoder: images + calibration -> terrain property maps on the physics grid."""
from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..errors import ShapeError
from ..utils.checks import check_shape
from .backbone import TRUNK_CHANNELS, CamEncoder
from .bev import BEVNet, ResBlock, TerrainHeads
from .config import EncoderConfig
from .frustum import (check_camera_inputs, depth_bins, frustum, frustum_to_map, ground_depth_log_prior,
                      ground_plane_depth)
from .splat import (SplatIndex, build_splat_index, expected_points, splat, splat_cumsum, splat_geometry,
                    splat_geometry_cumsum, splat_points_bilinear)

OUTPUT_KEYS = ("height_geom", "height_diff", "height_terrain", "stiffness", "damping", "friction")


class TerrainEncoder(nn.Module):
    """MonoForce terrain encoder (Lift-Splat-Shoot + BEV U-Net + terrain heads).

    Pipeline (shapes for B samples, N cameras, D depth bins, C features, fh x fw = image/16,
    S = grid size, Z = z bins):

    1. normalise ``images [B, N, 3, h, w]`` (0..1 RGB, ImageNet mean/std);
    2. :class:`CamEncoder` on ``B*N`` images -> depth logits ``[B, N, D, fh, fw]`` (softmax over D)
       and features ``[B, N, C, fh, fw]``;
    3. lift: frustum ``[D, fh, fw, 3]`` -> map frame ``[B, N, D, fh, fw, 3]`` (intrinsics, plumb_bob
       distortion, cam_to_map, post_rot/post_tran) -> :class:`SplatIndex` (cached);
    4. splat on the BEV grid (``config.bev_grid``: S' = S / ``bev_stride`` cells): ``[B, Z, C, S', S']``
       depth-weighted features plus ``[B, Z, 2, S', S']`` (depth mass, expected height = sum(p z) / sum(p),
       m), stacked into ``[B, Z*(C+2), S', S']``;
    5. :class:`BEVNet` -> ``[B, bev_width, S', S']`` (bilinearly upsampled to ``S x S`` when
       ``bev_stride > 1``); :class:`TerrainHeads` -> output dict on the physics grid.

    Args:
        config: :class:`EncoderConfig` (defaults run on a CPU).
        splat_cache_size: how many distinct camera geometries keep their :class:`SplatIndex`
            (0 disables the cache; an explicit ``splat_index=`` always wins).
    """

    def __init__(self, config: EncoderConfig | None = None, splat_cache_size: int = 8):
        super().__init__()
        self.config = config = config or EncoderConfig()
        self.grid = config.grid  # the outputs' (the physics grid)
        self.bev_grid = config.bev_grid  # the splat's and the U-Net's
        D, C = config.num_depth_bins, config.feature_channels
        self.cam_encoder = CamEncoder(D, C, config.fuse_channels, pretrained=config.pretrained,
                                      drop_connect_rate=config.drop_connect_rate, stride=config.feature_stride)
        if config.freeze_backbone:
            for p in self.cam_encoder.trunk.parameters():
                p.requires_grad_(False)
        self.bev_in_channels = config.z_bins * (C + 2) + (2 if config.depth_point_channels else 0)
        self.bev = BEVNet(self.bev_in_channels, config.bev_width)
        self.property_ranges = config.resolved_property_ranges()
        self.heads = TerrainHeads(config.bev_width, config.head_width, self.property_ranges,
                                  config.log_scale_properties, config.height_diff_init,
                                  config.resolved_property_init(), config.height_init, config.zero_init_heads,
                                  config.height_diff_beta)
        if config.ground_depth_prior:
            # how much the ground-plane prior counts against the image's own depth logits (learned)
            self.ground_prior_weight = nn.Parameter(torch.ones(()))
        self.register_buffer("image_mean", torch.tensor(config.image_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(config.image_std).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("depth_bins", depth_bins(config.depth_min, config.depth_max, config.depth_step),
                             persistent=False)
        self.splat_cache_size = splat_cache_size
        self._splat_cache: OrderedDict = OrderedDict()

    # ------------------------------------------------------------------ geometry
    def frustum_points(self, intrinsics, distortion=None, cam_to_map=None, post_rot=None, post_tran=None):
        """Map-frame frustum points ``[B, N, D, fh, fw, 3]`` m for a camera rig (see :func:`frustum_to_map`)."""
        fr = frustum(self.config.image_size, self.config.lift_stride, self.depth_bins.to(intrinsics.dtype))
        return frustum_to_map(fr, intrinsics, distortion, cam_to_map, post_rot, post_tran)

    def build_splat_index(self, intrinsics, distortion=None, cam_to_map=None, post_rot=None,
                          post_tran=None) -> SplatIndex:
        """Precompute the splat for one camera geometry; pass it to ``forward(splat_index=...)``.

        Same tensors as :meth:`forward` (``[B, N, ...]``). Build it once for a fixed rig and
        augmentation (e.g. inference), reuse it for every frame.
        """
        pts = self.frustum_points(intrinsics, distortion, cam_to_map, post_rot, post_tran)
        c = self.config
        return build_splat_index(pts, self.bev_grid, c.z_min, c.z_max, c.z_bins)

    def _cached_splat_index(self, intrinsics, distortion, cam_to_map, post_rot, post_tran) -> SplatIndex:
        # Keyed on the *values* of the geometry tensors (a few hundred numbers): a data_ptr key
        # would go stale when memory is reused.
        parts = [intrinsics, cam_to_map, post_rot, post_tran] + ([distortion] if distortion is not None else [])
        with torch.inference_mode(False):
            key_vec = torch.cat([p.detach().reshape(-1).to(torch.float64) for p in parts]).clone()
        meta = (tuple(intrinsics.shape), distortion is None, str(intrinsics.device), intrinsics.dtype)
        for (kmeta, kvec), index in self._splat_cache.items():
            if kmeta == meta and kvec.shape == key_vec.shape and torch.equal(kvec, key_vec):
                self._splat_cache.move_to_end((kmeta, kvec))
                return index
        # Built outside inference mode (from clones) so that an index first made under
        # torch.inference_mode() can still be used by a later training step.
        with torch.inference_mode(False), torch.no_grad():
            index = self.build_splat_index(*(t.clone() if t is not None else None for t in
                                             (intrinsics, distortion, cam_to_map, post_rot, post_tran)))
        if self.splat_cache_size > 0:
            self._splat_cache[(meta, key_vec)] = index
            while len(self._splat_cache) > self.splat_cache_size:
                self._splat_cache.popitem(last=False)
        return index

    def clear_splat_cache(self) -> None:
        self._splat_cache.clear()

    # ------------------------------------------------------------------ network
    def train(self, mode: bool = True) -> "TerrainEncoder":
        """As ``nn.Module.train``, but a frozen trunk (``config.freeze_backbone``) always stays in eval
        mode: its BatchNorm uses the ImageNet running statistics and stochastic depth is off, so its
        features are a fixed function of the image (what lets the trainer cache them)."""
        super().train(mode)
        if self.config.freeze_backbone:
            self.cam_encoder.trunk.eval()
        return self

    def trunk_features(self, images: torch.Tensor):
        """``images [B, N, 3, h, w]`` 0..1 -> the trunk's maps, contiguous: ``(f16 [B, N, 112, h/16,
        w/16], f32 [B, N, 320, h/32, w/32])``, preceded by ``f8 [B, N, 40, h/8, w/8]`` when
        ``config.feature_stride`` is 8. With a frozen trunk these depend on the image only: compute
        them once and pass them to :meth:`forward` as ``trunk_features``."""
        B, N = images.shape[:2]
        x = images.reshape(B * N, *images.shape[2:])
        x = (x - self.image_mean.to(x.dtype)) / self.image_std.to(x.dtype)
        if self.config.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return tuple(f.contiguous().view(B, N, *f.shape[1:]) for f in self.cam_encoder.trunk(x))

    def trunk_feature_shapes(self, batch: int, cams: int) -> list[tuple]:
        """The shapes :meth:`trunk_features` returns for ``batch`` x ``cams`` images."""
        h, w = self.config.image_size
        return [(batch, cams, TRUNK_CHANNELS[s], h // s, w // s) for s in self.cam_encoder.trunk.endpoints]

    def encode_images(self, images: torch.Tensor | None = None, trunk_features=None):
        """``images [B, N, 3, h, w]`` 0..1 (or precomputed ``trunk_features``, see :meth:`trunk_features`)
        -> depth probabilities ``[B, N, D, fh, fw]``, features ``[B, N, C, fh, fw]``.

        The image alone: :meth:`forward` also adds the ground-plane depth prior
        (``config.ground_depth_prior``), which needs the camera geometry."""
        logits, feats = self.depth_logits(images, trunk_features)
        return logits.softmax(2), feats

    def depth_logits(self, images: torch.Tensor | None = None, trunk_features=None):
        """As :meth:`encode_images`, but the depth head's logits ``[B, N, D, fh, fw]`` (before the softmax
        and before any ground-plane prior)."""
        if trunk_features is None:
            if images is None:
                raise ShapeError("encode_images needs images [B, N, 3, h, w] or trunk_features")
            trunk_features = self.trunk_features(images)
        B, N = trunk_features[0].shape[:2]
        maps = [f.reshape(B * N, *f.shape[2:]) for f in trunk_features]
        if self.config.channels_last:
            maps = [f.contiguous(memory_format=torch.channels_last) for f in maps]
        logits, feats = self.cam_encoder.head(*maps)
        fh, fw = logits.shape[-2:]
        return logits.view(B, N, -1, fh, fw), feats.view(B, N, -1, fh, fw)

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, distortion: torch.Tensor | None = None,
                cam_to_map: torch.Tensor | None = None, post_rot: torch.Tensor | None = None,
                post_tran: torch.Tensor | None = None, splat_index: SplatIndex | None = None,
                splat_method: str = "index", return_aux: bool = False,
                trunk_features=None) -> dict[str, torch.Tensor]:
        """Predict terrain maps in the map frame.

        Args:
            images: ``[B, N, 3, h, w]`` RGB in 0..1, ``(h, w) == config.image_size`` (already
                augmented/resized, see :func:`monoforce.encoder.augment_images`). N >= 1 cameras.
            intrinsics: ``[B, N, 3, 3]`` of the *original* images (pixels).
            distortion: ``[B, N, 5]`` plumb_bob ``(k1, k2, p1, p2, k3)``, or None (pinhole).
            cam_to_map: ``[B, N, 4, 4]`` camera optical frame -> map frame
                (``base_to_map @ cam_to_base``), m.
            post_rot: ``[B, N, 3, 3]`` original -> network pixel map (None = identity).
            post_tran: ``[B, N, 3]`` pixels (None = zero).
            splat_index: precomputed :meth:`build_splat_index` for these tensors (skips the cache).
            splat_method: ``"index"`` (fast, default) or ``"cumsum"`` (LSS reference, for checks).
            return_aux: also return ``depth [B, N, D, fh, fw]`` (probabilities), ``bev_mass
                [B, Z, S', S']`` (depth mass per voxel) and ``bev_height [B, Z, S', S']`` m (expected height),
                on the BEV grid (``config.bev_grid``; S' = S unless ``bev_stride > 1``).
            trunk_features: the maps :meth:`trunk_features` returns for these (augmented) images
                (``(f16 [B, N, 112, h/16, w/16], f32 [B, N, 320, h/32, w/32])``, ``f8`` first at
                feature stride 8): the trunk is skipped and
                ``images`` may be None (its shape is still checked when given). Only valid for a
                frozen trunk (``config.freeze_backbone``), whose features do not change in training.

        Returns:
            dict of ``[B, S, S]`` maps (first index along +x, second along +y, ``config.grid``):
            ``height_geom`` H_g m, ``height_diff`` H_d >= 0 m, ``height_terrain`` H_t = H_g - H_d m,
            ``stiffness`` s^-2, ``damping`` s^-1 (per unit point mass), ``friction`` (mu),
            each inside ``self.property_ranges``.
        """
        h, w = self.config.image_size
        if trunk_features is not None:
            if not self.config.freeze_backbone:
                raise ShapeError("trunk_features are only valid with a frozen trunk (config.freeze_backbone): "
                                 "a trained trunk's features change every step")
            strides = self.cam_encoder.trunk.endpoints
            names = ", ".join(f"f{s} [B, N, {TRUNK_CHANNELS[s]}, h/{s}, w/{s}]" for s in strides)
            if len(trunk_features) != len(strides) or trunk_features[0].dim() != 5:
                raise ShapeError(f"trunk_features must be ({names}) for feature_stride "
                                 f"{self.config.feature_stride}, got {len(trunk_features)} tensors")
            B, N = trunk_features[0].shape[:2]
            for k, (f, want) in enumerate(zip(trunk_features, self.trunk_feature_shapes(B, N))):
                check_shape(f"trunk_features[{k}]", f, want)
            if images is not None:
                check_shape("images", images, (B, N, 3, h, w))
        else:
            if images is None or images.dim() != 5:
                raise ShapeError(f"images must have shape [B, Ncam, 3, h, w], got "
                                 f"{None if images is None else list(images.shape)}")
            B, N = images.shape[:2]
            check_shape("images", images, (B, N, 3, h, w))
        if cam_to_map is None:
            raise ShapeError("cam_to_map [B, Ncam, 4, 4] (camera optical frame -> map frame) is required")
        intrinsics, distortion, cam_to_map, post_rot, post_tran = check_camera_inputs(
            intrinsics, distortion, cam_to_map, post_rot, post_tran)
        check_shape("intrinsics", intrinsics, (B, N, 3, 3))
        c = self.config
        if c.ground_depth_prior:
            depth_cells, depth, feats = self._lift_with_ground_prior(
                images, trunk_features, intrinsics, distortion, cam_to_map, post_rot, post_tran)
        else:
            depth, feats = self.encode_images(images, trunk_features)
            depth_cells = depth  # [B, N, D, fh, fw] at the feature cells (what L_depth supervises)
            if c.lift_upsample > 1:
                depth, feats = self.upsample_for_lift(depth, feats)
        if splat_method == "cumsum":
            pts = self.frustum_points(intrinsics, distortion, cam_to_map, post_rot, post_tran)
            vox = splat_cumsum(depth, feats, pts, self.bev_grid, c.z_min, c.z_max, c.z_bins)
            geo = splat_geometry_cumsum(depth, pts, self.bev_grid, c.z_min, c.z_max, c.z_bins)
        elif splat_method == "index":
            index = splat_index if splat_index is not None else self._cached_splat_index(
                intrinsics, distortion, cam_to_map, post_rot, post_tran)
            if index.point_index.device != depth.device:
                index = index.to(depth.device)
            vox = splat(depth, feats, index)  # [B, Z, C, S', S']
            geo = splat_geometry(depth, index)  # [B, Z, 2, S', S']
        else:
            raise ShapeError(f"splat_method must be 'index' or 'cumsum', got {splat_method!r}")
        bev_in, mass, height = self.bev_input(vox, geo)
        if c.depth_point_channels:
            if splat_method != "cumsum":
                pts = self.frustum_points(intrinsics, distortion, cam_to_map, post_rot, post_tran)
            point_count, point_height = splat_points_bilinear(expected_points(depth, pts), self.bev_grid, c.z_min,
                                                              c.z_max)
            bev_in = torch.cat([bev_in, torch.log1p(point_count)[:, None], point_height[:, None]], 1)
        if c.channels_last:
            bev_in = bev_in.contiguous(memory_format=torch.channels_last)
        feats_bev = self.bev(bev_in)
        if c.bev_stride > 1:  # cell centres align: align_corners=False is the grids' own convention
            feats_bev = F.interpolate(feats_bev, size=(self.grid.size, self.grid.size), mode="bilinear",
                                      align_corners=False)
        out = self.heads(feats_bev)
        if return_aux:
            out.update(depth=depth_cells, bev_mass=mass, bev_height=height)
            if c.depth_point_channels:
                out.update(bev_point_count=point_count, bev_point_height=point_height)
        return out

    def _lift_with_ground_prior(self, images, trunk_features, intrinsics, distortion, cam_to_map, post_rot,
                                post_tran):
        """Depth probabilities at the feature cells (what L_depth supervises) and at the lift's rays, and
        the lift's features, with the ground-plane prior (``config.ground_depth_prior``) added to the
        logits at each resolution. The logits, not the probabilities, are upsampled, so that each
        upsampled ray gets the prior of its own crossing, not a blend of its neighbours'."""
        c = self.config
        bins = self.depth_bins.to(intrinsics.dtype)

        def prior(stride):
            with torch.no_grad():
                dg = ground_plane_depth(c.image_size, stride, intrinsics, distortion, cam_to_map, c.height_init,
                                        post_rot, post_tran)
                return ground_depth_log_prior(bins, dg, c.ground_depth_sigma)

        logits, feats = self.depth_logits(images, trunk_features)
        w = self.ground_prior_weight.to(logits.dtype)
        depth_cells = (logits + w * prior(c.feature_stride).to(logits.dtype)).softmax(2)
        if c.lift_upsample == 1:
            return depth_cells, depth_cells, feats
        logits, feats = self.upsample_for_lift(logits, feats)
        return depth_cells, (logits + w * prior(c.lift_stride).to(logits.dtype)).softmax(2), feats

    def upsample_for_lift(self, depth: torch.Tensor, feats: torch.Tensor):
        """``depth [B, N, D, fh, fw]`` (probabilities or logits), ``feats [B, N, C, fh, fw]`` -> the same at
        ``u fh x u fw`` (``config.lift_upsample``), bilinear with pixel-centre alignment (the frustum's convention)."""
        import torch.nn.functional as F

        u = self.config.lift_upsample
        B, N, D, fh, fw = depth.shape
        up = lambda x: F.interpolate(x.reshape(B * N, x.shape[2], fh, fw), scale_factor=u, mode="bilinear",  # noqa: E731
                                     align_corners=False).view(B, N, x.shape[2], u * fh, u * fw)
        return up(depth), up(feats)

    @staticmethod
    def bev_input(vox: torch.Tensor, geo: torch.Tensor):
        """Stack splat features and geometric channels into the BEV net input ``[B, Z*(C+2), S', S']``.

        Geometric channels per z bin: ``log1p(mass)`` and the expected height
        ``sum(p z) / sum(p)`` m (0 where the mass is negligible).
        """
        mass, mz = geo[:, :, 0], geo[:, :, 1]
        height = mz / mass.clamp_min(1e-3) * (mass > 1e-3).to(mz.dtype)
        B, Z, C, S, _ = vox.shape
        x = torch.cat([vox, torch.log1p(mass)[:, :, None], height[:, :, None]], 2)
        return x.reshape(B, Z * (C + 2), S, S), mass, height

    # ------------------------------------------------------------------ inference
    def fused_for_inference(self) -> "TerrainEncoder":
        """A copy in eval mode with every BatchNorm folded into the convolution before it.

        Same outputs up to float round-off, fewer ops (BatchNorm is ~15-20 % of the trunk's
        CPU time). For prediction only: the copy must not be trained (its BN layers are gone),
        and its state dict differs from the original's (save the original).
        """
        import copy

        from torch.nn.utils.fusion import fuse_conv_bn_eval

        model = copy.deepcopy(self).eval()
        model._splat_cache = OrderedDict()
        pairs = []
        trunk = model.cam_encoder.trunk
        pairs.append((trunk, "conv_stem", trunk, "bn0"))
        for block in trunk.blocks:
            if hasattr(block, "_expand_conv"):
                pairs.append((block, "_expand_conv", block, "_bn0"))
            pairs.append((block, "_depthwise_conv", block, "_bn1"))
            pairs.append((block, "_project_conv", block, "_bn2"))
        for mod in model.modules():
            if isinstance(mod, nn.Sequential) and len(mod) >= 2 and isinstance(mod[0], nn.Conv2d) \
                    and isinstance(mod[1], nn.BatchNorm2d):
                pairs.append((mod, "0", mod, "1"))
            if isinstance(mod, ResBlock):
                pairs += [(mod, "c1", mod, "b1"), (mod, "c2", mod, "b2")]
        def get(mod, name):
            return mod[int(name)] if name.isdigit() else getattr(mod, name)

        def put(mod, name, value):
            if name.isdigit():
                mod[int(name)] = value
            else:
                setattr(mod, name, value)

        for cmod, cname, bmod, bname in pairs:
            put(cmod, cname, fuse_conv_bn_eval(get(cmod, cname), get(bmod, bname)))
            put(bmod, bname, nn.Identity())
        return model

    # ------------------------------------------------------------------ checkpoints
    def checkpoint(self) -> dict:
        """``{"config": dict, "property_ranges": dict, "state_dict": ...}`` (use with atomic_save_torch)."""
        return {"config": self.config.to_dict(), "property_ranges": {k: list(v) for k, v in self.property_ranges.items()},
                "state_dict": self.state_dict()}

    @classmethod
    def from_checkpoint(cls, ckpt: dict, map_location=None) -> "TerrainEncoder":
        """Rebuild from :meth:`checkpoint` output (or a path to a saved one); no ImageNet load needed."""
        if not isinstance(ckpt, dict):
            from ..utils.torchfile import load_torch_file  # weights only, errors name the file

            ckpt = load_torch_file(ckpt, "terrain-encoder checkpoint", map_location=map_location or "cpu")
        cfg = dict(ckpt["config"])
        cfg["pretrained"] = False  # the state dict carries the weights
        cfg["property_ranges"] = ckpt.get("property_ranges", cfg.get("property_ranges"))
        model = cls(EncoderConfig.from_dict(cfg))
        model.load_state_dict(ckpt["state_dict"])
        return model
