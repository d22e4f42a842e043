"""Each expert alone against the rendered truth, and who saw the drone where fusion did not.

    skytrace bench --suite standard --work WORK [--seed N]     # once: renders and detections
    python benchmarks/expert_recall.py --work WORK [--suite standard] [--seed N]

Reads the raw detections a bench run cached in ``WORK`` (no expert is run again) and
prints, per difficulty, the share of frames with the drone in view where each expert has
a box on it (IoU >= 0.5 with the rendered box), where fusion has one, and how often an
expert boxes most of the frame (a box over half its width or height). Then, over the
frames with the drone in view but no fused box, which experts had it: one good expert
alone never makes a box (fusion needs two), so this says which to help first.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from skytrace.eval.bench import load_run, suite
from skytrace.geometry.boxes import iou_matrix

ON_TARGET_IOU = 0.5


def on_target(boxes: np.ndarray, truth: np.ndarray) -> bool:
    """Whether any of ``boxes`` (N, 4) xyxy pixels overlaps ``truth`` (4,) by the IoU."""
    return bool(len(boxes)) and float(iou_matrix(truth[None], boxes)[0].max()) >= ON_TARGET_IOU


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="a `skytrace bench --work` folder")
    ap.add_argument("--suite", default="standard")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    seqs = [s for s in suite(args.suite, args.seed) if (args.work / f"{s.name}.npz").exists()]
    if not seqs:
        raise SystemExit(
            f"{args.work}: no cached runs of suite {args.suite!r}, seed {args.seed} "
            f"(run skytrace bench --suite {args.suite} --seed {args.seed} --work {args.work})"
        )
    hits: dict[str, Counter[str]] = {}
    giant: dict[str, Counter[str]] = {}
    visible: Counter[str] = Counter()
    frames: Counter[str] = Counter()
    missed: Counter[str] = Counter()
    for seq in seqs:
        run = load_run(seq, args.work)
        level = seq.difficulty
        half = np.array([seq.scene.width_px, seq.scene.height_px], np.float32) / 2
        truth_boxes = run.truth.box_xyxy_px.astype(np.float32)
        for raw, fused, truth in zip(run.raw, run.fused, truth_boxes, strict=True):
            frames[level] += 1
            names = raw.expert.astype(str)
            by_expert = {name: raw.xyxy_px[names == name] for name in np.unique(names)}
            for name, box in by_expert.items():
                if np.any((box[:, 2:] - box[:, :2] > half).any(axis=1)):
                    giant.setdefault(name, Counter())[level] += 1
            if not np.all(np.isfinite(truth)):
                continue
            visible[level] += 1
            good = [name for name, box in by_expert.items() if on_target(box, truth)]
            for name in good:
                hits.setdefault(name, Counter())[level] += 1
            if fused.found and on_target(fused.xyxy_px[None].astype(np.float32), truth):
                hits.setdefault("fused", Counter())[level] += 1
            if not fused.found:
                missed[" + ".join(good) or "none"] += 1
    levels = [d for d in ("easy", "medium", "hard") if visible[d]] + sorted(
        d for d in visible if d not in ("easy", "medium", "hard")
    )
    print(f"{len(seqs)} sequences, seed {args.seed}; share of frames with the drone in view")
    print(f"  {'':32s}" + "".join(f"{d:>10s}" for d in levels))
    for name in sorted(hits, key=lambda n: (n == "fused", n)):
        row = "".join(f"{hits[name][d] / visible[d]:10.3f}" for d in levels)
        print(f"  {name + ' on the drone':32s}{row}")
    for name in sorted(giant):
        row = "".join(f"{giant[name][d] / frames[d]:10.3f}" for d in levels)
        print(f"  {name + ' boxes half a frame':32s}{row}")
    total = sum(missed.values())
    print(f"frames with the drone in view and no fused box: {total}; who had it:")
    for who, n in missed.most_common():
        print(f"  {who:30s} {n:6d}  ({n / max(total, 1):.2f})")


if __name__ == "__main__":
    main()
