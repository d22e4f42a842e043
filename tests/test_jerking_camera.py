"""A camera that jerks, end to end: a rendered clip filmed as a pan-tilt head that follows
in jumps, labelled with and without aligning to the camera's measured moves."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import render_small, write_video

from skytrace.eval.synth import load_truth
from skytrace.labelling.classify import ClassifyConfig
from skytrace.run.label import LabelConfig, label_video

pytestmark = pytest.mark.slow


def _jerked(src: Path, dst: Path, every: int = 8, step_px: int = 6) -> np.ndarray:
    """``src`` as a camera would film it whose view jumps ``step_px`` right and half that
    down every ``every`` frames, turning back at 40 px; (T, 2) the content's move in each
    frame (pixels)."""
    import cv2

    from skytrace.io.video import iter_frames

    frames, offsets, at, sign = [], [], np.zeros(2), 1.0
    for frame in iter_frames(src, "rgb24"):
        if frame.index and frame.index % every == 0:
            if abs(at[0] + sign * step_px) > 40:
                sign = -sign
            at = at + sign * np.array([step_px, step_px / 2])
        offsets.append(at.copy())
        m = np.array([[1, 0, at[0]], [0, 1, at[1]]], np.float32)
        size = (frame.image.shape[1], frame.image.shape[0])
        frames.append(cv2.warpAffine(frame.image, m, size, borderMode=cv2.BORDER_REFLECT))
    write_video(dst, frames)
    return np.array(offsets)


def _recall(result, truth_xyxy: np.ndarray) -> float:
    """Share of frames with a visible drone whose labelled centre lies in its true box."""
    xyxy = result.track2d.xyxy_px
    centre = (xyxy[:, :2] + xyxy[:, 2:]) / 2
    visible = np.all(np.isfinite(truth_xyxy), axis=1)
    with np.errstate(invalid="ignore"):
        inside = np.all((centre >= truth_xyxy[:, :2]) & (centre <= truth_xyxy[:, 2:]), axis=1)
    return float(inside[visible].mean())


def test_a_jerking_camera_keeps_the_drone_when_aligned(tmp_path):
    clip = render_small(tmp_path / "still.mp4", seed=3)
    truth = load_truth(clip)
    offsets = _jerked(clip, tmp_path / "jerked.mp4")
    moved = truth.box_xyxy_px + np.tile(offsets[: len(truth.box_xyxy_px)], 2)
    k = truth.intrinsics
    base = LabelConfig(drone_class="dji-mavic-3", intrinsics=(k.fx, k.fy, k.cx, k.cy))
    aligned = replace(
        base,
        classify=replace(base.classify, align_lag_frames=True),
        expert_options=(("motion", (("align_camera", True),)),),
    )
    plain = replace(
        base,
        classify=ClassifyConfig(align_lag_frames=False),
        expert_options=(("motion", (("align_camera", False),)),),
    )
    got = {
        name: label_video(tmp_path / "jerked.mp4", cfg)
        for name, cfg in (("aligned", aligned), ("plain", plain))
    }
    still = label_video(clip, aligned)
    recall = {name: _recall(r, moved) for name, r in got.items()}
    labels = {name: (r.label.category, r.label.dropped) for name, r in got.items()}
    print(f"\nrecall: still {_recall(still, truth.box_xyxy_px):.3f}, jerked {recall}, {labels}")
    # Measured (seed 3): still 0.989; jerked 0.917 aligned, 0.000 as before (voted clutter).
    assert _recall(still, truth.box_xyxy_px) > 0.9
    assert recall["aligned"] > 0.8 and labels["aligned"] == ("drone", None)
    assert recall["plain"] < recall["aligned"] - 0.3  # what aligning is for
    assert not got["aligned"].camera_motion.static  # and the camera is still named as turning
