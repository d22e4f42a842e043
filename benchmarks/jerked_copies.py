"""Copies of Halmstad-layout clips as a jerking camera would film them, labels moved along.

python benchmarks/jerked_copies.py SRC DST [--clips A,B,...] [--static-only RESULTS.json]

Each clip's view jumps 4-14 px (in the frames' pixels) every 6-12 frames, mostly one way
and turning back at 80 px, as a pan-tilt head that follows in jumps or a hand that jerks;
the hand-drawn boxes move with the content, so ``benchmarks/halmstad.py --root DST``
scores the copies as it scores the clips. Draws are seeded by the clip's name (CRC-32), so
a copy is the same on every run. Frames are warped with reflected borders and encoded at
CRF 18.
"""

from __future__ import annotations

import argparse
import csv
import json
import zlib
from pathlib import Path

import numpy as np


def offsets(name: str, frames: int) -> np.ndarray:
    """(frames, 2) the content's move in each frame (pixels), for clip ``name``."""
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    heading = rng.uniform(0, 2 * np.pi)
    at, next_jump, out = np.zeros(2), int(rng.integers(6, 13)), []
    for k in range(frames):
        if k == next_jump:
            angle = heading + rng.normal(0, 0.7)
            step = rng.uniform(4, 14) * np.array([np.cos(angle), np.sin(angle)])
            if np.linalg.norm(at + step) > 80:
                heading += np.pi
                step = -step
            at = at + step
            next_jump = k + int(rng.integers(6, 13))
        out.append(at.copy())
    return np.array(out).reshape(-1, 2)


def jerk_clip(src: Path, dst: Path, name: str) -> None:
    import av
    import cv2

    with av.open(str(src / "videos" / f"{name}.mp4")) as inp:
        stream = inp.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in inp.decode(stream)]
        rate = stream.average_rate
    moves = offsets(name, len(frames))
    with av.open(str(dst / "videos" / f"{name}.mp4"), "w") as out:
        enc = out.add_stream("h264", rate=rate)
        enc.width, enc.height = frames[0].shape[1], frames[0].shape[0]
        enc.pix_fmt, enc.options = "yuv420p", {"crf": "18"}
        for image, (dx, dy) in zip(frames, moves, strict=True):
            m = np.array([[1, 0, dx], [0, 1, dy]], np.float32)
            size = (image.shape[1], image.shape[0])
            moved = np.asarray(
                cv2.warpAffine(image, m, size, borderMode=cv2.BORDER_REFLECT), np.uint8
            )
            for packet in enc.encode(av.VideoFrame.from_ndarray(moved, format="rgb24")):
                out.mux(packet)
        for packet in enc.encode():
            out.mux(packet)
    labels = src / "labels" / f"{name}_LABELS.csv"
    with labels.open() as fh:
        rows = list(csv.DictReader(fh))
    with (dst / "labels" / labels.name).open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            f = int(row["frame"])
            if row.get("x") and f < len(moves):
                row["x"] = f"{float(row['x']) + moves[f][0]:.2f}"
                row["y"] = f"{float(row['y']) + moves[f][1]:.2f}"
            writer.writerow(row)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("src", type=Path, help="a Halmstad-layout folder (clips.csv, videos/, labels/)")
    ap.add_argument("dst", type=Path)
    ap.add_argument("--clips", help="comma-separated clip names [default: all]")
    ap.add_argument(
        "--static-only",
        type=Path,
        help="a benchmarks/halmstad.py --json of SRC: copy only the clips it found static",
    )
    args = ap.parse_args()
    with (args.src / "clips.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    if args.clips:
        wanted = set(args.clips.split(","))
        rows = [r for r in rows if r["clip"] in wanted]
    if args.static_only:
        static = {
            c["clip"]
            for c in json.loads(args.static_only.read_text())["clips"]
            if c["camera_static"]
        }
        rows = [r for r in rows if r["clip"] in static]
    if not rows:
        raise SystemExit(f"{args.src}: no clips to copy")
    (args.dst / "videos").mkdir(parents=True, exist_ok=True)
    (args.dst / "labels").mkdir(exist_ok=True)
    with (args.dst / "clips.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    for k, row in enumerate(rows, 1):
        jerk_clip(args.src, args.dst, row["clip"])
        print(f"[{k}/{len(rows)}] {row['clip']}", flush=True)


if __name__ == "__main__":
    main()
