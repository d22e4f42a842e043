"""Motion expert: change detection for a static camera.

The background at frame t is the per-pixel median of three earlier frames
(t-5, t-10, t-15 by default). A drone that moves more than its own size in
five frames is in at most one of them, so the median is clean sky: no ghost
trail, no slow absorption, and memory fixed at a ring buffer of frames.

A target that moves less than its own length in that time is in two of those
frames over part of its body, which then shows no change: the expert sees its
ends as separate specks (a thermal drone crossing at 1 px a frame is two hot
motors, each boxed alone and cropped as a bird). So each box is grown again
over what differs from an older background (t-10, t-20, t-30: ``extent_lags_frames``),
on pixels of the box's own polarity only: a bright target is brighter than that
background, while its ghost, where the background still holds it, is darker.
Seeds stay with the short lags, whose background drifts least under moving
cloud. A large target that slow is also still in the background behind it: its ghost
(the sky now, against the drone then) joins its blob, with the opposite sign, and the
box runs on along its path; such a box is cut to what stands out from the sky in the
current frame (``trim_ghosts``). A
pixel counts as changed when it differs from the background by more than
``k_sigma`` noise levels plus what a shift of ``clutter_shift_px`` of the
background's own texture could explain (|∇B|·shift): drifting clouds and
swaying leaves move a pixel or two over the window and are suppressed. A
hovering drone is not seen by this expert; the other two cover it.

A camera that jerks or drifts (a hand, a pan-tilt head following in jumps) would light
up every edge of the scene against frames a second old. Each earlier frame is moved onto
the current one by the view's move since then (``align_camera``), measured between
consecutive frames at small size with the last frame's boxes masked
(:func:`skytrace.labelling.camera_motion.image_shift`); a still camera measures none, and
its frames are used as they are.

Labelling is offline, so the first frames of a clip, which have no past,
take their background from the future: frames t+5, t+10, t+15 (the clip's
head, see :func:`skytrace.experts.base.head_frames`). No frame is lost to the
history.

The future can also cut ghosts (``cut_to_future``, off by default). Against the past background a slow
target's box spans it and where it was (it is still in that background); against a
background of later frames (t+5, t+10, t+15) it spans the target and where it will be.
Only the target is in both, so a box whose changed pixels have both signs (a target and
its ghost) is cut to where it overlaps the box grown over the future's difference. The
expert then answers frame t once frame t+15 has come (``delay_frames``); the clip's last
frames, which have no such future, keep their boxes as they are. A ghost over a cloud
escapes ``trim_ghosts``, which compares with the sky around the box; this cut does not.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import cv2
import numpy as np

from skytrace.experts.base import (
    COARSE_FACTOR,
    ConsensusFeed,
    add_coarse,
    as_gray,
    blobs_from_mask,
    grow_boxes,
    growth_window,
    head_frames,
    logistic,
    merge_overlapping,
    robust_sigma,
    shrink,
)
from skytrace.types import Detections, Frame, SkytraceError, check_fields


@dataclass(frozen=True, kw_only=True)
class MotionConfig:
    lags_frames: tuple[int, ...] = (5, 10, 15)  # frames whose median is the background
    k_sigma: float = 5.0  # seed threshold in noise sigmas
    k_sigma_extent: float = 2.5  # extent threshold (box growth), noise sigmas
    extent_relative: float = 0.15  # ... and this fraction of the blob's peak contrast
    min_abs_diff: float = 8.0  # grey levels
    clutter_shift_px: float = 3.0  # apparent texture motion tolerated over the window
    min_area_px: int = 3
    max_area_frac: float = 0.01
    max_blobs: int = 6
    # A second pass on frames shrunk by this factor (0: off) finds objects too large for the
    # full-resolution pass, which sees only their moving edges and rotor tips as fragments
    # (and drops changes over max_area_frac): at 1/8 a 160 px drone is 20 px, the size the
    # thresholds here are made for. Its boxes are added to the fine ones (base.add_coarse).
    coarse_factor: int = 0
    coarse_min_side_px: float = 48.0  # coarse boxes smaller than this (full-res px) are dropped
    coarse_max_blobs: int = 3
    coarse_max_area_frac: float = 0.0625  # up to a quarter of the frame's width and height
    # The older background that boxes also grow over (see the module docstring); () off.
    extent_lags_frames: tuple[int, ...] = (10, 20, 30)
    look_ahead: bool = True  # the first frames take their background from later ones
    # Cut a large box that spans a slow target and its ghost down to the target (see
    # _without_ghosts).
    trim_ghosts: bool = True
    confidence_mid_snr: float = 8.0  # SNR at which confidence is 0.5
    confidence_scale_snr: float = 2.0
    # Move each earlier frame by the camera's measured turn since then (whole pixels, the
    # part of the view it did not see taken from the current frame) before it serves as
    # background: a hand-held or jerking camera otherwise shows every edge of the scene as
    # change. A still camera measures no turn, and its frames are used as they are.
    align_camera: bool = False
    # Cut each box of a target and its ghost to what also differs from the background of
    # later frames (t + lags_frames), see the module docstring: answers come lags_frames'
    # longest frames late. Not with align_camera (the future's frames are not aligned).
    # On the standard bench it took the label row's box IoU from 0.742 to 0.755 (seed 1)
    # and 0.720 to 0.730 (seed 0), easy scenes' depth error from 0.064 / 0.076 of range to
    # 0.064 / 0.065; halmstad-train's recall 0.901 -> 0.902. Off by default all the same:
    # on the demo's tripod clip its boxes were better too (IoU 0.717 -> 0.724) but its
    # depth worse (0.074 -> 0.090 of range), as the ghosts it removes had made up for
    # widths that miss faint rotor discs (README, known limits).
    cut_to_future: bool = False

    def __post_init__(self) -> None:
        check_fields(self, coarse_factor=COARSE_FACTOR)
        for name, allow_none in (("lags_frames", False), ("extent_lags_frames", True)):
            lags = getattr(self, name)
            if allow_none and len(lags) == 0:
                continue
            if len(lags) != 3 or any(not isinstance(lag, int) or lag < 1 for lag in lags):
                off = " or none (off)" if allow_none else ""
                raise SkytraceError(
                    f"MotionConfig: {name} must be 3 whole frame counts >= 1{off} (the "
                    f"background is the median of those 3 past frames), got {list(lags)}"
                )


def median3(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Per-pixel median of three images (min/max only: a few cheap passes)."""
    return cv2.max(cv2.min(a, b), cv2.min(cv2.max(a, b), c))


@dataclass
class MotionExpert:
    config: MotionConfig = field(default_factory=MotionConfig)
    name: str = "motion"
    runs_ahead: ClassVar[bool] = True  # never reads the consensus (see Expert)

    @property
    def lookahead_frames(self) -> int:
        """Frames of the clip's head it needs: t + lag for every t that has no past yet."""
        return 2 * self._longest_lag if self.config.look_ahead else 0

    @property
    def delay_frames(self) -> int:
        """Frames after t it reads before it answers frame t (see ``cut_to_future``)."""
        cfg = self.config
        return max(cfg.lags_frames) if cfg.cut_to_future and not cfg.align_camera else 0

    @property
    def _longest_lag(self) -> int:
        return max((*self.config.lags_frames, *self.config.extent_lags_frames))

    def detect(self, frames: Iterable[Frame], consensus: ConsensusFeed) -> Iterator[Detections]:
        cfg = self.config
        longest = self._longest_lag
        history: deque[np.ndarray] = deque(maxlen=longest + 1)
        head = [as_gray(f.image) for f in head_frames(consensus)] if cfg.look_ahead else []

        def frames_at(t: int, lags: tuple[int, ...]) -> tuple[np.ndarray, ...] | None:
            """The frames ``lags`` before t, or after it within the clip's head where t has
            no such past; None where neither has them."""
            if not lags:
                return None
            if len(history) > max(lags):
                return tuple(history[-1 - lag] for lag in lags)
            if t + max(lags) < len(head):
                return tuple(head[t + lag] for lag in lags)
            return None

        view = _ViewTrack(longest, head) if cfg.align_camera else None
        delay = self.delay_frames
        # Frames answered late (cut_to_future): the boxes found against the past, waiting
        # for the frames that make their future background (all held in ``history``).
        pending: deque[_Pending] = deque()

        for t, frame in enumerate(frames):
            gray = as_gray(frame.image)
            history.append(gray)
            if view is not None:
                view.push(t, gray)
            if len(history) > longest:
                head = []  # the past suffices from here on
            found = self._found_now(t, frame, gray, history, frames_at, view, delay > 0)
            if delay == 0:
                yield found.detections(self.name)
                continue
            pending.append(found)
            if len(pending) > delay:
                due = pending.popleft()
                # Frame t is due + delay: its future frames are in the history's newest.
                future = tuple(history[-1 - (delay - lag)] for lag in cfg.lags_frames)
                yield due.cut(future, cfg).detections(self.name)
        while pending:  # the clip's last frames: no future to cut with
            yield pending.popleft().detections(self.name)

    def _found_now(
        self,
        t: int,
        frame: Frame,
        gray: np.ndarray,
        history: deque[np.ndarray],
        frames_at: Callable[[int, tuple[int, ...]], tuple[np.ndarray, ...] | None],
        view: _ViewTrack | None,
        cuts: bool,
    ) -> _Pending:
        """Frame t's boxes against its past background (the head's future for the clip's
        first frames), with what cutting them to the future needs where ``cuts``."""
        cfg = self.config
        recent = frames_at(t, cfg.lags_frames)
        if recent is None:
            return _Pending(frame, gray, np.zeros((0, 4), np.float32), np.zeros(0, np.float32))
        if view is not None:
            recent = view.aligned(t, gray, recent, cfg.lags_frames, len(history))
        background = median3(*recent)
        older = frames_at(t, cfg.extent_lags_frames)
        if view is not None and older is not None:
            older = view.aligned(t, gray, older, cfg.extent_lags_frames, len(history))
        noise = _noise_threshold(gray, background, cfg)
        boxes, score = _changed(
            gray, background, cfg, cfg.max_blobs, cfg.max_area_frac, older=older, noise=noise
        )
        boxes, score = merge_overlapping(boxes, score)
        conf = logistic(score, cfg.confidence_mid_snr, cfg.confidence_scale_snr)
        if cfg.coarse_factor > 1:
            f = cfg.coarse_factor
            big, big_score = merge_overlapping(
                *_changed(
                    shrink(gray, f),
                    shrink(background, f),
                    cfg,
                    cfg.coarse_max_blobs,
                    cfg.coarse_max_area_frac,
                )
            )
            big_conf = logistic(big_score, cfg.confidence_mid_snr, cfg.confidence_scale_snr)
            boxes, conf = add_coarse(
                boxes, conf, big, big_conf, f, cfg.coarse_min_side_px, gray=gray
            )
        if view is not None:
            view.moving = boxes
        found = _Pending(frame, gray, boxes, conf)
        # The clip's head takes its background from the future already: nothing to cut.
        if cuts and len(history) > max(cfg.lags_frames) and len(boxes):
            found.threshold = noise[2]
            found.two_signed = _two_signed(gray, background, boxes, noise[2])
        return found


@dataclass
class _Pending:
    """A frame's boxes (xyxy, pixels) and confidences, and what cutting them to the future
    needs: the noise threshold (grey levels) and which boxes hold both signs of change."""

    frame: Frame
    gray: np.ndarray
    boxes: np.ndarray
    conf: np.ndarray
    threshold: float = 0.0
    two_signed: np.ndarray | None = None

    def detections(self, name: str) -> Detections:
        return Detections.from_boxes(self.boxes, self.conf, name, self.frame.index, self.frame.t_s)

    def cut(self, future: tuple[np.ndarray, ...], cfg: MotionConfig) -> _Pending:
        """The boxes cut to what also differs from the median of ``future`` (see
        :func:`_cut_to_future`)."""
        if self.two_signed is None or not self.two_signed.any():
            return self
        self.boxes = _cut_to_future(
            self.gray, future, self.boxes, self.two_signed, self.threshold, cfg
        )
        return self


#: Boxes up to this side (pixels) are not cut to the future: a target that small moves
#: off its own length within a lag, and leaves no ghost in the median background.
FUTURE_CUT_MIN_SIDE_PX = 12.0
#: A cut keeps at least this share of the box's area: less is another object in the future
#: (a bird crossing), not the target's own ghost.
FUTURE_CUT_MIN_KEEP = 0.3


def _noise_threshold(
    gray: np.ndarray, background: np.ndarray, cfg: MotionConfig
) -> tuple[np.ndarray, float, float]:
    """The absolute difference of ``gray`` from ``background``, its noise σ and the change
    a pixel must exceed (``k_sigma`` σ, at least ``min_abs_diff``), grey levels."""
    diff = cv2.absdiff(gray, background)
    sigma = robust_sigma(diff)
    return diff, sigma, max(cfg.k_sigma * sigma, cfg.min_abs_diff)


def _two_signed(
    gray: np.ndarray, background: np.ndarray, boxes: np.ndarray, thresh: float
) -> np.ndarray:
    """(N,) bool: boxes over :data:`FUTURE_CUT_MIN_SIDE_PX` whose pixels changed by more
    than ``thresh`` both ways (:func:`_both_signs`): a target (one sign against the sky it
    covers) and its ghost (the other: the sky now, the target then)."""
    h, w = gray.shape
    out = np.zeros(len(boxes), bool)
    for i, (x0, y0, x1, y1) in enumerate(boxes.tolist()):
        if max(x1 - x0, y1 - y0) <= FUTURE_CUT_MIN_SIDE_PX:
            continue
        window = np.s_[
            max(int(y0), 0) : min(math.ceil(y1), h), max(int(x0), 0) : min(math.ceil(x1), w)
        ]
        signed = gray[window].astype(np.int16) - background[window].astype(np.int16)
        out[i] = _both_signs(signed > thresh, signed < -thresh)
    return out


def _both_signs(brighter: np.ndarray, darker: np.ndarray) -> bool:
    """Whether a box's changed pixels, ``brighter`` and ``darker`` than the background
    (bool masks), hold each sign by ``GHOST_SHARE`` of them at least: a target and its
    ghost, rather than a target alone."""
    n_bright, n_dark = int(brighter.sum()), int(darker.sum())
    return n_bright + n_dark > 0 and min(n_bright, n_dark) >= GHOST_SHARE * (n_bright + n_dark)


def _cut_to_future(
    gray: np.ndarray,
    future: tuple[np.ndarray, ...],
    boxes: np.ndarray,
    which: np.ndarray,
    thresh: float,
    cfg: MotionConfig,
) -> np.ndarray:
    """``boxes`` with each of ``which`` cut to where it overlaps the box grown, from it,
    over what differs from the median of the ``future`` frames.

    A target moving slowly spans, against the past background, itself and where it was;
    against the future one, itself and where it will be: their overlap is the target.
    Where nothing in the future's difference touches a box (the target stopped, or the
    future holds it where it is now), or the overlap keeps less than
    :data:`FUTURE_CUT_MIN_KEEP` of the box, the box stays as it was. Computed in each
    box's growth window only; ``thresh`` is the past difference's (the noise is the
    frame's)."""
    h, w = gray.shape
    out = boxes.copy()
    shift = float(cfg.clutter_shift_px)
    floor_offset = thresh * cfg.k_sigma_extent / cfg.k_sigma
    for i in np.flatnonzero(which):
        box = boxes[i].tolist()
        wx0, wy0, wx1, wy1 = growth_window(box, 1.0, h, w)
        window = np.s_[wy0:wy1, wx0:wx1]
        after = median3(*(f[window] for f in future))
        offset = np.array([wx0, wy0, wx0, wy0], np.float32)
        grown = grow_boxes(
            boxes[i : i + 1] - offset,
            cv2.absdiff(gray[window], after),
            functools.partial(clutter_window, after, shift),
            relative=cfg.extent_relative,
            margin=1.0,
            floor_offset=floor_offset,
            unfound=np.full((1, 4), np.nan, np.float32),
        )[0]
        if not np.all(np.isfinite(grown)):
            continue
        grown = grown + offset
        cut = np.concatenate(
            [np.maximum(boxes[i, :2], grown[:2]), np.minimum(boxes[i, 2:], grown[2:])]
        )
        area = float(np.prod(np.maximum(cut[2:] - cut[:2], 0.0)))
        if area >= FUTURE_CUT_MIN_KEEP * float(np.prod(boxes[i, 2:] - boxes[i, :2])) and area > 0:
            out[i] = cut
    return out


class _ViewTrack:
    """Where the view's content has moved to in each frame since the clip's first (pixels),
    from :func:`~skytrace.labelling.camera_motion.image_shift` between consecutive frames,
    and earlier frames moved onto the current one by it. Holds the positions of the
    frames a background is made of, and one small frame."""

    def __init__(self, longest_lag: int, head: Sequence[np.ndarray]) -> None:
        from skytrace.labelling.camera_motion import ImageShiftConfig

        self.config = ImageShiftConfig()
        self.longest_lag = longest_lag
        self.moving: np.ndarray = np.zeros((0, 4))  # the last frame's boxes: not the view
        self._positions: dict[int, np.ndarray] = {}
        self._last: tuple[int, np.ndarray] | None = None
        # The clip's head is measured first, unmasked, so that frames before and after any
        # t of the head are placed alike.
        for t, gray in enumerate(head):
            self._measure(t, gray, None)
        self._head_len = len(head)

    def _measure(self, t: int, gray: np.ndarray, masks: np.ndarray | None) -> None:
        from skytrace.labelling.camera_motion import analysis_grey, view_move

        small = analysis_grey(gray, self.config.analysis_width_px)
        if self._last is None or self._last[0] != t - 1:
            self._positions[t] = np.zeros(2)
        else:
            m = None if masks is None or not len(masks) else masks
            move = view_move(self._last[1], small, gray.shape[1], self.config, m)
            self._positions[t] = self._positions[t - 1] + move
        self._last = (t, small)

    def push(self, t: int, gray: np.ndarray) -> None:
        """Place frame t (frames of the head were placed at the start)."""
        if t >= self._head_len:
            self._measure(t, gray, self.moving)
        for old in [k for k in self._positions if k < t - self.longest_lag]:
            del self._positions[old]

    def aligned(
        self,
        t: int,
        gray: np.ndarray,
        frames: tuple[np.ndarray, ...],
        lags: tuple[int, ...],
        held: int,
    ) -> tuple[np.ndarray, ...]:
        """``frames``, those ``lags`` before t (after it, in the clip's head, while fewer
        than max(lags) + 1 frames are ``held``: see ``frames_at``), moved by the view's
        move since then onto frame t."""
        now = self._positions[t]
        past = held > max(lags)
        out = []
        for frame, lag in zip(frames, lags, strict=True):
            then = self._positions.get(t - lag if past else t + lag, now)
            dx, dy = (int(v) for v in np.rint(now - then))
            out.append(frame if dx == dy == 0 else _moved_onto(frame, gray, dx, dy))
        return tuple(out)


def _moved_onto(frame: np.ndarray, gray: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """``frame`` with its content moved by whole pixels (dx, dy); where it has nothing to
    show, ``gray``'s pixels (no change there)."""
    out = gray.copy()
    h, w = frame.shape[:2]
    if abs(dx) >= w or abs(dy) >= h:
        return out
    src_y, dst_y = slice(max(-dy, 0), h - max(dy, 0)), slice(max(dy, 0), h - max(-dy, 0))
    src_x, dst_x = slice(max(-dx, 0), w - max(dx, 0)), slice(max(dx, 0), w - max(-dx, 0))
    out[dst_y, dst_x] = frame[src_y, src_x]
    return out


def _changed(
    gray: np.ndarray,
    background: np.ndarray,
    cfg: MotionConfig,
    max_blobs: int,
    max_area_frac: float,
    older: tuple[np.ndarray, ...] | None = None,
    noise: tuple[np.ndarray, float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (N, 4) xyxy in ``gray``'s pixels and SNR scores of what differs from
    ``background`` by more than noise and texture shift explain; with ``older`` (three
    older frames, whose median is an older background), each box also spans what of its
    own polarity differs from that one. ``noise``: :func:`_noise_threshold`'s answer for
    these frames, where the caller has it."""
    diff, sigma, thresh = _noise_threshold(gray, background, cfg) if noise is None else noise
    shift = float(cfg.clutter_shift_px)
    # A pixel passes where diff > thresh + clutter, and clutter >= 0: only pixels over the
    # noise threshold alone can. Over open sky they are a few hundred, so the clutter term
    # (two Sobel passes and a magnitude over the frame) is computed at them and in the
    # boxes' growth windows only; the same numbers. Where drifting cloud puts many pixels
    # over it (6 % of a rendered 720p frame), a cheap bound first keeps the few hundred that
    # may pass (clutter_candidates), and those are tested the same way.
    _, over = cv2.threshold(diff, thresh, 255, cv2.THRESH_BINARY)  # diff is whole levels
    if cv2.countNonZero(over) > SPARSE_CLUTTER_FRACTION * diff.size:
        over = clutter_candidates(diff, background, over, thresh, shift)
    above = np.zeros_like(over)
    points = cv2.findNonZero(over)
    if points is not None:
        xs, ys = points.reshape(-1, 2).T
        limit_at = clutter_at(background, xs, ys, shift) + np.float32(thresh)
        passed = diff[ys, xs].astype(np.float32) > limit_at
        above[ys[passed], xs[passed]] = 255
    floor = functools.partial(clutter_window, background, shift)
    seeds = cv2.morphologyEx(above, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    boxes, score, _ = blobs_from_mask(
        seeds,
        diff,
        min_area_px=cfg.min_area_px,
        max_area_frac=max_area_frac,
        max_blobs=max_blobs,
        score_divisor=sigma,
    )
    extent_floor = thresh * cfg.k_sigma_extent / cfg.k_sigma
    grown = grow_boxes(boxes, diff, floor, relative=cfg.extent_relative, floor_offset=extent_floor)
    if older is not None and len(boxes):
        # Over the older background at the seed threshold, not the extent one: drifting cloud
        # and haze differ from a second ago by more than from half of it, a target's body
        # by its full contrast.
        grown = _grown_by_polarity(gray, older, boxes, grown, cfg, thresh)
    if cfg.trim_ghosts and len(grown):
        trimmed = _without_ghosts(
            gray, background, grown, thresh, extent_floor, cfg.extent_relative
        )
        keep = _outside_ghosts(grown, trimmed)
        grown, score = trimmed[keep], score[keep]
    return grown, score


def _outside_ghosts(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """(N,) bool: False for the boxes that lie inside a box's ghost (inside it before
    :func:`_without_ghosts` cut it, clear of it after): fragments of the same ghost, which
    the untrimmed box took in when overlapping boxes were merged."""
    keep = np.ones(len(before), bool)
    for i in np.flatnonzero(np.any(before != after, axis=1)):
        inside = np.all(before[:, :2] >= before[i, :2], axis=1) & np.all(
            before[:, 2:] <= before[i, 2:], axis=1
        )
        clear = (
            (before[:, 0] >= after[i, 2])
            | (before[:, 2] <= after[i, 0])
            | (before[:, 1] >= after[i, 3])
            | (before[:, 3] <= after[i, 1])
        )
        keep &= ~(inside & clear) | (np.arange(len(before)) == i)
    return keep


#: Boxes over this side (pixels) are checked for a ghost: a target that moves less than its
#: own length in a lag is still in the background where it just was.
GHOST_MIN_SIDE_PX = 40.0
#: A box is a target and its ghost when each polarity holds this share of its changed
#: pixels ...
GHOST_SHARE = 0.2
#: ... and one polarity's pixels stand out from the sky around the box in the current frame
#: by less than this share of how much the other's do (a ghost is sky now).
GHOST_CONTRAST_RATIO = 0.5


def _without_ghosts(
    gray: np.ndarray,
    background: np.ndarray,
    boxes: np.ndarray,
    thresh: float,
    floor: float,
    relative: float,
    ring_px: int = 3,
) -> np.ndarray:
    """``boxes`` with each large one that spans a target and its ghost cut to the target.

    A large drone moving slowly is still in the median background where it was a few
    frames ago: the difference there (the sky now against the drone then) has the opposite
    sign of the difference on the drone, and both join in one blob, a box up to twice the
    drone's length along its path. Of the two polarities, the ghost's pixels look like the
    sky around the box in the current frame; the drone's do not. The box becomes the
    current frame's silhouette in it: pixels that differ from that sky, with the target's
    sign, by more than ``floor`` and ``relative`` of the target part's typical contrast
    (the extent thresholds of the box's growth). ``thresh`` (grey levels) is the change
    that counts a pixel to either part.
    """
    h, w = gray.shape
    out = boxes.copy()
    for i, (x0, y0, x1, y1) in enumerate(boxes.tolist()):
        if max(x1 - x0, y1 - y0) <= GHOST_MIN_SIDE_PX:
            continue
        ix0, iy0 = max(int(x0), 0), max(int(y0), 0)
        ix1, iy1 = min(math.ceil(x1), w), min(math.ceil(y1), h)
        here = gray[iy0:iy1, ix0:ix1].astype(np.int16)
        signed = here - background[iy0:iy1, ix0:ix1].astype(np.int16)
        brighter, darker = signed > thresh, signed < -thresh
        if not _both_signs(brighter, darker):
            continue  # one sign only: no ghost joined
        rx0, ry0 = max(ix0 - ring_px, 0), max(iy0 - ring_px, 0)
        rx1, ry1 = min(ix1 + ring_px, w), min(iy1 + ring_px, h)
        ring = gray[ry0:ry1, rx0:rx1].astype(np.int16)
        outside = np.ones(ring.shape, bool)
        outside[iy0 - ry0 : iy1 - ry0, ix0 - rx0 : ix1 - rx0] = False
        if not outside.any():
            continue  # the box fills the frame: no sky to compare with
        above_sky = here - np.int16(np.median(ring[outside]))  # the current frame, vs sky
        c_bright = float(np.abs(above_sky[brighter]).mean())
        c_dark = float(np.abs(above_sky[darker]).mean())
        if min(c_bright, c_dark) >= GHOST_CONTRAST_RATIO * max(c_bright, c_dark):
            continue  # both parts stand out now: a two-tone target, not a ghost
        # The target's own polarity against the sky: a bright cloud beside a dark drone
        # stays out.
        # (The ghost's sign is no test of a pixel: where a slow drone's faint rotor disc now
        # covers what its dark body covered then, the disc is brighter than the background.)
        silhouette, target = (above_sky, brighter) if c_bright >= c_dark else (-above_sky, darker)
        level = max(floor, relative * float(np.percentile(silhouette[target], 90)))
        ys, xs = np.nonzero(silhouette > level)
        if len(xs) == 0:
            continue
        out[i] = (ix0 + xs.min(), iy0 + ys.min(), ix0 + xs.max() + 1, iy0 + ys.max() + 1)
    return out


#: The share of a box's peak difference from the older background that a pixel needs to
#: join it (sky-contrast's extent share; the motion expert's own 0.15 let a drone's box
#: grow over the haze around it).
OLDER_RELATIVE = 0.3
#: Only boxes up to this side (pixels) grow over the older background: a slow small
#: target's fragments. A larger moving box is most often drifting cloud, which grew with it
#: into a box the tracker then followed instead of the drone (rendered hard scenes).
OLDER_MAX_SEED_PX = 40.0


def _grown_by_polarity(
    gray: np.ndarray,
    older: tuple[np.ndarray, ...],
    seeds: np.ndarray,
    grown: np.ndarray,
    cfg: MotionConfig,
    floor: float,
    margin: float = 0.5,
) -> np.ndarray:
    """``grown`` (the ``seeds`` grown over the recent background), each also spanning what
    its seed grows to over the pixels brighter than the median of the ``older`` frames (the
    seed's own pixels are, on the whole) or darker than it (else): the body of a slow target,
    without its ghost. Rows whose seed is over ``OLDER_MAX_SEED_PX``, or that find nothing
    over the older background, are ``grown``'s as they are: a seed's own extent, which the
    recent growth's relative test may have trimmed (a halo the closing took in), is never
    put back. Computed in each box's :func:`growth_window` only (where
    ``grow_boxes`` looks too): a whole-frame median and difference
    cost 2-4 ms a 720p frame."""
    h, w = gray.shape
    # Drifting cloud moves further over the older background's span: as much more of its
    # texture's shift is tolerated.
    shift_px = cfg.clutter_shift_px * max(cfg.extent_lags_frames) / max(cfg.lags_frames)
    out = grown.copy()
    for i, box in enumerate(seeds.tolist()):
        x0, y0, x1, y1 = box
        if max(x1 - x0, y1 - y0) > OLDER_MAX_SEED_PX:
            continue
        wx0, wy0, wx1, wy1 = growth_window(box, margin, h, w)
        window = np.s_[wy0:wy1, wx0:wx1]
        before = median3(*(f[window] for f in older))
        here = gray[window]
        brighter = cv2.subtract(here, before)  # saturating: 0 where darker
        darker = cv2.subtract(before, here)
        inside = np.s_[int(y0) - wy0 : math.ceil(y1) - wy0, int(x0) - wx0 : math.ceil(x1) - wx0]
        strength = brighter if int(brighter[inside].sum()) >= int(darker[inside].sum()) else darker
        offset = np.array([wx0, wy0, wx0, wy0], np.float32)
        local = np.array([[x0, y0, x1, y1]], np.float32) - offset
        older_grown = grow_boxes(
            local,
            strength,
            functools.partial(clutter_window, before, shift_px),
            relative=OLDER_RELATIVE,
            margin=margin,
            floor_offset=floor,
            unfound=grown[i : i + 1] - offset,
        )
        out[i] = _union(grown[i : i + 1], older_grown + offset)[0]
    return out


def _union(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row by row, the box spanning both."""
    return np.column_stack([np.minimum(a[:, :2], b[:, :2]), np.maximum(a[:, 2:], b[:, 2:])])


#: Where more than this share of a frame's pixels exceed the noise threshold (drifting
#: cloud, swaying trees, a cut in the video), candidates are first thinned by the bound of
#: :func:`clutter_candidates`; below it, every such pixel is tested. Both give the same
#: numbers; this is speed only.
SPARSE_CLUTTER_FRACTION = 0.01


def clutter_candidates(
    diff: np.ndarray, background: np.ndarray, over: np.ndarray, thresh: float, shift_px: float
) -> np.ndarray:
    """(H, W) uint8 mask, 255 at every pixel of ``over`` that may pass ``diff > thresh +
    clutter_map(background, shift_px)``, and at few others: all in 8-bit passes.

    ``max(|sx|, |sy|) <= sqrt(sx² + sy²)`` bounds the clutter term from below. Each Sobel
    sum is scaled by shift/8 and rounded to whole levels (saturated at 255, still a bound),
    then the threshold's whole part is added: a pixel that passes the exact test has
    ``diff > thresh + round(m·k) - 1/2``, so, all being whole, ``diff >= round(m·k) +
    ceil(thresh) - 1``, and no such pixel is missed. Two scaled absolute values, a
    saturating add and a comparison: 0.8 against 4.7 ms a 720p frame for the exact map,
    and 0.4 ms less than looking each grey level's limit up in a table."""
    k = float(np.float32(shift_px) / np.float32(8))
    scaled = cv2.max(
        cv2.convertScaleAbs(cv2.Sobel(background, cv2.CV_16S, 1, 0, ksize=3), alpha=k),
        cv2.convertScaleAbs(cv2.Sobel(background, cv2.CV_16S, 0, 1, ksize=3), alpha=k),
    )
    # float32, as the exact test adds it; saturating, so a bound over 255 keeps diff 255 only.
    # An image of the offset, not a Python number: how OpenCV's bindings read a scalar
    # operand has changed between releases.
    whole = math.ceil(float(np.float32(thresh))) - 1
    offset = np.full_like(scaled, min(abs(whole), 255))
    limit = cv2.add(scaled, offset) if whole >= 0 else cv2.subtract(scaled, offset)
    may_pass = cv2.compare(diff, limit, cv2.CMP_GE)
    return cv2.bitwise_and(may_pass, over)


def clutter_map(background: np.ndarray, shift_px: float) -> np.ndarray:
    """(H, W) float32 grey levels: |∇B|·shift, the change a shift of ``shift_px`` pixels of
    the background's texture could explain (3x3 Sobel / 8 per pixel, reflected border).

    In float32 with every step correctly rounded (OpenCV's vector ``magnitude`` is not:
    it is an ulp off at a fifth of the pixels), so :func:`clutter_at` and
    :func:`clutter_window` give the same numbers from a few pixels; the integer Sobel
    sums make it faster than the float one too."""
    sx = cv2.Sobel(background, cv2.CV_16S, 1, 0, ksize=3)
    sy = cv2.Sobel(background, cv2.CV_16S, 0, 1, ksize=3)
    # _scaled_norm's steps by OpenCV's vector code, a quarter faster over a whole frame:
    # whole products and their sum (exact), numpy's sqrt, one rounded product.
    q = cv2.multiply(sx, sx, dtype=cv2.CV_32F)
    cv2.add(q, cv2.multiply(sy, sy, dtype=cv2.CV_32F), dst=q)
    np.sqrt(q, out=q)
    return cv2.multiply(q, np.float64(np.float32(shift_px) / np.float32(8)), dst=q)


def _scaled_norm(sx: np.ndarray, sy: np.ndarray, shift_px: float) -> np.ndarray:
    """sqrt(sx² + sy²)·shift/8 in float32 from whole Sobel sums (|s| <= 1020, so the sum of
    squares is exact in float32; the /8 is exact too)."""
    q = sx.astype(np.float32)
    q *= q
    t = sy.astype(np.float32)
    t *= t
    q += t
    np.sqrt(q, out=q)
    q *= np.float32(shift_px) / np.float32(8)
    return q


def clutter_window(
    background: np.ndarray, shift_px: float, y0: int, y1: int, x0: int, x1: int
) -> np.ndarray:
    """``clutter_map(background, shift_px)[y0:y1, x0:x1]``, computed on that window and a
    pixel around it only (at the frame's edge the window's edge is the frame's, so the
    reflected border is the same)."""
    h, w = background.shape
    py0, py1, px0, px1 = max(y0 - 1, 0), min(y1 + 1, h), max(x0 - 1, 0), min(x1 + 1, w)
    whole = clutter_map(background[py0:py1, px0:px1], shift_px)
    return whole[y0 - py0 : y1 - py0, x0 - px0 : x1 - px0]


def clutter_at(
    background: np.ndarray, xs: np.ndarray, ys: np.ndarray, shift_px: float
) -> np.ndarray:
    """``clutter_map(background, shift_px)[ys, xs]``, computed at those pixels only: the
    same float32 numbers (the same whole Sobel sums, then the same rounded steps)."""
    h, w = background.shape
    # OpenCV's default border reflects about the edge pixel: -1 -> 1, w -> w - 2.
    xm = np.where(xs == 0, min(1, w - 1), xs - 1)
    xp = np.where(xs == w - 1, max(w - 2, 0), xs + 1)
    ym = np.where(ys == 0, min(1, h - 1), ys - 1)
    yp = np.where(ys == h - 1, max(h - 2, 0), ys + 1)

    def at(y: np.ndarray, x: np.ndarray) -> np.ndarray:
        return background[y, x].astype(np.int32)

    left, right = at(ym, xm) + 2 * at(ys, xm) + at(yp, xm), at(ym, xp) + 2 * at(ys, xp) + at(yp, xp)
    top, bottom = at(ym, xm) + 2 * at(ym, xs) + at(ym, xp), at(yp, xm) + 2 * at(yp, xs) + at(yp, xp)
    return _scaled_norm(right - left, bottom - top, shift_px)
