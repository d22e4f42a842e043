"""Benchmark of the acquisition filter (offline scorer + rule policy) on labelled clips.

1. Rendered suite: clips of six kinds (static view with a drone = good; panning,
   shaking and onboard cameras; no drone; a drone too small to see), run through
   `skytrace acquire` into a real catalog; precision and recall of "good", next to
   the paper's Table II counts.
2. The real Halmstad clips (../shared/data/halmstad): the confusion table by class,
   and what happened to the two moving-camera drone clips.

    python benchmarks/acquire_filter.py [--work DIR] [--json OUT.json] [--skip-halmstad]
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import time
from pathlib import Path

from skytrace.acquisition.catalog import Catalog
from skytrace.acquisition.sources import FolderSource
from skytrace.eval import filter_bench
from skytrace.run.acquire import AcquireConfig, acquire

HALMSTAD = Path(__file__).resolve().parents[2] / "shared" / "data" / "halmstad"
COUNTS = {
    "good": 12,
    "pan": 6,
    "shake": 6,
    "fpv": 6,
    "no-drone": 7,
    "too-small": 7,
}  # 44 clips, 12 good

# Table II of the paper: 200 audited clips (50 good); clips retained after each criterion.
PAPER_TABLE_II = {
    "truth": (130, 50),
    "CLIP (ViT-B/32)": (65, 25),
    "OpenCLIP (ViT-B/32)": (60, 21),
    "SigLIP (ViT-B/32)": (63, 23),
    "EVA-CLIP (ViT-B/32)": (67, 27),
    "MetaCLIP (ViT-B/32)": (64, 26),
}


def decisions_of(dataset: Path) -> dict[str, dict]:
    out = {}
    with Catalog(dataset / "catalog.sqlite") as cat:
        for v in cat.videos():
            name = Path(v.path or v.source_key).stem
            d = cat.decision(v.id)
            scores = cat.scores(v.id)
            clips = [c for c in cat.clips(v.id) if c.state in ("cut", "labelled")]
            out[name] = {
                "decision": d.decision if d else "failed",
                "reason": d.reason if d else v.reason,
                "kept": sum(s.kept for s in scores),
                "samples": len(scores),
                "clips": [(c.start_s, c.end_s) for c in clips],
            }
    return out


def run_acquire(folder: Path, dataset: Path) -> float:
    shutil.rmtree(dataset, ignore_errors=True)
    t = time.perf_counter()
    acquire(dataset, [FolderSource(folder)], AcquireConfig())
    return time.perf_counter() - t


def rendered_suite(work: Path, seed: int) -> dict:
    clips = filter_bench.plan(COUNTS, seed)
    t = time.perf_counter()
    filter_bench.render_suite(
        work / "clips",
        clips,
        progress=lambda d, n: print(f"  rendered {d}/{n}", end="\r", flush=True),
    )
    print(f"rendered {len(clips)} clips in {time.perf_counter() - t:.0f} s (cached when unchanged)")
    seconds = run_acquire(work / "clips", work / "dataset")
    res = filter_bench.score(clips, decisions_of(work / "dataset"))
    print(
        f"\nfilter on {len(clips)} rendered clips ({res.good_truth} good), {seconds:.1f} s "
        f"({seconds / len(clips):.2f} s per 8 s clip):"
    )
    print(f"  precision {res.precision:.3f}  recall {res.recall:.3f}   (goal: both >= 0.9)")
    print("\n  category    accept  reject  failed")
    for cat, row in res.confusion.items():
        print(f"  {cat:<10} {row['accept']:>7} {row['reject']:>7} {row['failed']:>7}")
    print("\n  Table II shape: clips retained after each criterion")
    print(f"  {'':<24}{'visible UAV':>12}{'static view':>13}   (of)")
    print(f"  {'truth, this suite':<24}{res.visible_truth:>12}{res.good_truth:>13}   {len(clips)}")
    print(f"  {'skytrace offline':<24}{res.visible_passed:>12}{res.accepted:>13}   {len(clips)}")
    for name, (vis, sta) in PAPER_TABLE_II.items():
        print(f"  {'paper ' + name:<24}{vis:>12}{sta:>13}   200")
    wrong = [r for r in res.per_clip if (r["decision"] == "accept") != r["good"]]
    if wrong:
        print("\n  mistakes:")
        for r in wrong:
            print(
                f"    {r['clip']:<14} {r['decision']:<7} kept {r['kept']:>2}/{r['samples']:<3} {r['reason']}"
            )
    return {
        "seed": seed,
        "counts": COUNTS,
        "precision": res.precision,
        "recall": res.recall,
        "visible_truth": res.visible_truth,
        "visible_passed": res.visible_passed,
        "good_truth": res.good_truth,
        "accepted": res.accepted,
        "confusion": res.confusion,
        "seconds": seconds,
        "per_clip": res.per_clip,
    }


def halmstad(work: Path) -> dict:
    with (HALMSTAD / "clips.csv").open() as fh:
        meta = {r["clip"]: r for r in csv.DictReader(fh)}
    seconds = run_acquire(HALMSTAD / "videos", work / "halmstad")
    decisions = decisions_of(work / "halmstad")
    table: dict[str, dict[str, int]] = {}
    for clip, d in decisions.items():
        m = meta[clip]
        key = (
            m["class"]
            + (" (moving camera)" if clip in ("V_DRONE_005", "V_DRONE_043") else "")
            + (" IR" if m["sensor"] == "IR" else "")
        )
        row = table.setdefault(key, {"accept": 0, "reject": 0, "failed": 0})
        row[d["decision"] if d["decision"] in row else "failed"] += 1
    print(f"\nHalmstad, {len(decisions)} real clips, {seconds:.1f} s:")
    print("  class                      accept  reject  failed")
    for key in sorted(table):
        r = table[key]
        print(f"  {key:<26} {r['accept']:>7} {r['reject']:>7} {r['failed']:>7}")
    print("  per clip:")
    for clip in sorted(decisions):
        d = decisions[clip]
        segs = ", ".join(f"{a:.1f}-{b:.1f} s" for a, b in d["clips"]) or "-"
        print(
            f"    {clip:<18} {meta[clip]['class']:<10} {meta[clip]['distance_bin']:<8} {d['decision']:<7} "
            f"kept {d['kept']:>2}/{d['samples']:<3} clips {segs}  | {d['reason']}"
        )
    return {"seconds": seconds, "confusion": table, "per_clip": decisions}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("benchmarks/.cache/acquire_filter"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--skip-halmstad", action="store_true")
    args = ap.parse_args()
    out = {"rendered": rendered_suite(args.work, args.seed)}
    if not args.skip_halmstad:
        if not HALMSTAD.exists():
            sys.exit(f"{HALMSTAD}: not found (the Halmstad clips ship in ../shared/data)")
        out["halmstad"] = halmstad(args.work)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2, default=str))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
