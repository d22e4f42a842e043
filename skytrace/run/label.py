"""Label one video end to end: experts → fusion → B-spline → depth cue → EKF/RTS → files.

This module composes the stages; the algorithms live in their own modules.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from skytrace import __version__, registry
from skytrace.experts.base import Expert
from skytrace.geometry.camera import resolve_intrinsics
from skytrace.io.files import write_json, write_table
from skytrace.io.video import Frame, VideoInfo, iter_frames, probe
from skytrace.label import drones
from skytrace.label.fusion import FusionConfig, fuse_frame
from skytrace.label.spline import SplineConfig, smooth_track
from skytrace.refine.ekf import RefineConfig, refine, size_prior_m
from skytrace.types import ClipLabel, Detections, FusedBox, Intrinsics, Track2D, Track3D

log = logging.getLogger(__name__)

DEFAULT_EXPERTS = ("motion", "sky-contrast", "tracker")

Progress = Callable[[int, int], None]


@dataclass(frozen=True, kw_only=True)
class LabelConfig:
    experts: tuple[str, ...] = DEFAULT_EXPERTS  # K = 3, as the paper
    fusion: FusionConfig = field(default_factory=FusionConfig)
    spline: SplineConfig = field(default_factory=SplineConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    drone_class: str | None = None  # None: the generic prior until a classifier is configured
    intrinsics: str | None = None  # "fx,fy,cx,cy" in pixels
    intrinsics_file: str | None = None
    hfov_deg: float | None = None  # forces the FOV prior when set


@dataclass(frozen=True)
class LabelResult:
    video: VideoInfo
    intrinsics: Intrinsics
    label: ClipLabel
    track2d: Track2D
    track3d: Track3D
    detections_per_expert: dict[str, int]
    seconds: dict[str, float]

    @property
    def frames(self) -> int:
        return len(self.track2d)


class _LatestConsensus:
    """Holds the last fused box with support, for experts that re-initialise from it."""

    def __init__(self) -> None:
        self.box: FusedBox | None = None

    def latest(self) -> FusedBox | None:
        return self.box


class _Slot:
    """One-frame hand-over so every expert sees the same decoded frame in lock-step."""

    frame: Frame | None = None

    def stream(self) -> Iterator[Frame]:
        while self.frame is not None:
            yield self.frame


def build_experts(names: Sequence[str]) -> list[Expert]:
    return [registry.create("experts", name) for name in names]


def detect_and_fuse(
    frames: Iterator[Frame],
    experts: Sequence[Expert],
    fusion: FusionConfig,
    progress: Progress | None = None,
    total: int = 0,
    record: list[Detections] | None = None,
) -> tuple[list[FusedBox], dict[str, int]]:
    """Run the experts in lock-step over ``frames`` and fuse each frame's boxes.

    With ``record``, every frame's raw detections (all experts) are appended to it,
    so studies can re-fuse subsets of experts without running them again.
    """
    slot = _Slot()
    consensus = _LatestConsensus()
    streams = [e.detect(slot.stream(), consensus) for e in experts]
    fused: list[FusedBox] = []
    counts = {e.name: 0 for e in experts}
    try:
        for n, frame in enumerate(frames, start=1):
            slot.frame = frame
            parts = [next(s) for s in streams]
            for e, d in zip(experts, parts, strict=True):
                counts[e.name] += len(d)
            raw = Detections.concat(parts)
            if record is not None:
                record.append(raw)
            box = fuse_frame(raw, fusion)
            box = FusedBox(frame.index, frame.t_s, box.xyxy_px, box.confidence, box.support)
            if box.found:
                consensus.box = box
            fused.append(box)
            if progress is not None:
                progress(n, total)
    finally:
        slot.frame = None
        for s in streams:
            s.close()
    return fused, counts


def track_from_fused(fused: Sequence[FusedBox], spline: SplineConfig) -> Track2D:
    n = len(fused)
    frame_index = np.array([b.frame_index for b in fused], dtype=np.int64)
    t_s = np.array([b.t_s for b in fused], dtype=np.float64)
    xyxy = np.array([b.xyxy_px for b in fused], dtype=np.float64).reshape(n, 4)
    conf = np.array([b.confidence for b in fused], dtype=np.float64)
    support = np.array([b.support for b in fused], dtype=np.int64)
    valid = support > 0
    centers = (xyxy[:, :2] + xyxy[:, 2:]) / 2
    sizes = xyxy[:, 2:] - xyxy[:, :2]
    both = smooth_track(frame_index, np.column_stack([centers, sizes]), valid, spline)
    return Track2D(frame_index, t_s, xyxy, conf, support, both[:, :2], both[:, 2:])


def label_video(
    path: str | Path, config: LabelConfig = LabelConfig(), *, progress: Progress | None = None
) -> LabelResult:
    """Label ``path``; nothing is written (see ``write_outputs``)."""
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    info = probe(path)
    k = resolve_intrinsics(
        width_px=info.width,
        height_px=info.height,
        metadata=info.metadata,
        given=config.intrinsics,
        file=config.intrinsics_file,
        hfov_deg=config.hfov_deg,
    )
    slug = config.drone_class or "generic"
    drones.get(slug)  # fail early on an unknown name
    experts = build_experts(config.experts)
    fused, counts = detect_and_fuse(
        iter_frames(path, "gray"), experts, config.fusion, progress, info.frame_count
    )
    t1 = time.perf_counter()
    track2d = track_from_fused(fused, config.spline)
    t2 = time.perf_counter()
    track3d = refine(track2d, k, slug, info.fps, config.refine)
    t3 = time.perf_counter()
    seconds.update(detect_fuse=t1 - t0, spline=t2 - t1, refine=t3 - t2, total=t3 - t0)
    label = (
        ClipLabel(slug, 1.0, "given") if config.drone_class else ClipLabel("generic", 0.0, "prior")
    )
    return LabelResult(info, k, label, track2d, track3d, counts, seconds)


def trajectory_columns(result: LabelResult) -> dict[str, np.ndarray]:
    """The per-frame table of the output contract (ARCHITECTURE.md)."""
    t2, t3 = result.track2d, result.track3d
    has_box = t2.measured
    nan = np.full(len(t2), np.nan)
    center = np.where(
        has_box[:, None] & np.isfinite(t2.center_px),
        t2.center_px,
        np.where(has_box[:, None], (t2.xyxy_px[:, :2] + t2.xyxy_px[:, 2:]) / 2, np.nan),
    )
    wh = t2.xyxy_px[:, 2:] - t2.xyxy_px[:, :2]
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


def label_document(result: LabelResult, config: LabelConfig) -> dict[str, Any]:
    slug = result.label.drone_class
    d = drones.get(slug)
    obs = config.refine.observation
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
        "class": slug,
        "class_confidence": result.label.confidence,
        "class_source": result.label.source,
        "size_prior": {
            "slug": slug,
            "name": d.name,
            "length_m": d.length_m,
            "width_m": d.width_m,
            "height_m": d.height_m,
            "diagonal_m": d.diagonal_m,
            "prop_m": d.prop_m,
            "observation": obs,
            "H_real_m": size_prior_m(slug, "paper"),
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
        "parameters": asdict(config),
    }


def write_outputs(result: LabelResult, config: LabelConfig, out_dir: str | Path) -> dict[str, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "csv": out / "trajectory.csv",
        "parquet": out / "trajectory.parquet",
        "label": out / "label.json",
    }
    write_table(trajectory_columns(result), paths["csv"], paths["parquet"])
    write_json(paths["label"], label_document(result, config))
    return paths
