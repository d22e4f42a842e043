"""Label one video end to end: experts → fusion → B-spline → depth cue → EKF/RTS.

This module composes the stages and holds no algorithm: the 2D track is built in
:mod:`skytrace.labelling.track2d`, the 3D one in :mod:`skytrace.refine.ekf`, and
:mod:`skytrace.io.dataset` writes the result.
"""

from __future__ import annotations

import importlib
import itertools
import logging
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from skytrace.experts import DEFAULT_EXPERTS
from skytrace.experts.base import as_gray, build_experts
from skytrace.geometry.camera import PinholeSpec, resolve_intrinsics
from skytrace.io.video import iter_frames, prefetch, probe
from skytrace.labelling import drones
from skytrace.labelling.camera_motion import CameraMotionSampler
from skytrace.labelling.classify import (
    ClassifyConfig,
    CropClassifier,
    CropSampler,
    checks_boxes,
    clip_label,
    drone_preference,
    drop_reason,
    make_classifier,
    verdict,
    with_model_size,
)
from skytrace.labelling.fusion import FusionConfig
from skytrace.labelling.spline import SplineConfig
from skytrace.labelling.track2d import Progress, detect_and_fuse, track_from_fused, without_boxes
from skytrace.refine.config import RefineConfig
from skytrace.refine.ekf import TypeSource, refine, type_source_of
from skytrace.run.heap import reuse_freed_memory
from skytrace.types import (
    NON_NEGATIVE,
    ClipLabel,
    ExpertBoxesRecorder,
    Frame,
    FusedBox,
    Intrinsics,
    LabelResult,
    SkytraceError,
    VideoInfo,
    check_fields,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class LabelConfig:
    experts: tuple[str, ...] = DEFAULT_EXPERTS  # K = 3, as the paper
    # Per expert, the fields of its config to change: (("motion", (("k_sigma", 4.0),)),)
    expert_options: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()
    fusion: FusionConfig = field(default_factory=FusionConfig)
    spline: SplineConfig = field(default_factory=SplineConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    drone_class: str | None = None  # None: the generic prior until a classifier is configured
    # Camera intrinsics, first of: these, a JSON file, the video's metadata, the FOV prior.
    intrinsics: Intrinsics | PinholeSpec | None = None  # (fx, fy, cx, cy) in the video's pixels
    intrinsics_file: str | None = None
    hfov_deg: float | None = None  # forces the FOV prior when set
    classify: ClassifyConfig = field(default_factory=ClassifyConfig)
    # Threads running the experts side by side (None: one per expert, at most OpenCV's
    # thread count: the cores, or 1 in a worker of a parallel run). Results do not depend
    # on it. On 2 cores at 720p, 2 threads ran 74-85 frames/s against 62 with 1 (the 60 s
    # label_throughput clip; freed frame buffers are kept, skytrace.run.heap, or threads
    # fight over the kernel's page faults and 1 is fastest).
    expert_threads: int | None = None
    prefetch_frames: int = 4  # decoded ahead by a background thread (0: decode in turn)
    # At most this many experts that run ahead, each moved into a child process and given
    # the frames through shared memory (skytrace.experts.worker), past this process's
    # interpreter lock. None: all that can, where there are threads to spare and the clip
    # is long enough to repay a child's start (EXPERT_PROCESS_MIN_FRAMES); 0: none.
    # Results do not depend on it.
    expert_processes: int | None = None
    # Where a box is first fused after frames without one, the tracker follows it back
    # through up to this many earlier frames (0: off). Frames without a box are kept for it:
    # at most this many, 0.9 MB each at 720p grey, and no more than backfill_max_mb of them
    # (the oldest are let go first): 90 frames of 4K grey would be 750 MB. What a clip holds
    # is its longest gap, not its length: the 300 s label_throughput clip holds 46 frames at
    # once (41 MB) and its 60 s one 7.
    backfill_frames: int = 90
    backfill_max_mb: float = 256.0

    def __post_init__(self) -> None:
        check_fields(
            self,
            backfill_frames=NON_NEGATIVE,
            backfill_max_mb=NON_NEGATIVE,
            prefetch_frames=NON_NEGATIVE,
            expert_processes=NON_NEGATIVE,
        )
        named = tuple(dict.fromkeys(e for e in self.experts if e))
        if not named:
            raise SkytraceError(
                f"no expert named; choose at least {self.fusion.min_support}, e.g. "
                f"--experts {','.join(DEFAULT_EXPERTS)}"
            )
        if len(named) < self.fusion.min_support:
            raise SkytraceError(
                f"--experts {','.join(named)}: fusion keeps a box only where "
                f"{self.fusion.min_support} different experts agree, so name at least "
                f"{self.fusion.min_support} (default {','.join(DEFAULT_EXPERTS)})"
            )

    @property
    def backfill_max_bytes(self) -> int:
        """``backfill_max_mb`` in bytes, as the backfill window counts its images."""
        return int(self.backfill_max_mb * 2**20)

    def to_dict(self) -> dict[str, Any]:
        """Every parameter, as ``label.json`` records it."""
        return asdict(self)


def label_video(
    path: str | Path,
    config: LabelConfig = LabelConfig(),
    *,
    progress: Progress | None = None,
    classifier: CropClassifier | None = None,
) -> LabelResult:
    """Label ``path``; nothing is written (see :meth:`LabelResult.write`).

    ``classifier``: use this crop classifier instead of building ``config.classify``'s (a
    model served to many workers, :mod:`skytrace.run.serving`).
    """
    t0 = time.perf_counter()
    info = probe(path)
    frames = iter_frames(
        path, "rgb24" if wants_rgb(config.experts, config.expert_options) else "gray"
    )
    if config.prefetch_frames > 0:
        frames = prefetch(frames, config.prefetch_frames)
    result = _label(frames, info, config, progress, t0, classifier)
    if result.frames < 0.9 * info.frame_count:
        log.warning(
            "%s: decoded %d of the %d frames its container announces; the file looks cut "
            "off and is labelled up to where it stops",
            path,
            result.frames,
            info.frame_count,
        )
    return result


#: Clips shorter than this get no expert process by default: its start (about 0.5 s of
#: imports on one core) costs more than it saves (about 3 ms a 720p frame on 2 cores).
EXPERT_PROCESS_MIN_FRAMES = 300


def expert_processes(chosen: int | None, frame_count: int, experts: int) -> int:
    """How many experts to move into child processes at most: ``chosen``, or by default
    every one that can move (of ``experts``) in a clip of at least EXPERT_PROCESS_MIN_FRAMES
    frames. The driver moves none where it has no thread to spare, so a worker of a
    parallel run keeps to its one core."""
    if chosen is not None:
        return max(0, chosen)
    return experts if frame_count >= EXPERT_PROCESS_MIN_FRAMES else 0


def wants_rgb(
    experts: Iterable[str], options: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()
) -> bool:
    """Whether any of these experts wants colour frames (the learned ones, and any whose
    boxes a segmenter tightens: ``options`` as ``LabelConfig.expert_options``); grey
    otherwise."""
    from skytrace import registry

    segmented = {name for name, opts in options if "segment" in dict(opts)}
    return any(
        e in segmented or getattr(registry.resolve("experts", e), "wants_rgb", False)
        for e in experts
    )


def label_frames(
    frames: Iterable[np.ndarray],
    fps: float,
    config: LabelConfig = LabelConfig(),
    *,
    frame_count: int | None = None,
    name: str = "<frames>",
    progress: Progress | None = None,
) -> LabelResult:
    """Label frames the caller already decoded: (H, W) grey or (H, W, 3) RGB uint8 arrays,
    all the same size, at ``fps`` frames per second. They are consumed one at a time, so a
    generator keeps memory flat; ``frame_count`` only sizes the progress bar."""
    if not fps > 0:
        raise SkytraceError(f"fps must be > 0, got {fps}")
    t0 = time.perf_counter()
    it = iter(frames)
    first = next(it, None)
    if first is None:
        raise SkytraceError("no frames to label")
    shape = _frame_shape(first, 0)
    info = VideoInfo(
        name,
        shape[1],
        shape[0],
        float(fps),
        (frame_count or 0) / fps,
        frame_count or 0,
        0,
        "frames",
    )

    colour = wants_rgb(config.experts, config.expert_options)

    def decoded() -> Iterator[Frame]:
        for i, image in enumerate(itertools.chain([first], it)):
            if _frame_shape(image, i)[:2] != shape[:2]:
                raise SkytraceError(
                    f"frame {i} is {image.shape[1]}x{image.shape[0]}, frame 0 was "
                    f"{shape[1]}x{shape[0]}: all frames must have one size"
                )
            yield Frame(i, i / fps, image if colour else as_gray(image))

    result = _label(decoded(), info, config, progress, t0)
    seen = replace(info, duration_s=result.frames / fps, frame_count=result.frames)
    return replace(result, video=seen)


def _frame_shape(image: np.ndarray, index: int) -> tuple[int, ...]:
    shape: tuple[int, ...] = tuple(getattr(image, "shape", ()))
    ok = getattr(image, "dtype", None) == np.uint8 and (
        len(shape) == 2 or (len(shape) == 3 and shape[2] == 3)
    )
    if not ok:
        raise SkytraceError(
            f"frame {index}: expected an (H, W) or (H, W, 3) uint8 array, got "
            f"{type(image).__name__} {getattr(image, 'dtype', '')} {shape}"
        )
    return shape


#: What the stages after detection import on first use: the spline's banded solver, the box
#: model's hull and the gate's χ² quantile. About 0.25 s, loaded while the experts run
#: rather than after the last frame (6 % of labelling a 10 s clip).
LATER_IMPORTS = ("scipy.linalg", "scipy.spatial", "scipy.special")


class _LaterImports:
    """Imports :data:`LATER_IMPORTS` in a background thread once :meth:`start` is called.

    Started at the first fused frame, not with the clip: before it, this process decodes
    the clip's head while its expert processes import, and an import holds the interpreter
    lock most of its time, so it delayed the head's decoding, and with it every expert
    (the head's 30 frames took 0.45 s against 0.23, and the first fused box came 0.61 s
    after detection began against 0.51-0.56, the 60 s label_throughput clip). Past it,
    this process mostly waits for its experts' answers. The stage itself imports what it
    needs too: a failure here is only reported there. :meth:`join` (after detection) waits
    for the thread, so it does not outlive a labelling call that succeeds (a fork after
    could otherwise inherit a held import lock)."""

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._load, name="skytrace-imports", daemon=True)
            self._thread.start()

    @staticmethod
    def _load() -> None:
        for name in LATER_IMPORTS:
            try:
                importlib.import_module(name)
            except Exception:  # the stage that needs it raises, with context
                continue

    def join(self) -> None:
        if self._thread is not None:
            self._thread.join()


def type_source(label: ClipLabel) -> TypeSource:
    """Where ``label``'s size prior came from, for the refinement's σ: the user's type
    (``--drone-class``), the crop vote's (or a type the classifier sized), or none (the
    generic prior)."""
    return type_source_of(label.drone_class, label.source == "given", bool(label.sized_type))


def _label(
    frames: Iterator[Frame],
    info: VideoInfo,
    config: LabelConfig,
    progress: Progress | None,
    t0: float,
    given: CropClassifier | None = None,
) -> LabelResult:
    seconds: dict[str, float] = {}
    reuse_freed_memory()
    imports = _LaterImports()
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
    experts = build_experts(config.experts, {n: dict(o) for n, o in config.expert_options})
    cc = config.classify
    classifier = given
    if classifier is None and cc.classifier:
        classifier = make_classifier(cc.classifier, **dict(cc.classifier_options))
    check_boxes = classifier is not None and checks_boxes(classifier, cc)
    sampler = (
        CropSampler(classifier, cc.sample_hz, every_box=check_boxes, align=cc.lag_alignment)
        if classifier
        else None
    )
    camera = CameraMotionSampler(k.fx, info.width)
    raw = ExpertBoxesRecorder()

    def on_fused(frame: Frame, box: FusedBox) -> None:
        imports.start()  # once: see _LaterImports
        camera(frame, box)
        if sampler is not None:
            sampler(frame, box)

    fused, counts = detect_and_fuse(
        frames,
        experts,
        config.fusion,
        progress,
        info.frame_count,
        record=raw,
        on_fused=on_fused,
        prefer=drone_preference(sampler.classifier, sampler.history, cc.other_flying_weight)
        if sampler and cc.rank_clusters
        else None,
        threads=config.expert_threads,
        backfill_frames=config.backfill_frames,
        backfill_max_bytes=config.backfill_max_bytes,
        processes=expert_processes(config.expert_processes, info.frame_count, len(experts)),
    )
    imports.join()
    t1 = time.perf_counter()
    not_drone = 0
    if sampler is not None and check_boxes:
        fused, not_drone = sampler.checked(fused, cc)
    track2d = track_from_fused(fused, config.spline)
    t2 = time.perf_counter()
    if sampler is not None:
        types = sampler.classifier.drone_types
        result = verdict(sampler.vote_samples(), types, cc)
        label = clip_label(result, types, sampler.classifier.name, config.drone_class)
        label = with_model_size(label, sampler.classifier)
        label = replace(label, boxes_not_drone=not_drone)
        reason = drop_reason(label, cc)
        if reason is not None:
            track2d = without_boxes(track2d)
            label = replace(label, dropped=reason)
    elif config.drone_class:
        label = ClipLabel(config.drone_class, 1.0, "given")
    else:
        label = ClipLabel("generic", 0.0, "prior")
    t3 = time.perf_counter()
    track3d = refine(
        track2d, k, drones.prior_type(label), info.fps, config.refine, type_source(label)
    )
    t4 = time.perf_counter()
    seconds.update(
        detect_fuse=t1 - t0, spline=t2 - t1, classify=t3 - t2, refine=t4 - t3, total=t4 - t0
    )
    per_expert = raw.boxes()
    motion = camera.result()
    turned = motion.warning()
    if turned:
        log.warning("%s: %s", info.path, turned)
    return LabelResult(
        info, k, label, track2d, track3d, counts, seconds, config.to_dict(), per_expert, motion
    )
