"""Compare crop-classifier weights end to end on the training data's own validation clips.

    python benchmarks/classifier_select.py --data ../shared/data/halmstad-train MODEL_DIR [MODEL_DIR ...]

Choosing between trained models must not look at the held-out evaluation clips
(``../shared/data/halmstad``). This labels the clips that ``skytrace train classifier``
held out for validation (the same split: clips, seed and renders as in the training
config each model folder records) with the full labeller (with the ``[label]`` settings
of ``--config``, if given), and prints the clip-level category accuracy, negative clips
still given a drone track, and type accuracy.

With ``--unseen DIR`` it also labels a render of each catalog type that neither the
renders nor the clips taught (a retrained model once called a dji-air-3 a bird).

The training clips are all visible-light video at 640x512. With ``--shifted DIR`` the
same validation clips are also scored as thermal-like footage: half the resolution,
grey levels inverted, slightly blurred (written once into DIR, boxes halved): a check,
still on clips no weights were trained on, of how they do on a camera unlike the
training clips' (the held-out set has thermal clips; the training set has none).
"""

from __future__ import annotations

import argparse
import csv
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from skytrace.config import load as load_config
from skytrace.eval.halmstad import classification_summary, read_clips, score_clip
from skytrace.experts.base import shrink
from skytrace.io.files import VideoWriter
from skytrace.io.video import iter_frames, probe
from skytrace.labelling.classify import CATEGORIES
from skytrace.models.train_patch import TrainConfig, config_of, recorded_split
from skytrace.run.label import LabelConfig


def validation_clips(root: Path, meta: dict) -> list[dict[str, str]]:
    """The rows of ``root``'s clips that the model with metadata ``meta`` held out."""
    rows = read_clips(root)[: config_of(meta).max_clips]
    names = [r["clip"] for r in rows]
    val, _ = recorded_split(meta, names, [CATEGORIES.index(r["class"].lower()) for r in rows])
    return [r for r in rows if r["clip"] in val]


def write_shifted(root: Path, rows: list[dict[str, str]], out: Path) -> None:
    """Thermal-like copies of ``rows``' clips in the Halmstad layout under ``out``."""
    (out / "videos").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(exist_ok=True)
    for r in rows:
        clip = r["clip"]
        source, target = root / "videos" / f"{clip}.mp4", out / "videos" / f"{clip}.mp4"
        if not target.exists():
            info = probe(source)
            video = VideoWriter(target, max(info.width // 2, 1), max(info.height // 2, 1), info.fps)
            for frame in iter_frames(source, "gray"):
                g = cv2.GaussianBlur(255 - shrink(frame.image, 2), (0, 0), 0.7)
                video.write(np.repeat(g[..., None], 3, axis=2))
            video.close()
        with (root / "labels" / f"{clip}_LABELS.csv").open() as fh:
            labels = list(csv.DictReader(fh))
        for row in labels:
            for key in ("x", "y", "width", "height"):
                if row.get(key):
                    row[key] = f"{float(row[key]) / 2:.2f}"
        with (out / "labels" / f"{clip}_LABELS.csv").open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(labels[0]) if labels else ["frame"])
            writer.writeheader()
            writer.writerows(labels)
    with (out / "clips.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--shifted", type=Path, help="also score thermal-like copies, kept here")
    ap.add_argument(
        "--config", type=Path, help="a skytrace TOML file whose [label] settings to label with"
    )
    ap.add_argument(
        "--unseen",
        type=Path,
        help="also label renders of catalog types the model never saw (one each, kept here)",
    )
    ap.add_argument("models", type=Path, nargs="+")
    args = ap.parse_args()
    base = (load_config(args.config).label if args.config else None) or LabelConfig()
    for folder in args.models:
        meta = json.loads((folder / "patch_classifier.json").read_text())
        cfg = config_of(meta)
        rows = validation_clips(args.data, meta)
        label = replace(
            base,
            # The config's other options (e.g. mirror = false) kept, the folder the model's.
            classify=replace(
                base.classify,
                classifier_options=(
                    *(o for o in base.classify.classifier_options if o[0] != "folder"),
                    ("folder", str(folder)),
                ),
            ),
        )
        report(f"{folder}", args.data, rows, label)
        if args.unseen:
            report_unseen(f"{folder}", args.unseen, cfg, label)
        if args.shifted:
            write_shifted(args.data, rows, args.shifted)
            report(f"{folder} (thermal-like)", args.shifted, rows, label)


def report(name: str, root: Path, rows: list[dict[str, str]], label: LabelConfig) -> None:
    scores = [score_clip(root, r, label) for r in rows]
    s = classification_summary(scores, rows)
    recall = np.mean([x.center_in_box for x in scores if x.cls == "DRONE"])
    wrong = [
        f"{x.clip} {x.cls.lower()} -> {x.category}{' (dropped)' if x.dropped else ''}"
        for x in scores
        if x.category != x.cls.lower()
    ]
    print(f"{name}: wrong: {'; '.join(wrong) or 'none'}")
    print(
        f"{name}: {len(rows)} validation clips; category accuracy "
        f"{s['category_accuracy']:.3f}; negatives with a drone track "
        f"{s['negatives_with_drone_track']}/{s['negatives']}; type accuracy "
        f"{s['type_accuracy']:.3f}; drone-clip recall {recall:.3f}",
        flush=True,
    )


def report_unseen(name: str, work: Path, cfg: TrainConfig, label: LabelConfig) -> None:
    """Label one 640x360 render of each catalog type neither the renders nor the Halmstad
    clips taught: a drone of an unknown type must stay a drone (and keep its track)."""
    from skytrace.eval.synth import SceneConfig, render
    from skytrace.labelling import drones
    from skytrace.models.train_patch import halmstad_types
    from skytrace.run.label import label_video

    taught = {*cfg.render_types, *halmstad_types().values(), "generic"}
    unseen = [d.slug for d in drones.catalog() if d.slug not in taught]
    work.mkdir(parents=True, exist_ok=True)
    outcomes = []
    for k, slug in enumerate(unseen):
        video = work / f"{slug}.mp4"
        if not video.exists():
            scene = SceneConfig(
                drone=slug,
                width_px=640,
                height_px=360,
                duration_s=6.0,
                min_range_m=10.0,
                max_range_m=30.0,
                pitch_deg=8.0,
                seed=100 + k,
            )
            render(video, scene)
        result = label_video(video, label).label
        outcomes.append(
            (slug, result.category if result else "none", bool(result and result.dropped))
        )
    drone = sum(c == "drone" for _, c, _ in outcomes)
    kept = sum(not d for _, _, d in outcomes)
    wrong = [f"{s} -> {c}{' (dropped)' if d else ''}" for s, c, d in outcomes if c != "drone"]
    print(
        f"{name} (unseen types): voted drone {drone}/{len(outcomes)}, track kept "
        f"{kept}/{len(outcomes)}; wrong: {'; '.join(wrong) or 'none'}",
        flush=True,
    )


if __name__ == "__main__":
    main()
