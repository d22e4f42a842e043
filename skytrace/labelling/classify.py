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

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal, Protocol

import numpy as np

from skytrace import registry
from skytrace.labelling import drones
from skytrace.types import AT_LEAST_ONE, POSITIVE, SHARE, ClipLabel, Frame, FusedBox, check_fields

#: What a box can hold. "clutter" is anything that is not a flying object (cloud edges,
#: glare, insects on the lens, branches).
CATEGORIES: tuple[str, ...] = ("drone", "bird", "airplane", "helicopter", "clutter")
UNCERTAIN = "uncertain"


@dataclass(frozen=True, kw_only=True)
class ClassifyConfig:
    classifier: str | None = "patch"  # a name in the "classifiers" registry; None: off
    classifier_options: tuple[tuple[str, Any], ...] = ()  # e.g. (("model", "openai/clip-..."),)
    sample_hz: float = 2.0  # crops classified per second (paper: 0.1 Hz on long videos)
    window: int = 5  # N, consecutive samples the dominant label must hold
    agreement: float = 0.9  # ρ, its share within such a window
    drop_non_drone: bool = True  # a track voted bird/airplane/helicopter/clutter is dropped
    rank_clusters: bool = True  # fusion weighs competing clusters by their crops' p(drone)

    def __post_init__(self) -> None:
        check_fields(self, sample_hz=POSITIVE, window=AT_LEAST_ONE, agreement=SHARE)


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
    """Crops in, probabilities out. Crops are (N, S, S) uint8 grey patches (see ``crop``)."""

    name: str
    drone_types: tuple[str, ...]  # catalog slugs, in the order of ``type_p``

    def crop(self, gray: np.ndarray, xyxy_px: np.ndarray) -> np.ndarray:
        """The patch this classifier wants around box ``xyxy_px`` (pixels) of a grey frame."""
        ...

    def predict(self, crops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, len(CATEGORIES)) category and (N, len(drone_types)) type probabilities."""
        ...


def make_classifier(name: str, **options: Any) -> CropClassifier:
    classifier: CropClassifier = registry.create("classifiers", name, **options)
    return classifier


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
    """Vote the category over all crops, then the drone type over the crops voted drone."""
    category = temporal_vote(
        [p.category for p in predictions],
        [p.confidence for p in predictions],
        cfg.window,
        cfg.agreement,
    )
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


class CropSampler:
    """Cuts a crop of the fused box every ``1 / sample_hz`` seconds while frames stream by.

    Use its bound :meth:`__call__` as ``on_fused`` of
    :func:`skytrace.labelling.track2d.detect_and_fuse`; frames without a box are skipped and
    the next frame with one is taken. Crops are classified ``batch`` at a time as they come,
    so memory stays flat however long the clip (a network's activations for a whole clip's
    crops at once grew the peak by 80 MB at 300 s).
    """

    def __init__(self, classifier: CropClassifier, sample_hz: float, batch: int = 64) -> None:
        self.classifier = classifier
        self.period_s = 1.0 / sample_hz
        self.next_t_s = float("-inf")
        self.batch = batch
        self.crops: list[np.ndarray] = []
        self.frames: list[tuple[int, float]] = []
        self._done: list[CropPrediction] = []

    def __call__(self, frame: Frame, box: FusedBox) -> None:
        if not box.found or frame.t_s < self.next_t_s - 1e-9:
            return
        self.crops.append(self.classifier.crop(_gray(frame), box.xyxy_px))
        self.frames.append((frame.index, frame.t_s))
        self.next_t_s = frame.t_s + self.period_s
        if len(self.crops) >= self.batch:
            self._classify_pending()

    def _classify_pending(self) -> None:
        if not self.crops:
            return
        cat_p, type_p = self.classifier.predict(np.stack(self.crops))
        self._done += [
            CropPrediction(i, t, cat_p[k], type_p[k]) for k, (i, t) in enumerate(self.frames)
        ]
        self.crops, self.frames = [], []

    def predictions(self) -> list[CropPrediction]:
        self._classify_pending()
        return list(self._done)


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


def drone_preference(classifier: CropClassifier) -> Callable[[Frame, np.ndarray], np.ndarray]:
    """``prefer`` for fusion: p(drone) of each candidate box's crop in ``frame``."""
    drone = CATEGORIES.index("drone")

    def prefer(frame: Frame, boxes: np.ndarray) -> np.ndarray:
        gray = _gray(frame)
        cat_p, _ = classifier.predict(np.stack([classifier.crop(gray, b) for b in boxes]))
        return cat_p[:, drone]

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
