"""Correlation tracker expert: normalised cross-correlation in a search window.

Stands in for the anti-UAV benchmark tracker of the paper. It starts from
the consensus box of the other experts, follows it frame to frame by
matching a template (the box with context, at least ``min_template_px``)
inside a window around the last position with OpenCV's ``matchTemplate``,
and re-initialises whenever a newer consensus disagrees with it or has not
been taken for ``reinit_every_frames``. The peak normalised
cross-correlation is the confidence.

A track lost a frame after a consensus (its template aged) starts again from the box
another expert gives where that consensus was. Otherwise, where there is no consensus,
one expert that reports the same object
``seed_frames`` frames running (each box overlapping the one before), moving
at least ``seed_travel`` of its size over those frames, starts the track too (a
cloud or a mast one expert keeps reporting stays where it is). A drone in
front of trees moves, so ``motion`` sees it, but ``sky-contrast`` cannot, and
without this it would never get a box.

Large aircraft need a second way in: a helicopter 120 px wide crossing at about
1 px a frame (halmstad-train) moves a fifteenth of its size in 8 frames, while the
motion expert, whose background lags 15 frames at most, sees only its edges; it got
no box at all. So a chain also starts a track when its box moved ``seed_travel_px``
as a whole: both its top-left and its bottom-right corner along straight lines, the
same way, ``seed_steadiness`` times more than they wandered off them, with the box
clear of the frame's edge. A first version that tested the box's centre started tracks
on rendered cloud, whose boxes change shape: an edge creeps, the centre follows it
steadily, the opposite corner stays (the bench's easy scenes went from 2.3 to 4.0 m).
The tracker then checks the object's appearance frame to frame, an independent cue,
and fusion still needs the two to agree.

OpenCV 5.1's KCF tracker raises on its second ``update`` call and CSRT costs
about 20 ms a frame on 2 cores, so neither is used; plain NCC is exact,
fast and gives a score KCF does not.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Generator, Iterable, Iterator
from dataclasses import dataclass, field
from typing import ClassVar

import cv2
import numpy as np

from skytrace.experts.base import ConsensusFeed, as_gray, previous_detections
from skytrace.geometry.boxes import centers, iou_matrix, longest_side
from skytrace.types import Detections, Frame, FusedBox


@dataclass(frozen=True, kw_only=True)
class TrackerConfig:
    min_template_px: int = 24  # tiny targets are tracked with context around them
    reinit_every_frames: int = 10
    reinit_iou: float = 0.5  # re-initialise when the consensus overlaps less than this
    max_coast_frames: int = 45  # stop after this long without a consensus
    min_ncc: float = 0.5  # below this the track is dropped
    search_factor: float = 1.5  # search window half-size, in template sizes, plus a margin
    search_margin_px: int = 16
    seed_frames: int = 8  # one expert's box this many frames running starts a track (0: never)
    seed_iou: float = 0.3  # ... each overlapping its predecessor at least this much
    seed_min_confidence: float = 0.5
    seed_travel: float = 0.5  # ... and it moved this many of its sizes along the way (not cloud)
    # ... or this many pixels, the whole box along a line (a large aircraft is slow); None
    # (or inf in a TOML file): sizes only.
    seed_travel_px: float | None = 4.0
    seed_steadiness: float = 2.0  # ... each corner that many times its wander off its line
    seed_corner_agreement: float = 0.8  # ... both corners the same way (cosine of velocities)
    # A track lost while the experts still agreed on the object a frame or two ago starts
    # again from the raw box that continues that consensus (IoU >= reinit_iou), before any
    # chain is looked at; 0: chains only.
    continue_frames: int = 2
    coarse_above_px: int = 64  # templates larger than this are matched at half size first


def _padded(box: np.ndarray, min_size: float, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    w = max(box[2] - box[0], min_size)
    h = max(box[3] - box[1], min_size)
    x0 = int(np.clip(round(cx - w / 2), 0, shape[1] - 2))
    y0 = int(np.clip(round(cy - h / 2), 0, shape[0] - 2))
    return x0, y0, int(min(round(w), shape[1] - x0)), int(min(round(h), shape[0] - y0))


def _patch(gray: np.ndarray, rect: tuple[int, int, int, int]) -> np.ndarray:
    x, y, w, h = rect
    return gray[y : y + h, x : x + w]


def best_match(
    window: np.ndarray, template: np.ndarray, coarse_above_px: int
) -> tuple[float, tuple[int, int]]:
    """Peak normalised cross-correlation of ``template`` in ``window`` and its top-left
    offset (x, y), pixels of ``window``.

    The cost of ``matchTemplate`` grows with the template: 4.6 ms a frame for a 105 px
    helicopter, 10 ms at 180 px (2 cores). Templates whose longer side exceeds
    ``coarse_above_px`` are matched at half size, then at full size only within a pixel
    of the coarse peak: the same peak wherever the correlation surface is smooth at the
    scale of 2 px, which it is for an object that large.
    """
    th, tw = template.shape
    if max(th, tw) <= coarse_above_px:
        scores = cv2.matchTemplate(window, template, cv2.TM_CCOEFF_NORMED)
        _, peak, _, (x, y) = cv2.minMaxLoc(scores)
        return float(peak), (x, y)
    half = cv2.resize(
        window, (window.shape[1] // 2, window.shape[0] // 2), interpolation=cv2.INTER_AREA
    )
    small = cv2.resize(template, (tw // 2, th // 2), interpolation=cv2.INTER_AREA)
    _, _, _, (cx, cy) = cv2.minMaxLoc(cv2.matchTemplate(half, small, cv2.TM_CCOEFF_NORMED))
    x0 = int(np.clip(2 * cx - 2, 0, window.shape[1] - tw))
    y0 = int(np.clip(2 * cy - 2, 0, window.shape[0] - th))
    near = window[y0 : min(y0 + th + 4, window.shape[0]), x0 : min(x0 + tw + 4, window.shape[1])]
    _, peak, _, (px, py) = cv2.minMaxLoc(cv2.matchTemplate(near, template, cv2.TM_CCOEFF_NORMED))
    return float(peak), (x0 + px, y0 + py)


class _Persistent:
    """Chains of one expert's boxes over consecutive frames: each box linked to the box of
    the same expert it overlaps most in the frame before, for the last ``seed_frames``."""

    def __init__(self, config: TrackerConfig, own_name: str) -> None:
        self.config = config
        self.own_name = own_name
        self.boxes = np.zeros((0, 4))
        self.runs = np.zeros(0, np.int64)
        self.experts = np.zeros(0, object)
        self.frame = -(10**9)
        # Per recent frame: its boxes (n, 4) and each box's predecessor index (-1: none).
        self.history: deque[tuple[np.ndarray, np.ndarray]] = deque(
            maxlen=max(config.seed_frames, 1)
        )

    def add(self, dets: Detections | None) -> None:
        """Extend the chains with one frame's raw boxes (the tracker's own are not evidence)."""
        cfg = self.config
        if dets is None or dets.frame_index == self.frame:
            return
        take = (dets.expert != self.own_name) & (dets.confidence >= cfg.seed_min_confidence)
        boxes, experts = dets.xyxy_px[take].astype(np.float64), dets.expert[take]
        runs = np.ones(len(boxes), np.int64)
        back = np.full(len(boxes), -1)
        if len(boxes) and len(self.boxes) and dets.frame_index == self.frame + 1:
            overlap = iou_matrix(boxes, self.boxes)
            overlap[experts[:, None] != self.experts[None, :]] = 0.0
            best = overlap.argmax(axis=1)
            linked = overlap[np.arange(len(boxes)), best] >= cfg.seed_iou
            runs[linked] = self.runs[best[linked]] + 1
            back[linked] = best[linked]
        else:
            self.history.clear()
        self.history.append((boxes, back))
        self.boxes, self.runs, self.experts, self.frame = boxes, runs, experts, dets.frame_index

    def seed(self, frame_index: int, shape: tuple[int, int]) -> FusedBox | None:
        """The longest chain ending at ``frame_index`` that is ``seed_frames`` long and moved
        ``seed_travel`` of its size over those frames (a drifting cloud, seen for a minute,
        moves far in all but moves little in any 8 frames), or else moved steadily by
        ``seed_travel_px`` as a whole (see :func:`_rigid_travel`) well inside the frame
        ``shape``."""
        cfg = self.config
        n = cfg.seed_frames
        if n <= 0 or self.frame != frame_index or not len(self.runs) or self.runs.max() < n:
            return None
        long = np.flatnonzero(self.runs >= n)
        path = self._path(long)
        boxes = path[-1]
        travel = np.linalg.norm(centers(boxes) - centers(path[0]), axis=1)
        ok = travel >= cfg.seed_travel * longest_side(boxes)
        if cfg.seed_travel_px is not None:
            h, w = shape
            inside = (boxes[:, 0] > 1) & (boxes[:, 1] > 1)
            inside &= (boxes[:, 2] < w - 1) & (boxes[:, 3] < h - 1)
            ok |= inside & _rigid_travel(path, cfg.seed_travel_px, cfg)
        if not ok.any():
            return None
        i = long[ok][np.argmax(self.runs[long[ok]])]
        return FusedBox(frame_index, float("nan"), self.boxes[i], 0.0, 1)

    def continuation(
        self, recent: FusedBox | None, frame_index: int, max_age: int, min_iou: float
    ) -> FusedBox | None:
        """The box of ``frame_index`` (another expert's) that continues the consensus
        ``recent``, made at most ``max_age`` frames before it: the one overlapping it most,
        if by ``min_iou``. A drone the tracker lost for one frame (its template had aged)
        is still what the other experts see there; a chain chosen for its travel could be
        a bird passing nearby."""
        if (
            recent is None
            or self.frame != frame_index
            or not len(self.boxes)
            or not 0 < frame_index - recent.frame_index <= max_age
        ):
            return None
        overlap = iou_matrix(self.boxes, recent.xyxy_px[None])[:, 0]
        best = int(np.argmax(overlap))
        if overlap[best] < min_iou:
            return None
        return FusedBox(frame_index, float("nan"), self.boxes[best], 0.0, 1)

    def _path(self, chains: np.ndarray) -> np.ndarray:
        """(n, k, 4) boxes of the ``chains`` (indices into the newest frame's boxes) over the
        last n frames, oldest first, pixels."""
        idx = chains.copy()
        steps = list(self.history)
        path = [steps[-1][0][idx]]
        for k in range(len(steps) - 1, 0, -1):
            idx = steps[k][1][idx]
            path.append(steps[k - 1][0][idx])
        return np.stack(path[::-1])


def _line_fit(path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity (k, 2) of a straight line fitted to each of ``path``'s (n, k, 2) point
    tracks, pixels a frame, and the tracks' rms distance from their lines, pixels."""
    n = len(path)
    t = np.arange(n, dtype=np.float64) - (n - 1) / 2
    mean = path.mean(axis=0)
    velocity = np.einsum("t,tkc->kc", t, path - mean) / max(float((t**2).sum()), 1e-9)
    fit = mean[None] + t[:, None, None] * velocity[None]
    return velocity, np.sqrt(((path - fit) ** 2).sum(axis=2).mean(axis=0))


def _rigid_travel(path: np.ndarray, travel_px: float, config: TrackerConfig) -> np.ndarray:
    """(k,) bool: which chains of boxes ``path`` (n, k, 4), pixels, moved as a whole: both
    the top-left and the bottom-right corner travelled
    ``travel_px`` along a line, ``seed_steadiness`` times their wander off it, the
    same way (cosine of their velocities at least ``seed_corner_agreement``).

    A box on drifting cloud changes shape from frame to frame. Its centre can travel
    several pixels along a line while one edge creeps and the opposite one stays: on the
    bench's rendered cloud the centre moved 5-9 px in 8 frames, the slower corner 0.6-3.3
    px, and the two corners' velocities mostly pointed apart (median cosine per sequence
    -0.5 to 0.76). A helicopter's or an airplane's box moves with both corners together
    (halmstad-train: median cosine 0.93-1.0).
    (A box clipped by the frame's edge also changes shape as it slides out; the caller
    keeps those out.)
    """
    n = len(path)
    v0, wobble0 = _line_fit(path[..., :2])
    v1, wobble1 = _line_fit(path[..., 2:])
    speed0, speed1 = np.linalg.norm(v0, axis=1), np.linalg.norm(v1, axis=1)
    travel = np.minimum(speed0, speed1) * (n - 1)
    wobble = np.maximum(wobble0, wobble1)
    cosine = (v0 * v1).sum(axis=1) / np.maximum(speed0 * speed1, 1e-12)
    return (
        (travel >= travel_px)
        & (travel >= config.seed_steadiness * wobble)
        & (cosine >= config.seed_corner_agreement)
    )


@dataclass
class CorrelationTrackerExpert:
    config: TrackerConfig = field(default_factory=TrackerConfig)
    name: str = "tracker"
    # Its box keeps the size of the consensus it was cut from; fusion takes a cluster's
    # size from the experts that measure it (see skytrace.labelling.fusion).
    measures_extent: ClassVar[bool] = False

    def detect(self, frames: Iterable[Frame], consensus: ConsensusFeed) -> Iterator[Detections]:
        cfg = self.config
        template: np.ndarray | None = None
        flat = True  # whether the template has no contrast to match (set with it)
        offset = np.zeros(2)  # box centre minus template top-left, pixels
        box_wh = np.zeros(2)
        top_left = np.zeros(2)
        last_box: np.ndarray | None = None
        init_frame = -(10**9)
        prev_gray: np.ndarray | None = None
        persistent = _Persistent(cfg, self.name)
        last_source = -(10**9)  # the last frame with a consensus (or a persistent seed)
        for frame in frames:
            gray = as_gray(frame.image)
            fused = consensus.latest()
            persistent.add(previous_detections(consensus))
            if fused is not None:
                last_source = max(last_source, fused.frame_index)
            if fused is None or fused.frame_index != frame.index - 1:
                fused = persistent.continuation(
                    fused, frame.index - 1, cfg.continue_frames, cfg.reinit_iou
                ) or persistent.seed(frame.index - 1, gray.shape)
                if fused is not None:
                    last_source = frame.index - 1
            if fused is not None and prev_gray is not None:
                stale = frame.index - init_frame >= cfg.reinit_every_frames
                disagree = (
                    last_box is None
                    or iou_matrix(last_box[None], fused.xyxy_px[None])[0, 0] < cfg.reinit_iou
                )
                if template is None or stale or disagree:
                    template, top_left, box_wh, offset = _template(prev_gray, fused.xyxy_px, cfg)
                    flat = _flat(template)
                    init_frame = frame.index - 1
            elif template is not None and frame.index - last_source > cfg.max_coast_frames:
                template, last_box = None, None
            prev_gray = gray
            if template is None or flat:
                yield Detections.empty(frame.index, frame.t_s)
                continue
            found = _follow(gray, template, top_left, cfg)
            if found is None:
                template, last_box = None, None
                yield Detections.empty(frame.index, frame.t_s)
                continue
            top_left, peak = found
            last_box = _box(top_left, offset, box_wh)
            yield Detections.from_boxes(last_box, [float(peak)], self.name, frame.index, frame.t_s)

    def track_back(
        self, start: FusedBox, start_image: np.ndarray, earlier: Iterable[Frame]
    ) -> Generator[Detections, FusedBox | None, None]:
        """Follow the fused box ``start`` of the frame ``start_image`` back in time, through
        the ``earlier`` frames, newest first: one ``Detections`` per frame, until the match
        fails or no fused box was sent back for ``max_coast_frames``.

        Labelling is offline, so the frames before a track's first consensus are not lost:
        there one expert often saw the drone alone (motion, from the clip's first frame,
        while sky-contrast found it only later). The caller fuses each frame's boxes with
        these and sends the fused box back (or None); the template re-initialises from it
        as it does going forward.
        """
        cfg = self.config
        template, top_left, box_wh, offset = _template(as_gray(start_image), start.xyxy_px, cfg)
        flat = _flat(template)
        since_init, since_fused = 0, 0
        for frame in earlier:
            gray = as_gray(frame.image)
            if flat:
                return
            found = _follow(gray, template, top_left, cfg)
            if found is None:
                return
            top_left, peak = found
            last_box = _box(top_left, offset, box_wh)
            fused = yield Detections.from_boxes(
                last_box, [float(peak)], self.name, frame.index, frame.t_s
            )
            since_init += 1
            since_fused = 0 if fused is not None and fused.found else since_fused + 1
            if since_fused > cfg.max_coast_frames:
                return
            if fused is not None and fused.found:
                stale = since_init >= cfg.reinit_every_frames
                disagree = iou_matrix(last_box[None], fused.xyxy_px[None])[0, 0] < cfg.reinit_iou
                if stale or disagree:
                    template, top_left, box_wh, offset = _template(gray, fused.xyxy_px, cfg)
                    flat = _flat(template)
                    since_init = 0


def _template(
    gray: np.ndarray, box: np.ndarray, cfg: TrackerConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The template cut around ``box`` (xyxy pixels) in ``gray``, its top-left (x, y), the
    box's (w, h) and the box centre's offset from that top-left, pixels."""
    box = np.asarray(box, float)
    rect = _padded(box, cfg.min_template_px, gray.shape)
    top_left = np.array(rect[:2], float)
    return (
        _patch(gray, rect).copy(),
        top_left,
        box[2:] - box[:2],
        (box[:2] + box[2:]) / 2 - top_left,
    )


def _flat(template: np.ndarray) -> bool:
    """Whether a template is one grey level (nothing to correlate): checked once per
    template, not every frame it is matched in (its std cost 15-30 µs a frame)."""
    return bool(template.std() < 1e-3)


def _box(top_left: np.ndarray, offset: np.ndarray, box_wh: np.ndarray) -> np.ndarray:
    """(4,) xyxy pixels: a (w, h) box centred ``offset`` from a template's top-left."""
    c = top_left + offset
    return np.concatenate([c - box_wh / 2, c + box_wh / 2])


def _follow(
    gray: np.ndarray, template: np.ndarray, top_left: np.ndarray, cfg: TrackerConfig
) -> tuple[np.ndarray, float] | None:
    """The template's new top-left (x, y), pixels, and its NCC peak, searched in a window
    around ``top_left``; None where the window is cut by the frame or the match is weak."""
    th, tw = template.shape
    mx = int(cfg.search_factor * tw) + cfg.search_margin_px
    my = int(cfg.search_factor * th) + cfg.search_margin_px
    x0, y0 = int(max(top_left[0] - mx, 0)), int(max(top_left[1] - my, 0))
    x1 = int(min(top_left[0] + tw + mx, gray.shape[1]))
    y1 = int(min(top_left[1] + th + my, gray.shape[0]))
    window = gray[y0:y1, x0:x1]
    if window.shape[0] < th or window.shape[1] < tw:
        return None
    peak, (px, py) = best_match(window, template, cfg.coarse_above_px)
    if not np.isfinite(peak) or peak < cfg.min_ncc:
        return None
    return np.array([x0 + px, y0 + py], float), peak
