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


def cut_by_frame(
    xyxy_px: np.ndarray, width_px: int, height_px: int, margin_px: float = 1.0
) -> np.ndarray:
    """(N,) bool: boxes (N, 4) that reach within ``margin_px`` of the frame's edge, where
    the object may go on beyond it (its box measures the visible part only); False for
    NaN rows."""
    b = np.asarray(xyxy_px, dtype=np.float64).reshape(-1, 4)
    with np.errstate(invalid="ignore"):
        return (
            (b[:, 0] < margin_px)
            | (b[:, 1] < margin_px)
            | (b[:, 2] > width_px - margin_px)
            | (b[:, 3] > height_px - margin_px)
        )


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
    a = np.asarray(a_xyxy, dtype=np.float64)
    b = np.asarray(b_xyxy, dtype=np.float64)
    # Few numpy calls, no np.clip or np.prod (their Python wrappers cost more than the
    # arithmetic): fusion and the tracker call this on a handful of boxes every frame, with
    # the interpreter lock held while experts' threads wait for it.
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    wh = np.minimum(a[:, None, 2:], b[None, :, 2:]) - lo
    np.maximum(wh, 0.0, out=wh)
    inter = wh[..., 0] * wh[..., 1]
    sa = np.maximum(a[:, 2:] - a[:, :2], 0.0)
    sb = np.maximum(b[:, 2:] - b[:, :2], 0.0)
    union = (sa[:, 0] * sa[:, 1])[:, None] + (sb[:, 0] * sb[:, 1])[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
