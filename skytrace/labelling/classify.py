"""What is in the box: crop classification and the paper's temporal vote (Sec. III-B, IV-A).

A :class:`CropClassifier` answers, per crop of a fused box, a probability over
:data:`CATEGORIES` and, for drones, over the drone types it knows. The clip's label comes
from a vote over the sampled crops: the majority category wins only if it holds an
agreement of at least ρ over some N consecutive samples (paper: N = 5, ρ = 0.9, so all
five must agree); otherwise the clip is ``uncertain``. The drone type is voted the same
way over the samples that voted "drone"; a type that fails the vote is ``generic``.

Backends are found by name in the ``classifiers`` registry (``patch``: the weight-free
default shipped with skytrace, :mod:`skytrace.models.patch`).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal, Protocol

import numpy as np

from skytrace import registry
from skytrace.labelling import drones
from skytrace.labelling.camera_motion import ImageShiftConfig
from skytrace.types import (
    AT_LEAST_ONE,
    NON_NEGATIVE,
    POSITIVE,
    SHARE,
    ClipLabel,
    Frame,
    FusedBox,
    Rule,
    check_fields,
)

#: What a box can hold. "clutter" is anything that is not a flying object (cloud edges,
#: glare, insects on the lens, branches).
CATEGORIES: tuple[str, ...] = ("drone", "bird", "airplane", "helicopter", "clutter")
UNCERTAIN = "uncertain"


_BELOW_ONE: Rule = ("in [0, 1)", lambda v: 0 <= v < 1)
_OFF_OR_SHARE: Rule = ("in [0, 1] (0: off)", lambda v: 0 <= v <= 1)


@dataclass(frozen=True, kw_only=True)
class ClassifyConfig:
    classifier: str | None = "patch"  # a name in the "classifiers" registry; None: off
    classifier_options: tuple[tuple[str, Any], ...] = ()  # e.g. (("model", "openai/clip-..."),)
    sample_hz: float = 2.0  # crops classified per second (paper: 0.1 Hz on long videos)
    window: int = 5  # N, consecutive samples the dominant label must hold
    agreement: float = 0.9  # ρ, its share within such a window
    drop_non_drone: bool = True  # a track voted bird/airplane/helicopter/clutter is dropped
    # ... and one voted uncertain whose crops are mostly one category that is not drone (the
    # vote failed, but what the crops say most is still "not a drone")
    drop_uncertain: bool = True
    rank_clusters: bool = True  # fusion weighs competing clusters by their crops' p(drone)
    # ... plus this share of p(bird, airplane or helicopter): among clusters that are no
    # drone, the flying object beats the clutter (a pole, a cloud's edge), so the track of a
    # clip without a drone follows what flies and its crops say what that is (0: p(drone)).
    other_flying_weight: float = 0.25
    # Clutter crops are the fused box on the background, no evidence of what the tracked
    # object is: the category is voted over the other crops while clutter is at most half.
    vote_over_objects: bool = True
    # Each sample votes the mean probabilities of the samples within ± half this many
    # seconds of it (0: its own crop alone, as the paper). One crop's answer flickers between
    # drone and bird as a small target turns or its box slips; a few seconds' crops agree
    # more often on what it is (2.5 s: 5 samples at 2 Hz, the window N at that rate).
    smooth_s: float = 2.5
    # A fused box that the classifier gives p(drone) below this is not the drone: its frame
    # gets no box (0: off). Fusion's rank only chooses between clusters; when the one
    # cluster of a frame is a bird, it was the box. Every fused box is then classified, by
    # classifiers cheap enough for that (``checks_every_box``: the patch network, 0.2 ms a
    # crop); the vote still sees the crops at ``sample_hz`` only.
    box_min_drone_p: float = 0.05
    # ... judged on the mean p(drone) of the boxes overlapping it within ± half this many
    # seconds (the same object), not on its crop alone (see without_non_drone_boxes).
    box_check_span_s: float = 0.2
    # The boxes of one object (fused boxes linked frame to frame, see object_runs) whose
    # mean p(drone) is below this share of the most drone-like object's in the clip are no
    # drone (0: off). What a drone's crops look like depends on the footage (a real F450 at
    # medium range is called bird by the patch network), so no fixed p(drone) separates it
    # from the birds it is confused with; the clip's own drone does (a bird beside it is
    # called bird far more surely). Only where that object is a drone at least
    # OBJECT_MIN_BEST_P, over OBJECT_MIN_CROPS crops or more.
    object_min_drone_ratio: float = 0.25
    # A classifier that looks back (the patch network's frames 0.12 and 0.24 s before) sees
    # each earlier frame's window where the background under the box was then: a camera that
    # turns or jerks otherwise shows the sky moving past a still drone, which the network
    # never saw (jerked copies of halmstad-train's still clips lost 5 of 44 drone tracks).
    align_lag_frames: bool = True

    def __post_init__(self) -> None:
        check_fields(
            self,
            box_min_drone_p=_BELOW_ONE,
            box_check_span_s=NON_NEGATIVE,
            object_min_drone_ratio=_OFF_OR_SHARE,
            sample_hz=POSITIVE,
            window=AT_LEAST_ONE,
            smooth_s=NON_NEGATIVE,
            agreement=SHARE,
            other_flying_weight=SHARE,
        )

    @property
    def lag_alignment(self) -> ImageShiftConfig | None:
        """How a :class:`FrameHistory` aligns lag frames, None where it does not."""
        return ImageShiftConfig() if self.align_lag_frames else None


@dataclass(frozen=True)
class CropPrediction:
    """One classified crop: ``category_p`` (len(CATEGORIES),) and ``type_p`` (len(types),)."""

    frame_index: int
    t_s: float
    category_p: np.ndarray
    type_p: np.ndarray

    @property
    def category(self) -> str:
        """The most likely category; :data:`UNCERTAIN` when the classifier gave no answer
        (all probabilities zero, e.g. a chat model that failed)."""
        if not np.any(self.category_p > 0):
            return UNCERTAIN
        return CATEGORIES[int(np.argmax(self.category_p))]

    def drone_type(self, types: Sequence[str]) -> str:
        """The most likely type, or ``generic`` when no known type has any probability."""
        if not len(self.type_p) or not np.any(self.type_p > 0):
            return "generic"
        return types[int(np.argmax(self.type_p))]

    @property
    def confidence(self) -> float:
        return float(np.max(self.category_p))


class CropClassifier(Protocol):
    """Crops in, probabilities out. Crops are what ``crop`` cuts: (S, S) uint8 grey patches,
    or (K, S, S) stacks for a classifier that looks back in time.

    A classifier may set ``frame_lags_s`` (seconds before the current frame, oldest first,
    the last 0.0): ``crop`` is then given one grey frame per lag (see :class:`FrameHistory`)
    instead of the current frame alone, and must take ``shifts_px`` (K, 2): each lag
    frame's window moved back by that many pixels (the camera's turn since then, see
    ``ClassifyConfig.align_lag_frames``). Without it, one frame.
    """

    name: str
    drone_types: tuple[str, ...]  # catalog slugs, in the order of ``type_p``

    def crop(self, gray: Any, xyxy_px: np.ndarray) -> np.ndarray:
        """The patch this classifier wants around box ``xyxy_px`` (pixels) of a grey frame
        (a list of grey frames, one per lag, for a classifier with ``frame_lags_s``)."""
        ...

    def predict(self, crops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, len(CATEGORIES)) category and (N, len(drone_types)) type probabilities."""
        ...


def make_classifier(name: str, **options: Any) -> CropClassifier:
    classifier: CropClassifier = registry.create("classifiers", name, **options)
    return classifier


def frame_lags(classifier: CropClassifier) -> tuple[float, ...]:
    """The classifier's ``frame_lags_s``, ``(0.0,)`` for one that sees the current frame only."""
    return tuple(getattr(classifier, "frame_lags_s", (0.0,)))


class FrameHistory:
    """The last grey frames of a stream, enough to cut a classifier's crop stacks.

    :meth:`push` every decoded frame (twice is harmless); :meth:`frames` gives, for each of
    the lags, the held frame nearest that long before the newest one. Memory: the frames of
    the longest lag and one more (at 30 frames/s and 0.24 s, 9 grey frames), at most
    ``max_frames``.
    """

    def __init__(
        self,
        lags_s: Sequence[float],
        max_frames: int = 64,
        align: ImageShiftConfig | None = None,
    ) -> None:
        self.lags_s = tuple(float(v) for v in lags_s)
        self.span_s = max(self.lags_s, default=0.0)
        self.max_frames = max_frames
        self.align = align
        self._frames: list[tuple[int, float, np.ndarray]] = []
        self._small: dict[int, np.ndarray] = {}  # frame index -> frame at the align width
        self._steps: dict[int, np.ndarray] = {}  # frame index -> the view's move since the last
        self._shifts: tuple[int, np.ndarray] | None = None  # the newest frame's lag shifts

    def push(self, frame: Frame) -> None:
        if self._frames and self._frames[-1][0] == frame.index:
            return
        self._frames.append((frame.index, frame.t_s, _gray(frame)))
        # Keep one frame older than the longest lag, so it has a neighbour on both sides.
        while len(self._frames) > self.max_frames or (
            len(self._frames) > 1 and self._frames[1][1] <= frame.t_s - self.span_s
        ):
            gone = self._frames.pop(0)[0]
            self._small.pop(gone, None)
            self._steps.pop(gone, None)

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def complete(self) -> bool:
        """Whether the held frames reach back the longest lag (at a stream's start they do
        not, and the oldest frame stands in for the missing ones)."""
        return bool(self._frames) and (
            self._frames[-1][1] - self._frames[0][1] >= self.span_s - 1e-6
        )

    @property
    def latest(self) -> np.ndarray:
        return self._frames[-1][2]

    def _lag_rows(self) -> list[int]:
        t_now = self._frames[-1][1]
        times = np.array([t for _, t, _ in self._frames])
        return [int(np.argmin(np.abs(times - (t_now - lag)))) for lag in self.lags_s]

    def frames(self) -> list[np.ndarray]:
        """One grey frame per lag (the oldest held where the stream is younger than a lag)."""
        return [self._frames[row][2] for row in self._lag_rows()]

    def lag_shifts(self, masks_xyxy: np.ndarray | None = None) -> np.ndarray:
        """(len(lags_s), 2) how far the view moved from each lag's frame to the newest, in
        pixels of the frames (content at x then is at x + shift now; :func:`image_shift`),
        zeros without ``align``. ``masks_xyxy``: boxes of objects that move on their own.
        Each frame's move from the one before is measured once, with the masks of the first
        call that needs it."""
        newest = self._frames[-1][0]
        if self._shifts is not None and self._shifts[0] == newest:
            return self._shifts[1]
        shifts = np.zeros((len(self.lags_s), 2))
        if self.align is not None and len(self._frames) > 1:
            placed = self._placed(masks_xyxy)
            shifts = placed[-1] - placed[self._lag_rows()]
        self._shifts = (newest, shifts)
        return shifts

    def _placed(self, masks_xyxy: np.ndarray | None) -> np.ndarray:
        """(frames held, 2) where each held frame's content is, relative to the oldest's
        (pixels): the sum of the moves measured between consecutive frames."""
        from skytrace.labelling.camera_motion import view_move

        assert self.align is not None
        masks = None if masks_xyxy is None else np.asarray(masks_xyxy, np.float64)
        for row in range(1, len(self._frames)):
            index, _, gray = self._frames[row]
            if index not in self._steps:
                then, now = self._small_frame(row - 1), self._small_frame(row)
                self._steps[index] = view_move(then, now, gray.shape[1], self.align, masks)
        steps = [self._steps[f[0]] for f in self._frames[1:]]
        return np.cumsum(np.vstack([np.zeros((1, 2)), *steps]), axis=0)

    def _small_frame(self, row: int) -> np.ndarray:
        from skytrace.labelling.camera_motion import analysis_grey

        assert self.align is not None
        index, _, gray = self._frames[row]
        if index not in self._small:
            self._small[index] = analysis_grey(gray, self.align.analysis_width_px)
        return self._small[index]

    def crop(
        self,
        classifier: CropClassifier,
        xyxy_px: np.ndarray,
        masks_xyxy: np.ndarray | None = None,
    ) -> np.ndarray:
        """``classifier``'s crop of box ``xyxy_px`` in the newest frame (and its lags).

        With ``align``, each lag's window is cut where the background under the box was
        then, so that a camera that turned does not show the sky moving past a still object
        (``masks_xyxy``: what moves on its own, the box itself when not given)."""
        if self.lags_s == (0.0,):
            return classifier.crop(self.latest, xyxy_px)
        frames = self.frames()
        if self.align is not None:
            box = np.asarray(xyxy_px, np.float64).reshape(1, 4)
            shifts = self.lag_shifts(box if masks_xyxy is None else masks_xyxy)
            if np.any(shifts):
                return classifier.crop(frames, xyxy_px, shifts_px=shifts)  # type: ignore[call-arg]
        return classifier.crop(frames, xyxy_px)


@dataclass(frozen=True)
class Vote:
    """The outcome of :func:`temporal_vote`: the label, its mean confidence, the tally."""

    label: str
    confidence: float
    counts: dict[str, int]


def temporal_vote(
    labels: Sequence[str], confidences: Sequence[float], window: int = 5, agreement: float = 0.9
) -> Vote:
    """The paper's vote: majority label, kept when it holds ≥ ``agreement`` of ``window``
    consecutive votes somewhere in the sequence; else :data:`UNCERTAIN`.

    Ties in count go to the larger summed confidence; an exact tie is uncertain. A
    sequence shorter than ``window`` is judged as one window. ``confidence`` is the mean
    self-reported confidence of the winning votes (0 when uncertain).
    """
    counts = dict(Counter(labels))
    if not labels:
        return Vote(UNCERTAIN, 0.0, counts)
    conf = np.asarray(confidences, dtype=np.float64)
    lab = np.asarray(labels, dtype=object)
    score = {k: (n, float(conf[lab == k].sum())) for k, n in counts.items()}
    ranked = sorted(score.items(), key=lambda kv: kv[1], reverse=True)
    if len(ranked) > 1 and ranked[0][1] == ranked[1][1]:
        return Vote(UNCERTAIN, 0.0, counts)
    best = ranked[0][0]
    hits = (lab == best).astype(np.float64)
    n = min(window, len(hits))
    shares = np.convolve(hits, np.ones(n), mode="valid") / n
    if shares.max() < agreement - 1e-9:
        return Vote(UNCERTAIN, 0.0, counts)
    return Vote(best, float(conf[lab == best].mean()), counts)


@dataclass(frozen=True)
class ClipVerdict:
    """What the crops of one track say: category, drone type and every vote."""

    category: Vote
    drone_type: Vote  # label "generic" when the type vote fails or the clip is no drone
    predictions: tuple[CropPrediction, ...]


def verdict(
    predictions: Sequence[CropPrediction], drone_types: Sequence[str], cfg: ClassifyConfig
) -> ClipVerdict:
    """Vote the category over the crops, then the drone type over the crops voted drone.

    With ``cfg.vote_over_objects``, crops voted clutter are left out of the category vote
    while they are at most half of all crops (so a track mostly on clutter is still voted
    clutter); ``counts`` always tallies every crop.
    """
    predictions = smoothed(predictions, cfg.smooth_s)
    voters = list(predictions)
    if cfg.vote_over_objects:
        objects = [p for p in voters if p.category != "clutter"]
        if 2 * len(objects) >= len(voters):
            voters = objects
    category = temporal_vote(
        [p.category for p in voters], [p.confidence for p in voters], cfg.window, cfg.agreement
    )
    category = replace(category, counts=dict(Counter(p.category for p in predictions)))
    drone = [p for p in predictions if p.category == "drone" and len(p.type_p)]
    kind = Vote("generic", 0.0, {})
    if category.label == "drone" and drone:
        typed = temporal_vote(
            [p.drone_type(drone_types) for p in drone],
            [float(np.max(p.type_p)) for p in drone],
            cfg.window,
            cfg.agreement,
        )
        kind = typed if typed.label != UNCERTAIN else Vote("generic", 0.0, typed.counts)
    return ClipVerdict(category, kind, tuple(predictions))


def smoothed(predictions: Sequence[CropPrediction], span_s: float) -> list[CropPrediction]:
    """Each prediction with the mean category probabilities of the answered predictions
    whose times lie within ± ``span_s`` / 2 seconds of its own (fewer at a track's ends),
    and their type probabilities averaged with weights p(drone)."""
    if span_s <= 0 or len(predictions) < 2:
        return list(predictions)
    t = np.array([p.t_s for p in predictions])
    order = np.argsort(t, kind="stable")
    t, predictions = t[order], [predictions[k] for k in order]
    # Window sums from cumulative sums: a long video's thousands of samples stay linear.
    lo = np.searchsorted(t, t - span_s / 2 - 1e-9, side="left")
    hi = np.searchsorted(t, t + span_s / 2 + 1e-9, side="right")

    def window_sum(values: np.ndarray) -> np.ndarray:
        total = np.concatenate([np.zeros((1, values.shape[1])), np.cumsum(values, axis=0)])
        return total[hi] - total[lo]

    cat_p = np.stack([p.category_p for p in predictions]).astype(np.float64)
    # A crop the classifier gave no answer for (all zeros: a chat model that failed) is left
    # out of its neighbours' means; one with no answered neighbour stays unanswered.
    answered = np.any(cat_p > 0, axis=1, keepdims=True).astype(np.float64)
    cat = window_sum(cat_p) / np.maximum(window_sum(answered), 1.0)
    # The type is what the drone crops say: each crop's type answer weighs by its p(drone).
    p_drone = cat_p[:, CATEGORIES.index("drone"), None]
    kinds = window_sum(p_drone * np.stack([p.type_p for p in predictions]))
    kinds /= np.maximum(window_sum(p_drone), 1e-12)
    out = [replace(p, category_p=cat[k], type_p=kinds[k]) for k, p in enumerate(predictions)]
    return [out[k] for k in np.argsort(order)]  # in the order given


class CropSampler:
    """Cuts a crop of the fused box every ``1 / sample_hz`` seconds while frames stream by.

    Use its bound :meth:`__call__` as ``on_fused`` of
    :func:`skytrace.labelling.track2d.detect_and_fuse`; frames without a box are skipped and
    the next frame with one is taken. Crops are classified ``batch`` at a time as they come,
    so memory stays flat however long the clip (a network's activations for a whole clip's
    crops at once grew the peak by 80 MB at 300 s).
    """

    def __init__(
        self,
        classifier: CropClassifier,
        sample_hz: float,
        batch: int = 64,
        *,
        every_box: bool = False,
        align: ImageShiftConfig | None = None,
    ) -> None:
        self.classifier = classifier
        self.sample_hz = sample_hz
        # Every fused box (for the box check), or one every 1 / sample_hz seconds.
        self.period_s = 0.0 if every_box else 1.0 / sample_hz
        self.next_t_s = float("-inf")
        self.batch = batch
        self.history = FrameHistory(frame_lags(classifier), align=align)
        # Frames whose crop stack lacked its older frames (the clip's first tenths of a
        # second): the network never saw such stacks in training.
        self.partial: set[int] = set()
        self.crops: list[np.ndarray] = []
        self.frames: list[tuple[int, float]] = []
        # Answers as columns, a batch per entry: a CropPrediction a frame cost about 0.5 kB,
        # a 300 s clip's 9000 of them 4.5 MB that grew with the clip; as columns, 60 bytes.
        self._done: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def __call__(self, frame: Frame, box: FusedBox) -> None:
        self.history.push(frame)
        if not box.found or frame.t_s < self.next_t_s - 1e-9:
            return
        self.crops.append(self.history.crop(self.classifier, box.xyxy_px))
        if not self.history.complete:
            self.partial.add(frame.index)
        self.frames.append((frame.index, frame.t_s))
        self.next_t_s = frame.t_s + self.period_s
        if len(self.crops) >= self.batch:
            self._classify_pending()

    def _classify_pending(self) -> None:
        if not self.crops:
            return
        cat_p, type_p = self.classifier.predict(np.stack(self.crops))
        index, t_s = (np.array(c) for c in zip(*self.frames, strict=True))
        self._done.append((index.astype(np.int64), t_s.astype(np.float64), cat_p, type_p))
        self.crops, self.frames = [], []

    def columns(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every answer so far as columns: frame index (N,), t_s (N,), category_p
        (N, len(CATEGORIES)) and type_p (N, len(drone_types)), in frame order."""
        self._classify_pending()
        if len(self._done) > 1:
            index, t_s, cat_p, type_p = (np.concatenate(c) for c in zip(*self._done, strict=True))
            self._done = [(index, t_s, cat_p, type_p)]
        if not self._done:
            types = len(self.classifier.drone_types)
            return (
                np.zeros(0, np.int64),
                np.zeros(0),
                np.zeros((0, len(CATEGORIES))),
                np.zeros((0, types)),
            )
        return self._done[0]

    def _predictions(self, rows: Iterable[int]) -> list[CropPrediction]:
        index, t_s, cat_p, type_p = self.columns()
        return [CropPrediction(int(index[k]), float(t_s[k]), cat_p[k], type_p[k]) for k in rows]

    def predictions(self) -> list[CropPrediction]:
        """Every classified crop, in frame order."""
        return self._predictions(range(len(self.columns()[0])))

    def checked(self, fused: Sequence[FusedBox], cfg: ClassifyConfig) -> tuple[list[FusedBox], int]:
        """``fused`` through :func:`without_non_drone_boxes` with these crops, as ``cfg``
        says, the crops that lacked their older frames exempt."""
        index, _, cat_p, _ = self.columns()
        return _without_no_drone(
            fused,
            index,
            cat_p,
            cfg.box_min_drone_p,
            cfg.box_check_span_s,
            self.partial,
            cfg.object_min_drone_ratio,
        )

    def vote_samples(self) -> list[CropPrediction]:
        """The crops the vote sees: one every 1 / ``sample_hz`` seconds, the same crops a
        sampler without ``every_box`` takes."""
        return self._predictions(_rows_at_rate(self.columns()[1], self.sample_hz))


def at_rate(predictions: Sequence[CropPrediction], sample_hz: float) -> list[CropPrediction]:
    """Of ``predictions`` (in time order), the first and then each first one at least
    1 / ``sample_hz`` seconds after the last taken: what :class:`CropSampler` takes at that
    rate from the frames these were cut from."""
    return [predictions[k] for k in _rows_at_rate([p.t_s for p in predictions], sample_hz)]


def _rows_at_rate(t_s: Iterable[float], sample_hz: float) -> list[int]:
    """Which of these times (seconds, in order) :func:`at_rate` takes."""
    period, next_t, rows = 1.0 / sample_hz, float("-inf"), []
    for k, t in enumerate(t_s):
        if t >= next_t - 1e-9:
            rows.append(k)
            next_t = float(t) + period
    return rows


def without_non_drone_boxes(
    fused: Sequence[FusedBox],
    predictions: Sequence[CropPrediction],
    min_drone_p: float,
    span_s: float = 0.2,
    keep: Collection[int] = (),
    object_min_ratio: float = 0.0,
) -> tuple[list[FusedBox], int]:
    """``fused`` with the boxes that are no drone emptied, and how many were.

    A box is no drone where the mean p(drone) of its crop and of the crops of the boxes
    that overlap it within ± ``span_s`` / 2 seconds (the same object, a frame or two on) is
    below ``min_drone_p``. One crop of a small drone now and then says bird as it turns (on
    halmstad-train's static drone clips, crops judged alone at 0.1 took recall from 0.910
    to 0.892; with their neighbours, 0.902); a bird's crops say bird frame after frame.
    With ``object_min_ratio``, the boxes of an object (:func:`object_runs`) whose mean
    p(drone) is below that share of the most drone-like object's are no drone too (see
    ``ClassifyConfig.object_min_drone_ratio``). Boxes without a crop (``predictions``
    holds none for their frame, or an unanswered one), and frames in ``keep``, are kept.
    """
    index = np.array([p.frame_index for p in predictions], np.int64)
    category_p = np.array([p.category_p for p in predictions]).reshape(-1, len(CATEGORIES))
    return _without_no_drone(fused, index, category_p, min_drone_p, span_s, keep, object_min_ratio)


#: An object whose boxes are to set what the clip's drone looks like must have at least
#: this many crops, and a mean p(drone) of at least this (ClassifyConfig.object_min_drone_ratio).
OBJECT_MIN_CROPS = 5
OBJECT_MIN_BEST_P = 0.2
#: Fused boxes are one object while each is within this many seconds of the last and its
#: centre within the larger box's longest side plus OBJECT_LINK_PX of that one's.
OBJECT_GAP_S = 0.3
OBJECT_LINK_PX = 3.0


def object_runs(fused: Sequence[FusedBox], skip: Collection[int] = ()) -> list[list[int]]:
    """The fused boxes (indices into ``fused``; boxes found only, and not in ``skip``)
    grouped by object: in time order, each box joins the nearest object whose last box is at most ``OBJECT_GAP_S``
    before it and whose centre is within the larger box's longest side plus
    ``OBJECT_LINK_PX`` pixels; else it starts an object of its own. A drone and a bird a
    few box sizes apart stay two objects, the frames that jump between them notwithstanding."""
    runs: list[list[int]] = []
    last: list[tuple[float, float, float, float]] = []  # t_s, centre u, v, longest side
    for k, b in enumerate(fused):
        if not b.found or k in skip:
            continue
        x0, y0, x1, y1 = (float(v) for v in b.xyxy_px)
        u, v, side = (x0 + x1) / 2, (y0 + y1) / 2, max(x1 - x0, y1 - y0)
        nearest, nearest_d = -1, math.inf
        for j, (t, uj, vj, sj) in enumerate(last):
            if b.t_s - t > OBJECT_GAP_S + 1e-9:
                continue
            d = math.hypot(u - uj, v - vj)
            if d <= max(side, sj) + OBJECT_LINK_PX and d < nearest_d:
                nearest, nearest_d = j, d
        if nearest < 0:
            runs.append([k])
            last.append((b.t_s, u, v, side))
        else:
            runs[nearest].append(k)
            last[nearest] = (b.t_s, u, v, side)
    return runs


def _unlike_objects(
    drone_p_of_box: dict[int, float], runs: list[list[int]], ratio: float
) -> list[int]:
    """The boxes (indices) of the objects whose mean p(drone) over their boxes with a crop
    (``drone_p_of_box``: index -> p) is below ``ratio`` times the most drone-like object's,
    of those with OBJECT_MIN_CROPS crops; none where that one is below OBJECT_MIN_BEST_P."""
    means = []
    for run in runs:
        ps = [drone_p_of_box[k] for k in run if k in drone_p_of_box]
        means.append((float(np.mean(ps)) if ps else math.nan, len(ps)))
    best = max((m for m, n in means if n >= OBJECT_MIN_CROPS), default=math.nan)
    if not best >= OBJECT_MIN_BEST_P:
        return []
    return [k for run, (m, _) in zip(runs, means, strict=True) if m < ratio * best for k in run]


def _without_no_drone(
    fused: Sequence[FusedBox],
    frame_index: np.ndarray,
    category_p: np.ndarray,
    min_drone_p: float,
    span_s: float,
    keep: Collection[int],
    object_min_ratio: float = 0.0,
) -> tuple[list[FusedBox], int]:
    """:func:`without_non_drone_boxes` with the crops' answers as columns: ``frame_index``
    (N,) and ``category_p`` (N, len(CATEGORIES))."""
    answered = np.flatnonzero(np.any(category_p > 0, axis=1))
    row_of_frame = dict(zip(frame_index[answered].tolist(), answered.tolist(), strict=True))
    rows = [k for k, b in enumerate(fused) if b.found and b.frame_index in row_of_frame]
    out = list(fused)
    if not rows:
        return out, 0
    t = np.array([fused[k].t_s for k in rows])
    xyxy = np.stack([fused[k].xyxy_px for k in rows]).astype(np.float64)
    crop_rows = [row_of_frame[fused[k].frame_index] for k in rows]
    p = category_p[crop_rows, CATEGORIES.index("drone")]
    # The neighbours of each box: the boxes up to ``reach`` places on either side, of those
    # within the span, and overlapping it; summed offset by offset, in numpy.
    hi = np.searchsorted(t, t + span_s / 2 + 1e-9, side="right")
    reach = int(np.max(hi - np.arange(len(t)))) - 1
    total, count = p.copy(), np.ones(len(p))
    for d in range(1, reach + 1):
        a, b = xyxy[:-d], xyxy[d:]
        w = np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0])
        h = np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1])
        linked = (w > 0) & (h > 0) & (t[d:] - t[:-d] <= span_s / 2 + 1e-9)
        total[:-d] += np.where(linked, p[d:], 0.0)
        total[d:] += np.where(linked, p[:-d], 0.0)
        count[:-d] += linked
        count[d:] += linked
    no_drone = (total / count) < min_drone_p
    kept = set(keep)
    gone = {k for k, g in zip(rows, no_drone, strict=True) if g}
    if object_min_ratio > 0:
        # Objects are formed from the boxes the p(drone) test left (a bird's boxes it took
        # no longer link the drone's to a bird's further on), and from every box: the
        # boxes of a bird that the test left are fragments of it, whose crops, chosen by
        # that test, look more like a drone than the bird's did (on a rendered hard scene,
        # fragments of 4-6 boxes at mean p(drone) 0.15-0.35 of birds at 0.00-0.04, beside
        # a drone at 0.54), and judged on the whole bird they go too.
        drone_p = dict(zip(rows, p.tolist(), strict=True))
        every = object_runs(fused)
        # Where the test took no box, the two groupings are one.
        for runs in (object_runs(fused, skip=gone), every) if gone else (every,):
            gone.update(_unlike_objects(drone_p, runs, object_min_ratio))
    emptied = 0
    for k in sorted(gone):
        box = fused[k]
        if box.frame_index not in kept:
            out[k] = FusedBox(box.frame_index, box.t_s, np.full(4, np.nan), 0.0, 0)
            emptied += 1
    return out, emptied


def checks_boxes(classifier: CropClassifier, cfg: ClassifyConfig) -> bool:
    """Whether the box check runs: ``cfg`` asks for it and ``classifier`` is cheap enough to
    classify every fused box (its ``checks_every_box``; a chat model or CLIP on a CPU is
    not)."""
    asked = cfg.box_min_drone_p > 0 or cfg.object_min_drone_ratio > 0
    return asked and bool(getattr(classifier, "checks_every_box", False))


def drop_reason(label: ClipLabel, cfg: ClassifyConfig) -> str | None:
    """Why a track with this label is no drone track, or None to keep it.

    Voted bird, airplane, helicopter or clutter: dropped (``drop_non_drone``). Voted
    uncertain: dropped (``drop_uncertain``) when the most common crop category is not drone
    and drone does not tie with it, so a drone whose vote failed keeps its track.
    """
    if not cfg.drop_non_drone:
        return None
    if label.category in CATEGORIES and label.category != "drone":
        return f"crops voted {label.category} ({label.category_confidence:.2f})"
    if cfg.drop_uncertain and label.category == UNCERTAIN and label.votes:
        top = max(label.votes.values())
        leaders = sorted(k for k, n in label.votes.items() if n == top)
        if "drone" not in leaders:
            total = sum(label.votes.values())
            return f"crops voted uncertain, mostly {'/'.join(leaders)} ({top} of {total})"
    return None


def clip_label(
    result: ClipVerdict, drone_types: Sequence[str], classifier: str, given_class: str | None
) -> ClipLabel:
    """The clip's :class:`~skytrace.types.ClipLabel` from a verdict; ``given_class`` wins the type."""
    samples = tuple(
        (
            p.frame_index,
            round(p.t_s, 3),
            p.category,
            round(p.confidence, 4),
            p.drone_type(drone_types),
        )
        for p in result.predictions
    )
    cat = result.category
    source: Literal["given", "classifier", "prior"]
    if given_class:
        slug, conf, source = given_class, 1.0, "given"
    elif result.drone_type.label != "generic":
        slug, conf, source = result.drone_type.label, result.drone_type.confidence, "classifier"
    else:
        slug, conf, source = "generic", 0.0, "prior"
    return ClipLabel(
        slug,
        conf,
        source,
        cat.counts,
        cat.label,
        cat.confidence,
        classifier,
        samples,
        voted_class=result.drone_type.label,
    )


def drone_preference(
    classifier: CropClassifier, history: FrameHistory | None = None, other_flying: float = 0.0
) -> Callable[[Frame, np.ndarray], np.ndarray]:
    """``prefer`` for fusion: p(drone) + ``other_flying`` x p(bird, airplane or helicopter)
    of each candidate box's crop in ``frame``, in [0, 1].

    ``history``: the stream's frames, for a classifier that looks back: pass the
    :class:`CropSampler`'s, which sees every frame. Without it, one that sees only the
    frames ``prefer`` is called on (fusion calls it on frames with competing clusters).
    """
    drone = CATEGORIES.index("drone")
    others = [CATEGORIES.index(c) for c in ("bird", "airplane", "helicopter")]
    frames = history if history is not None else FrameHistory(frame_lags(classifier))

    def prefer(frame: Frame, boxes: np.ndarray) -> np.ndarray:
        frames.push(frame)
        crops = [frames.crop(classifier, b, masks_xyxy=boxes) for b in boxes]
        cat_p, _ = classifier.predict(np.stack(crops))
        return cat_p[:, drone] + other_flying * cat_p[:, others].sum(axis=1)

    return prefer


def _gray(frame: Frame) -> np.ndarray:
    from skytrace.experts.base import as_gray  # OpenCV: imported on first use, not at start-up

    return as_gray(frame.image)


def sized_type(sizes: Sequence[tuple[str, float, bool]]) -> tuple[str, float] | None:
    """The type most accepted (name, width, accepted) answers name, with the median of its
    widths: the paper's g_size over a clip's crops."""
    from statistics import median

    accepted = [(name, width) for name, width, ok in sizes if ok]
    if not accepted:
        return None
    name = Counter(n for n, _ in accepted).most_common(1)[0][0]
    return name, float(median(w for n, w in accepted if n == name))


def with_model_size(label: ClipLabel, classifier: object) -> ClipLabel:
    """With a classifier that sizes types the catalog lacks (``type_sizes``, the VLM): a
    drone of unknown type gets the size its crops' answers agree on, if plausible."""
    sizes = getattr(classifier, "type_sizes", None)
    if not sizes or label.source != "prior" or label.category != "drone":
        return label
    chosen = sized_type(sizes)
    if chosen is None:
        lo, hi = drones.PLAUSIBLE_WIDTH_M
        widths = ", ".join(f"{w:g} m" for _, w, _ in sizes[:3])
        note = f"model sizes ({widths}) outside {lo}-{hi} m: generic prior kept"
        return replace(label, size_note=note)
    return replace(label, sized_type=chosen, voted_class=chosen[0])
