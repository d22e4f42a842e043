"""Correlation-filter tracker expert (KCF from OpenCV contrib).

Stands in for the anti-UAV benchmark tracker of the paper. It starts from
the consensus box of the other experts, follows it frame to frame, and
re-initialises whenever a newer consensus disagrees with it or has not been
taken for ``reinit_every_frames``. KCF reports no score, so the confidence
is the normalised cross-correlation between the patch it lands on and the
patch it was initialised with, mapped to [0, 1].
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import cv2
import numpy as np

from skytrace.experts.base import ConsensusFeed
from skytrace.io.video import Frame
from skytrace.label.fusion import iou_matrix
from skytrace.types import Detections


@dataclass(frozen=True, kw_only=True)
class TrackerConfig:
    min_template_px: int = 24  # tiny targets are tracked with context around them
    reinit_every_frames: int = 10
    reinit_iou: float = 0.5  # re-initialise when the consensus overlaps less than this
    max_coast_frames: int = 45  # stop after this long without a consensus
    min_ncc: float = 0.2  # below this the track is dropped


def _padded(box: np.ndarray, min_size: float, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    w = max(box[2] - box[0], min_size)
    h = max(box[3] - box[1], min_size)
    x0 = int(np.clip(round(cx - w / 2), 0, shape[1] - 2))
    y0 = int(np.clip(round(cy - h / 2), 0, shape[0] - 2))
    return x0, y0, int(min(round(w), shape[1] - x0)), int(min(round(h), shape[0] - y0))


def _patch(gray: np.ndarray, rect: tuple[int, int, int, int]) -> np.ndarray:
    x, y, w, h = rect
    return gray[y:y + h, x:x + w]


@dataclass
class CorrelationTrackerExpert:
    config: TrackerConfig = field(default_factory=TrackerConfig)
    name: str = "tracker"

    def detect(self, frames: Iterable[Frame], consensus: ConsensusFeed) -> Iterator[Detections]:
        cfg = self.config
        tracker = None
        template: np.ndarray | None = None
        box_wh = np.zeros(2)
        last_box: np.ndarray | None = None
        init_frame = -10**9
        prev_gray: np.ndarray | None = None
        for frame in frames:
            gray = frame.image if frame.image.ndim == 2 else cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY)
            fused = consensus.latest()
            fresh = fused is not None and fused.frame_index == frame.index - 1 and prev_gray is not None
            if fresh:
                stale = frame.index - init_frame >= cfg.reinit_every_frames
                disagree = last_box is None or iou_matrix(last_box[None], fused.xyxy_px[None])[0, 0] < cfg.reinit_iou
                if tracker is None or stale or disagree:
                    rect = _padded(fused.xyxy_px, cfg.min_template_px, gray.shape)
                    tracker = cv2.TrackerKCF_create()
                    tracker.init(prev_gray, rect)
                    template = _patch(prev_gray, rect).copy()
                    box_wh = fused.xyxy_px[2:] - fused.xyxy_px[:2]
                    init_frame = frame.index - 1
            elif tracker is not None and (fused is None or frame.index - fused.frame_index > cfg.max_coast_frames):
                tracker, last_box = None, None
            prev_gray = gray
            if tracker is None or template is None:
                yield Detections.empty(frame.index, frame.t_s)
                continue
            try:
                ok, rect = tracker.update(gray)
            except cv2.error:  # KCF fails on windows pushed off the image edge
                ok, rect = False, (0, 0, 0, 0)
            if not ok:
                tracker, last_box = None, None
                yield Detections.empty(frame.index, frame.t_s)
                continue
            x, y, w, h = (float(v) for v in rect)
            patch = _patch(gray, (int(round(x)), int(round(y)), template.shape[1], template.shape[0]))
            if patch.shape != template.shape or template.std() < 1e-3:
                yield Detections.empty(frame.index, frame.t_s)
                continue
            ncc = float(cv2.matchTemplate(patch, template, cv2.TM_CCOEFF_NORMED)[0, 0])
            if ncc < cfg.min_ncc:
                tracker, last_box = None, None
                yield Detections.empty(frame.index, frame.t_s)
                continue
            cx, cy = x + w / 2, y + h / 2
            last_box = np.array([cx - box_wh[0] / 2, cy - box_wh[1] / 2, cx + box_wh[0] / 2, cy + box_wh[1] / 2])
            yield Detections.from_boxes(last_box, [np.clip(ncc, 0.0, 1.0)], self.name, frame.index, frame.t_s)
