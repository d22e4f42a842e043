"""Scoring sampled frames: is a drone visible, and is the camera static? (paper III-A, IV-A)

A :class:`FrameScorer` turns the 2 Hz samples of one video (:mod:`skytrace.acquisition.sample`)
into one :class:`~skytrace.types.FrameScore` per sample; the aggregation and the decision
(:mod:`skytrace.acquisition.aggregate`, :mod:`skytrace.acquisition.decide`) only see those scores.
Scorers are found by name in the ``scorers`` registry: ``offline`` (no weights,
:mod:`skytrace.acquisition.offline_scorer`), ``clip`` and ``open-clip``
(:mod:`skytrace.models.clip`), or a plugin.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any, Protocol

from skytrace import registry
from skytrace.types import Burst, FrameScore


class FrameScorer(Protocol):
    name: str
    burst_frames: int  # consecutive frames the scorer needs per sample (the last is scored)

    def score(self, bursts: Iterable[Burst]) -> Iterator[FrameScore]: ...


def make_scorer(name: str, **options: Any) -> FrameScorer:
    """The scorer registered as ``name``, built with ``options`` (e.g. ``model=...``)."""
    scorer: FrameScorer = registry.create("scorers", name, **options)
    return scorer
