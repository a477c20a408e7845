"""The paper's outlier rule on path lengths."""

from __future__ import annotations

import numpy as np


def outlier_mask(lengths: np.ndarray, max_std: float) -> np.ndarray:
    """True where a length lies within ``max_std`` standard deviations of the mean."""
    if len(lengths) < 2:
        return np.ones(len(lengths), dtype=bool)
    mean, std = lengths.mean(), lengths.std()
    if std == 0:
        return np.ones(len(lengths), dtype=bool)
    return np.abs(lengths - mean) <= max_std * std
