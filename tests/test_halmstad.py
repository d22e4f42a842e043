"""Real footage: the Halmstad clips with hand-drawn boxes (../shared/data/halmstad).

Bounds are the measured values with headroom (see the issue note); the
paper-level goals (centre in box >= 0.9) are not yet met and are not
asserted.
"""

from __future__ import annotations

import pytest
from conftest import HALMSTAD

from skytrace.eval.halmstad import overall, read_clips, score_clip, static_drone_clips
from skytrace.run.label import LabelConfig

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not (HALMSTAD / "clips.csv").exists(), reason="shared data not present"),
]


def test_static_drone_clips_2d_scores():
    rows = static_drone_clips(read_clips(HALMSTAD))
    scores = [score_clip(HALMSTAD, r, LabelConfig()) for r in rows]
    for s in scores:
        print(
            f"{s.clip}: in-box {s.center_in_box:.3f} median {s.median_center_error_px:.1f} px "
            f"false {s.false_box_rate:.3f}"
        )
    tot = overall(scores)
    print(tot)
    assert tot["center_in_box"] > BOUND_RECALL
    assert tot["median_center_error_px"] < 3.0  # measured 1.7
    assert tot["false_box_rate"] < 0.03  # measured 0.006


BOUND_RECALL = 0.7  # measured 0.810 on 14 clips
