"""The static-view test the labeller runs: a turning camera is measured and named, a still
one (noise, a moving target, drifting texture of its own) is not."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from skytrace.labelling.camera_motion import (
    CameraMotionSampler,
    StaticViewConfig,
    camera_motion,
    small_grey,
)
from skytrace.types import CameraMotion, Frame, FusedBox

FPS = 30.0
NO_BOX = FusedBox(0, 0.0, np.full(4, np.nan), 0.0, 0)


def _scene(rng, h=360, w=640, margin=400):
    """A smooth textured background larger than the frame (so it can pan), grey levels."""
    import cv2

    noise = rng.normal(0, 1, (h + 2 * margin, w + 2 * margin)).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), 6)
    return np.clip(128 + tex / tex.std() * 30, 0, 255).astype(np.uint8)


def _frames(rng, pan_px_per_frame: float, n: int = 90, h=360, w=640, margin=400):
    scene = _scene(rng, h, w, margin)
    for i in range(n):
        x = margin + int(round(i * pan_px_per_frame))
        img = scene[margin : margin + h, x : x + w].copy()
        img = np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
        yield Frame(i, i / FPS, img)


@pytest.mark.parametrize("pan", [0.0, 2.0, 4.0])
def test_a_pan_is_measured_at_its_angular_speed_and_a_still_camera_is_static(rng, pan):
    fx = 600.0  # at 640 px: HFOV about 56 degrees
    sampler = CameraMotionSampler(fx, 640)
    for frame in _frames(rng, pan):
        sampler(frame, NO_BOX)
    got = sampler.result()
    assert got.pairs == 5  # 3 s at 2 Hz: 6 samples, 5 pairs
    expected = math.degrees(pan * FPS / fx)  # px/frame -> rad/s -> deg/s
    assert got.median_deg_s == pytest.approx(expected, abs=0.15)
    if pan == 0:
        assert got.static and got.warning() is None and got.static_share == 1.0
    else:  # 5.7 and 11.5 deg/s: well past the 1 deg/s at which p(static) is one half
        assert not got.static and got.static_share == 0.0
        assert "the camera turns" in got.warning() and "static camera" in got.warning()


def test_a_target_crossing_a_still_view_does_not_make_it_turn(rng):
    frames = list(_frames(rng, 0.0))
    for f in frames:  # a dark 30 px object crossing the view at 10 px a frame
        x = 20 + 10 * f.index % 560
        f.image[150:180, x : x + 30] = 20
    sampler = CameraMotionSampler(600.0, 640)
    for f in frames:
        sampler(f, NO_BOX)
    assert sampler.result().static


def test_a_blank_sky_has_nothing_to_measure_and_counts_as_static():
    sampler = CameraMotionSampler(600.0, 640)
    for i in range(60):
        sampler(Frame(i, i / FPS, np.full((360, 640), 200, np.uint8)), NO_BOX)
    got = sampler.result()
    assert got.pairs == 0 and got.static and got.to_dict()["median_deg_s"] is None


def test_the_measure_is_the_offline_scorers(rng):
    """Acquisition and labelling judge a view with the same function and thresholds."""
    from skytrace.acquisition.offline_scorer import OfflineScorerConfig, _static_view

    assert _static_view(OfflineScorerConfig()) == StaticViewConfig()
    a, b = (small_grey(f.image, 320) for f in list(_frames(rng, 3.0, n=16))[::15])
    p_static, speed = camera_motion(a, b, 0.5, 300.0, StaticViewConfig())
    assert speed == pytest.approx(math.degrees(45 / 2 / 300.0) / 0.5, abs=0.3)
    assert p_static < 0.01
    assert CameraMotion(3, 0.2, 2 / 3).static and not CameraMotion(3, 2.0, 1 / 3).static


def test_measuring_leaves_the_frames_as_they_were(rng):
    # OpenCV 4.x's phaseCorrelate windows its inputs in place; the sampler then compared
    # windowed frames and called a still camera turning.
    a, b = (small_grey(f.image, 320) for f in list(_frames(rng, 0.0, n=16))[::15])
    a0, b0 = a.copy(), b.copy()
    camera_motion(a, b, 0.5, 300.0, StaticViewConfig())
    np.testing.assert_array_equal(a, a0)
    np.testing.assert_array_equal(b, b0)


def _textured(rng, h=90, w=160):
    import cv2

    tex = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 2)
    return (128 + tex / tex.std() * 30).astype(np.float32)


def _moved(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """``image`` with its content moved by (dx, dy) pixels."""
    import cv2

    m = np.array([[1, 0, dx], [0, 1, dy]], np.float32)
    size = (image.shape[1], image.shape[0])
    return cv2.warpAffine(image, m, size, borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("shift", [(2.5, -1.5), (-6.0, 0.75), (0.0, 4.0)])
def test_image_shift_measures_a_jerk_of_the_view(rng, shift):
    from skytrace.labelling.camera_motion import ImageShiftConfig, image_shift

    a = _textured(rng)
    b = _moved(a, *shift) + rng.normal(0, 1.0, a.shape).astype(np.float32)
    got = image_shift(a, b, ImageShiftConfig())
    assert got == pytest.approx(shift, abs=0.15)


def test_image_shift_keeps_none_for_a_still_view_noise_or_a_blank_sky(rng):
    from skytrace.labelling.camera_motion import ImageShiftConfig, image_shift

    cfg = ImageShiftConfig()
    a = _textured(rng)
    noisy = a + rng.normal(0, 2.0, a.shape).astype(np.float32)
    assert image_shift(a, noisy, cfg) == (0.0, 0.0)
    blank = np.full((90, 160), 200, np.float32)
    assert image_shift(blank, blank + 0.2, cfg) == (0.0, 0.0)  # nothing to measure


def test_image_shift_does_not_follow_an_object_across_a_blank_sky(rng):
    """A dark object moving 4 px on a noisy, otherwise empty sky: the shift that carries it
    explains most of the frame's change, but only in its own cell of the grid; masked,
    nothing is left that moved at all."""
    from skytrace.labelling.camera_motion import ImageShiftConfig, image_shift

    cfg = ImageShiftConfig()
    a = 200 + rng.normal(0, 2.0, (90, 160)).astype(np.float32)
    b = 200 + rng.normal(0, 2.0, (90, 160)).astype(np.float32)
    a[40:48, 50:58] = 40
    b[40:48, 54:62] = 40
    assert image_shift(a, b, cfg) == (0.0, 0.0)
    boxes = np.array([[50.0, 40.0, 58.0, 48.0], [54.0, 40.0, 62.0, 48.0]])
    assert image_shift(a, b, cfg, boxes) == (0.0, 0.0)
    # The same object with one cell enough, as before the grid: it is followed.
    assert image_shift(a, b, replace(cfg, min_tiles=1))[0] == pytest.approx(4.0, abs=0.3)
