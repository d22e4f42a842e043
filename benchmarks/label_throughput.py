"""End-to-end `label` frames/s against decode-only frames/s, and peak memory vs clip length.

    python benchmarks/label_throughput.py [--seconds 60 300] [--workdir DIR] [--loop 5]

Renders 1280x720 Mavic 3 clips of the given lengths (cached in the work
folder), then for each runs, in a fresh process, (a) decode-only and (b)
the full `label` pipeline with and without the crop classifier, (c) the same without
decoding ahead in a thread, (d) with every expert in the labelling process (no expert
processes), and (e) with the motion expert's future cut on (it answers 15 frames late, so
the driver holds 15 more frames), and reports frames/s, their ratio and the peak resident memory of each run:
VmHWM for decoding, and for labelling the peak of the labelling process and its expert
processes together (sampled at 20 Hz). A longer render differs from a short one in what it
shows too (a longer gap without the drone fills the backfill window), so ``--loop`` also
labels the first clip played over and over: the same frames, only longer. With
``--stages`` it also says where the time goes: milliseconds a frame on one thread
(OpenCV's too) for decoding, for each expert that runs on its own (needing no consensus),
and for the rest of a one-thread `label` (tracker, fusion, crops, refinement).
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
from skytrace.io.video import iter_frames
t = time.perf_counter()
if mode == "decode":
    n = sum(1 for _ in iter_frames(path, "gray"))
elif mode == "stages":
    import cv2
    from skytrace.experts import DEFAULT_EXPERTS
    from skytrace.experts.base import NoConsensus, build_experts
    from skytrace.run.heap import reuse_freed_memory
    from skytrace.run.label import LabelConfig, label_video
    cv2.setNumThreads(1)
    reuse_freed_memory()  # as label_video does, so temporaries cost what they cost there
    t = time.perf_counter()
    n = sum(1 for _ in iter_frames(path, "gray"))
    ms = {"decode": (time.perf_counter() - t) / n * 1e3}
    for expert in build_experts(DEFAULT_EXPERTS):
        if getattr(expert, "runs_ahead", False):  # needs no consensus: timed on its own
            t = time.perf_counter()
            for _ in expert.detect(iter_frames(path, "gray"), NoConsensus()):
                pass
            ms[expert.name] = (time.perf_counter() - t) / n * 1e3 - ms["decode"]
    cfg = LabelConfig(drone_class="dji-mavic-3", prefetch_frames=0, expert_threads=1)
    t = time.perf_counter()
    label_video(path, cfg)
    whole = (time.perf_counter() - t) / n * 1e3
    ms["the rest"] = whole - sum(ms.values())
    ms["label on one thread"] = whole
    print(json.dumps(ms))
    sys.exit()
else:
    import os, threading
    from skytrace.labelling.classify import ClassifyConfig
    from skytrace.run.label import LabelConfig, label_video

    def tree_rss_kb(pid):  # resident kB of a process and its descendants (expert processes)
        try:
            kb = int(next(l for l in open(f"/proc/{pid}/status") if l.startswith("VmRSS:")).split()[1])
            kids = set()
            for task in os.listdir(f"/proc/{pid}/task"):
                kids.update(int(c) for c in open(f"/proc/{pid}/task/{task}/children").read().split())
        except (OSError, StopIteration, ValueError):
            return 0
        return kb + sum(tree_rss_kb(k) for k in kids)

    peak, done = [0], threading.Event()

    def sample():
        while not done.wait(0.05):
            peak[0] = max(peak[0], tree_rss_kb(os.getpid()))

    threading.Thread(target=sample, daemon=True).start()
    classify = ClassifyConfig(classifier=None) if mode == "label-no-classifier" else ClassifyConfig()
    changed = {
        "label-serial": dict(prefetch_frames=0),
        "label-one-process": dict(expert_processes=0),
        "label-future-cut": dict(expert_options=(("motion", (("cut_to_future", True),)),)),
    }
    cfg = LabelConfig(drone_class="dji-mavic-3", classify=classify, **changed.get(mode, {}))
    t = time.perf_counter()
    n = label_video(path, cfg).frames
    done.set()
dt = time.perf_counter() - t
# VmHWM, not ru_maxrss: exec keeps the parent's high-water mark in ru_maxrss, and the
# parent may just have rendered a long clip.
hwm = next(l for l in open("/proc/self/status") if l.startswith("VmHWM:")).split()[1]
row = {"frames": n, "seconds": dt, "fps": n / dt, "peak_rss_mb": int(hwm) / 1024}
if mode != "decode":  # this process and its expert processes together, sampled at 20 Hz
    row["peak_tree_rss_mb"] = max(peak[0], int(hwm)) / 1024
print(json.dumps(row))
"""


def measure(mode: str, path: Path) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, mode, str(path)], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def looped(src: Path, times: int, dst: Path) -> None:
    """``src`` played ``times`` times over, into ``dst``: its packets copied with shifted
    timestamps, so every pass decodes to the same frames (no re-encoding). A clip this long
    with nothing new in it shows what length alone costs in memory."""
    import av

    tmp = dst.with_suffix(".part.mp4")
    with av.open(str(src)) as inp, av.open(str(tmp), "w", format="mp4") as out:
        for key, value in inp.metadata.items():
            out.metadata[key] = value  # the intrinsics the renderer wrote
        s_in = inp.streams.video[0]
        s_out = out.add_stream_from_template(s_in)
        span = 0
        for k in range(times):
            inp.seek(0)
            end = 0
            for packet in inp.demux(s_in):
                if packet.dts is None:  # the demuxer's flush packet
                    continue
                end = max(end, packet.pts + (packet.duration or 0))
                packet.pts += k * span
                packet.dts += k * span
                packet.stream = s_out
                out.mux(packet)
            span = span or end
    tmp.replace(dst)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, nargs="+", default=[60.0, 300.0])
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "skytrace-bench")
    ap.add_argument("--json", type=Path)
    ap.add_argument(
        "--stages", action="store_true", help="also time decoding and each expert on one thread"
    )
    ap.add_argument(
        "--loop",
        type=int,
        default=5,
        metavar="N",
        help="also label the first clip played N times over (the same frames: what length "
        "alone costs in memory); 0: off",
    )
    args = ap.parse_args()
    import skytrace
    from skytrace.eval.synth import SceneConfig, render

    # Bytecode first, as an installed package has it: where none is written
    # (PYTHONDONTWRITEBYTECODE, as on the machine these numbers come from) every expert
    # process compiled skytrace's modules from source while the clip started, and the
    # labelling stack took 0.48 s to import against 0.38 s from bytecode.
    subprocess.run(
        [sys.executable, "-m", "compileall", "-q", str(Path(skytrace.__file__).parent)],
        check=True,
    )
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
        one = measure("label-one-process", clip)
        cut = measure("label-future-cut", clip)
        stages = measure("stages", clip) if args.stages else None
        rows.append(
            {
                "clip_s": seconds,
                "stages_ms_per_frame": stages,
                "decode": dec,
                "label": lab,
                "label_no_classifier": bare,
                "label_serial": serial,
                "label_one_process": one,
                "label_future_cut": cut,
                "ratio": lab["fps"] / dec["fps"],
            }
        )
        print(
            f"{seconds:6.0f} s clip: decode {dec['fps']:7.1f} fps ({dec['peak_rss_mb']:.0f} MB)  "
            f"label {lab['fps']:6.1f} fps ({lab['peak_tree_rss_mb']:.0f} MB with its expert "
            f"processes), without the classifier {bare['fps']:6.1f} fps "
            f"({bare['peak_tree_rss_mb']:.0f} MB), no decode thread {serial['fps']:6.1f} fps, "
            f"experts in one process {one['fps']:6.1f} fps ({one['peak_tree_rss_mb']:.0f} MB), "
            f"motion with its future cut {cut['fps']:6.1f} fps "
            f"({cut['peak_tree_rss_mb']:.0f} MB)  label/decode {lab['fps'] / dec['fps']:.3f}",
            flush=True,
        )
        if stages:
            print(
                "         one thread, ms a frame: "
                + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()),
                flush=True,
            )
    if args.loop > 1 and rows:
        first = args.workdir / f"mavic3_{int(args.seconds[0])}s.mp4"
        clip = args.workdir / f"mavic3_{int(args.seconds[0])}s_x{args.loop}.mp4"
        if not clip.exists():
            looped(first, args.loop, clip)
        lab = measure("label", clip)
        base = rows[0]["label"]
        rows.append({"clip_s": args.seconds[0] * args.loop, "looped": args.loop, "label": lab})
        print(
            f"{args.seconds[0] * args.loop:6.0f} s: the {args.seconds[0]:.0f} s clip played "
            f"{args.loop} times: label {lab['fps']:6.1f} fps ({lab['peak_tree_rss_mb']:.0f} MB "
            f"with its expert processes, the labelling process alone {lab['peak_rss_mb']:.0f}"
            f" MB), against {base['peak_tree_rss_mb']:.0f} MB ({base['peak_rss_mb']:.0f} MB) "
            "played once",
            flush=True,
        )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
