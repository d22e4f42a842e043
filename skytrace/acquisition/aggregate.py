"""From frame scores to video statistics and static-view segments (paper III-A, IV-A).

A frame is *kept* when its winning visibility prompt says a drone is
visible and its margin is at least τ (0.3): frames aligned with "no drone"
go first, then ambiguous ones. A *segment* is a maximal run of samples whose
static confidence is at least the threshold (0.3), trimmed to start and end
on kept frames or on discarded (ambiguous) ones next to them; it qualifies when it is long enough, its mean relevance over
kept frames is ≥ 0.7 and its mean static confidence ≥ 0.3 (the paper's
thresholds), and — skytrace's addition, since a video of sky with one bird
frame would otherwise pass — when kept frames cover at least
``min_visible_fraction`` of its samples.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from skytrace.types import NON_NEGATIVE, POSITIVE, FrameScore, check_fields


@dataclass(frozen=True, kw_only=True)
class FilterConfig:
    sample_hz: float = 2.0  # frames scored per second (paper: 2 Hz)
    tau_margin: float = 0.3  # τ: frames with a visibility margin below it are dropped
    min_relevance: float = 0.7  # clip-level UAV relevance
    min_static_confidence: float = 0.3  # clip-level static-view confidence
    min_visible_fraction: float = 0.5  # share of a segment's samples that must be kept frames
    min_clip_s: float = 3.0
    max_clip_s: float = 120.0  # longer static runs are cut into pieces of at most this length

    def __post_init__(self) -> None:
        check_fields(
            self,
            sample_hz=POSITIVE,
            tau_margin=NON_NEGATIVE,
            min_relevance=NON_NEGATIVE,
            min_visible_fraction=NON_NEGATIVE,
            min_clip_s=NON_NEGATIVE,
            max_clip_s=POSITIVE,
        )


@dataclass(frozen=True)
class Segment:
    start_s: float
    end_s: float
    samples: int
    kept: int
    relevance: float  # mean over kept frames
    static_confidence: float  # mean over all samples of the segment
    qualifies: bool
    why_not: str | None = None

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


@dataclass(frozen=True)
class VideoSummary:
    """The aggregated scores the decider sees (besides the metadata)."""

    samples: int
    kept: int
    relevance: float | None  # mean over kept frames; None when no frame is kept
    static_confidence: float | None  # mean over kept frames
    static_fraction: float  # share of all samples that look static
    visible_fraction: float
    segments: tuple[Segment, ...] = field(default_factory=tuple)

    @property
    def qualifying(self) -> tuple[Segment, ...]:
        return tuple(s for s in self.segments if s.qualifies)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["segments"] = [asdict(s) | {"duration_s": round(s.duration_s, 3)} for s in self.segments]
        return _rounded(d)


def _rounded(obj: Any) -> Any:
    if isinstance(obj, float):
        return round(obj, 4)
    if isinstance(obj, dict):
        return {k: _rounded(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_rounded(v) for v in obj]
    return obj


_EPS = 1e-9  # a mean that equals a threshold passes it, whatever rounding did to it


def is_kept(score: FrameScore, cfg: FilterConfig) -> bool:
    return bool(score.drone_visible and score.visibility_margin >= cfg.tau_margin - _EPS)


def summarize(scores: Sequence[FrameScore], cfg: FilterConfig = FilterConfig()) -> VideoSummary:
    if not scores:
        return VideoSummary(0, 0, None, None, 0.0, 0.0, ())
    scores = sorted(scores, key=lambda s: s.t_s)
    t = np.array([s.t_s for s in scores])
    kept = np.array([is_kept(s, cfg) for s in scores])
    rel = np.array([s.relevance for s in scores])
    stat = np.array([s.static_confidence for s in scores])
    static = stat >= cfg.min_static_confidence - _EPS
    half = 0.5 / cfg.sample_hz
    segments = []
    ambiguous = np.array([s.visibility_margin < cfg.tau_margin - _EPS for s in scores])
    for run_a, run_b in _runs(static):
        idx = np.flatnonzero(kept[run_a:run_b]) + run_a
        if len(idx) == 0:
            continue
        a, b = int(idx[0]), int(idx[-1]) + 1
        # Discarded (ambiguous) samples at the ends join the segment; "no drone" samples do not.
        while a > run_a and ambiguous[a - 1]:
            a -= 1
        while b < run_b and ambiguous[b]:
            b += 1
        for lo in range(a, b, max(int(cfg.max_clip_s * cfg.sample_hz), 1)):
            hi = min(lo + int(cfg.max_clip_s * cfg.sample_hz), b)
            k = kept[lo:hi]
            seg_rel = float(rel[lo:hi][k].mean()) if k.any() else 0.0
            seg_stat = float(stat[lo:hi].mean())
            start, end = max(float(t[lo]) - half, 0.0), float(t[hi - 1]) + half
            # Coverage counts between the first and last kept sample, not over the discarded ends.
            core = np.flatnonzero(k)
            seen = k.sum() / (core[-1] - core[0] + 1) if len(core) else 0.0
            why = None
            if end - start < cfg.min_clip_s - _EPS:
                why = f"shorter than {cfg.min_clip_s:g} s"
            elif seen < cfg.min_visible_fraction - _EPS:
                why = f"drone seen in {seen:.0%} of samples (< {cfg.min_visible_fraction:.0%})"
            elif seg_rel < cfg.min_relevance - _EPS:
                why = f"relevance {seg_rel:.2f} < {cfg.min_relevance}"
            elif seg_stat < cfg.min_static_confidence - _EPS:
                why = f"static confidence {seg_stat:.2f} < {cfg.min_static_confidence}"
            segments.append(
                Segment(start, end, hi - lo, int(k.sum()), seg_rel, seg_stat, why is None, why)
            )
    return VideoSummary(
        samples=len(scores),
        kept=int(kept.sum()),
        relevance=float(rel[kept].mean()) if kept.any() else None,
        static_confidence=float(stat[kept].mean()) if kept.any() else None,
        static_fraction=float(static.mean()),
        visible_fraction=float(kept.mean()),
        segments=tuple(segments),
    )


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the True runs of a boolean array."""
    padded = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))
