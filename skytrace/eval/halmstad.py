"""2D scoring on real footage laid out like the Halmstad drone dataset.

A folder with ``clips.csv`` (clip, sensor, class, distance_bin, ...),
``videos/<clip>.mp4`` and ``labels/<clip>_LABELS.csv`` (frame, label, x, y,
width, height; pixels, top-left corner). Hand-drawn boxes are loose, so the
scores are about centres: the fused centre inside the labelled box (recall),
the median centre distance, and fused boxes that miss the labelled box
entirely (false boxes).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from skytrace.eval.metrics import center_in_box
from skytrace.geometry.boxes import centers as box_centers
from skytrace.run.label import LabelConfig, label_video
from skytrace.types import SkytraceError


@dataclass(frozen=True)
class ClipScore:
    clip: str
    cls: str
    distance_bin: str
    drone_type: str
    frames: int
    labelled_frames: int
    fused_frames: int
    center_in_box: float  # over labelled frames (a frame without a fused box counts as a miss)
    head_in_box: float  # the same over the clip's first HEAD_FRAMES frames (no past to learn from)
    head_labelled_frames: int
    median_center_error_px: float  # over frames with both
    # Fused box height over the hand-drawn one, median over frames whose fused centre lies in
    # the labelled box. Halmstad's boxes are loose (3-5x a distant drone's extent, seen on
    # halmstad-train), so this compares runs and shows fragments of large objects; it is no
    # depth error by itself.
    median_height_ratio: float
    false_box_rate: float  # fused boxes with no overlap with the label, over fused frames
    fps: float
    median_depth_m: float
    category: str  # what the crop vote said (uncertain without a classifier)
    voted_class: str | None  # the classifier's drone-type vote
    dropped: bool  # the track was dropped as not a drone
    # The camera's median rotation between frames 0.5 s apart (°/s; NaN: nothing to measure)
    # and whether label judged it static (skytrace.labelling.camera_motion).
    camera_deg_s: float = float("nan")
    camera_static: bool = True


def read_clips(root: Path) -> list[dict[str, str]]:
    index = root / "clips.csv"
    if not index.exists():
        raise SkytraceError(
            f"{root} has no clips.csv; expected the Halmstad layout (see its README)"
        )
    with index.open() as fh:
        return list(csv.DictReader(fh))


def read_labels(path: Path, n_frames: int) -> np.ndarray:
    """(n_frames, 4) xyxy pixels of each frame's first labelled object, NaN where the frame
    has none (a clip of one object; :func:`read_all_labels` for clips of several)."""
    return read_all_labels(path, n_frames)[:, 0]


def read_all_labels(path: Path, n_frames: int) -> np.ndarray:
    """(n_frames, K, 4) xyxy pixels of every labelled object of each frame, in the file's
    order, K the most any frame has (at least 1), NaN-padded."""
    rows: dict[int, list[list[float]]] = {}
    with path.open() as fh:
        for row in csv.DictReader(fh):
            f = int(row["frame"])
            if 0 <= f < n_frames and row.get("x"):
                x, y, w, h = (float(row[k]) for k in ("x", "y", "width", "height"))
                rows.setdefault(f, []).append([x, y, x + w, y + h])
    boxes = np.full((n_frames, max(map(len, rows.values()), default=1), 4), np.nan)
    for f, found in rows.items():
        boxes[f, : len(found)] = found
    return boxes


HEAD_FRAMES = 15  # a clip's first frames, scored apart: a background model has no past there


def score_clip(root: Path, meta: dict[str, str], config: LabelConfig) -> ClipScore:
    clip = meta["clip"]
    result = label_video(root / "videos" / f"{clip}.mp4", config)
    t2 = result.track2d
    # Some clips hold two drones (or a flock): a fused box on any labelled object counts.
    objects = read_all_labels(root / "labels" / f"{clip}_LABELS.csv", len(t2))
    present: np.ndarray = np.all(np.isfinite(objects), axis=2)  # (frames, K)
    labelled = np.asarray(present.any(axis=1))
    centers = t2.observed_center_px
    fused = t2.measured
    fb = t2.xyxy_px
    inside_each = np.zeros(present.shape, bool)
    overlap = np.zeros(len(t2), bool)
    err = np.full(len(t2), np.inf)
    for k in range(objects.shape[1]):
        labels = objects[:, k]
        inside_each[:, k] = fused & center_in_box(centers, labels)  # False where either is NaN
        with np.errstate(invalid="ignore"):
            overlap |= (np.minimum(fb[:, 2], labels[:, 2]) > np.maximum(fb[:, 0], labels[:, 0])) & (
                np.minimum(fb[:, 3], labels[:, 3]) > np.maximum(fb[:, 1], labels[:, 1])
            )
        err = np.fmin(err, np.linalg.norm(centers - box_centers(labels), axis=1))
    inside = np.asarray(inside_each.any(axis=1))
    both = labelled & fused
    # The object whose box holds the fused centre (the first such), for the height ratio.
    holding = objects[np.arange(len(t2)), np.argmax(inside_each, axis=1)]
    false_box = fused & ~(labelled & overlap)
    head = labelled & (np.arange(len(t2)) < HEAD_FRAMES)
    z = result.track3d.position_m[:, 2]
    motion = result.camera_motion
    return ClipScore(
        clip,
        meta["class"],
        meta["distance_bin"],
        meta.get("drone_type_or_source", ""),
        len(t2),
        int(labelled.sum()),
        int(fused.sum()),
        float(inside[labelled].mean()) if labelled.any() else float("nan"),
        float(inside[head].mean()) if head.any() else float("nan"),
        int(head.sum()),
        float(np.median(err[both])) if both.any() else float("nan"),
        _median_height_ratio(fb[inside], holding[inside]),
        float(false_box.sum() / fused.sum()) if fused.any() else 0.0,
        result.frames / result.seconds["total"],
        float(np.nanmedian(z)) if np.isfinite(z).any() else float("nan"),
        result.label.category,
        result.label.voted_class,
        result.label.dropped is not None,
        motion.median_deg_s if motion else float("nan"),
        motion.static if motion else True,
    )


def _median_height_ratio(fused_xyxy: np.ndarray, label_xyxy: np.ndarray) -> float:
    if not len(fused_xyxy):
        return float("nan")
    fused_h = fused_xyxy[:, 3] - fused_xyxy[:, 1]
    label_h = label_xyxy[:, 3] - label_xyxy[:, 1]
    return float(np.median(fused_h / np.maximum(label_h, 1.0)))


def static_drone_clips(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """Drone clips filmed by a static camera (the README names the two that move)."""
    moving = {"V_DRONE_005", "V_DRONE_043"}
    return [r for r in rows if r["class"] == "DRONE" and r["clip"] not in moving]


def overall(scores: list[ClipScore]) -> dict[str, float]:
    """Frame-weighted totals over clips."""
    return {
        "center_in_box": _frame_weighted(scores, "center_in_box", "labelled_frames"),
        "median_center_error_px": float(np.nanmedian([s.median_center_error_px for s in scores])),
        "median_height_ratio": float(np.nanmedian([s.median_height_ratio for s in scores])),
        "false_box_rate": _frame_weighted(scores, "false_box_rate", "fused_frames"),
        "head_in_box": _frame_weighted(scores, "head_in_box", "head_labelled_frames"),
        "labelled_frames": sum(s.labelled_frames for s in scores),
        "fused_frames": sum(s.fused_frames for s in scores),
    }


def _frame_weighted(scores: list[ClipScore], value: str, frames: str) -> float:
    """Mean of a per-clip rate weighted by the frames it is over (clips with none skipped:
    their rate is NaN); 0 when no clip has any."""
    pairs = [(getattr(s, value), getattr(s, frames)) for s in scores if getattr(s, frames)]
    return sum(v * n for v, n in pairs) / max(sum(n for _, n in pairs), 1)


# The dataset's drone types, by the names clips.csv gives them, as catalog slugs.
HALMSTAD_TYPES = {"F450": "dji-f450", "HUBSAN": "hubsan-h107d", "PHANTOM": "dji-phantom-4"}
DISTANCE_BINS = ("CLOSE", "MEDIUM", "DISTANT")


def drone_slug(meta: dict[str, str]) -> str | None:
    name = meta.get("drone_type_or_source", "").upper()
    return next((slug for key, slug in HALMSTAD_TYPES.items() if key in name), None)


def single_type(meta: dict[str, str]) -> str | None:
    """The catalog slug of a clip's drone when the clip holds exactly one known type."""
    name = meta.get("drone_type_or_source", "").upper()
    found = [slug for key, slug in HALMSTAD_TYPES.items() if key in name]
    return found[0] if len(found) == 1 else None


def suite(root: Path, config: LabelConfig | None = None) -> dict[str, Any]:
    """Every clip of a folder in the Halmstad layout: per clip, per distance bin, depth ordering.

    Drone clips are labelled with their type's size prior (the FOV prior for
    intrinsics: the dataset has no calibration). Depth consistency: for each
    drone type, the median estimated distance should grow CLOSE < MEDIUM < DISTANT.
    """
    from dataclasses import asdict, replace

    rows = read_clips(root)
    base = config or LabelConfig()
    scores = []
    for r in rows:
        slug = drone_slug(r) if r["class"] == "DRONE" else None
        scores.append(score_clip(root, r, replace(base, drone_class=slug) if slug else base))
    static_names = {r["clip"] for r in static_drone_clips(rows)}
    static = [s for s in scores if s.clip in static_names]
    bins = {
        b: overall([s for s in static if s.distance_bin == b])
        for b in DISTANCE_BINS
        if any(s.distance_bin == b for s in static)
    }
    ordering: dict[str, dict[str, Any]] = {}
    slugs = {drone_slug(r) for r in rows if r["class"] == "DRONE"}
    for slug in sorted(s for s in slugs if s is not None):
        med = {}
        for b in DISTANCE_BINS:
            z = [
                s.median_depth_m
                for s, r in zip(scores, rows, strict=True)
                if r["clip"] in static_names and drone_slug(r) == slug and s.distance_bin == b
            ]
            if z:
                med[b] = float(np.median(z))
        vals = [med[b] for b in DISTANCE_BINS if b in med]
        ordering[slug] = {
            "median_depth_m": med,
            "ordered": bool(len(vals) >= 2 and np.all(np.diff(vals) > 0)),
        }
    negatives = [s for s in scores if s.cls != "DRONE"]
    return {
        **classification_summary(scores, rows),
        "clips": [asdict(s) for s in scores],
        "static_drone_overall": overall(static),
        "per_bin": bins,
        "depth_ordering": ordering,
        "negatives_box_rate": {s.clip: s.fused_frames / max(s.frames, 1) for s in negatives},
    }


def classification_summary(scores: list[ClipScore], rows: list[dict[str, str]]) -> dict[str, Any]:
    """Clip-level confusion over categories and over drone types, and how many negative
    clips still come out with a drone track (boxes that were not dropped)."""
    from skytrace.labelling.classify import CATEGORIES, UNCERTAIN

    voted = (*CATEGORIES, UNCERTAIN)
    truths = sorted({s.cls.lower() for s in scores})
    confusion = {t: dict.fromkeys(voted, 0) for t in truths}
    for s in scores:
        confusion[s.cls.lower()][s.category if s.category in voted else UNCERTAIN] += 1
    types = {}
    for s, r in zip(scores, rows, strict=True):
        truth = single_type(r) if r["class"] == "DRONE" else None
        if truth is not None:
            types[s.clip] = (truth, s.voted_class)
    type_confusion: dict[str, dict[str, int]] = {}
    for truth, got in types.values():
        row = type_confusion.setdefault(truth, {})
        row[str(got)] = row.get(str(got), 0) + 1
    negatives = [s for s in scores if s.cls != "DRONE"]
    return {
        "category_confusion": confusion,
        "category_accuracy": sum(confusion[t].get(t, 0) for t in truths) / max(len(scores), 1),
        "type_confusion": type_confusion,
        "type_accuracy": (
            sum(t == g for t, g in types.values()) / len(types) if types else float("nan")
        ),
        "negatives_with_drone_track": sum(
            (not s.dropped) and s.fused_frames > 0 for s in negatives
        ),
        "negatives": len(negatives),
    }


def format_suite(result: dict[str, Any]) -> str:
    lines = [
        f"{'clip':18s} {'class':10s} {'bin':8s} {'in-box':>7s} {'med px':>7s} {'h/hand':>6s} {'false':>6s} {'boxes':>6s} {'Z med':>6s}"
    ]
    for s in result["clips"]:
        lines.append(
            f"{s['clip']:18s} {s['cls']:10s} {s['distance_bin']:8s} {s['center_in_box']:7.3f} "
            f"{s['median_center_error_px']:7.1f} {s['median_height_ratio']:6.2f} {s['false_box_rate']:6.3f} "
            f"{s['fused_frames'] / max(s['frames'], 1):6.0%} {s['median_depth_m']:6.1f}"
        )
    tot = result["static_drone_overall"]
    lines.append(
        f"static drone clips: centre in box {tot['center_in_box']:.3f}, median centre error "
        f"{tot['median_center_error_px']:.1f} px, false boxes {tot['false_box_rate']:.3f}"
    )
    for b, r in result["per_bin"].items():
        lines.append(
            f"  {b:8s} centre in box {r['center_in_box']:.3f}, median {r['median_center_error_px']:.1f} px, "
            f"false {r['false_box_rate']:.3f}"
        )
    for slug, o in result["depth_ordering"].items():
        meds = ", ".join(f"{b} {z:.1f} m" for b, z in o["median_depth_m"].items())
        lines.append(
            f"  depth ordering {slug}: {meds} -> {'ordered' if o['ordered'] else 'NOT ordered'}"
        )
    lines += format_classification(result)
    return "\n".join(lines)


def format_classification(result: dict[str, Any]) -> list[str]:
    """The clip-level confusion tables of :func:`classification_summary`, as text."""
    conf = result["category_confusion"]
    voted = list(next(iter(conf.values())))
    lines = [
        f"clip category accuracy {result['category_accuracy']:.3f}; negative clips with a drone "
        f"track {result['negatives_with_drone_track']}/{result['negatives']}; drone-type "
        f"accuracy {result['type_accuracy']:.3f}",
        "  truth \\ voted " + " ".join(f"{v:>10s}" for v in voted),
    ]
    lines += [f"  {t:14s}" + " ".join(f"{row[v]:10d}" for v in voted) for t, row in conf.items()]
    for truth, row in result["type_confusion"].items():
        lines.append(f"  type {truth}: " + ", ".join(f"{k} {n}" for k, n in row.items()))
    return lines
