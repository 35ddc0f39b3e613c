"""Dataset: on-disk format (ROUGH layout), validation, loader, torch Dataset, lidar heightmap H_g*.

See ``docs/data.md`` for the layout and the Sample schema.
"""
from .format import (CameraCalibration, SequenceWriter, label_path, read_label_status, stamp_to_str, str_to_stamp,
                     write_label)
from .sequence import Sequence, Truth, find_sequences, is_sequence_dir, load_sequence
from .heightmap import HeightmapConfig, interpolate_holes, lidar_heightmap
from .dataset import MonoforceDataset, Sample, collate_samples, make_sample, resample_truth

__all__ = [
    "CameraCalibration", "SequenceWriter", "label_path", "read_label_status", "write_label", "stamp_to_str",
    "str_to_stamp",
    "Sequence", "Truth", "find_sequences", "is_sequence_dir", "load_sequence",
    "HeightmapConfig", "interpolate_holes", "lidar_heightmap",
    "MonoforceDataset", "Sample", "collate_samples", "make_sample", "resample_truth",
]
