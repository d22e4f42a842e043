"""What ``skytrace label`` writes: the per-frame trajectory table and ``label.json``.

The table's columns are the output contract of ARCHITECTURE.md (camera frame, metres,
x right, y down, z forward; boxes in pixels); :mod:`skytrace.io.files` writes it as CSV
and Parquet atomically.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from skytrace import __version__
from skytrace.geometry import boxes
from skytrace.io.files import write_json, write_table
from skytrace.labelling import drones
from skytrace.labelling.depth import size_prior_m
from skytrace.types import LabelResult


def trajectory_columns(result: LabelResult) -> dict[str, np.ndarray]:
    """The per-frame table of the output contract (ARCHITECTURE.md)."""
    t2, t3 = result.track2d, result.track3d
    has_box = t2.measured
    nan = np.full(len(t2), np.nan)
    center = t2.observed_center_px
    wh = boxes.sizes(t2.xyxy_px)
    sigma = t3.sigma_m
    return {
        "frame": t2.frame_index,
        "time_s": t2.t_s,
        "u": center[:, 0],
        "v": center[:, 1],
        "w": wh[:, 0],
        "h": wh[:, 1],
        "support": t2.support,
        "confidence": np.where(has_box, t2.confidence, nan),
        "X": t3.state[:, 0],
        "Y": t3.state[:, 1],
        "Z": t3.state[:, 2],
        "VX": t3.state[:, 3],
        "VY": t3.state[:, 4],
        "VZ": t3.state[:, 5],
        "sigma_X": sigma[:, 0],
        "sigma_Y": sigma[:, 1],
        "sigma_Z": sigma[:, 2],
        "measured": t3.measured,
        "z_cue": t3.raw_depth_m,
    }


def label_document(result: LabelResult, parameters: dict[str, Any]) -> dict[str, Any]:
    """``label.json``: class, size prior, intrinsics, counts, timings and every parameter used."""
    slug = result.label.drone_class
    d = drones.get(slug)
    obs = parameters["refine"]["observation"]
    return {
        "skytrace_version": __version__,
        "video": {
            "path": result.video.path,
            "width": result.video.width,
            "height": result.video.height,
            "fps": result.video.fps,
            "duration_s": result.video.duration_s,
            "rotation_deg": result.video.rotation_deg,
        },
        "category": result.label.category,
        "category_confidence": round(result.label.category_confidence, 4),
        "class": slug,
        "class_confidence": round(result.label.confidence, 4),
        "class_source": result.label.source,
        "voted_class": result.label.voted_class,
        "classifier": result.label.classifier,
        "votes": result.label.votes,
        "vote_samples": [
            dict(zip(("frame", "time_s", "category", "confidence", "drone_type"), s, strict=True))
            for s in result.label.samples
        ],
        "dropped": result.label.dropped,
        "size_prior": {
            "slug": slug,
            "name": d.name,
            "length_m": d.length_m,
            "width_m": d.width_m,
            "height_m": d.height_m,
            "diagonal_m": d.diagonal_m,
            "prop_m": d.prop_m,
            "observation": obs,
            "H_real_m": size_prior_m(slug, "height"),
            "W_real_m": size_prior_m(slug, "width"),
            "source": d.source,
        },
        "intrinsics": result.intrinsics.to_dict(),
        "frames": result.frames,
        "frames_with_box": int(result.track2d.measured.sum()),
        "frames_measured_3d": int(result.track3d.measured.sum()),
        "detections_per_expert": result.detections_per_expert,
        "seconds": {k: round(v, 4) for k, v in result.seconds.items()},
        "fps_end_to_end": round(result.frames / max(result.seconds["total"], 1e-9), 2),
        "parameters": parameters,
    }


def write_outputs(
    result: LabelResult, parameters: dict[str, Any], out_dir: str | Path
) -> dict[str, Path]:
    """Write ``trajectory.csv``, ``trajectory.parquet`` and ``label.json`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "csv": out / "trajectory.csv",
        "parquet": out / "trajectory.parquet",
        "label": out / "label.json",
    }
    write_table(trajectory_columns(result), paths["csv"], paths["parquet"])
    write_json(paths["label"], label_document(result, parameters))
    return paths
