"""Terrain encoder: camera images -> terrain property maps on the physics grid (LSS).

Public API::

    from monoforce.encoder import TerrainEncoder, EncoderConfig, augment_images
    from monoforce.model import build_encoder
    model = build_encoder(EncoderConfig())             # pretrained EfficientNet-Lite0 trunk; the physics'
                                                       # property ranges filled in (TerrainEncoder needs them)
    out = model(images, intrinsics, distortion, cam_to_map, post_rot, post_tran)
    out["height_terrain"]  # [B, H, W] m, map frame, GridSpec convention

See docs/encoder.md.
"""
from .augment import (
    ImageAugmentation,
    apply_augmentation,
    augment_images,
    augmentation_matrix,
    post_transform,
    sample_augmentation,
)
from .backbone import CamEncoder, EfficientNetLite0Trunk, efficientnet_lite0_weights_path
from .bev import BEVNet, TerrainHeads
from .config import PROPERTY_NAMES, AugmentationConfig, EncoderConfig
from .frustum import depth_bins, frustum, frustum_to_map, ground_depth_log_prior, ground_plane_depth
from .model import OUTPUT_KEYS, TerrainEncoder
from .splat import (
    QuickCumsum, SplatIndex, build_splat_index, concat_splat_indices, splat, splat_cumsum, splat_geometry, splat_geometry_cumsum,
    expected_points, splat_points_bilinear,
    voxel_coordinates, voxel_pool_cumsum,
)

__all__ = [
    "TerrainEncoder", "EncoderConfig", "AugmentationConfig", "OUTPUT_KEYS", "PROPERTY_NAMES",
    "CamEncoder", "EfficientNetLite0Trunk", "efficientnet_lite0_weights_path", "BEVNet", "TerrainHeads",
    "depth_bins", "frustum", "frustum_to_map", "ground_plane_depth", "ground_depth_log_prior",
    "SplatIndex", "build_splat_index", "concat_splat_indices", "splat", "splat_cumsum", "splat_geometry", "splat_geometry_cumsum",
    "expected_points", "splat_points_bilinear",
    "voxel_coordinates", "voxel_pool_cumsum", "QuickCumsum",
    "ImageAugmentation", "sample_augmentation", "augmentation_matrix", "post_transform", "apply_augmentation",
    "augment_images",
]
