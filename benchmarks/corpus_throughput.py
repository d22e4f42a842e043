"""Corpus labelling throughput: clips/hour and frames/s per executor, against decode-only.

    python benchmarks/corpus_throughput.py [--clips 20] [--seconds 8] [--workdir DIR] [--json F]

Renders ``--clips`` static-camera 1280x720 videos (cached in the work folder), acquires
them into a dataset (score, decide, cut; no labelling), then labels a fresh copy of that
dataset with each executor, each in a fresh process running ``skytrace run``:

- ``local`` (one clip at a time in this process, OpenCV free to use every core),
- ``process`` with 1 and with 2 workers (one OpenCV thread each: the workers fill the
  cores), the 2-worker speed-up being over the 1-worker pool,
- ``ray`` with a local instance of 2 CPUs (its start-up is inside the wall time),

and decodes the same clip files once, in one process, for the decode-only rate. Reports
clips/hour, frames/s, the ratio to decode-only, and the speed-up over ``local``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DECODE = r"""
import json, sys, time
from skytrace.io.video import iter_frames
t = time.perf_counter()
n = sum(sum(1 for _ in iter_frames(p, "gray")) for p in sys.argv[1:])
print(json.dumps({"frames": n, "seconds": time.perf_counter() - t}))
"""


def skytrace(*args: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "skytrace.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, check=True)


def build_corpus(workdir: Path, clips: int, seconds: float) -> Path:
    from skytrace.eval.synth import SceneConfig, render

    videos = workdir / f"videos_{seconds:g}s"  # shared by runs with more or fewer clips
    videos.mkdir(parents=True, exist_ok=True)
    drones = ("dji-mavic-3", "dji-air-3", "dji-mini-2", "dji-phantom-4")
    for i in range(clips):
        path = videos / f"corpus_{i:03d}.mp4"
        if not path.exists():
            print(f"rendering {path.name}", flush=True)
            cfg = SceneConfig(
                drone=drones[i % len(drones)],
                duration_s=seconds,
                min_range_m=10.0,
                max_range_m=40.0,
                seed=100 + i,
            )
            render(path, cfg)
    dataset = workdir / f"acquired_{clips}x{seconds:g}s"
    if not (dataset / "catalog.sqlite").exists():
        print("acquiring (score, decide, cut)", flush=True)
        skytrace("acquire", "--folder", str(videos), "--out", str(dataset), "-q")
    return dataset


def cut_clips(dataset: Path) -> list[Path]:
    from skytrace.acquisition.catalog import Catalog

    with Catalog(dataset / "catalog.sqlite") as cat:
        return [dataset / "clips" / Path(c.path or "").name for c in cat.clips(state="cut")]


def run_executor(template: Path, workdir: Path, executor: str, workers: int) -> dict[str, float]:
    ds = workdir / f"run_{executor}_{workers}"
    shutil.rmtree(ds, ignore_errors=True)
    shutil.copytree(template, ds)
    t = time.perf_counter()
    out = skytrace("run", str(ds), "--executor", executor, "--workers", str(workers), "-q")
    wall = time.perf_counter() - t
    from skytrace.io.tables import open_dataset

    read = open_dataset(ds, verify=True)
    frames = read.frames.num_rows
    clips = read.clips.num_rows
    del out
    return {
        "executor": executor,
        "workers": workers,
        "clips": clips,
        "frames": frames,
        "wall_s": wall,
        "frames_per_s": frames / wall,
        "clips_per_hour": 3600 * clips / wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--clips", type=int, default=24, help="videos (acquisition may reject some)")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "skytrace-bench")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray executor")
    args = ap.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    template = build_corpus(args.workdir, args.clips, args.seconds)
    files = cut_clips(template)
    print(f"{len(files)} cut clips from {args.clips} videos; {os.cpu_count()} cores", flush=True)
    dec = json.loads(
        subprocess.run(
            [sys.executable, "-c", DECODE, *map(str, files)],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    decode_fps = dec["frames"] / dec["seconds"]
    runs = [("local", 1), ("process", 1), ("process", 2)] + ([] if args.no_ray else [("ray", 2)])
    rows = []
    for executor, workers in runs:
        print(f"labelling with {executor} x{workers}", flush=True)
        rows.append(run_executor(template, args.workdir, executor, workers))
    base = rows[0]["frames_per_s"]
    one_worker = rows[1]["frames_per_s"]
    print(f"\ndecode-only: {decode_fps:.0f} frames/s ({dec['frames']} frames, one process)")
    print(
        f"{'executor':<12}{'clips':>6}{'frames':>8}{'wall s':>9}{'clips/h':>9}{'frames/s':>10}"
        f"{'/decode':>9}{'vs local':>10}{'vs 1 worker':>12}"
    )
    for r in rows:
        r["ratio_to_decode"] = r["frames_per_s"] / decode_fps
        r["speedup_vs_local"] = r["frames_per_s"] / base
        r["speedup_vs_one_worker"] = r["frames_per_s"] / one_worker
        name = f"{r['executor']} x{r['workers']}"
        print(
            f"{name:<12}{r['clips']:>6}{r['frames']:>8}{r['wall_s']:>9.1f}"
            f"{r['clips_per_hour']:>9.0f}{r['frames_per_s']:>10.1f}{r['ratio_to_decode']:>9.3f}"
            f"{r['speedup_vs_local']:>9.2f}x{r['speedup_vs_one_worker']:>11.2f}x"
        )
    if args.json:
        args.json.write_text(
            json.dumps({"decode": dec | {"frames_per_s": decode_fps}, "runs": rows}, indent=2)
        )


if __name__ == "__main__":
    main()
