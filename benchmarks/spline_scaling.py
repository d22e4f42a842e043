"""Time and memory of the B-spline smoother against the length of one unbroken track.

    python benchmarks/spline_scaling.py [--minutes 1 5 10 30] [--fps 30]

Each length runs in a fresh process (so peak memory is its own): a random-walk track of
that many frames with no gap, smoothed as `label` smooths centres and sizes. Both must
grow linearly; the dense basis this replaced took 5.3 s and 0.7 GB for 5 minutes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, sys, time
import numpy as np
from skytrace.labelling.spline import SplineConfig, smooth_track
n = int(sys.argv[1])
values = np.random.default_rng(0).normal(size=(n, 4)).cumsum(axis=0)
frames, valid = np.arange(n), np.ones(n, bool)
smooth_track(frames[:100], values[:100], valid[:100], SplineConfig())  # imports, warm-up
t = time.perf_counter()
smooth_track(frames, values, valid, SplineConfig())
dt = time.perf_counter() - t
hwm = next(l for l in open("/proc/self/status") if l.startswith("VmHWM:")).split()[1]
print(json.dumps({"frames": n, "seconds": dt, "peak_rss_mb": int(hwm) / 1024}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--minutes", type=float, nargs="+", default=[1.0, 5.0, 10.0, 30.0])
    ap.add_argument("--fps", type=float, default=30.0)
    args = ap.parse_args()
    for minutes in args.minutes:
        n = int(minutes * 60 * args.fps)
        out = subprocess.run(
            [sys.executable, "-c", CHILD, str(n)], capture_output=True, text=True, check=True
        )
        row = json.loads(out.stdout.strip().splitlines()[-1])
        print(
            f"{minutes:5.1f} min ({n:6d} frames): {row['seconds'] * 1e3:8.1f} ms, "
            f"peak RSS {row['peak_rss_mb']:.0f} MB",
            flush=True,
        )


if __name__ == "__main__":
    main()
