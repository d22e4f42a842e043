"""The public surface: golden names, a clean import, and the registry."""

from __future__ import annotations

import subprocess
import sys

import pytest

import skytrace
from skytrace import registry
from skytrace.types import Detections, SkytraceError


def test_public_api_is_stable():
    assert sorted(skytrace.__all__) == sorted(
        [
            "ClipLabel",
            "Detections",
            "LabelResult",
            "acquire",
            "label",
            "label_frames",
            "label_dataset",
            "open_dataset",
            "FusedBox",
            "Intrinsics",
            "SkytraceError",
            "Track2D",
            "Track3D",
            "__version__",
        ]
    )


def test_api_signatures_are_stable():
    import importlib
    import inspect

    def keywords(fn) -> list[str]:
        return [
            p.name for p in inspect.signature(fn).parameters.values() if p.kind is p.KEYWORD_ONLY
        ]

    shared = ["drone_class", "intrinsics", "camera_pitch_deg", "experts", "classifier", "refine"]
    assert keywords(skytrace.label)[:6] == shared
    assert keywords(skytrace.label_frames)[:7] == ["fps", *shared]
    assert keywords(skytrace.acquire)[:5] == ["folders", "urls", "topic", "platform", "label"]
    assert keywords(skytrace.label_dataset)[:3] == ["executor", "workers", "address"]
    assert keywords(skytrace.open_dataset) == ["as_pandas", "verify"]
    for method in ("to_arrow", "to_pandas", "write"):
        assert callable(getattr(skytrace.LabelResult, method))
    # A stage import must not rebind the verbs (the stage packages are nouns).
    importlib.import_module("skytrace.acquisition.catalog")
    importlib.import_module("skytrace.labelling.fusion")

    assert inspect.isfunction(skytrace.label) and inspect.isfunction(skytrace.acquire)


def test_import_is_light_and_silent():
    code = (
        "import warnings, sys; warnings.simplefilter('error'); import skytrace, skytrace.cli; "
        "bad = [m for m in ('torch', 'cv2', 'av', 'pyarrow', 'matplotlib', 'scipy') if m in sys.modules]; "
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "" and out.stderr == ""


def test_registry_finds_builtin_experts_and_rejects_unknown():
    assert registry.available("experts")[:3] == ["motion", "sky-contrast", "tracker"]
    expert = registry.create("experts", "motion")
    assert expert.name == "motion"
    with pytest.raises(SkytraceError, match="unknown expert 'nope'"):
        registry.create("experts", "nope")


def test_detections_container(rng):
    boxes = rng.uniform(0, 100, (5, 4)).astype("float32")
    d = Detections.from_boxes(boxes, rng.uniform(0, 1, 5), "a", frame_index=3)
    assert len(d) == 5 and set(d.expert) == {"a"}
    sub = d[d.confidence > 0.5]
    assert len(sub) == int((d.confidence > 0.5).sum()) and sub.frame_index == 3
    both = Detections.concat([d, Detections.empty(3)])
    assert len(both) == 5
    with pytest.raises(ValueError, match="disagree in length"):
        Detections(boxes, [0.5], ["a"] * 5)
