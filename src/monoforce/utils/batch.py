"""The one accessor for batches that are either dicts (``collate_samples``, user code) or objects with
attributes (``Sample``, ``FitBatch``, dataclasses)."""
from __future__ import annotations


def batch_field(batch, name: str, default=None):
    """``batch[name]`` for a mapping, ``batch.name`` otherwise; ``default`` when absent."""
    if isinstance(batch, dict):
        return batch.get(name, default)
    return getattr(batch, name, default)
