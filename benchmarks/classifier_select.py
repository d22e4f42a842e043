"""Compare crop-classifier weights end to end on the training data's own validation clips.

    python benchmarks/classifier_select.py --data ../shared/data/halmstad-train MODEL_DIR [MODEL_DIR ...]

Choosing between trained models must not look at the held-out evaluation clips
(``../shared/data/halmstad``). This labels the clips that ``skytrace train classifier``
held out for validation (the same split: clips, seed and renders as in the training
config each model folder records) with the full labeller, and prints the clip-level
category accuracy, negative clips still given a drone track, and type accuracy.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from skytrace.eval.halmstad import classification_summary, read_clips, score_clip
from skytrace.labelling.classify import CATEGORIES, ClassifyConfig
from skytrace.models.train_patch import CropSet, TrainConfig, split_by_clip
from skytrace.run.label import LabelConfig


def validation_clips(root: Path, cfg: TrainConfig) -> list[dict[str, str]]:
    rows = read_clips(root)[: cfg.max_clips]
    names = [r["clip"] for r in rows]
    cats = [CATEGORIES.index(r["class"].lower()) for r in rows]
    renders = [f"render_{s}_{k}" for s in cfg.render_types for k in range(cfg.renders_per_type)]
    names += renders
    cats += [CATEGORIES.index("drone")] * len(renders)
    fake = CropSet(
        np.zeros((len(names), 1, 1), np.uint8),
        np.array(cats),
        np.full(len(names), -1),
        np.array(names, dtype=object),
    )
    val = {str(c) for c in fake.clip[split_by_clip(fake, cfg.val_fraction, cfg.seed)]}
    return [r for r in rows if r["clip"] in val]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("models", type=Path, nargs="+")
    args = ap.parse_args()
    for folder in args.models:
        meta = json.loads((folder / "patch_classifier.json").read_text())
        known = TrainConfig.__dataclass_fields__
        cfg = TrainConfig(
            **{k: v for k, v in meta["config"].items() if k in known and k != "render_types"}
        )
        rows = validation_clips(args.data, cfg)
        label = LabelConfig(classify=ClassifyConfig(classifier_options=(("folder", str(folder)),)))
        scores = [score_clip(args.data, r, label) for r in rows]
        s = classification_summary(scores, rows)
        recall = np.mean([x.center_in_box for x in scores if x.cls == "DRONE"])
        print(
            f"{folder}: {len(rows)} validation clips; category accuracy "
            f"{s['category_accuracy']:.3f}; negatives with a drone track "
            f"{s['negatives_with_drone_track']}/{s['negatives']}; type accuracy "
            f"{s['type_accuracy']:.3f}; drone-clip recall {recall:.3f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
