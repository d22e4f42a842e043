"""Score `label` on real ground-to-sky clips (Halmstad layout) against hand-drawn boxes.

python benchmarks/halmstad.py [--root ../shared/data/halmstad] [--json out.json] [--config skytrace.toml]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, replace
from pathlib import Path

from skytrace.config import load as load_config
from skytrace.eval.halmstad import (
    DISTANCE_BINS,
    HEAD_FRAMES,
    classification_summary,
    format_classification,
    overall,
    read_clips,
    score_clip,
    static_drone_clips,
)
from skytrace.labelling.classify import ClassifyConfig
from skytrace.run.label import LabelConfig


def main() -> None:
    here = Path(__file__).resolve().parent.parent
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--root", type=Path, default=here.parent / "shared" / "data" / "halmstad")
    ap.add_argument("--json", type=Path)
    ap.add_argument(
        "--no-classifier", action="store_true", help="label without the crop classifier (before)"
    )
    ap.add_argument(
        "--config", type=Path, help="a skytrace TOML file whose [label] settings to label with"
    )
    args = ap.parse_args()
    rows = read_clips(args.root)
    config = (load_config(args.config).label if args.config else None) or LabelConfig()
    if args.no_classifier:
        config = replace(config, classify=ClassifyConfig(classifier=None))
    scores = [score_clip(args.root, r, config) for r in rows]
    print(
        f"{'clip':18s} {'class':10s} {'bin':8s} {'in-box':>7s} {'med px':>7s} {'h/hand':>6s} {'false':>6s} "
        f"{'boxes':>6s} {'fps':>6s} {'Z med':>6s} {'voted':>10s} {'type':>14s} {'camera':>11s}"
    )
    for s in scores:
        print(
            f"{s.clip:18s} {s.cls:10s} {s.distance_bin:8s} {s.center_in_box:7.3f} {s.median_center_error_px:7.1f} "
            f"{s.median_height_ratio:6.2f} {s.false_box_rate:6.3f} {s.fused_frames / s.frames:6.0%} {s.fps:6.1f} {s.median_depth_m:6.1f} "
            f"{s.category + (' (dropped)' if s.dropped else ''):>10s} {s.voted_class or '-':>14s} "
            f"{('static' if s.camera_static else 'turns') + f' {s.camera_deg_s:.1f}°/s':>11s}"
        )
    static = [s for s in scores if s.clip in {r["clip"] for r in static_drone_clips(rows)}]
    tot = overall(static)
    print(
        f"static drone clips ({len(static)}): centre in box {tot['center_in_box']:.3f} (goal >= 0.9), "
        f"median centre error {tot['median_center_error_px']:.1f} px, fused/hand box height {tot['median_height_ratio']:.2f}, false boxes {tot['false_box_rate']:.3f} (goal <= 0.02); "
        f"first {HEAD_FRAMES} frames in box {tot['head_in_box']:.3f}"
    )
    for b in DISTANCE_BINS:
        part = [s for s in static if s.distance_bin == b]
        if part:
            r = overall(part)
            print(
                f"  {b:8s} ({len(part):2d} clips): centre in box {r['center_in_box']:.3f}, height ratio "
                f"{r['median_height_ratio']:.2f}, false boxes "
                f"{r['false_box_rate']:.3f}, first {HEAD_FRAMES} frames {r['head_in_box']:.3f}"
            )
    summary = classification_summary(scores, rows)
    print("\n".join(format_classification(summary)))
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "clips": [asdict(s) for s in scores],
                    "static_drone_overall": tot,
                    "classification": summary,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
