"""Trajectory and classification metrics, named with their units.

Shapes: positions (T, 3) metres in one common frame; rows with NaN in either
input are left out and counted in ``frames_scored``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class TrajectoryErrors:
    D_x_m: float  # mean absolute error per axis (paper Table I)
    D_y_m: float
    D_z_m: float
    e3d_mean_m: float  # mean Euclidean error
    e3d_rmse_m: float
    e3d_paper_m2: float  # the paper's formula: mean squared norm, m²
    depth_rel: float  # mean |ΔZ| / Z
    frames_scored: int
    mean_range_m: float

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


def trajectory_errors(estimate_m: np.ndarray, truth_m: np.ndarray) -> TrajectoryErrors:
    est = np.asarray(estimate_m, float)
    gt = np.asarray(truth_m, float)
    ok = np.all(np.isfinite(est), axis=1) & np.all(np.isfinite(gt), axis=1)
    if not ok.any():
        nan = float("nan")
        return TrajectoryErrors(nan, nan, nan, nan, nan, nan, nan, 0, nan)
    d = est[ok] - gt[ok]
    norm = np.linalg.norm(d, axis=1)
    absd = np.abs(d).mean(axis=0)
    return TrajectoryErrors(
        float(absd[0]),
        float(absd[1]),
        float(absd[2]),
        float(norm.mean()),
        float(np.sqrt((norm**2).mean())),
        float((norm**2).mean()),
        float(np.mean(np.abs(d[:, 2]) / np.abs(gt[ok, 2]))),
        int(ok.sum()),
        float(np.linalg.norm(gt[ok], axis=1).mean()),
    )


def clip_accuracy(predicted: Sequence[str], truth: Sequence[str], clip_frames: int = 30) -> float:
    """Accuracy of majority-vote labels over consecutive clips of ``clip_frames`` frames."""
    pred, gt = np.asarray(predicted, object), np.asarray(truth, object)
    correct = total = 0
    for start in range(0, len(gt) - clip_frames + 1, clip_frames):
        p = pred[start : start + clip_frames]
        g = gt[start : start + clip_frames]
        vals, counts = np.unique(p[p != None], return_counts=True)  # noqa: E711
        gv, gc = np.unique(g, return_counts=True)
        total += 1
        correct += int(len(vals) > 0 and vals[np.argmax(counts)] == gv[np.argmax(gc)])
    return correct / total if total else float("nan")


def center_in_box(centers_px: np.ndarray, boxes_xyxy_px: np.ndarray) -> np.ndarray:
    """(N,) whether centre n (N, 2) lies inside box n (N, 4), pixels; False where either is NaN."""
    c, b = np.asarray(centers_px, float), np.asarray(boxes_xyxy_px, float)
    with np.errstate(invalid="ignore"):
        return (
            (c[:, 0] >= b[:, 0])
            & (c[:, 0] <= b[:, 2])
            & (c[:, 1] >= b[:, 1])
            & (c[:, 1] <= b[:, 3])
        )


def center_in_box_rate(centers_px: np.ndarray, boxes_xyxy_px: np.ndarray) -> float:
    """Fraction of rows whose centre (N, 2) lies inside the box (N, 4); NaN rows left out."""
    ok = np.all(np.isfinite(centers_px), axis=1) & np.all(np.isfinite(boxes_xyxy_px), axis=1)
    if not ok.any():
        return float("nan")
    return float(center_in_box(centers_px[ok], boxes_xyxy_px[ok]).mean())
