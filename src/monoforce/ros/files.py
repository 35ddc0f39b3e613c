"""Map and trajectory ``.npz`` files of the library, as ``monoforce ros export`` reads them.

Every file below is understood without options:

* ``monoforce predict``: ``terrain.npz`` (``height_geom``, ``height_terrain``, ``height_diff``,
  ``stiffness``, ``damping``, ``friction``, ``visible`` (blanks the cells no camera sees),
  ``resolution``, ``size``, ``extent``) and
  ``trajectory.npz`` (``t``, ``x``, ``R``, ...);
* ``monoforce fit-terrain`` labels ``SEQ/labels/<stamp>.npz`` (``height``, ``mask``, properties,
  ``grid_resolution``, report scalars): ``mask`` blanks cells (NaN) instead of becoming a layer;
* ``monoforce plan``: ``costmap.npz`` (``expected``, ``worst``, ``untraversable``, ``count``,
  ``height``, ``resolution``) and ``path.npz`` (``t``, ``x``, ``R``);
* ``monoforce simulate``: ``trajectory.npz`` (``height`` map plus per-step arrays, which are not
  maps and are left out);
* hand-made files: ``[H, W]`` layers, or ``[N, H, W]`` layers with ``stamps [N]`` s.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from ..errors import DataFormatError
from .messages import LAYER_ALIASES, LAYERS

#: keys holding the cell size, m, in the order they are looked up
RESOLUTION_KEYS = ("resolution", "grid_resolution")
#: keys holding the validity mask of every layer (True = valid): a label's W_t, predict's camera visibility
MASK_KEYS = ("mask", "visible")
#: keys that hold per-map stamps, s
STAMP_KEYS = ("stamps",)


@dataclass
class MapFile:
    """The layers of a map file, batched: ``layers[name] [N, H, W]``, ``mask [N, H, W]`` or None."""

    layers: dict
    resolution: float | None
    stamps: np.ndarray | None
    mask: np.ndarray | None
    ignored: list = field(default_factory=list)

    @property
    def count(self) -> int:
        return len(next(iter(self.layers.values())))


def _known(name: str) -> bool:
    return name in LAYERS or name in LAYER_ALIASES


def read_map_arrays(arrays: dict, what: str = "maps") -> MapFile:
    """Split the arrays of a map ``.npz`` into layers, resolution, stamps and mask (see module doc).

    The map shape ``[H, W]`` is the trailing shape shared by most arrays with a known layer name
    (:data:`LAYERS`, :data:`LAYER_ALIASES`), or by most 2-D/3-D arrays when none has one; arrays of another shape (per-step data of a trajectory file) are
    left out and listed in ``ignored``. ``[H, W]`` layers next to ``[N, H, W]`` ones repeat for
    every map.
    """
    arrays = dict(arrays)
    res = next((float(np.asarray(arrays.pop(k))) for k in RESOLUTION_KEYS if k in arrays), None)
    for k in RESOLUTION_KEYS:
        arrays.pop(k, None)
    stamps = next((np.asarray(arrays.pop(k), dtype=np.float64).reshape(-1) for k in STAMP_KEYS if k in arrays), None)
    mask = next((np.asarray(arrays[k]).astype(bool) for k in MASK_KEYS if k in arrays), None)
    for k in MASK_KEYS:
        arrays.pop(k, None)
    cands = {k: a for k, a in arrays.items() if a.ndim in (2, 3) and a.dtype.kind in "fiub"}
    if not cands:
        raise DataFormatError(f"{what} holds no [H, W] or [N, H, W] layer; arrays: "
                              + ", ".join(f"{k} {list(np.shape(a))}" for k, a in arrays.items()))
    known = {k: a for k, a in cands.items() if _known(k)}
    votes = Counter(a.shape[-2:] for a in (known or cands).values())
    hw = max(votes, key=votes.get)
    layers = {k: a for k, a in cands.items() if a.shape[-2:] == hw}
    ignored = sorted(set(arrays) - set(layers))
    ns = {len(a) for a in layers.values() if a.ndim == 3}
    if len(ns) > 1:
        raise DataFormatError(f"{what}: batched layers disagree on the number of maps: "
                              + ", ".join(f"{k} {list(a.shape)}" for k, a in layers.items() if a.ndim == 3))
    n = ns.pop() if ns else 1
    layers = {k: (a if a.ndim == 3 else np.broadcast_to(a, (n, *hw))).astype(np.float32) for k, a in layers.items()}
    if mask is not None:
        if mask.shape[-2:] != hw or mask.ndim not in (2, 3) or (mask.ndim == 3 and len(mask) != n):
            raise DataFormatError(f"{what}: mask has shape {list(mask.shape)}, the layers {[n, *hw]}")
        mask = np.broadcast_to(mask, (n, *hw))
    if stamps is not None and len(stamps) != n:
        raise DataFormatError(f"{what}: stamps has {len(stamps)} entries for {n} maps")
    return MapFile(layers, res, stamps, mask, ignored)
