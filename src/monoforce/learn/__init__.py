"""Learning: terrain labels fitted through the physics (H_t*), losses, trainers.

Keep this a short list of imports; each owner adds their own line.
"""
from .footprint import footprint_box, footprint_mask
from .fit_terrain import FitBatch, FitConfig, FitResult, fit_terrain
from .labelling import LabellingSummary, label_dataset

__all__ = ["fit_terrain", "FitConfig", "FitResult", "FitBatch", "footprint_mask", "footprint_box",
           "label_dataset", "LabellingSummary"]
