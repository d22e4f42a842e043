"""Find pluggable parts (experts, ...) by name.

Built-in parts are registered by dotted path so that nothing is imported
until it is asked for; third-party parts come from Python entry points in the
group ``skytrace.<kind>`` (for example ``skytrace.experts``), read lazily on
the first lookup of an unknown name.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from importlib import metadata
from typing import Any

from skytrace.types import SkytraceError

_BUILTIN: dict[str, dict[str, str]] = {
    "experts": {
        "motion": "skytrace.experts.motion:MotionExpert",
        "sky-contrast": "skytrace.experts.sky_contrast:SkyContrastExpert",
        "tracker": "skytrace.experts.tracker:CorrelationTrackerExpert",
        "owlv2": "skytrace.experts.learned:Owlv2Expert",
        "grounding-dino": "skytrace.experts.learned:GroundingDinoExpert",
        "yolo": "skytrace.experts.yolo:YoloExpert",
    },
    "segmenters": {
        "sam": "skytrace.experts.sam:SamSegmenter",
    },
    "classifiers": {
        "patch": "skytrace.models.patch:PatchClassifier",
        "clip": "skytrace.models.clip:ClipCropClassifier",
        "vlm": "skytrace.models.vlm:VlmCropClassifier",
    },
    "executors": {
        "local": "skytrace.run.executors:LocalExecutor",
        "process": "skytrace.run.executors:ProcessExecutor",
        "ray": "skytrace.run.executors:RayExecutor",
    },
    "scorers": {
        "offline": "skytrace.acquisition.offline_scorer:OfflineScorer",
        "clip": "skytrace.models.clip:HFClipScorer",
        "open-clip": "skytrace.models.clip:OpenClipScorer",
    },
}


def _entry_points(kind: str) -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=f"skytrace.{kind}")}


def available(kind: str) -> list[str]:
    """Names of every part of ``kind``: built-in first, then entry points."""
    names = list(_BUILTIN.get(kind, {}))
    names += [n for n in _entry_points(kind) if n not in names]
    return names


def resolve(kind: str, name: str) -> Callable[..., Any]:
    """The factory (usually a class) registered under ``name``."""
    target = _BUILTIN.get(kind, {}).get(name)
    if target is not None:
        module, _, attr = target.partition(":")
        return getattr(importlib.import_module(module), attr)
    ep = _entry_points(kind).get(name)
    if ep is None:
        raise SkytraceError(
            f"unknown {kind[:-1]} {name!r}; available: {', '.join(available(kind))}"
        )
    return ep.load()


def create(kind: str, name: str, **kwargs: Any) -> Any:
    return resolve(kind, name)(**kwargs)
