"""The weight-free frame scorer (``--scorer offline``, the default).

Visibility is the consensus of two offline experts (motion change and sky
contrast) on the sampled frame; static view is measured: the global image
shift between consecutive samples (phase correlation), turned into the
camera's angular speed. It answers in the same two-prompt form as the CLIP
scorers (relevance, margin, static confidence), so the paper's thresholds
apply unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, fields

import numpy as np

from skytrace.geometry.boxes import centers, longest_side
from skytrace.geometry.camera import DEFAULT_HFOV_DEG
from skytrace.labelling.camera_motion import StaticViewConfig, camera_motion, small_grey
from skytrace.labelling.classify import CATEGORIES, FrameHistory, frame_lags, make_classifier
from skytrace.types import Burst, Detections, FrameScore


@dataclass(frozen=True, kw_only=True)
class OfflineScorerConfig:
    history_samples: int = (
        3  # background = median of the previous 3 samples (0.5, 1.0, 1.5 s back at 2 Hz)
    )
    # Camera motion: the labeller's static-view test and its defaults (StaticViewConfig).
    analysis_width_px: int = StaticViewConfig.analysis_width_px
    hfov_deg: float = DEFAULT_HFOV_DEG  # to turn pixels into degrees when the camera is unknown
    static_below_deg_s: float = StaticViewConfig.static_below_deg_s
    static_scale_deg_s: float = StaticViewConfig.static_scale_deg_s
    residual_grey: float = StaticViewConfig.residual_grey
    min_texture: float = StaticViewConfig.min_texture
    textureless_p_static: float = 0.7  # a featureless sky shows no motion: assume a static camera
    max_gap_s: float = 1.5  # samples further apart than this are not compared
    min_response: float = StaticViewConfig.min_response
    clutter_shift_px: float = 6.0  # cloud drift tolerated by the motion cue over 1.5 s
    # The two cues agree when their boxes overlap by IoU ≥ this. On the rendered filter suite, a
    # drone's pairs had IoU 0.54-0.89 (10th-90th percentile) and drifting-cloud pairs 0.02-0.30.
    consensus_iou: float = 0.4
    # Drones are hard-edged, clouds soft (see edge_sharpness): rendered drones 0.39-0.51
    # (5th-90th percentile), cloud puffs 0.15-0.25.
    min_sharpness: float = 0.3
    continuation_s: float = 2.0  # how long one cue alone keeps a drone "visible" after both agreed
    continuation_p: float = (
        0.7  # p(drone) of such a sample: kept (margin 0.4 ≥ τ), below a consensus
    )
    continuation_sizes: float = 3.0  # search radius per 0.5 s, in box sizes ...
    continuation_frac: float = 0.04  # ... or this fraction of the image width, whichever is larger
    sky_scales: tuple[int, ...] = (1, 4)  # as the labelling expert: targets up to ~60 px
    large_scale: int = (
        8  # a second sky-contrast pass at 1/8 resolution for drones of 40-120 px (0: off)
    )
    large_min_px: float = 40.0
    max_blobs: int = 60  # per cue: cloud edges must not crowd the drone out
    # The crop classifier (a "classifiers" name; None: off) must see a drone where the cues
    # agree, so birds, airplanes and helicopters do not make a video "drone visible".
    classifier: str | None = "patch"


@dataclass
class OfflineScorer:
    """Visibility from the offline experts' consensus, static view from measured image motion.

    Needs one frame per sample: the motion cue's background is the median of
    the previous samples' frames (a drone that moves its own size in half a
    second is in at most one of them), and camera motion is the image shift
    between consecutive samples. The first samples of a video (no history
    yet) can only be ambiguous or "no drone".
    """

    config: OfflineScorerConfig = field(default_factory=OfflineScorerConfig)
    name: str = "offline"

    @property
    def burst_frames(self) -> int:
        """One frame per sample, or, for a classifier that looks back ``frame_lags_s``, the
        frames before it that cover its longest lag at 30 frames/s (fewer seconds at higher
        frame rates: its oldest crop is then the oldest frame of the burst)."""
        if not self.config.classifier:
            return 1
        lags = frame_lags(make_classifier(self.config.classifier))
        return 1 + math.ceil(max(lags) * 30 - 1e-9)

    def score(self, bursts: Iterable[Burst]) -> Iterator[FrameScore]:

        from skytrace.experts.base import NoConsensus, as_gray
        from skytrace.experts.motion import MotionConfig, MotionExpert
        from skytrace.experts.sky_contrast import SkyContrastConfig, SkyContrastExpert

        cfg = self.config
        lags = tuple(range(1, cfg.history_samples + 1))
        # Without the labeller's coarse pass: the filter's own large-scale pass is what finds
        # large drones here, and its thresholds were measured with that alone.
        sky = SkyContrastExpert(
            SkyContrastConfig(max_blobs=cfg.max_blobs, scales=cfg.sky_scales, coarse_factor=0)
        )
        sky_large = (
            SkyContrastExpert(
                SkyContrastConfig(
                    max_blobs=cfg.max_blobs, scales=(cfg.large_scale,), coarse_factor=0
                )
            )
            if cfg.large_scale
            else None
        )
        history: list[tuple[float, np.ndarray, np.ndarray]] = []  # (t, full grey, small float grey)
        track: tuple[float, np.ndarray, float] | None = None  # (last agreement t, box, last seen t)
        fx_small = cfg.analysis_width_px / (2 * math.tan(math.radians(cfg.hfov_deg) / 2))
        static = _static_view(cfg)
        classifier = make_classifier(cfg.classifier) if cfg.classifier else None
        for burst in bursts:
            frame = burst.frames[-1]
            gray = as_gray(frame.image)
            h, w = gray.shape
            small = small_grey(gray, cfg.analysis_width_px)
            if history and not 0 < burst.t_s - history[-1][0] <= cfg.max_gap_s:
                history, track = [], None  # a gap (a seek, a dropped sample): start over
            as_frame = type(frame)
            current = as_frame(frame.index, frame.t_s, gray)
            one = [current]
            sky_dets = next(iter(sky.detect(one, NoConsensus())))
            if sky_large is not None:  # close, large drones (> 60 px) in a second, coarse pass
                large = next(iter(sky_large.detect(one, NoConsensus())))
                sizes = longest_side(large.xyxy_px)
                sky_dets = Detections.concat([sky_dets, large[sizes >= cfg.large_min_px]])
            motion_dets = None
            if len(history) == cfg.history_samples:
                motion = MotionExpert(
                    MotionConfig(
                        lags_frames=lags,
                        clutter_shift_px=cfg.clutter_shift_px,
                        max_blobs=cfg.max_blobs,
                        # The burst's newest frame is scored: it has no future to cut with.
                        cut_to_future=False,
                    )
                )
                seq = [as_frame(frame.index, t, g) for t, g, _ in history] + [current]
                motion_dets = list(motion.detect(seq, NoConsensus()))[-1]
            agreed = _agreement(sky_dets, motion_dets, gray, cfg)
            fired = [len(sky_dets) > 0, motion_dets is not None and len(motion_dets) > 0]
            p_drone = _visibility(agreed is not None, agreed[0] if agreed else 0.0, fired)
            crop_p_drone = float("nan")
            if agreed is not None and classifier is not None:
                burst_history = FrameHistory(frame_lags(classifier))
                for f in burst.frames:
                    burst_history.push(f)
                cat_p, _ = classifier.predict(burst_history.crop(classifier, agreed[1])[None])
                crop_p_drone = float(cat_p[0, CATEGORIES.index("drone")])
                if CATEGORIES[int(np.argmax(cat_p[0]))] != "drone":
                    # Both cues agree on something that does not look like a drone: a bird,
                    # an airplane, a helicopter or clutter. That is "no drone", not ambiguous.
                    agreed, track, p_drone = None, None, 0.1
            if agreed is not None:
                track = (burst.t_s, agreed[1], burst.t_s)
            elif track is not None and burst.t_s - track[0] <= cfg.continuation_s:
                # A drone both cues agreed on moments ago, still seen by one of them nearby
                # (a hover hides it from the motion cue, a cloud behind it from sky contrast).
                near = _nearest(sky_dets, motion_dets, track[1], burst.t_s - track[2], w, cfg)
                if near is not None:
                    p_drone = cfg.continuation_p
                    track = (track[0], near, burst.t_s)
            measured = (
                camera_motion(history[-1][2], small, burst.t_s - history[-1][0], fx_small, static)
                if history
                else None
            )
            p_static, speed = (
                measured if measured is not None else (cfg.textureless_p_static, float("nan"))
            )
            history = [*history, (burst.t_s, gray, small)][-cfg.history_samples :]
            yield FrameScore(
                burst.t_s,
                relevance=max(p_drone, 1 - p_drone),
                drone_visible=p_drone > 0.5,
                visibility_margin=abs(2 * p_drone - 1),
                static_confidence=2 * p_static - 1,
                extra={
                    "camera_deg_s": speed,
                    "agreed": float(agreed is not None),
                    "crop_p_drone": crop_p_drone,
                    "box_size_px": float(longest_side(agreed[1])) if agreed else float("nan"),
                },
            )


def _agreement(
    a: Detections, b: Detections | None, gray: np.ndarray, cfg: OfflineScorerConfig
) -> tuple[float, np.ndarray] | None:
    """(mean confidence, box) of the best pair of boxes, one per cue, that agree on a sharp object.

    Agree: IoU ≥ ``consensus_iou``. Sharp: see :func:`edge_sharpness`; a small cloud puff
    drifting against blue sky passes both cues but not this one.
    """
    from skytrace.geometry.boxes import iou_matrix

    if b is None or not len(a) or not len(b):
        return None
    ok = iou_matrix(a.xyxy_px, b.xyxy_px) >= cfg.consensus_iou
    conf = np.where(ok, (a.confidence[:, None] + b.confidence[None, :]) / 2, -1.0)
    for flat in np.argsort(conf, axis=None)[::-1][: int(ok.sum())]:
        i, j = np.unravel_index(int(flat), conf.shape)
        box = (a.xyxy_px[i] + b.xyxy_px[j]) / 2
        if edge_sharpness(gray, box) >= cfg.min_sharpness:
            return float(conf[i, j]), box
    return None


def edge_sharpness(gray: np.ndarray, box: np.ndarray) -> float:
    """Steepest edge around ``box`` per unit of its contrast (1/pixels).

    The largest grey-level gradient (per pixel) in and around the box divided by
    the largest departure of the box from the local background (the median of a
    margin around it). A hard-edged object — a drone, a bird — reaches its full
    contrast within a pixel or two (≈ 0.4-0.5 on rendered clips); a soft cloud puff
    over several (≈ 0.15-0.25).
    """
    import cv2

    x0, y0, x1, y1 = (float(v) for v in box)
    m = int(max(x1 - x0, y1 - y0)) + 4
    h, w = gray.shape
    ys, xs = (
        slice(max(int(y0) - m, 0), min(int(np.ceil(y1)) + m, h)),
        slice(max(int(x0) - m, 0), min(int(np.ceil(x1)) + m, w)),
    )
    patch = gray[ys, xs].astype(np.float32)
    inner = gray[
        max(int(y0), 0) : max(int(np.ceil(y1)), int(y0) + 1),
        max(int(x0), 0) : max(int(np.ceil(x1)), int(x0) + 1),
    ]
    if patch.size < 9 or inner.size == 0:
        return 0.0
    contrast = float(np.max(np.abs(inner.astype(np.float32) - np.median(patch))))
    gx = cv2.Sobel(patch, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(patch, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    return float(np.max(cv2.magnitude(gx, gy))) / max(contrast, 1.0)


def _nearest(
    a: Detections,
    b: Detections | None,
    box: np.ndarray,
    dt_s: float,
    width_px: int,
    cfg: OfflineScorerConfig,
) -> np.ndarray | None:
    """The box of either cue nearest ``box``, within the distance a drone can move in ``dt_s``."""
    boxes = a.xyxy_px if b is None else np.concatenate([a.xyxy_px, b.xyxy_px])
    if not len(boxes):
        return None
    size = max(float(longest_side(box)), 1.0)
    d = np.hypot(*(centers(boxes) - centers(box)).T)
    sizes = longest_side(boxes)
    ok = (
        (
            d
            <= max(cfg.continuation_sizes * size, cfg.continuation_frac * width_px)
            * max(dt_s, 0.5)
            / 0.5
        )
        & (sizes <= 3 * size)
        & (sizes >= size / 3)
    )
    if not ok.any():
        return None
    return boxes[int(np.argmin(np.where(ok, d, np.inf)))]


def _visibility(consensus: bool, confidence: float, fired: list[bool]) -> float:
    """p(drone visible) in the two-prompt form: consensus → ≥ 0.75; one expert alone → 0.5 (ambiguous)."""
    if consensus:
        return 0.75 + 0.25 * confidence
    if any(fired):
        return 0.5  # one expert alone: a bird, a corner, or a hovering drone — cannot tell
    return 0.1


def _static_view(cfg: OfflineScorerConfig) -> StaticViewConfig:
    """The static-view test's thresholds, as this scorer's config sets them (its fields of
    the same names)."""
    return StaticViewConfig(**{f.name: getattr(cfg, f.name) for f in fields(StaticViewConfig)})
