"""Scoring a labelled clip in the Halmstad layout, on a tiny clip written here."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from skytrace.eval.halmstad import read_all_labels, read_labels, score_clip
from skytrace.io.files import VideoWriter
from skytrace.labelling.classify import ClassifyConfig
from skytrace.run.label import LabelConfig


def _two_object_clip(root: Path) -> dict[str, str]:
    """A dark square crossing a bright sky, labelled first in every frame, then a second
    object (another drone, far from it) labelled after it, as Halmstad's two-drone clips
    are."""
    (root / "videos").mkdir(parents=True)
    (root / "labels").mkdir()
    name = "V_DRONE_900"
    rng = np.random.default_rng(0)
    with (root / "labels" / f"{name}_LABELS.csv").open("w") as fh:
        fh.write("frame,label,x,y,width,height\n")
        with VideoWriter(root / "videos" / f"{name}.mp4", 320, 240, 30.0) as video:
            for f in range(60):
                img = np.clip(rng.normal(200, 2.0, (240, 320, 3)), 0, 255).astype(np.uint8)
                x, y = 40 + 3 * f, 60
                cv2.rectangle(img, (x, y), (x + 11, y + 11), (40, 40, 40), -1)
                video.write(img)
                fh.write(f"{f},DRONE,{x - 2},{y - 2},16,16\n")
                fh.write(f"{f},DRONE,{250 - f},{180},16,16\n")
    return {"clip": name, "class": "DRONE", "distance_bin": "CLOSE"}


def test_every_labelled_object_of_a_frame_is_read(tmp_path):
    meta = _two_object_clip(tmp_path)
    path = tmp_path / "labels" / f"{meta['clip']}_LABELS.csv"
    both = read_all_labels(path, 62)
    assert both.shape == (62, 2, 4)
    np.testing.assert_array_equal(both[5, 0], [53, 58, 69, 74])
    np.testing.assert_array_equal(both[5, 1], [245, 180, 261, 196])
    assert np.isnan(both[60:]).all()  # frames past the labels
    np.testing.assert_array_equal(read_labels(path, 62), both[:, 0])


def test_a_box_on_either_labelled_object_counts(tmp_path):
    """The labeller follows the first object; it was once scored against the last one a
    frame lists only, so on clips of two drones it scored 0."""
    meta = _two_object_clip(tmp_path)
    score = score_clip(tmp_path, meta, LabelConfig(classify=ClassifyConfig(classifier=None)))
    assert score.labelled_frames == 60
    assert score.center_in_box > 0.7
    assert score.false_box_rate < 0.05
    assert score.median_center_error_px < 3.0
