"""Least-squares cubic B-spline smoothing of a 2D track (paper Sec. IV-A: θ = 3, η = 5).

Each frame touches only θ + 1 basis functions, so the basis is kept as those values and
their first index (Cox–de Boor's local recursion), the normal equations are banded, and a
banded solver fits them: time and memory grow linearly with a segment's length. The dense
basis this replaced took 5.3 s and 0.7 GB for one 300 s segment at 30 frames/s (and four
times the memory at 600 s). The fit is cross-checked against
``scipy.interpolate.make_lsq_spline`` and against the dense basis (:func:`bspline_basis`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, kw_only=True)
class SplineConfig:
    degree: int = 3  # θ, cubic
    knot_spacing_frames: int = 5  # η
    max_gap_frames: int = 15  # longer runs of missing boxes split the track
    min_segment_frames: int = 4  # shorter segments keep their raw centres
    # A box whose centre lies more than this many of the larger box's longest sides per
    # elapsed frame from the last one starts a new segment (0: never): the fused box moved
    # to another object (a second drone, a bird), and one spline through both draws a box
    # in the empty sky between them (halmstad-train's V_DRONE_107, two drones, had its
    # smoothed centre in neither drone's box in 0.8 of its frames). Rendered drones move
    # at most 2.7 sides a frame (`standard` suite's truth, seed 1; 99th percentile 1.6).
    max_jump_sides: float = 3.0


def clamped_knots(x0: float, x1: float, spacing: float, degree: int) -> np.ndarray:
    """Uniform interior knots every ``spacing`` on [x0, x1], ends repeated degree+1 times."""
    n_spans = max(1, int(np.ceil((x1 - x0) / spacing - 1e-9)))
    interior = np.linspace(x0, x1, n_spans + 1)
    return np.concatenate([np.full(degree, x0), interior, np.full(degree, x1)])


def bspline_basis(x: np.ndarray, knots: np.ndarray, degree: int) -> np.ndarray:
    """(len(x), n_coef) B-spline basis matrix; right end included in the last span."""
    x = np.asarray(x, dtype=np.float64)
    t = np.asarray(knots, dtype=np.float64)
    n_coef = len(t) - degree - 1
    # Degree 0: indicator of the span [t_i, t_{i+1}); the last non-empty span is closed.
    b = ((x[:, None] >= t[None, :-1]) & (x[:, None] < t[None, 1:])).astype(np.float64)
    last = np.flatnonzero(t[:-1] < t[1:])[-1]
    b[x >= t[-1], last] = 1.0
    for k in range(1, degree + 1):
        left_den = t[k:-1] - t[: -k - 1]
        right_den = t[k + 1 :] - t[1:-k]
        with np.errstate(divide="ignore", invalid="ignore"):
            left = np.where(left_den > 0, (x[:, None] - t[None, : -k - 1]) / left_den, 0.0)
            right = np.where(right_den > 0, (t[None, k + 1 :] - x[:, None]) / right_den, 0.0)
        b = left * b[:, :-1] + right * b[:, 1:]
    return b[:, :n_coef]


def local_basis(x: np.ndarray, knots: np.ndarray, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """The nonzero basis values at each x: (N, degree+1) values of basis functions
    ``first[i] .. first[i] + degree``, and ``first`` (N,). Rows of :func:`bspline_basis`
    without their zeros (right end included in the last span, as there)."""
    x = np.asarray(x, dtype=np.float64)
    t = np.asarray(knots, dtype=np.float64)
    n_coef = len(t) - degree - 1
    span = np.clip(np.searchsorted(t, x, side="right") - 1, degree, n_coef - 1)
    values = np.zeros((len(x), degree + 1))
    values[:, 0] = 1.0
    left = np.zeros((len(x), degree + 1))
    right = np.zeros((len(x), degree + 1))
    for j in range(1, degree + 1):  # The NURBS Book, A2.2, on every x at once
        left[:, j] = x - t[span + 1 - j]
        right[:, j] = t[span + j] - x
        saved = np.zeros(len(x))
        for r in range(j):
            den = right[:, r + 1] + left[:, j - r]
            temp = np.divide(values[:, r], den, out=np.zeros(len(x)), where=den != 0)
            values[:, r] = saved + right[:, r + 1] * temp
            saved = left[:, j - r] * temp
        values[:, j] = saved
    return values, span - degree


def fit_lsq_spline(
    x: np.ndarray, y: np.ndarray, knots: np.ndarray, degree: int, ridge: float = 1e-8
) -> np.ndarray:
    """Coefficients (n_coef, D) of the least-squares spline through (x, y (N, D)).

    A tiny second-difference penalty keeps the system solvable when a knot
    span holds no data (a bridged gap); it changes a well-posed fit by far
    less than a pixel. The normal equations are banded (bandwidth ``degree``).
    """
    from scipy.linalg import solve_banded

    n_coef = len(knots) - degree - 1
    values, first = local_basis(x, knots, degree)
    y = np.asarray(y, dtype=np.float64).reshape(len(values), -1)
    band = max(degree, 2)  # the second-difference penalty reaches two coefficients away
    # ab[band + i - j, j] = lhs[i, j] (scipy's banded layout), both triangles.
    ab = np.zeros((2 * band + 1, n_coef))
    for a in range(degree + 1):
        for b in range(degree + 1):
            w = np.bincount(first + b, weights=values[:, a] * values[:, b], minlength=n_coef)
            ab[band + a - b] += w
    if n_coef >= 3:
        diff2 = (1.0, -2.0, 1.0)
        k = np.arange(n_coef - 2)
        for a in range(3):
            for b in range(3):
                w = np.bincount(
                    k + b, weights=np.full(len(k), diff2[a] * diff2[b]), minlength=n_coef
                )
                ab[band + a - b] += ridge * len(values) * w
    rhs = np.zeros((n_coef, y.shape[1]))
    for a in range(degree + 1):
        for d in range(y.shape[1]):
            rhs[:, d] += np.bincount(first + a, weights=values[:, a] * y[:, d], minlength=n_coef)
    return np.asarray(solve_banded((band, band), ab, rhs))


def evaluate(x: np.ndarray, knots: np.ndarray, degree: int, coef: np.ndarray) -> np.ndarray:
    """(len(x), D) values of the spline with coefficients ``coef`` (n_coef, D) at x."""
    values, first = local_basis(x, knots, degree)
    idx = first[:, None] + np.arange(degree + 1)
    return np.einsum("nk,nkd->nd", values, coef[idx])


def segments(
    valid: np.ndarray, max_gap: int, starts_anew: np.ndarray | None = None
) -> list[tuple[int, int]]:
    """[start, stop) index ranges of valid samples, split where more than ``max_gap`` are
    missing, and before every valid sample that ``starts_anew`` (bool, like ``valid``) marks."""
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return []
    cut = np.diff(idx) > max_gap + 1
    if starts_anew is not None:
        cut |= np.asarray(starts_anew, bool)[idx[1:]]
    breaks = np.flatnonzero(cut)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    stops = np.concatenate([idx[breaks], [idx[-1]]]) + 1
    return list(zip(starts.tolist(), stops.tolist(), strict=True))


def jumps(
    frames: np.ndarray, cxcywh: np.ndarray, valid: np.ndarray, max_sides: float
) -> np.ndarray:
    """(T,) bool: the valid boxes (centre x, y, width, height in pixels) whose centre lies
    more than ``max_sides`` of the larger longest side per elapsed frame from the previous
    valid box's; all False where ``max_sides`` is 0."""
    out = np.zeros(len(valid), bool)
    idx = np.flatnonzero(valid)
    if max_sides <= 0 or len(idx) < 2:
        return out
    b = np.asarray(cxcywh, np.float64)[idx]
    step = np.hypot(*np.diff(b[:, :2], axis=0).T)
    side = np.max(b[:, 2:], axis=1)
    elapsed = np.diff(np.asarray(frames, np.float64)[idx])
    out[idx[1:]] = step > max_sides * np.maximum(side[1:], side[:-1]) * elapsed
    return out


def smooth_track(
    frames: np.ndarray,
    values: np.ndarray,
    valid: np.ndarray,
    config: SplineConfig = SplineConfig(),
    starts_anew: np.ndarray | None = None,
) -> np.ndarray:
    """Smooth (T, D) ``values`` over ``frames`` where ``valid``; NaN outside every segment.

    Inside a segment, missing frames (a gap up to ``max_gap_frames``) get the
    spline's value, so short dropouts are bridged and long ones are not. A valid frame
    that ``starts_anew`` marks begins a segment of its own.
    """
    out = np.full(np.shape(values), np.nan, dtype=np.float64)
    for start, stop in segments(valid, config.max_gap_frames, starts_anew):
        sel = slice(start, stop)
        x = frames[sel].astype(np.float64)
        ok = valid[sel]
        if ok.sum() < max(config.min_segment_frames, config.degree + 1):
            out[sel][ok] = values[sel][ok]
            continue
        knots = clamped_knots(x[0], x[-1], config.knot_spacing_frames, config.degree)
        coef = fit_lsq_spline(x[ok], values[sel][ok], knots, config.degree)
        out[sel] = evaluate(x, knots, config.degree, coef)
    return out
