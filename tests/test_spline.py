from __future__ import annotations

import numpy as np
from scipy.interpolate import make_lsq_spline

from skytrace.labelling.spline import (
    SplineConfig,
    clamped_knots,
    fit_lsq_spline,
    segments,
    smooth_track,
)


def test_lsq_spline_matches_scipy_on_the_same_knots(rng):
    x = np.arange(60.0)
    y = np.column_stack([np.sin(x / 7), np.cos(x / 5)]) * 40 + rng.normal(0, 1.5, (60, 2))
    knots = clamped_knots(0, 59, 5, 3)
    ours = fit_lsq_spline(x, y, knots, 3, ridge=0.0)
    for d in range(2):
        ref = make_lsq_spline(x, y[:, d], knots, k=3)
        np.testing.assert_allclose(ours[:, d], ref.c, atol=1e-8)
        from skytrace.labelling.spline import bspline_basis

        np.testing.assert_allclose(bspline_basis(x, knots, 3) @ ours[:, d], ref(x), atol=1e-8)


def test_default_ridge_changes_a_well_posed_fit_by_far_less_than_a_pixel(rng):
    x = np.arange(40.0)
    y = rng.normal(0, 3, (40, 1)) + x[:, None]
    knots = clamped_knots(0, 39, 5, 3)
    ref = make_lsq_spline(x, y[:, 0], knots, k=3)
    from skytrace.labelling.spline import bspline_basis

    fit = bspline_basis(x, knots, 3) @ fit_lsq_spline(x, y, knots, 3)
    assert np.abs(fit[:, 0] - ref(x)).max() < 1e-2


def test_segments_split_at_long_gaps_only():
    valid = np.ones(100, bool)
    valid[20:25] = False  # 5 missing: bridged
    valid[50:80] = False  # 30 missing: split
    assert segments(valid, 15) == [(0, 50), (80, 100)]


def test_smoothing_reduces_jitter_and_leaves_long_gaps_empty(rng):
    t = np.arange(120)
    truth = np.column_stack([300 + 2.0 * t, 200 + 20 * np.sin(t / 15)])
    noisy = truth + rng.normal(0, 2.0, truth.shape)
    valid = np.ones(120, bool)
    valid[60:90] = False
    out = smooth_track(t, noisy, valid, SplineConfig())
    assert np.isnan(out[60:90]).all()
    err_raw = np.abs(noisy[valid] - truth[valid]).mean()
    err_s = np.abs(out[valid] - truth[valid]).mean()
    assert err_s < 0.7 * err_raw
