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
from skytrace.io.files import atomic_path, stale_temporaries, write_json, write_table
from skytrace.labelling import drones
from skytrace.labelling.depth import size_prior_m
from skytrace.types import LabelResult

#: The unit of every trajectory column (Parquet field metadata ``unit``).
UNITS = {
    "frame": "frame index",
    "time_s": "s",
    **dict.fromkeys(("u", "v", "w", "h", "x0", "y0", "x1", "y1"), "px"),
    **dict.fromkeys(("raw_x0", "raw_y0", "raw_x1", "raw_y1"), "px"),
    "support": "experts",
    "confidence": "1",
    **dict.fromkeys(("X", "Y", "Z", "sigma_X", "sigma_Y", "sigma_Z", "z_cue"), "m"),
    **dict.fromkeys(("VX", "VY", "VZ"), "m/s"),
    "measured": "bool",
}

#: Decimals kept in the CSV: a microsecond, a thousandth of a pixel, a tenth of a millimetre.
_DECIMALS_BY_UNIT = {"s": 6, "px": 3, "m": 4, "m/s": 4, "1": 4}
CSV_DECIMALS = {n: _DECIMALS_BY_UNIT[u] for n, u in UNITS.items() if u in _DECIMALS_BY_UNIT}

FRAME_CONVENTION = (
    "camera frame: metres, x right, y down, z forward (optical axis); image: pixels, origin at "
    "the top-left corner of the top-left pixel, u right, v down"
)


def trajectory_columns(result: LabelResult) -> dict[str, np.ndarray]:
    """The per-frame table of the output contract (ARCHITECTURE.md).

    ``u, v, w, h`` and the corners ``x0, y0, x1, y1`` are the B-spline-smoothed box (the
    fused box itself where no spline segment covers the frame); ``raw_*`` is the fused box
    as the experts gave it. Box columns are empty in frames without a box; 3D columns are
    empty beyond the refinement's report horizon from a measurement.
    """
    t2, t3 = result.track2d, result.track3d
    has_box = t2.measured
    nan = np.full(len(t2), np.nan)
    center = t2.observed_center_px
    raw_wh = boxes.sizes(t2.xyxy_px)
    # The fused size where no spline covers a frame; NaN without a box (Track2D's contract).
    wh = np.where(has_box[:, None] & np.isfinite(t2.size_px), t2.size_px, raw_wh)
    smoothed = boxes.from_cxcywh(np.column_stack([center, wh]))
    sigma = t3.sigma_m
    return {
        "frame": t2.frame_index,
        "time_s": t2.t_s,
        "u": center[:, 0],
        "v": center[:, 1],
        "w": wh[:, 0],
        "h": wh[:, 1],
        "x0": smoothed[:, 0],
        "y0": smoothed[:, 1],
        "x1": smoothed[:, 2],
        "y1": smoothed[:, 3],
        "support": t2.support,
        "confidence": np.where(has_box, t2.confidence, nan),
        "raw_x0": t2.xyxy_px[:, 0],
        "raw_y0": t2.xyxy_px[:, 1],
        "raw_x1": t2.xyxy_px[:, 2],
        "raw_y1": t2.xyxy_px[:, 3],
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


EXPERT_UNITS = {
    "frame": "frame index",
    "expert": "name",
    **dict.fromkeys(("x0", "y0", "x1", "y1"), "px"),
    "confidence": "1",
}


def expert_table(result: LabelResult) -> Any:
    """``experts.parquet``: each expert's raw boxes, a row per box (pixels), by frame."""
    from skytrace.io.files import arrow_table

    eb = result.expert_boxes
    assert eb is not None
    order = np.argsort(eb.frame_index, kind="stable")
    xyxy = eb.xyxy_px[order]
    columns = {
        "frame": eb.frame_index[order],
        "expert": eb.expert[order].astype(str),
        "x0": xyxy[:, 0],
        "y0": xyxy[:, 1],
        "x1": xyxy[:, 2],
        "y1": xyxy[:, 3],
        "confidence": eb.confidence[order],
    }
    return arrow_table(columns, units=EXPERT_UNITS, metadata={"units": EXPERT_UNITS})


def table_metadata(result: LabelResult) -> dict[str, Any]:
    """What a reader of the Parquet file needs besides the columns (schema key ``skytrace``)."""
    return {
        "skytrace_version": __version__,
        "video": result.video.path,
        "fps": result.video.fps,
        "frames": result.frames,
        "frame_convention": FRAME_CONVENTION,
        "intrinsics": result.intrinsics.to_dict(),
        "class": result.label.drone_class,
        "category": result.label.category,
        "units": UNITS,
    }


def trajectory_table(result: LabelResult):
    """The trajectory as a ``pyarrow.Table`` with units and metadata, as the Parquet file."""
    from skytrace.io.files import arrow_table

    return arrow_table(trajectory_columns(result), units=UNITS, metadata=table_metadata(result))


def label_document(result: LabelResult, parameters: dict[str, Any]) -> dict[str, Any]:
    """``label.json``: class, size prior, intrinsics, counts, timings and every parameter used."""
    slug = result.label.drone_class
    d = drones.prior_type(result.label)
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
        # Frames whose fused box the classifier called no drone, left without a box.
        "boxes_not_drone": result.label.boxes_not_drone,
        "size_prior": {
            "slug": slug,
            "name": d.name,
            "length_m": d.length_m,
            "width_m": d.width_m,
            "height_m": d.height_m,
            "diagonal_m": d.diagonal_m,
            "prop_m": d.prop_m,
            "observation": obs,
            "H_real_m": size_prior_m(d, "height"),
            "W_real_m": size_prior_m(d, "width"),
            "source": d.source,
            "from": "classifier (g_size)" if result.label.sized_type else "catalog",
            "note": result.label.size_note,
        },
        "intrinsics": result.intrinsics.to_dict(),
        # Static camera or not (labelling assumes one): see skytrace.labelling.camera_motion.
        "camera": None if result.camera_motion is None else result.camera_motion.to_dict(),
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
    """Write ``trajectory.csv``, ``trajectory.parquet``, ``experts.parquet`` (each expert's
    raw boxes) and ``label.json`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "csv": out / "trajectory.csv",
        "parquet": out / "trajectory.parquet",
        "experts": out / "experts.parquet",
        "label": out / "label.json",
    }
    for stale in stale_temporaries(out, *(p.name for p in paths.values())):
        stale.unlink(missing_ok=True)  # left by a run that was killed while writing
    write_table(
        trajectory_columns(result),
        paths["csv"],
        paths["parquet"],
        units=UNITS,
        metadata=table_metadata(result),
        csv_decimals=CSV_DECIMALS,
    )
    if result.expert_boxes is not None:
        with atomic_path(paths["experts"]) as tmp:
            import pyarrow.parquet as pq

            pq.write_table(expert_table(result), tmp)
    else:
        del paths["experts"]
    write_json(paths["label"], label_document(result, parameters))  # last: it says "done"
    return paths
