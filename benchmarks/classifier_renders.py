"""Check crop-classifier weights on rendered drones: would the labeller keep their tracks?

    skytrace bench --suite standard --work WORK        # once: renders and fused boxes
    python benchmarks/classifier_renders.py --work WORK [MODEL_DIR ...]

The Halmstad numbers of a retrained classifier say nothing about drones that look unlike
Halmstad's. This re-classifies the fused boxes a bench run cached in ``WORK`` (every
rendered sequence is a drone; the boxes are those fusion chose with that run's weights)
with each weights folder (default: the shipped weights), the way ``skytrace label`` does:
crops at the labeller's sample rate, the temporal vote and the drop rule. It prints, per
folder, the share of on-target crops called drone by box size, and how many sequences'
tracks the vote would drop. A retrain that teaches small dark blobs to be birds shows here
first (one did: 22 of the 50 standard sequences dropped, 9 with the shipped weights). With
the box check on (``box_min_drone_p``), it also classifies every fused box and says which
share of the boxes on the drone the check would drop, and which share of those off it.
"""

from __future__ import annotations

import argparse
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skytrace.eval.metrics import center_in_box
from skytrace.eval.synth import load_truth
from skytrace.geometry.boxes import centers, longest_side
from skytrace.io.video import iter_frames
from skytrace.labelling.classify import (
    ClassifyConfig,
    CropSampler,
    checks_boxes,
    clip_label,
    drop_reason,
    make_classifier,
    verdict,
)
from skytrace.types import FusedBox

SIZE_BINS_PX = (0, 8, 16, 32, 64, 10**6)


@dataclass(frozen=True)
class RenderScore:
    sequences: int
    votes: dict[str, int]  # clip-level category votes
    dropped: list[str]  # sequences whose track the labeller would drop
    on_target_drone: float  # share of on-target crops called drone
    by_size: dict[str, tuple[float, int]]  # the same share and count, per box-size bin
    # The box check (ClassifyConfig.box_min_drone_p), over every fused box: the share of the
    # boxes on the drone it drops, and of the boxes off it (birds, cloud); NaN if off.
    check_drops_on: float = float("nan")
    check_drops_off: float = float("nan")


def score_folder(work: Path, folder: str | None, cfg: ClassifyConfig) -> RenderScore:
    """Per-sequence votes and on-target crop categories of one weights ``folder``."""
    classifier = make_classifier("patch", **({"folder": folder} if folder else {}))
    votes: Counter[str] = Counter()
    dropped: list[str] = []
    sides: list[float] = []
    called_drone: list[bool] = []
    check = checks_boxes(classifier, cfg)
    dropped_on: list[bool] = []
    dropped_off: list[bool] = []
    caches = sorted(work.glob("std_*.npz"))
    if not caches:
        raise SystemExit(f"{work}: no cached bench runs (run skytrace bench --work {work})")
    for cache in caches:
        video = cache.with_suffix(".mp4")
        runs = np.load(cache)
        boxes, support = runs["ranked_xyxy"], runs["ranked_support"]
        truth = load_truth(video).box_xyxy_px  # (T, 4), NaN where the drone is not visible
        sampler = CropSampler(classifier, cfg.sample_hz, every_box=check, align=cfg.lag_alignment)
        fused: list[FusedBox] = []
        for frame in iter_frames(video, "gray"):
            i = frame.index
            if i >= len(boxes):
                break
            box = boxes[i]
            found = bool(np.all(np.isfinite(box)) and support[i] > 0)
            fused.append(FusedBox(i, frame.t_s, box, 1.0, int(support[i]) if found else 0))
            sampler(frame, fused[-1])
        if check:
            kept, _ = sampler.checked(fused, cfg)
            had = np.flatnonzero([b.found for b in fused])
            on_drone = center_in_box(centers(boxes[had]), truth[had])
            gone = np.array([not kept[k].found for k in had], bool)
            dropped_on += gone[on_drone].tolist()
            dropped_off += gone[~on_drone].tolist()
        predictions = sampler.vote_samples()
        at = np.array([p.frame_index for p in predictions], np.int64)
        on = center_in_box(centers(boxes[at]), truth[at])
        sides += [float(v) for v in longest_side(boxes[at][on])]
        called_drone += [predictions[k].category == "drone" for k in np.flatnonzero(on)]
        types = classifier.drone_types
        label = clip_label(verdict(predictions, types, cfg), types, classifier.name, None)
        votes[label.category] += 1
        if drop_reason(label, cfg) is not None:
            dropped.append(cache.stem)
    side, drone = np.array(sides), np.array(called_drone, bool)
    by_size = {}
    for lo, hi in zip(SIZE_BINS_PX[:-1], SIZE_BINS_PX[1:], strict=True):
        m = (side >= lo) & (side < hi)
        share = float(drone[m].mean()) if m.any() else float("nan")
        by_size[f"{lo}-{hi if hi < SIZE_BINS_PX[-1] else ''}px"] = (share, int(m.sum()))
    on_target = float(drone.mean()) if len(drone) else float("nan")

    def mean_or_nan(v: list[bool]) -> float:
        return float(np.mean(v)) if v else float("nan")

    return RenderScore(
        len(caches),
        dict(votes),
        dropped,
        on_target,
        by_size,
        mean_or_nan(dropped_on),
        mean_or_nan(dropped_off),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="a `skytrace bench --work` folder")
    ap.add_argument("folders", nargs="*", help="weights folders (default: the shipped weights)")
    args = ap.parse_args()
    cfg = ClassifyConfig()
    for folder in args.folders or [None]:
        r = score_folder(args.work, folder, cfg)
        sizes = ", ".join(f"{k} {v:.2f} (n {n})" for k, (v, n) in r.by_size.items())
        print(f"{folder or 'shipped weights'}:")
        print(f"  on-target crops called drone {r.on_target_drone:.2f}; by box size: {sizes}")
        print(f"  clip votes {r.votes}; tracks dropped {len(r.dropped)} of {r.sequences}")
        if np.isfinite(r.check_drops_on):
            print(
                f"  box check (p(drone) < {cfg.box_min_drone_p}): drops {r.check_drops_on:.3f} of "
                f"the boxes on the drone, {r.check_drops_off:.3f} of those off it"
            )
        if r.dropped:
            print(f"  dropped: {', '.join(r.dropped)}")


if __name__ == "__main__":
    main()
