"""Exports of a labelled dataset for detector and tracker training: YOLO, COCO, MOT.

Boxes are the dataset's smoothed boxes (``x0, y0, x1, y1`` of the ``frames`` table; the
fused box as the experts gave it with ``box="raw"``), in pixels, clipped to the image;
frames are decoded from the clip videos and written as JPEG. Train and validation are
split by source video, never by frame: every clip of a video lands on one side, so
near-identical neighbouring frames cannot leak from train into val. A video's side
depends only on a hash of its ``source_key``, so it stays put as the corpus grows.

- ``yolo``: ``images/{train,val}/*.jpg``, ``labels/{train,val}/*.txt`` (``class cx cy w h``,
  normalised) and ``data.yaml`` (Ultralytics layout).
- ``coco``: ``images/{train,val}/*.jpg`` and ``annotations/instances_{train,val}.json``
  (``bbox`` = ``[x, y, w, h]`` pixels; each annotation also keeps ``score`` and ``support``).
- ``mot``: ``{train,val}/<clip>/img1/000001.jpg``, ``gt/gt.txt`` (MOT17: ``frame, id, x, y,
  w, h, 1, class, 1``), ``seqinfo.ini``, and ``seqmaps/{train,val}.txt`` for TrackEval.
"""

from __future__ import annotations

import configparser
import hashlib
import io
import json
import os
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from skytrace.io.files import atomic_path, write_json
from skytrace.types import SkytraceError

Format = Literal["yolo", "coco", "mot"]
FORMATS: tuple[str, ...] = ("yolo", "coco", "mot")
SPLITS = ("train", "val")


@dataclass(frozen=True, kw_only=True)
class ExportConfig:
    val_fraction: float = 0.2  # share of source videos (not frames) in the validation split
    categories: tuple[str, ...] | None = None  # clip categories kept (None: all)
    min_support: int = 2  # experts behind a box
    min_confidence: float = 0.0
    every: int = 1  # every N-th frame (MOT: the sequence's frame rate drops N times)
    box: Literal["smoothed", "raw"] = "smoothed"
    label_by: Literal["category", "class"] = "category"  # what a box's class is
    jpeg_quality: int = 95

    def __post_init__(self) -> None:
        if not 0.0 <= self.val_fraction < 1.0:
            raise SkytraceError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.every < 1:
            raise SkytraceError(f"--every must be at least 1, got {self.every}")
        if self.box not in ("smoothed", "raw"):
            raise SkytraceError(f"--box must be smoothed | raw, got {self.box!r}")
        if self.label_by not in ("category", "class"):
            raise SkytraceError(f"--label-by must be category | class, got {self.label_by!r}")


@dataclass(frozen=True)
class ExportReport:
    format: str
    out: Path
    clips: dict[str, int]  # per split
    images: dict[str, int]
    boxes: dict[str, int]
    names: tuple[str, ...]  # class names, in class-id order
    skipped: dict[str, int] = field(default_factory=dict)  # clips left out, by reason


def check_format(fmt: str) -> str:
    if fmt not in FORMATS:
        raise SkytraceError(f"unknown export format {fmt!r}; choose {' | '.join(FORMATS)}")
    return fmt


def _video_hash(source_key: str) -> float:
    """A source video's place in [0, 1), from a hash of its key alone."""
    return int.from_bytes(hashlib.sha256(source_key.encode()).digest()[:8], "big") / 2.0**64


def split_of(source_key: str, val_fraction: float) -> str:
    """``train`` or ``val`` for a source video, from a hash of its key alone."""
    return "val" if _video_hash(source_key) < val_fraction else "train"


def export_dataset(
    root: str | os.PathLike[str],
    fmt: str,
    out: str | os.PathLike[str],
    cfg: ExportConfig = ExportConfig(),
    *,
    progress: Callable[[int, int], None] | None = None,
) -> ExportReport:
    """Write the dataset at ``root`` in format ``fmt`` (yolo | coco | mot) into ``out``."""
    from skytrace.io.tables import read_clips

    check_format(fmt)
    base, dest = Path(root), Path(out)
    clips = read_clips(base).to_pylist()
    if not clips:
        raise SkytraceError(f"{base}: no labelled clip to export; run 'skytrace run {base}'")
    wanted = lambda c: cfg.categories is None or c["category"] in cfg.categories  # noqa: E731
    kept = [c for c in clips if wanted(c)]
    skipped = dict(Counter(f"category {c['category']}" for c in clips if not wanted(c)))
    if not kept:
        found = sorted({c["category"] for c in clips})
        raise SkytraceError(
            f"no clip has category {', '.join(cfg.categories or ())}; the dataset has "
            f"{', '.join(found)}"
        )
    names = tuple(sorted({str(c[cfg.label_by]) for c in kept}))
    splits = _assign_splits(kept, cfg.val_fraction)
    writer = _WRITERS[fmt](dest, names, cfg)
    counts = {k: dict.fromkeys(SPLITS, 0) for k in ("clips", "images", "boxes")}
    for n, clip in enumerate(kept, start=1):
        split = splits[clip["clip_id"]]
        rows = _frame_columns(base, clip["clip_id"])
        images, nboxes = writer.clip(base, clip, rows, split, names.index(str(clip[cfg.label_by])))
        counts["clips"][split] += 1
        counts["images"][split] += images
        counts["boxes"][split] += nboxes
        if progress is not None:
            progress(n, len(kept))
    writer.finish()
    return ExportReport(
        fmt, dest, counts["clips"], counts["images"], counts["boxes"], names, skipped
    )


def _assign_splits(clips: Sequence[dict[str, Any]], val_fraction: float) -> dict[int, str]:
    keys = sorted({c["source_key"] for c in clips})
    side = {k: split_of(k, val_fraction) for k in keys}
    if val_fraction > 0 and len(keys) >= 2 and "val" not in side.values():
        # Too few videos for the hash to pick one: the lowest hash goes to val.
        side[min(keys, key=_video_hash)] = "val"
    if len(keys) >= 2 and "train" not in side.values():
        # ... or to leave one for training (two videos at 0.4 both land in val 16 % of the
        # time): the highest hash trains.
        side[max(keys, key=_video_hash)] = "train"
    return {c["clip_id"]: side[c["source_key"]] for c in clips}


_FRAME_COLUMNS = ["frame", "support", "confidence", "x0", "y0", "x1", "y1"]
_FRAME_COLUMNS += ["raw_x0", "raw_y0", "raw_x1", "raw_y1"]


def _frame_columns(root: Path, clip_id: int) -> dict[str, np.ndarray]:
    """The columns an export needs of one clip's frames (read a clip at a time)."""
    from skytrace.io.tables import clip_frames

    part = clip_frames(root, clip_id, _FRAME_COLUMNS)
    return {
        c: part.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in _FRAME_COLUMNS
    }


def selected_boxes(
    rows: dict[str, np.ndarray], width: int, height: int, cfg: ExportConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Frames exported and their boxes: (frame, xyxy (N, 4) pixels clipped to the image,
    confidence, support) for frames passing the stride and the filters. Frames with no
    box (or a box filtered out) are not returned."""
    prefix = "raw_" if cfg.box == "raw" else ""
    xyxy = np.column_stack([rows[prefix + k] for k in ("x0", "y0", "x1", "y1")])
    xyxy = np.clip(xyxy, 0.0, [width, height, width, height])
    frame = rows["frame"].astype(np.int64)
    with np.errstate(invalid="ignore"):
        ok = (
            np.isfinite(xyxy).all(axis=1)
            & (xyxy[:, 2] - xyxy[:, 0] >= 1.0)
            & (xyxy[:, 3] - xyxy[:, 1] >= 1.0)
            & (rows["support"] >= cfg.min_support)
            & (np.nan_to_num(rows["confidence"], nan=-1.0) >= cfg.min_confidence)
            & (frame % cfg.every == 0)
        )
    return frame[ok], xyxy[ok], rows["confidence"][ok], rows["support"][ok].astype(np.int64)


def _decoded(path: Path, wanted: set[int]) -> Any:
    """(frame index, RGB image) for the wanted frames of a clip, in order."""
    from skytrace.io.video import iter_frames

    if not wanted:
        return
    last = max(wanted)
    for f in iter_frames(path, "rgb24"):
        if f.index in wanted:
            yield f.index, f.image
        if f.index >= last:
            return


def _write_jpeg(path: Path, rgb: np.ndarray, quality: int) -> None:
    import cv2

    ok, data = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise SkytraceError(f"{path}: JPEG encoding failed")
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.tobytes())


def _stem(clip: dict[str, Any]) -> str:
    return Path(clip["clip_file"]).stem


class _YoloWriter:
    def __init__(self, out: Path, names: tuple[str, ...], cfg: ExportConfig) -> None:
        self.out, self.names, self.cfg = out, names, cfg

    def clip(
        self, root: Path, clip: dict[str, Any], rows: dict[str, np.ndarray], split: str, cls: int
    ) -> tuple[int, int]:
        w, h = int(clip["width"]), int(clip["height"])
        frame, xyxy, _, _ = selected_boxes(rows, w, h, self.cfg)
        by_frame = {int(f): b for f, b in zip(frame, xyxy, strict=True)}
        for index, image in _decoded(root / clip["clip_file"], set(by_frame)):
            name = f"{_stem(clip)}_{index:06d}"
            _write_jpeg(self.out / "images" / split / f"{name}.jpg", image, self.cfg.jpeg_quality)
            x0, y0, x1, y1 = by_frame[index]
            line = f"{cls} {(x0 + x1) / 2 / w:.6f} {(y0 + y1) / 2 / h:.6f} "
            line += f"{(x1 - x0) / w:.6f} {(y1 - y0) / h:.6f}\n"
            with atomic_path(self.out / "labels" / split / f"{name}.txt") as tmp:
                tmp.write_text(line)
        return len(by_frame), len(by_frame)

    def finish(self) -> None:
        lines = [f"path: {self.out.resolve()}", "train: images/train", "val: images/val", "names:"]
        lines += [f"  {i}: {json.dumps(n)}" for i, n in enumerate(self.names)]
        with atomic_path(self.out / "data.yaml") as tmp:
            tmp.write_text("\n".join(lines) + "\n")


class _CocoWriter:
    def __init__(self, out: Path, names: tuple[str, ...], cfg: ExportConfig) -> None:
        self.out, self.names, self.cfg = out, names, cfg
        self.docs: dict[str, dict[str, list[Any]]] = {
            s: {"images": [], "annotations": []} for s in SPLITS
        }
        self.next_image = self.next_box = 1

    def clip(
        self, root: Path, clip: dict[str, Any], rows: dict[str, np.ndarray], split: str, cls: int
    ) -> tuple[int, int]:
        w, h = int(clip["width"]), int(clip["height"])
        frame, xyxy, conf, support = selected_boxes(rows, w, h, self.cfg)
        at = {int(f): i for i, f in enumerate(frame)}
        doc = self.docs[split]
        for index, image in _decoded(root / clip["clip_file"], set(at)):
            name = f"{split}/{_stem(clip)}_{index:06d}.jpg"
            _write_jpeg(self.out / "images" / name, image, self.cfg.jpeg_quality)
            i = at[index]
            x0, y0, x1, y1 = (float(v) for v in xyxy[i])
            doc["images"].append(
                {
                    "id": self.next_image,
                    "file_name": name,
                    "width": w,
                    "height": h,
                    "clip_id": clip["clip_id"],
                    "video_id": clip["video_id"],
                    "frame_index": index,
                }
            )
            doc["annotations"].append(
                {
                    "id": self.next_box,
                    "image_id": self.next_image,
                    "category_id": cls + 1,
                    "bbox": [x0, y0, x1 - x0, y1 - y0],
                    "area": (x1 - x0) * (y1 - y0),
                    "iscrowd": 0,
                    "score": float(conf[i]),
                    "support": int(support[i]),
                }
            )
            self.next_image += 1
            self.next_box += 1
        return len(at), len(at)

    def finish(self) -> None:
        cats = [{"id": i + 1, "name": n, "supercategory": "uav"} for i, n in enumerate(self.names)]
        for split, doc in self.docs.items():
            write_json(
                self.out / "annotations" / f"instances_{split}.json",
                {
                    "info": {"description": "skytrace pseudo-labels", "version": "1"},
                    "images": doc["images"],
                    "annotations": doc["annotations"],
                    "categories": cats,
                },
            )


class _MotWriter:
    def __init__(self, out: Path, names: tuple[str, ...], cfg: ExportConfig) -> None:
        self.out, self.names, self.cfg = out, names, cfg
        self.seqs: dict[str, list[str]] = {s: [] for s in SPLITS}

    def clip(
        self, root: Path, clip: dict[str, Any], rows: dict[str, np.ndarray], split: str, cls: int
    ) -> tuple[int, int]:
        w, h = int(clip["width"]), int(clip["height"])
        frame, xyxy, _, _ = selected_boxes(rows, w, h, self.cfg)
        seq = self.out / split / _stem(clip)
        every = self.cfg.every
        # A sequence has every (strided) frame, with or without a box; MOT frames count from 1.
        wanted = {int(f) for f in rows["frame"].astype(np.int64) if f % every == 0}
        images = 0
        for index, image in _decoded(root / clip["clip_file"], wanted):
            _write_jpeg(
                seq / "img1" / f"{index // every + 1:06d}.jpg", image, self.cfg.jpeg_quality
            )
            images += 1
        text = io.StringIO()
        for f, (x0, y0, x1, y1) in zip(frame, xyxy, strict=True):
            text.write(
                f"{f // every + 1},1,{x0:.3f},{y0:.3f},{x1 - x0:.3f},{y1 - y0:.3f},1,{cls + 1},1\n"
            )
        with atomic_path(seq / "gt" / "gt.txt") as tmp:
            tmp.write_text(text.getvalue())
        info = configparser.ConfigParser()
        info.optionxform = str  # type: ignore[assignment,method-assign]  # keys are case-sensitive
        info["Sequence"] = {
            "name": seq.name,
            "imDir": "img1",
            "frameRate": f"{float(clip['fps']) / every:g}",
            "seqLength": str(images),
            "imWidth": str(w),
            "imHeight": str(h),
            "imExt": ".jpg",
        }
        with atomic_path(seq / "seqinfo.ini") as tmp, tmp.open("w") as fh:
            info.write(fh, space_around_delimiters=False)
        self.seqs[split].append(seq.name)
        return images, len(frame)

    def finish(self) -> None:
        for split, seqs in self.seqs.items():
            with atomic_path(self.out / "seqmaps" / f"{split}.txt") as tmp:
                tmp.write_text("\n".join(["name", *seqs]) + "\n")
        with atomic_path(self.out / "classes.txt") as tmp:
            tmp.write_text("".join(f"{i + 1} {n}\n" for i, n in enumerate(self.names)))


_WRITERS: dict[str, Callable[[Path, tuple[str, ...], ExportConfig], Any]] = {
    "yolo": _YoloWriter,
    "coco": _CocoWriter,
    "mot": _MotWriter,
}
