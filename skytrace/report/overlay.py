"""The labels drawn on their video: what a person checks first (``skytrace overlay``).

Each expert's raw boxes in its own colour, the fused box with its support, the smoothed
box and the last 1.5 s of its centre as a trail, the clip's category and class with
their confidences, and the depth with its 1-σ, on every frame; encoded as H.264 (4:2:0,
faststart) so browsers play it. Frames stream: decoded, drawn, encoded, dropped.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from skytrace.types import SkytraceError

# RGB. The built-in experts keep these everywhere (overlay, report legend); others get
# a colour of the palette by a hash of their name.
EXPERT_COLOURS = {
    "motion": (255, 140, 0),
    "sky-contrast": (0, 200, 255),
    "tracker": (230, 60, 230),
}
_PALETTE = ((255, 215, 0), (120, 220, 80), (255, 99, 71), (100, 149, 237), (210, 180, 140))
FUSED = (255, 255, 255)
SMOOTHED = (60, 255, 60)
TRAIL = (255, 240, 90)
TRAIL_S = 1.5


def expert_colour(name: str) -> tuple[int, int, int]:
    if name in EXPERT_COLOURS:
        return EXPERT_COLOURS[name]
    return _PALETTE[sum(name.encode()) % len(_PALETTE)]


def hex_colour(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


@dataclass(frozen=True)
class OverlayData:
    """What the overlay draws, per frame of the clip (pixels, metres).

    ``frames`` maps column name → (T,) array of the trajectory table (``frame, x0…y1,
    raw_x0…raw_y1, support, u, v, Z, sigma_Z, measured``); ``experts`` is (frame, expert,
    x0, y0, x1, y1) rows; ``caption`` the clip's label line.
    """

    frames: dict[str, np.ndarray]
    expert_frame: np.ndarray
    expert_name: np.ndarray
    expert_xyxy: np.ndarray
    caption: str
    experts_in_use: tuple[str, ...]

    @property
    def k(self) -> int:
        return max(len(self.experts_in_use), 1)


def caption_of(label: dict[str, Any]) -> str:
    """``drone 0.88 | dji-mavic-3 0.76 (classifier)`` from label.json or a clips row."""
    category = label.get("category", "uncertain")
    cconf = label.get("category_confidence") or 0.0
    cls = label.get("class", "generic")
    conf = label.get("class_confidence") or 0.0
    source = label.get("class_source", "")
    return f"{category} {cconf:.2f} | {cls} {conf:.2f}" + (f" ({source})" if source else "")


def load_labels(labels_dir: str | os.PathLike[str]) -> OverlayData:
    """Read ``skytrace label``'s outputs in ``labels_dir`` for :func:`write_overlay`."""
    import pyarrow.parquet as pq

    base = Path(labels_dir)
    trajectory, doc_path = base / "trajectory.parquet", base / "label.json"
    if not trajectory.exists() or not doc_path.exists():
        raise SkytraceError(
            f"{base}: no trajectory.parquet and label.json here; give the folder "
            "'skytrace label --out' wrote"
        )
    table = pq.read_table(trajectory)
    frames = {c: table[c].to_numpy(zero_copy_only=False) for c in table.column_names}
    doc = json.loads(doc_path.read_text())
    experts_path = base / "experts.parquet"
    names = tuple(doc.get("parameters", {}).get("experts", ()))
    if experts_path.exists():
        e = pq.read_table(experts_path)
        ef = e["frame"].to_numpy()
        en = np.asarray(e["expert"].to_pylist(), dtype=object)
        exyxy = np.column_stack([e[c].to_numpy() for c in ("x0", "y0", "x1", "y1")])
    else:
        ef, en, exyxy = np.zeros(0, np.int64), np.zeros(0, object), np.zeros((0, 4))
    return OverlayData(_float_columns(frames), ef, en, exyxy, caption_of(doc), names)


def from_dataset(frames: Any, clip: dict[str, Any]) -> OverlayData:
    """The same from one clip's rows of the dataset's ``frames`` table and its clips row."""
    cols = [c for c in frames.column_names if c not in ("expert_boxes", "covariance")]
    data = {c: frames[c].to_numpy(zero_copy_only=False) for c in cols}
    lists = frames["expert_boxes"]
    counts = np.asarray(lists.combine_chunks().value_lengths().fill_null(0))
    flat = lists.combine_chunks().flatten()
    ef = np.repeat(data["frame"].astype(np.int64), counts)
    en = np.asarray(flat.field("expert").to_pylist(), dtype=object)
    exyxy = np.column_stack(
        [flat.field(c).to_numpy(zero_copy_only=False) for c in ("x0", "y0", "x1", "y1")]
    ).reshape(-1, 4)
    params = json.loads(clip.get("parameters") or "{}")
    return OverlayData(
        _float_columns(data), ef, en, exyxy, caption_of(clip), tuple(params.get("experts", ()))
    )


def _float_columns(cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = {}
    for k, v in cols.items():
        arr = np.asarray(v)
        if arr.dtype == object:  # nullable columns come back as objects with None
            arr = np.array([np.nan if x is None else x for x in arr], dtype=np.float64)
        out[k] = arr
    return out


def write_overlay(
    video: str | os.PathLike[str],
    data: OverlayData,
    out: str | os.PathLike[str],
    *,
    max_height: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Draw ``data`` on ``video`` into ``out`` (H.264 mp4); ``max_height`` scales it down."""
    from skytrace.io.files import VideoWriter
    from skytrace.io.video import iter_frames, probe

    info = probe(video)
    scale = 1.0
    if max_height and info.height > max_height:
        scale = max_height / info.height
    width = int(round(info.width * scale / 2)) * 2  # H.264 4:2:0 wants even sides
    height = int(round(info.height * scale / 2)) * 2
    by_frame = {int(f): i for i, f in enumerate(data.frames["frame"])}
    order = np.argsort(data.expert_frame, kind="stable")
    ef = data.expert_frame[order]
    painter = _Painter(data, scale, height)
    with VideoWriter(out, width, height, info.fps or 30.0, preset="veryfast", crf=26) as writer:
        for n, frame in enumerate(iter_frames(video, "rgb24"), start=1):
            image = np.ascontiguousarray(frame.image)
            if image.shape[:2] != (height, width):  # scaled down, or odd sides made even
                import cv2

                image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
            lo, hi = (
                np.searchsorted(ef, frame.index, "left"),
                np.searchsorted(ef, frame.index, "right"),
            )
            painter.draw(image, by_frame.get(frame.index), order[lo:hi])
            writer.write(image)
            if progress is not None:
                progress(n, info.frame_count)
    return Path(out)


class _Painter:
    """Draws one frame's labels (state: the scale and the line widths of this video)."""

    def __init__(self, data: OverlayData, scale: float, height: int) -> None:
        self.d, self.s = data, scale
        self.thick = max(1, round(height / 400))
        self.font = 0.5 * max(height / 360, 0.6)

    def _pt(self, x: float, y: float) -> tuple[int, int]:
        return int(round(x * self.s)), int(round(y * self.s))

    def _text(self, image: np.ndarray, text: str, org: tuple[int, int], colour: Any) -> int:
        """``text`` on a dark band at ``org`` (its baseline's left end); returns its width."""
        import cv2

        font = cv2.FONT_HERSHEY_SIMPLEX
        (w, h), base = cv2.getTextSize(text, font, self.font, self.thick)
        x, y = org
        x0, y0 = max(x - 3, 0), max(y - h - 3, 0)
        x1, y1 = min(x + w + 3, image.shape[1]), min(y + base + 1, image.shape[0])
        if x1 > x0 and y1 > y0:
            band = image[y0:y1, x0:x1]
            band[:] = (band * 0.35).astype(np.uint8)  # darken, so any colour reads on any sky
        cv2.putText(image, text, org, font, self.font, colour, self.thick, cv2.LINE_AA)
        return w

    def draw(self, image: np.ndarray, row: int | None, expert_rows: np.ndarray) -> None:
        import cv2

        d, f = self.d, self.d.frames
        for i in expert_rows:
            x0, y0, x1, y1 = d.expert_xyxy[i]
            colour = expert_colour(str(d.expert_name[i]))
            cv2.rectangle(image, self._pt(x0, y0), self._pt(x1, y1), colour, self.thick)
        line = 22 * self.font / 0.5
        self._text(image, d.caption, (8, int(line)), (255, 255, 255))
        if row is not None:
            t = f["time_s"][row]
            recent = (f["time_s"] > t - TRAIL_S) & (f["time_s"] <= t) & np.isfinite(f["u"])
            pts = np.column_stack([f["u"][recent], f["v"][recent]]) * self.s
            if len(pts) >= 2:
                cv2.polylines(
                    image, [pts.astype(np.int32).reshape(-1, 1, 2)], False, TRAIL, self.thick
                )
            if np.isfinite(f["raw_x0"][row]):
                x0, y0, x1, y1 = (f[c][row] for c in ("raw_x0", "raw_y0", "raw_x1", "raw_y1"))
                cv2.rectangle(image, self._pt(x0, y0), self._pt(x1, y1), FUSED, self.thick + 1)
                label = f"{int(f['support'][row])}/{d.k}"
                self._text(image, label, self._pt(x1 + 4 / self.s, y0), FUSED)
            if np.isfinite(f["x0"][row]):
                x0, y0, x1, y1 = (f[c][row] for c in ("x0", "y0", "x1", "y1"))
                cv2.rectangle(image, self._pt(x0, y0), self._pt(x1, y1), SMOOTHED, 1)
            z, sz = f["Z"][row], f["sigma_Z"][row]
            if np.isfinite(z):
                kind = "" if bool(f["measured"][row]) else " (predicted)"
                depth = f"Z {z:.1f} +/- {sz:.1f} m{kind}"
            else:
                depth = "no box"
            self._text(image, depth, (8, int(2 * line)), (255, 255, 255))
        x = 8
        y = image.shape[0] - 8
        for name in d.experts_in_use:
            x += self._text(image, name, (x, y), expert_colour(name)) + 14
        self._text(image, "fused (support)", (x, y), FUSED)
