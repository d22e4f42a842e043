"""Box refinement by segmentation: tighten an expert's boxes to the object inside them.

Depth comes from box height (z = f_y·H/h), so a box 20 % too tall is a range 17 % too
short. A segmenter (``sam``: Segment Anything, :mod:`skytrace.experts.sam`) segments the
object each box prompts and the box becomes its mask's extent. Any expert's boxes can be
segmented, offline or learned, from a table under its config (named ``segment`` so as
not to be confused with ``[label.refine]``, the 3D filter)::

    [experts.owlv2.segment]       # owlv2's boxes, tightened to their SAM masks
    method = "sam"
    model = "/models/sam-vit-base"

:func:`segmented` wraps the expert so the driver sees an expert like any other: the same
name, the same batching, and RGB frames (the segmenters were trained on colour).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator, Sequence
from typing import Any, Protocol

import numpy as np

from skytrace.experts.base import ConsensusFeed
from skytrace.types import Detections, Frame, SkytraceError


class Segmenter(Protocol):
    batch_size: int

    def tighten(
        self, frames: Sequence[Frame], detections: Sequence[Detections]
    ) -> list[Detections]:
        """``detections[i]`` (boxes of ``frames[i]``, pixels) with every box tightened."""
        ...


def tighten_to_mask(
    box: np.ndarray, mask: np.ndarray, *, margin: float, min_mask_px: int
) -> np.ndarray:
    """The extent (x0, y0, x1, y1, pixels; x1, y1 exclusive) of ``mask``'s pixels within
    ``box`` widened by ``margin`` of its sides, or ``box`` itself where fewer than
    ``min_mask_px`` mask pixels lie there (a segmenter that found nothing changes nothing).
    The window bounds what a mask leaking into the background can add."""
    h_img, w_img = mask.shape
    x0, y0, x1, y1 = (float(v) for v in box)
    dx, dy = margin * (x1 - x0), margin * (y1 - y0)
    wx0, wy0 = max(int(np.floor(x0 - dx)), 0), max(int(np.floor(y0 - dy)), 0)
    wx1, wy1 = min(int(np.ceil(x1 + dx)), w_img), min(int(np.ceil(y1 + dy)), h_img)
    window = mask[wy0:wy1, wx0:wx1]
    if window.size == 0 or np.count_nonzero(window) < min_mask_px:
        return np.asarray(box, np.float32)
    cols = np.flatnonzero(window.any(axis=0))
    rows = np.flatnonzero(window.any(axis=1))
    return np.array(
        [wx0 + cols[0], wy0 + rows[0], wx0 + cols[-1] + 1, wy0 + rows[-1] + 1], np.float32
    )


@dataclasses.dataclass
class SegmentedExpert:
    """A frame-by-frame expert whose boxes pass through ``segmenter`` as they come."""

    inner: Any
    segmenter: Segmenter
    wants_rgb = True

    @property
    def name(self) -> str:
        return str(self.inner.name)

    @property
    def lookahead_frames(self) -> int:
        return int(getattr(self.inner, "lookahead_frames", 0))

    @property
    def delay_frames(self) -> int:
        return int(getattr(self.inner, "delay_frames", 0))

    def detect(self, frames: Iterable[Frame], consensus: ConsensusFeed) -> Iterator[Detections]:
        seen: dict[int, Frame] = {}

        def remembered() -> Iterator[Frame]:
            for frame in frames:
                seen[frame.index] = frame
                yield frame

        for found in self.inner.detect(remembered(), consensus):
            frame = seen.pop(found.frame_index, None)
            for old in [i for i in seen if i < found.frame_index]:
                del seen[old]  # a frame the expert passed over is never asked for again
            yield found if frame is None else self.segmenter.tighten([frame], [found])[0]


@dataclasses.dataclass
class SegmentedBatchExpert(SegmentedExpert):
    """A batched (learned) expert whose boxes are segmented a batch at a time."""

    @property
    def batch_size(self) -> int:
        return int(getattr(self.inner, "batch_size", 1))

    def detect_batch(self, frames: Sequence[Frame]) -> list[Detections]:
        found = list(self.inner.detect_batch(frames))
        step = max(1, int(self.segmenter.batch_size))
        out: list[Detections] = []
        for i in range(0, len(frames), step):
            out += self.segmenter.tighten(frames[i : i + step], found[i : i + step])
        return out


def segmented(expert: Any, table: dict[str, Any], where: str, *, dry_run: bool = False) -> Any:
    """``expert`` wrapped by the segmenter ``table`` describes (``method`` names it, default
    ``sam``; the other keys fill its config). ``dry_run`` checks the table and builds
    nothing (``expert`` may then be None)."""
    from skytrace import registry
    from skytrace.config import build, config_type_of

    if not isinstance(table, dict):
        raise SkytraceError(f'{where}: expected a table, e.g. [{where}] method = "sam"')
    options = dict(table)
    method = options.pop("method", "sam")
    factory = registry.resolve("segmenters", str(method))
    config_type = config_type_of(factory)
    if config_type is None:
        raise SkytraceError(f"{where}: segmenter {method!r} takes no config")
    cfg = build(config_type, options, where)
    if dry_run:
        return None
    segmenter = factory(config=cfg)
    wrapper = (
        SegmentedBatchExpert if callable(getattr(expert, "detect_batch", None)) else SegmentedExpert
    )
    return wrapper(expert, segmenter)
