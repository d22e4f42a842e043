"""Sky-contrast expert: a single-frame small-target detector.

A drone against the sky is a compact patch darker (or brighter) than its
surroundings. Morphological black-hat (closing minus image) responds to dark
features smaller than the structuring element and top-hat (image minus
opening) to bright ones, while step edges such as cloud borders pass through
closing and opening unchanged and give no response. Two scales (full and
quarter resolution) cover targets from a few pixels to about 60 px. Blobs in
textured surroundings (trees, buildings, broken cloud) are down-weighted by
how much of their neighbourhood also responds.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import ClassVar

import cv2
import numpy as np

from skytrace.experts.base import (
    COARSE_FACTOR,
    ConsensusFeed,
    add_coarse,
    as_gray,
    blobs_from_mask,
    grow_boxes,
    logistic,
    merge_overlapping,
    remeasured,
    robust_sigma,
    shrink_many,
)
from skytrace.geometry.boxes import centers, longest_side
from skytrace.types import Detections, Frame, check_fields


@dataclass(frozen=True, kw_only=True)
class SkyContrastConfig:
    kernel_px: int = 15  # structuring element at each scale
    scales: tuple[int, ...] = (1, 4)  # downscale factors; 4 covers targets up to ~60 px
    bright_weight: float = 0.8  # bright targets (white drones) count slightly less than dark
    k_sigma: float = 5.0  # seed threshold
    k_sigma_extent: float = 2.5  # extent threshold (box growth), noise sigmas
    extent_relative: float = 0.3  # ... and this fraction of the blob's peak contrast
    min_abs_diff: float = 8.0  # grey levels
    min_area_px: int = 3
    max_area_frac: float = 0.03
    max_blobs: int = 6
    # Rank every blob by clutter-weighted confidence before the pool is cut: finds a drone
    # above textured trees (real clips) but also every clean bird in open sky (renders with
    # birds lose the drone to them), so it is off by default.
    rank_all: bool = False
    clutter_window: float = 3.0  # neighbourhood, in box sizes, checked for texture
    confidence_mid_snr: float = 7.0
    confidence_scale_snr: float = 2.0
    # A second pass on the frame shrunk by this factor (0: off): the same element then covers
    # objects up to kernel_px * factor at full resolution (120 px at 8, 240 at 16), a close
    # M300 or a helicopter, which the fine pass sees as fragments or not at all. Its boxes
    # are added to the fine ones (base.add_coarse), each first measured again at full
    # resolution around its box and dropped unless it is a sharp object in clear sky: unchecked,
    # the 1/16 pass boxed cloud and glare ~13 times as often as a drone (`standard` renders).
    coarse_factor: int = 16
    coarse_min_side_px: float = 48.0  # coarse boxes smaller than this (full-res px) are dropped
    coarse_max_blobs: int = 3
    coarse_max_area_frac: float = 0.0625  # up to a quarter of the frame's width and height

    def __post_init__(self) -> None:
        check_fields(self, coarse_factor=COARSE_FACTOR)


def _contrast(
    img: np.ndarray, shape: tuple[int, ...], kernel: np.ndarray, bright_weight: float
) -> np.ndarray:
    """Dark and bright contrast of ``img`` (a frame, or one shrunk), at the frame's
    ``shape`` (height, width)."""
    h, w = shape[:2]
    dark = cv2.morphologyEx(img, cv2.MORPH_BLACKHAT, kernel)
    bright = cv2.morphologyEx(img, cv2.MORPH_TOPHAT, kernel)
    resp = cv2.max(dark, cv2.convertScaleAbs(bright, alpha=bright_weight))
    return (
        resp if resp.shape == (h, w) else cv2.resize(resp, (w, h), interpolation=cv2.INTER_LINEAR)
    )


_CLOSING = np.ones((3, 3), np.uint8)  # joins a seed's pixels across one-pixel gaps


def _seeds(strength: np.ndarray, thresh: float) -> np.ndarray:
    """The 0/1 uint8 mask of ``strength`` (whole grey levels) over ``thresh``, closed over
    one-pixel gaps: 8 bits, as blobs_from_mask scans fastest (OpenCV's, not numpy's, scan).
    ``strength > thresh`` is ``strength > floor(thresh)``, what OpenCV's 8-bit threshold
    tests, in one vector pass."""
    _, above = cv2.threshold(strength, thresh, 1, cv2.THRESH_BINARY)
    return cv2.morphologyEx(above, cv2.MORPH_CLOSE, _CLOSING)


#: Up to this many blobs, the mask pixels around each are counted window by window; more
#: (``rank_all`` on textured ground) take one integral image. The same counts either way.
CLUTTER_WINDOWS_COUNTED = 64


@dataclass
class SkyContrastExpert:
    config: SkyContrastConfig = field(default_factory=SkyContrastConfig)
    name: str = "sky-contrast"
    runs_ahead: ClassVar[bool] = True  # never reads the consensus (see Expert)

    def detect_frame(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (N, 4) xyxy pixels and confidences (N,) in one grey frame."""
        cfg = self.config
        coarse = (cfg.coarse_factor,) if cfg.coarse_factor > 1 else ()
        shrunk = {1: gray, **shrink_many(gray, [f for f in cfg.scales if f > 1] + list(coarse))}
        boxes, conf = self._detect(
            [shrunk[f] for f in cfg.scales], gray.shape, cfg.max_area_frac, cfg.max_blobs
        )
        if coarse:
            f = cfg.coarse_factor
            small = shrunk[f]
            big, big_conf = self._detect(
                [small], small.shape, cfg.coarse_max_area_frac, cfg.coarse_max_blobs
            )
            boxes, conf = add_coarse(
                boxes, conf, big, big_conf, f, cfg.coarse_min_side_px, gray=gray
            )
        return boxes, conf

    def _detect(
        self,
        images: list[np.ndarray],
        shape: tuple[int, ...],
        max_area_frac: float,
        max_blobs: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Boxes in pixels of ``shape`` (height, width) from one view at the scales of
        ``images`` (the view at ``shape``, or shrunk from it), their contrasts combined at
        ``shape``."""
        cfg = self.config
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (cfg.kernel_px, cfg.kernel_px))
        diffs = [_contrast(img, shape, kernel, cfg.bright_weight) for img in images]
        diff = diffs[0]
        for d in diffs[1:]:
            diff = cv2.max(diff, d)
        sigma = robust_sigma(diff)
        thresh = max(cfg.k_sigma * sigma, cfg.min_abs_diff)
        seeds = _seeds(diff, thresh)
        oversized: list[tuple[int, int, int, int]] | None = [] if len(diffs) > 1 else None
        boxes, conf = self._blobs(seeds, diff, sigma, thresh, max_area_frac, max_blobs, oversized)
        if oversized:
            # The coarse scales respond to whole dark or bright masses (a tree line, a cloud
            # bank, the dark sky just above a warm horizon in thermal footage), and a target
            # beside one joins it in a region too large to be a target, which is dropped with
            # the target in it (a thermal F450 at the top of such a band got no box from this
            # expert for its first 12 frames). Inside those regions the fine scale alone
            # still separates what is small: its own blobs, grown and judged on it.
            finest = int(np.argmax([img.size for img in images]))
            fine = diffs[finest]
            fine_seeds = np.zeros_like(seeds)
            for x0, y0, x1, y1 in oversized:
                part = _seeds(fine[y0:y1, x0:x1], thresh)
                fine_seeds[y0:y1, x0:x1] = cv2.max(fine_seeds[y0:y1, x0:x1], part)
            more, more_conf = self._blobs(
                fine_seeds, fine, sigma, thresh, max_area_frac, max_blobs, None
            )
            # Each is measured again on the frame (base.remeasured) and kept only where it
            # stands in clear sky (nothing in the ring around it, a sharp edge) and is small:
            # within twice the structuring element. To the fine scale a larger object is
            # only edges and parts (an M300 beside a cloud came back as its halves and its
            # motors, fused into boxes a third of its size that put it 8 m too far); measured
            # again, a part spans the whole object, but one that large the 1/16 pass and
            # the other experts measure better.
            frame = images[finest]
            if len(more) and frame.shape[:2] == tuple(shape[:2]):
                more, found = remeasured(frame, more)
                found &= longest_side(more) <= 2 * cfg.kernel_px
                boxes = np.concatenate([boxes, more[found]])
                conf = np.concatenate([conf, more_conf[found]])
        if len(boxes) == 0:
            return boxes.astype(np.float32), conf.astype(np.float32)
        boxes, conf = merge_overlapping(boxes, conf)
        order = np.argsort(-conf)[:max_blobs]
        return boxes[order], conf[order].astype(np.float32)

    def _blobs(
        self,
        seeds: np.ndarray,
        strength: np.ndarray,
        sigma: float,
        thresh: float,
        max_area_frac: float,
        max_blobs: int,
        oversized: list[tuple[int, int, int, int]] | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The strongest blobs of the 0/1 mask ``seeds`` over the contrast ``strength``
        (grey levels; noise ``sigma``, seed threshold ``thresh``), grown and weighed by the
        clutter around them: boxes (N, 4) and confidences (N,), not merged. With
        ``oversized``, the regions dropped as too large are appended to it (see
        blobs_from_mask)."""
        cfg = self.config
        pool = 4 * max_blobs
        boxes, score, area = blobs_from_mask(
            seeds,
            strength,
            score_divisor=sigma,
            min_area_px=cfg.min_area_px,
            max_area_frac=max_area_frac,
            max_blobs=seeds.size if cfg.rank_all else pool,  # every blob, or the strongest
            oversized=oversized,
        )
        if len(boxes) == 0:
            return boxes, score
        if cfg.rank_all and len(boxes) > pool:
            # Textured ground or broken cloud can hold hundreds of strong blobs; ranked by
            # strength alone they fill the pool and a clean target in open sky is cut. Rank
            # every blob by its confidence in its surroundings first (cheap: integral image).
            first = logistic(score, cfg.confidence_mid_snr, cfg.confidence_scale_snr) * (
                1.0 - self._clutter(seeds, boxes, area)
            )
            keep = np.sort(np.argsort(-first, kind="stable")[:pool])
            boxes, score, area = boxes[keep], score[keep], area[keep]
        boxes = grow_boxes(
            boxes, strength, thresh * cfg.k_sigma_extent / cfg.k_sigma, relative=cfg.extent_relative
        )
        clutter = self._clutter(seeds, boxes, area)
        conf = logistic(score, cfg.confidence_mid_snr, cfg.confidence_scale_snr) * (1.0 - clutter)
        return boxes, conf

    def _clutter(self, mask: np.ndarray, boxes: np.ndarray, area: np.ndarray) -> np.ndarray:
        """Fraction of above-threshold pixels around each blob that are not the blob itself."""
        h, w = mask.shape
        cx, cy = centers(boxes).T
        half = longest_side(boxes) * self.config.clutter_window / 2 + 4
        x0 = np.clip(cx - half, 0, w).astype(int)
        x1 = np.clip(cx + half, 0, w).astype(int)
        y0 = np.clip(cy - half, 0, h).astype(int)
        y1 = np.clip(cy + half, 0, h).astype(int)
        if len(boxes) > CLUTTER_WINDOWS_COUNTED:
            integral = cv2.integral(mask.astype(np.uint8, copy=False))
            count = integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]
        else:  # a few windows: counted in place (an integral image costs 0.5 ms at 720p)
            count = np.array(
                [
                    np.count_nonzero(mask[a:b, c:d])
                    for a, b, c, d in zip(y0, y1, x0, x1, strict=True)
                ],
                dtype=np.int64,
            )
        window = np.maximum((x1 - x0) * (y1 - y0), 1)
        others = np.clip(count - area, 0, None)
        return np.clip(4.0 * others / window, 0.0, 1.0).astype(np.float32)

    def detect(self, frames: Iterable[Frame], consensus: ConsensusFeed) -> Iterator[Detections]:
        for frame in frames:
            gray = as_gray(frame.image)
            boxes, conf = self.detect_frame(gray)
            yield Detections.from_boxes(boxes, conf, self.name, frame.index, frame.t_s)
