"""Compare crop-classifier weights crop by crop on the training data's own validation clips.

    python benchmarks/classifier_crops.py --data ../shared/data/halmstad-train MODEL_DIR [MODEL_DIR ...]

The clip-level check (``benchmarks/classifier_select.py``) turns on a few borderline clips:
the validation split holds 12 negative clips, and one bird voted drone moves its accuracy
by 0.045. This scores every crop the trainer cuts from the clips the first folder's
weights held out (hand-drawn boxes with jittered context, the experts' boxes on them,
clutter): each category's recall, their mean (the balanced accuracy the trainer selects
epochs by), and the share of each category's crops called drone. A folder whose weights
were trained on any of those clips is refused.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from classifier_select import validation_clips

from skytrace.labelling.classify import CATEGORIES
from skytrace.models.patch import PatchClassifier
from skytrace.models.train_patch import build_crops, config_of


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("models", type=Path, nargs="+")
    args = ap.parse_args()
    metas = [json.loads((f / "patch_classifier.json").read_text()) for f in args.models]
    held = [{r["clip"] for r in validation_clips(args.data, m)} for m in metas]
    for folder, theirs in zip(args.models[1:], held[1:], strict=True):
        if not held[0] <= theirs:
            raise SystemExit(f"{folder} was trained on {', '.join(sorted(held[0] - theirs))}")
    crops = build_crops(
        args.data, config_of(metas[0]), tuple(metas[0]["drone_types"]), only=held[0]
    )
    print(f"{len(crops)} crops of {len(held[0])} held-out clips: {', '.join(sorted(held[0]))}")
    truth = crops.category
    for folder in args.models:
        classifier = PatchClassifier(str(folder))
        cat_p = np.concatenate(
            [classifier.predict(crops.crops[i : i + 512])[0] for i in range(0, len(crops), 512)]
        )
        confusion = np.zeros((len(CATEGORIES), len(CATEGORIES)), int)
        np.add.at(confusion, (truth, cat_p.argmax(axis=1)), 1)
        present = confusion.sum(axis=1) > 0
        recall = confusion.diagonal()[present] / confusion.sum(axis=1)[present]
        names = [c for c, p in zip(CATEGORIES, present, strict=True) if p]
        as_drone = confusion[present, 0] / confusion.sum(axis=1)[present]
        print(f"{folder}: balanced accuracy {recall.mean():.3f}")
        print(
            "  recall        "
            + "  ".join(f"{n} {r:.3f}" for n, r in zip(names, recall, strict=True))
        )
        print(
            "  called drone  "
            + "  ".join(f"{n} {r:.3f}" for n, r in zip(names, as_drone, strict=True))
        )


if __name__ == "__main__":
    main()
