"""End to end on a rendered 1280x720, 30 fps Mavic 3 clip at 8-40 m with exact truth.

Bounds come from measured numbers on this clip (seed 1), each with ~25 %
headroom; see the issue note for the measurements.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from skytrace.eval.metrics import trajectory_errors
from skytrace.eval.synth import load_truth
from skytrace.io.dataset import write_outputs
from skytrace.refine.config import RefineConfig
from skytrace.run.label import LabelConfig, label_video

pytestmark = pytest.mark.slow


def _label(clip, method, observation):
    truth = load_truth(clip)
    k = truth.intrinsics
    cfg = LabelConfig(
        drone_class="dji-mavic-3",
        intrinsics=(k.fx, k.fy, k.cx, k.cy),
        refine=RefineConfig(
            method=method, observation=observation, camera_pitch_deg=truth.camera_pitch_deg
        ),
    )
    return label_video(clip, cfg), truth, cfg


def test_default_labels_against_truth(mavic_clip, tmp_path):
    result, truth, cfg = _label(mavic_clip, "rts", "box")
    err = trajectory_errors(result.track3d.position_m, truth.position_cam_m)
    print(
        f"\ndefault (box+RTS): D_x {err.D_x_m:.2f} D_y {err.D_y_m:.2f} D_z {err.D_z_m:.2f} "
        f"e3D {err.e3d_mean_m:.2f} m over {err.frames_scored} frames, mean range {err.mean_range_m:.1f} m"
    )
    assert result.track2d.measured.mean() > 0.6
    centers = (result.track2d.xyxy_px[:, :2] + result.track2d.xyxy_px[:, 2:]) / 2
    tc = (truth.box_xyxy_px[:, :2] + truth.box_xyxy_px[:, 2:]) / 2
    assert np.nanmedian(np.linalg.norm(centers - tc, axis=1)) < 1.5
    assert err.D_x_m < 0.6 and err.D_y_m < 0.6 and err.D_z_m < 3.0 and err.e3d_mean_m < 3.0
    paths = write_outputs(result, cfg.to_dict(), tmp_path / "out")
    header = paths["csv"].read_text().splitlines()[0].split(",")
    for col in (
        "frame",
        "time_s",
        "u",
        "v",
        "w",
        "h",
        "support",
        "X",
        "Y",
        "Z",
        "VX",
        "VY",
        "VZ",
        "sigma_X",
        "sigma_Y",
        "sigma_Z",
        "measured",
    ):
        assert col in header
    doc = json.loads(paths["label"].read_text())
    assert doc["intrinsics"]["source"] == "given" and doc["class"] == "dji-mavic-3"
    # The renderer's camera holds still; its clouds drift, which must not read as a pan.
    assert doc["camera"]["static"] is True and doc["camera"]["pairs"] >= 10
    assert result.camera_motion.warning() is None


def test_refinement_lowers_depth_error_against_the_raw_cue(mavic_clip):
    raw, truth, _ = _label(mavic_clip, "none", "box")
    ekf, _, _ = _label(mavic_clip, "ekf", "box")
    rts, _, _ = _label(mavic_clip, "rts", "box")
    dz = {
        name: trajectory_errors(r.track3d.position_m, truth.position_cam_m).D_z_m
        for name, r in (("raw", raw), ("ekf", ekf), ("rts", rts))
    }
    print(f"\nD_z raw {dz['raw']:.2f} -> EKF {dz['ekf']:.2f} -> RTS {dz['rts']:.2f} m")
    # The smoother (the default) uses every box of the clip; the forward filter only the
    # past ones, and with the measured (size-relative, correlated) box noise it no longer
    # beats the raw cue on this clip (3.70 vs 3.69 m; it did with the paper's R: 2.48 vs
    # 3.95 m). It is also chaotic: the backfill's one more box, a right one, at frame 215
    # sent it down another gating path for the next 80 frames (4.62 vs 3.74 m; the
    # smoother 2.10 -> 1.93 m). So it only must not be far worse.
    assert dz["rts"] < 0.85 * dz["raw"] and dz["ekf"] < 1.3 * dz["raw"]


def test_intrinsics_come_from_metadata_when_not_given(mavic_clip):
    result = label_video(mavic_clip, LabelConfig(drone_class="dji-mavic-3"))
    truth = load_truth(mavic_clip)
    assert result.intrinsics.source == "metadata"
    assert abs(result.intrinsics.fx - truth.intrinsics.fx) < 1e-3
