"""Batch buckets: the stability kernels see their batches padded to a few sizes, so that jit
compiles few shapes (at most 25% of a padded batch is waste)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["bucket", "pad_rows"]


def bucket(n: int, min_batch: int) -> int:
    """Padded batch size for ``n`` samples: at least ``min_batch``, at most 25% waste, few shapes."""
    n = max(n, min_batch)
    step = 1 << max(int(math.floor(math.log2(n))) - 2, 0)
    return -(-n // step) * step


def pad_rows(x: np.ndarray, min_rows: int = 8) -> np.ndarray:
    """``x`` (N, ...) padded to ``bucket(N, min_rows)`` rows by repeating row 0 (a valid input)."""
    n = x.shape[0]
    return np.concatenate([x, np.repeat(x[:1], bucket(n, min_rows) - n, axis=0)])
