"""Dataset: on-disk format (ROUGH layout), validation, loader, torch Dataset, lidar heightmap H_g*."""
from .format import CameraCalibration, SequenceWriter, label_path

__all__ = ["CameraCalibration", "SequenceWriter", "label_path"]
