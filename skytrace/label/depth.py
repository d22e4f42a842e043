"""The monocular depth cue of the paper: ẑ = f_y · H_real / h (metres)."""

from __future__ import annotations

import numpy as np


def depth_from_height(h_px: np.ndarray, fy_px: float, size_m: float) -> np.ndarray:
    """Depth (camera z, metres) of an object of apparent height ``size_m`` imaged ``h_px`` tall."""
    h = np.asarray(h_px, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(h > 0, fy_px * size_m / h, np.nan)
