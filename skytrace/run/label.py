"""Label one video end to end: experts → fusion → B-spline → depth cue → EKF/RTS.

This module composes the stages and holds no algorithm: the 2D track is built in
:mod:`skytrace.labelling.track2d`, the 3D one in :mod:`skytrace.refine.ekf`, and
:mod:`skytrace.io.dataset` writes the result.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from skytrace.experts import DEFAULT_EXPERTS
from skytrace.experts.base import build_experts
from skytrace.geometry.camera import PinholeSpec, resolve_intrinsics
from skytrace.io.video import iter_frames, probe
from skytrace.labelling import drones
from skytrace.labelling.classify import (
    CATEGORIES,
    ClassifyConfig,
    CropSampler,
    clip_label,
    drone_preference,
    make_classifier,
    verdict,
)
from skytrace.labelling.fusion import FusionConfig
from skytrace.labelling.spline import SplineConfig
from skytrace.labelling.track2d import Progress, detect_and_fuse, track_from_fused, without_boxes
from skytrace.refine.config import RefineConfig
from skytrace.refine.ekf import refine
from skytrace.types import ClipLabel, Intrinsics, LabelResult

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class LabelConfig:
    experts: tuple[str, ...] = DEFAULT_EXPERTS  # K = 3, as the paper
    fusion: FusionConfig = field(default_factory=FusionConfig)
    spline: SplineConfig = field(default_factory=SplineConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    drone_class: str | None = None  # None: the generic prior until a classifier is configured
    # Camera intrinsics, first of: these, a JSON file, the video's metadata, the FOV prior.
    intrinsics: Intrinsics | PinholeSpec | None = None  # (fx, fy, cx, cy) in the video's pixels
    intrinsics_file: str | None = None
    hfov_deg: float | None = None  # forces the FOV prior when set
    classify: ClassifyConfig = field(default_factory=ClassifyConfig)

    def to_dict(self) -> dict[str, Any]:
        """Every parameter, as ``label.json`` records it."""
        return asdict(self)


def label_video(
    path: str | Path, config: LabelConfig = LabelConfig(), *, progress: Progress | None = None
) -> LabelResult:
    """Label ``path``; nothing is written (see :func:`skytrace.io.dataset.write_outputs`)."""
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
    if config.drone_class:
        drones.get(config.drone_class)  # fail early on an unknown name
    experts = build_experts(config.experts)
    cc = config.classify
    classifier = (
        make_classifier(cc.classifier, **dict(cc.classifier_options)) if cc.classifier else None
    )
    sampler = CropSampler(classifier, cc.sample_hz) if classifier else None
    fused, counts = detect_and_fuse(
        iter_frames(path, "gray"),
        experts,
        config.fusion,
        progress,
        info.frame_count,
        on_fused=sampler,
        prefer=drone_preference(classifier) if classifier and cc.rank_clusters else None,
    )
    t1 = time.perf_counter()
    track2d = track_from_fused(fused, config.spline)
    t2 = time.perf_counter()
    if sampler is not None:
        types = sampler.classifier.drone_types
        result = verdict(sampler.predictions(), types, cc)
        label = clip_label(result, types, sampler.classifier.name, config.drone_class)
        if cc.drop_non_drone and label.category in CATEGORIES and label.category != "drone":
            track2d = without_boxes(track2d)
            reason = f"crops voted {label.category} ({label.category_confidence:.2f})"
            label = replace(label, dropped=reason)
    elif config.drone_class:
        label = ClipLabel(config.drone_class, 1.0, "given")
    else:
        label = ClipLabel("generic", 0.0, "prior")
    t3 = time.perf_counter()
    track3d = refine(track2d, k, label.drone_class, info.fps, config.refine)
    t4 = time.perf_counter()
    seconds.update(
        detect_fuse=t1 - t0, spline=t2 - t1, classify=t3 - t2, refine=t4 - t3, total=t4 - t0
    )
    return LabelResult(info, k, label, track2d, track3d, counts, seconds)
