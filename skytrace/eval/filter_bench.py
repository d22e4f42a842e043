"""A labelled benchmark for the acquisition filter: rendered clips, good and bad, with the truth known.

Categories (the ways a web video fails the paper's two criteria):

- ``good``: static camera, a drone visible at 8-40 m;
- ``pan``, ``shake``: a drone visible but the camera sweeps or is hand-held;
- ``fpv``: an onboard camera (large yaw/pitch/roll swings, flying forward);
- ``no-drone``: a static view of sky (and skyline) with no drone;
- ``too-small``: a static view with a drone at 250-450 m (1-3 px): nothing to label.

Only ``good`` should be accepted. ``visible`` is the truth of the first
criterion (a drone large enough to see), as the paper's Table II counts it.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from skytrace.eval.synth import SceneConfig, render

CATEGORIES = ("good", "pan", "shake", "fpv", "no-drone", "too-small")
DRONES = (
    "dji-mavic-2",
    "dji-mavic-3",
    "dji-phantom-4",
    "dji-avata",
    "dji-m300",
    "dji-air-3",
    "dji-mini-4-pro",
)


@dataclass(frozen=True)
class FilterClip:
    name: str
    category: str
    visible: bool  # truth of "a drone is visible"
    good: bool  # truth of "visible and static": what the filter should accept
    scene: SceneConfig


def plan(
    counts: dict[str, int],
    seed: int = 0,
    *,
    width_px: int = 640,
    height_px: int = 360,
    duration_s: float = 8.0,
) -> list[FilterClip]:
    """The clips of a suite: ``counts[category]`` each, scene parameters drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    clips = []
    for category in CATEGORIES:
        for i in range(counts.get(category, 0)):
            s = int(rng.integers(0, 2**31 - 1))
            drone = DRONES[int(rng.integers(len(DRONES)))]
            base: dict[str, Any] = {
                "drone": drone,
                "width_px": width_px,
                "height_px": height_px,
                "duration_s": duration_s,
                "seed": s,
                "hfov_deg": float(rng.uniform(50, 80)),
                "pitch_deg": float(rng.uniform(3, 25)),
                "clouds": float(rng.uniform(0.0, 0.8)),
                "horizon": bool(rng.random() < 0.6),
                "min_range_m": 8.0,
                "max_range_m": 40.0,
            }
            if category in ("pan", "shake", "fpv"):
                base["camera_motion"] = category
                base["pan_deg"] = float(rng.uniform(10, 30))
                base["shake_deg"] = float(rng.uniform(0.8, 2.5))
            if category == "fpv":
                base["horizon"] = True
            if category == "no-drone":
                base["draw_drone"] = False
            if category == "too-small":
                base["min_range_m"], base["max_range_m"] = 250.0, 450.0
                base["drone"] = "dji-mini-4-pro" if rng.random() < 0.5 else "dji-mavic-3"
            visible = category not in ("no-drone", "too-small")
            clips.append(
                FilterClip(
                    f"{category}_{i:02d}",
                    category,
                    visible,
                    category == "good",
                    SceneConfig(**base),
                )
            )
    return clips


def _render_one(args: tuple[str, SceneConfig]) -> str:
    path, scene = args
    render(path, scene)
    return path


def render_suite(
    folder: Path,
    clips: list[FilterClip],
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> None:
    """Render the clips not yet in ``folder`` (a scene file records what each was rendered from)."""
    folder.mkdir(parents=True, exist_ok=True)
    todo = []
    for c in clips:
        video = folder / f"{c.name}.mp4"
        stamp = folder / f"{c.name}.scene"
        want = json.dumps(c.scene.__dict__, sort_keys=True)
        if not (video.exists() and stamp.exists() and stamp.read_text() == want):
            todo.append((str(video), c.scene, stamp, want))
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for done, (_, (_, _, stamp, want)) in enumerate(
            zip(pool.map(_render_one, [(v, s) for v, s, _, _ in todo]), todo, strict=True), 1
        ):
            stamp.write_text(want)
            if progress:
                progress(done, len(todo))


@dataclass(frozen=True)
class FilterResult:
    per_clip: list[dict[str, Any]]
    precision: float
    recall: float
    visible_truth: int
    visible_passed: int  # clips with at least one kept frame (the visibility criterion)
    good_truth: int
    accepted: int
    confusion: dict[str, dict[str, int]]  # category -> {"accept": n, "reject": n, "failed": n}


def score(clips: list[FilterClip], decisions: dict[str, dict[str, Any]]) -> FilterResult:
    """Precision and recall of "good" from ``decisions[name] = {"decision", "kept", "reason"}``."""
    rows, confusion = [], {c: {"accept": 0, "reject": 0, "failed": 0} for c in CATEGORIES}
    tp = fp = fn = 0
    visible_passed = 0
    for c in clips:
        d = decisions.get(c.name, {"decision": "failed", "kept": 0, "reason": "not processed"})
        accepted = d["decision"] == "accept"
        confusion[c.category][
            d["decision"] if d["decision"] in ("accept", "reject") else "failed"
        ] += 1
        tp += accepted and c.good
        fp += accepted and not c.good
        fn += (not accepted) and c.good
        visible_passed += d.get("kept", 0) > 0
        rows.append({"clip": c.name, "category": c.category, "good": c.good, **d})
    precision = tp / (tp + fp) if tp + fp else float("nan")
    recall = tp / (tp + fn) if tp + fn else float("nan")
    return FilterResult(
        rows,
        precision,
        recall,
        sum(c.visible for c in clips),
        visible_passed,
        sum(c.good for c in clips),
        tp + fp,
        {k: v for k, v in confusion.items() if sum(v.values())},
    )
