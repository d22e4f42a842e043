"""A YOLO detector as an expert, through Ultralytics (YOLOv8, YOLO11 and later).

Ultralytics is AGPL-3.0, so it is an optional extra (``pip install 'skytrace[yolo]'``),
imported on first use, never at CLI start-up. The weights are the user's: a drone
detector fine-tuned from YOLOv8n is what the paper's Table III calls the lightweight
expert. A weights file must already lie on disk; skytrace checks that before Ultralytics
sees the name, because Ultralytics downloads any ``yolov8n.pt``-like name it does not
find, and it runs with ``YOLO_OFFLINE`` set so that no settings or update check goes out.

Ultralytics returns boxes in the pixels of the image it was given (it letterboxes to
``image_size`` and maps back), so boxes are (x0, y0, x1, y1) frame pixels as they come.
Frames are handed over as BGR, the channel order Ultralytics assumes for numpy arrays.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from skytrace.experts.base import ConsensusFeed
from skytrace.experts.learned import best_boxes, pick_device, rgb
from skytrace.types import AT_LEAST_ONE, Detections, Frame, Rule, SkytraceError, check_fields

_PROBABILITY: Rule = ("in [0, 1]", lambda v: 0.0 <= v <= 1.0)
_IMAGE_SIZE: Rule = ("a multiple of 32, at least 32", lambda v: v >= 32 and v % 32 == 0)


@dataclass(frozen=True, kw_only=True)
class YoloConfig:
    weights: str = ""  # a .pt checkpoint (or an export Ultralytics loads) on disk
    # Class names or ids to keep (empty: every class the model knows).
    classes: tuple[str | int, ...] = ()
    image_size: int = 640  # pixels of the letterboxed input's longer side
    threshold: float = 0.1  # confidence a box needs
    nms_iou: float = 0.5  # Ultralytics' non-maximum suppression
    max_boxes: int = 6  # per frame, best first
    batch_size: int = 8
    device: str = "auto"  # auto | cuda | cuda:1 | mps | cpu
    half: bool = True  # float16 on cuda

    def __post_init__(self) -> None:
        check_fields(
            self,
            threshold=_PROBABILITY,
            nms_iou=_PROBABILITY,
            image_size=_IMAGE_SIZE,
            max_boxes=AT_LEAST_ONE,
            batch_size=AT_LEAST_ONE,
        )


def ultralytics_device(device: str) -> str:
    """Ultralytics' spelling of a torch device: ``cuda`` → ``0``, ``cuda:1`` → ``1``."""
    if device == "cuda":
        return "0"
    return device.removeprefix("cuda:")


@dataclass
class YoloExpert:
    """Ultralytics YOLO on every frame, in batches; boxes of the kept classes only."""

    config: YoloConfig = field(default_factory=YoloConfig)
    name: str = "yolo"
    wants_rgb = True  # YOLO was trained on colour images
    _loaded: Any = field(default=None, init=False, repr=False)

    @property
    def batch_size(self) -> int:
        return self.config.batch_size

    def _load(self) -> Any:
        if self._loaded is not None:
            return self._loaded
        weights = self.config.weights
        if not weights:
            raise SkytraceError(
                'yolo: no weights named; give [experts.yolo] weights = "/path/to/drone.pt" '
                "(a YOLOv8/YOLO11 checkpoint of yours: skytrace ships none and never downloads)"
            )
        if not Path(weights).is_file():
            raise SkytraceError(
                f"yolo: no weights file {weights!r} on this machine; skytrace never downloads "
                "at run time: copy the checkpoint here and give its path"
            )
        os.environ.setdefault("YOLO_OFFLINE", "1")  # no GitHub or hub checks from Ultralytics
        try:
            import torch
            import ultralytics
        except ImportError:
            raise SkytraceError(
                "the yolo expert needs Ultralytics (AGPL-3.0): pip install 'skytrace[yolo]'"
            ) from None
        try:
            model = ultralytics.YOLO(weights, task="detect")
        except Exception as exc:  # Ultralytics raises many kinds for a bad file
            first = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
            raise SkytraceError(f"yolo: cannot load {weights} ({first})") from None
        names: dict[int, str] = dict(model.names)
        device = pick_device(torch, self.config.device)
        half = self.config.half and device.startswith("cuda")
        # Ultralytics 8.4 folded ``half`` into ``quantize`` (16: float16; None: float32).
        from ultralytics.cfg import DEFAULT_CFG_DICT

        precision = (
            {"quantize": 16 if half else None} if "quantize" in DEFAULT_CFG_DICT else {"half": half}
        )
        self._loaded = (model, self._class_ids(names), device, precision)
        return self._loaded

    def _class_ids(self, names: dict[int, str]) -> list[int] | None:
        if not self.config.classes:
            return None
        by_name = {n.lower(): i for i, n in names.items()}
        ids = []
        for c in self.config.classes:
            if isinstance(c, int) and c in names:
                ids.append(c)
            elif isinstance(c, str) and c.lower() in by_name:
                ids.append(by_name[c.lower()])
            else:
                known = ", ".join(f"{i}: {n}" for i, n in sorted(names.items())[:20])
                raise SkytraceError(f"yolo: class {c!r} is not in {self.config.weights} ({known})")
        return ids

    def detect(self, frames: Iterable[Frame], consensus: ConsensusFeed) -> Iterator[Detections]:
        """The streaming form of the protocol, one frame at a time (``detect_batch`` is faster)."""
        for frame in frames:
            yield self.detect_batch([frame])[0]

    def detect_batch(self, frames: Sequence[Frame]) -> list[Detections]:
        """Detections of each frame of ``frames`` (RGB or grey images, pixels)."""
        if not frames:
            return []
        model, class_ids, device, precision = self._load()
        results = model.predict(
            [_bgr(f.image) for f in frames],
            imgsz=self.config.image_size,
            conf=self.config.threshold,
            iou=self.config.nms_iou,
            max_det=self.config.max_boxes,
            classes=class_ids,
            device=ultralytics_device(device),
            batch=self.config.batch_size,
            **precision,
            verbose=False,
        )
        return [self._detections(f, r.boxes) for f, r in zip(frames, results, strict=True)]

    def _detections(self, frame: Frame, boxes: Any) -> Detections:
        xyxy = boxes.xyxy.float().cpu().numpy().reshape(-1, 4)
        scores = boxes.conf.float().cpu().numpy().reshape(-1)
        return best_boxes(frame, scores, xyxy, self.name, self.config.max_boxes)


def _bgr(image: np.ndarray) -> np.ndarray:
    return rgb(image) if image.ndim == 2 else np.ascontiguousarray(image[..., ::-1])
