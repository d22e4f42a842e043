"""Axis-aligned boxes in pixels: IoU and conversions.

Boxes are ``xyxy`` (x_min, y_min, x_max, y_max) in pixels, origin at the top-left
pixel corner, as everywhere in skytrace (see :mod:`skytrace.types`). Every function
takes ``(..., 4)`` arrays and works row-wise, so one box and a batch go through the
same code.
"""

from __future__ import annotations

import numpy as np


def centers(xyxy_px: np.ndarray) -> np.ndarray:
    """(..., 2) box centres (u, v) in pixels."""
    b = np.asarray(xyxy_px)
    return (b[..., :2] + b[..., 2:]) / 2


def sizes(xyxy_px: np.ndarray) -> np.ndarray:
    """(..., 2) box widths and heights (w, h) in pixels."""
    b = np.asarray(xyxy_px)
    return b[..., 2:] - b[..., :2]


def longest_side(xyxy_px: np.ndarray) -> np.ndarray:
    """(...,) the larger of width and height, pixels."""
    return np.max(sizes(xyxy_px), axis=-1)


def to_cxcywh(xyxy_px: np.ndarray) -> np.ndarray:
    """(..., 4) centre and size (cx, cy, w, h), pixels."""
    return np.concatenate([centers(xyxy_px), sizes(xyxy_px)], axis=-1)


def from_cxcywh(cxcywh_px: np.ndarray) -> np.ndarray:
    """(..., 4) xyxy boxes from centre and size, pixels."""
    b = np.asarray(cxcywh_px, dtype=np.float64)
    half = b[..., 2:] / 2
    return np.concatenate([b[..., :2] - half, b[..., :2] + half], axis=-1)


def iou_matrix(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> np.ndarray:
    """(N, M) intersection over union of boxes (N, 4) and (M, 4), xyxy pixels.

    Degenerate (zero-area) pairs give 0, not NaN.
    """
    a = np.asarray(a_xyxy, dtype=np.float64)[:, None, :]
    b = np.asarray(b_xyxy, dtype=np.float64)[None, :, :]
    iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = iw * ih
    area_a = np.prod(np.clip(sizes(a), 0, None), axis=-1)
    area_b = np.prod(np.clip(sizes(b), 0, None), axis=-1)
    union = area_a + area_b - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / union, 0.0)
