"""Wavefront OBJ reading (robot meshes, terrain meshes)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DataFormatError


def read_obj(path, what: str = "mesh file") -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``[V, 3]`` float64 and triangles ``[F, 3]`` int64 (0-based) of an OBJ file.

    Polygons are fan-triangulated; negative (relative) indices are resolved. ``what`` names the
    file in error messages (e.g. ``"support_mesh"``).
    """
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"{what} {str(path)!r} does not exist")
    verts, faces = [], []
    with open(path) as f:
        for line in f:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                idx = [int(tok.split("/")[0]) for tok in line.split()[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]  # 1-based; negatives count from the end
                for k in range(1, len(idx) - 1):
                    faces.append([idx[0], idx[k], idx[k + 1]])
    if not verts or not faces:
        raise DataFormatError(f"{what} {str(path)!r} has no vertices or faces")
    return np.asarray(verts, np.float64), np.asarray(faces, np.int64)
