"""End-to-end `label` frames/s against decode-only frames/s, and peak memory vs clip length.

    python benchmarks/label_throughput.py [--seconds 60 300] [--workdir DIR]

Renders 1280x720 Mavic 3 clips of the given lengths (cached in the work
folder), then for each runs, in a fresh process, (a) decode-only and (b)
the full `label` pipeline with and without the crop classifier, and (c) the same without
decoding ahead in a thread, and reports frames/s, their ratio and the peak
resident memory (VmHWM) of each process.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = r"""
import json, sys, time
mode, path = sys.argv[1], sys.argv[2]
t = time.perf_counter()
if mode == "decode":
    from skytrace.io.video import iter_frames
    n = sum(1 for _ in iter_frames(path, "gray"))
else:
    from skytrace.labelling.classify import ClassifyConfig
    from skytrace.run.label import LabelConfig, label_video
    classify = ClassifyConfig(classifier=None) if mode == "label-no-classifier" else ClassifyConfig()
    serial = dict(prefetch_frames=0) if mode == "label-serial" else {}
    cfg = LabelConfig(drone_class="dji-mavic-3", classify=classify, **serial)
    n = label_video(path, cfg).frames
dt = time.perf_counter() - t
# VmHWM, not ru_maxrss: exec keeps the parent's high-water mark in ru_maxrss, and the
# parent may just have rendered a long clip.
hwm = next(l for l in open("/proc/self/status") if l.startswith("VmHWM:")).split()[1]
print(json.dumps({"frames": n, "seconds": dt, "fps": n / dt, "peak_rss_mb": int(hwm) / 1024}))
"""


def measure(mode: str, path: Path) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, mode, str(path)], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, nargs="+", default=[60.0, 300.0])
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "skytrace-bench")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from skytrace.eval.synth import SceneConfig, render

    args.workdir.mkdir(parents=True, exist_ok=True)
    rows = []
    for seconds in args.seconds:
        clip = args.workdir / f"mavic3_{int(seconds)}s.mp4"
        if not clip.exists():
            print(f"rendering {seconds:.0f} s clip -> {clip}", flush=True)
            render(clip, SceneConfig(duration_s=seconds, seed=3))
        dec, lab = measure("decode", clip), measure("label", clip)
        bare = measure("label-no-classifier", clip)
        serial = measure("label-serial", clip)
        rows.append(
            {
                "clip_s": seconds,
                "decode": dec,
                "label": lab,
                "label_no_classifier": bare,
                "label_serial": serial,
                "ratio": lab["fps"] / dec["fps"],
            }
        )
        print(
            f"{seconds:6.0f} s clip: decode {dec['fps']:7.1f} fps ({dec['peak_rss_mb']:.0f} MB)  "
            f"label {lab['fps']:6.1f} fps ({lab['peak_rss_mb']:.0f} MB), without the classifier "
            f"{bare['fps']:6.1f} fps ({bare['peak_rss_mb']:.0f} MB), no decode thread "
            f"{serial['fps']:6.1f} fps  label/decode {lab['fps'] / dec['fps']:.3f}",
            flush=True,
        )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
