from __future__ import annotations

import numpy as np
from scipy.interpolate import make_lsq_spline

from skytrace.labelling.spline import (
    SplineConfig,
    clamped_knots,
    fit_lsq_spline,
    jumps,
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


def test_a_jump_to_another_object_starts_a_segment_and_a_fast_drone_does_not():
    t = np.arange(12)
    # A 10 px drone flying 25 px a frame (2.5 sides), missing frame 5, then two frames on a
    # second object 200 px away, then the drone again (4 frames on, 100 px further).
    boxes = np.column_stack(
        [100 + 25.0 * t, np.full(12, 300.0), np.full(12, 10.0), np.full(12, 10.0)]
    )
    boxes[[7, 8], :2] = [[600.0, 100.0], [601.0, 101.0]]
    valid = np.ones(12, bool)
    valid[5] = False
    moved = jumps(t, boxes, valid, 3.0)
    assert np.flatnonzero(moved).tolist() == [7, 9]  # the gap at 5 allows two frames' travel
    assert not jumps(t, boxes, valid, 0.0).any()  # off
    assert segments(valid, 15, moved) == [(0, 7), (7, 9), (9, 12)]


def test_smoothing_never_draws_a_box_between_two_objects_the_track_alternates_on(rng):
    # Fusion's box alternates between two drones 200 px apart, a few frames each.
    from skytrace.labelling.track2d import track_from_fused
    from skytrace.types import FusedBox

    t = np.arange(90)
    a = np.column_stack([300 + 1.5 * t, 200 + 0.5 * t])
    b = np.column_stack([500 - 1.0 * t, 300 + 0.2 * t])
    on_b = (t // 7) % 3 == 2
    centre = np.where(on_b[:, None], b, a) + rng.normal(0, 0.5, (90, 2))
    fused = [
        FusedBox(int(k), k / 30, np.concatenate([c - 6, c + 6]), 0.8, 2)
        for k, c in zip(t, centre, strict=True)
    ]
    track = track_from_fused(fused, SplineConfig())
    truth = np.where(on_b[:, None], b, a)
    assert np.abs(track.center_px - truth).max() < 3.0
    # One spline through both (the old behaviour) puts the box tens of pixels off either.
    blended = track_from_fused(fused, SplineConfig(max_jump_sides=0.0))
    assert np.abs(blended.center_px - truth).max() > 30.0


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


def test_local_basis_is_the_dense_basis_without_its_zeros(rng):
    from skytrace.labelling.spline import bspline_basis, local_basis

    knots = clamped_knots(3.0, 97.0, 5, 3)
    x = np.concatenate([[3.0, 97.0], rng.uniform(3, 97, 200), knots[3:-3]])  # ends, knots
    dense = bspline_basis(x, knots, 3)
    values, first = local_basis(x, knots, 3)
    rebuilt = np.zeros_like(dense)
    rows = np.arange(len(x))[:, None]
    rebuilt[rows, first[:, None] + np.arange(4)] = values
    np.testing.assert_allclose(rebuilt, dense, atol=1e-14)
    np.testing.assert_allclose(values.sum(axis=1), 1.0, atol=1e-14)  # partition of unity


def test_banded_fit_equals_the_dense_normal_equations_on_a_long_gappy_track(rng):
    """The banded solve is the dense least-squares system it replaced, ridge included."""
    from skytrace.labelling.spline import bspline_basis, evaluate

    x = np.arange(1500.0)
    keep = rng.random(1500) > 0.3
    keep[400:412] = False  # a bridged gap: spans with no data lean on the ridge
    y = np.column_stack([np.sin(x / 40) * 50, x * 0.3]) + rng.normal(0, 1, (1500, 2))
    knots = clamped_knots(0, 1499, 5, 3)
    basis = bspline_basis(x[keep], knots, 3)
    n_coef = basis.shape[1]
    d2 = np.diff(np.eye(n_coef), n=2, axis=0)
    lhs = basis.T @ basis + 1e-8 * keep.sum() * (d2.T @ d2)
    dense = np.linalg.solve(lhs, basis.T @ y[keep])
    banded = fit_lsq_spline(x[keep], y[keep], knots, 3)
    np.testing.assert_allclose(banded, dense, atol=1e-8)
    np.testing.assert_allclose(
        evaluate(x, knots, 3, banded), bspline_basis(x, knots, 3) @ dense, atol=1e-8
    )
