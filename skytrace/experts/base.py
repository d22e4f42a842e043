"""The ``Expert`` protocol and helpers shared by the offline experts.

An expert turns the frames of one clip into per-frame ``Detections``; it may
keep state across frames (a background model, a tracker). Experts run in
lock-step: frame t of every expert is produced before frame t+1 of any, and
``consensus.latest()`` then holds the fused box of the frames before t, which
lets a tracker re-initialise from what the other experts agree on (and
:func:`previous_detections`, every expert's boxes of that frame, lets it start
from one expert that keeps seeing the same object).

Labelling is offline, so an expert may also look ahead: one that sets
``lookahead_frames`` gets the first that many frames of the clip from
:func:`head_frames` before its first detection (the motion expert builds the
background of a clip's first frames from later ones). The driver decodes them
once and holds no more than that many.

An expert whose detections depend on the frames alone, never on the consensus, may set
``runs_ahead = True``: the driver may then run it in a thread of its own, a few frames
ahead of fusion, instead of in lock-step (same detections, less waiting).

An expert may also read later frames before it answers: one with ``delay_frames = D``
yields frame t's detections after it has taken frame t + D (still one per frame, in
order; the clip's last D frames once its frames end). The driver always runs such an
expert ahead of fusion, D frames further, so it must never read the consensus.

An expert whose box size is carried over from the consensus rather than measured (a
template tracker re-initialised from it) sets ``measures_extent = False``: fusion then
centres on its box but sizes the fused box from the other experts' (a stale size averaged
in would feed back into the consensus and lag a drone that closes in).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, Protocol

import cv2
import numpy as np

from skytrace import registry
from skytrace.types import Detections, Frame, FusedBox, Rule


class ConsensusFeed(Protocol):
    def latest(self) -> FusedBox | None:
        """The most recent fused box with support, or None."""
        ...


class NoConsensus:
    def latest(self) -> FusedBox | None:
        return None


def previous_detections(consensus: ConsensusFeed) -> Detections | None:
    """Every expert's boxes of the last frame fused (before fusion), where the feed keeps them."""
    previous = getattr(consensus, "previous", None)
    return previous() if callable(previous) else None


def head_frames(consensus: ConsensusFeed) -> Sequence[Frame]:
    """The first frames of the clip, decoded before the lock-step began, for experts with
    ``lookahead_frames``; empty where the feed offers none (a single-frame caller)."""
    head = getattr(consensus, "head", None)
    return head() if callable(head) else ()


class Expert(Protocol):
    name: str

    def detect(self, frames: Iterable[Frame], consensus: ConsensusFeed) -> Iterator[Detections]:
        """One ``Detections`` per frame, in order, every row stamped with ``self.name``."""
        ...


def as_gray(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 grey view of a grey or RGB frame."""
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def robust_sigma(values: np.ndarray, stride: int = 7) -> float:
    """Noise standard deviation from the median absolute deviation of a subsample."""
    sample = values.reshape(-1)[::stride]
    if sample.dtype == np.uint8 and len(sample):
        mad = _uint8_mad(sample)
    else:
        sample = sample.astype(np.float32)
        mad = float(np.median(np.abs(sample - np.median(sample))))
    return max(1.4826 * mad, 0.5)


_LEVELS = np.arange(256, dtype=np.float64)


def _uint8_mad(sample: np.ndarray) -> float:
    """``median(|x - median(x)|)`` of uint8 values from their histogram: the same number as
    sorting (every value involved is a whole or half grey level, exact in float32), in one
    pass over the pixels instead of two partitions."""
    # The sample is copied to be contiguous for OpenCV.
    counts = _histogram(np.ascontiguousarray(sample).reshape(1, -1))
    med = _weighted_median(_LEVELS, counts)
    return _weighted_median(np.abs(_LEVELS - med), counts)


def _histogram(image: np.ndarray) -> np.ndarray:
    """(256,) int64 counts of each grey level of a uint8 image: OpenCV's histogram, the
    same counts as np.bincount in half the time (exact in float32 below 2**24 pixels)."""
    return cv2.calcHist([image], [0], None, [256], [0, 256]).reshape(-1).astype(np.int64)


def _weighted_median(values: np.ndarray, counts: np.ndarray) -> float:
    """np.median of the multiset holding ``counts[i]`` copies of ``values[i]``."""
    order = np.argsort(values, kind="stable")
    v, cum = values[order], np.cumsum(counts[order])
    n = int(cum[-1])
    lo = v[np.searchsorted(cum, (n - 1) // 2, side="right")]  # the ((n-1)//2)-th smallest
    hi = v[np.searchsorted(cum, n // 2, side="right")]
    return float((lo + hi) / 2)


def blobs_from_mask(
    mask: np.ndarray,
    score_image: np.ndarray,
    *,
    min_area_px: int,
    max_area_frac: float,
    max_blobs: int,
    score_divisor: float = 1.0,
    oversized: list[tuple[int, int, int, int]] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes (N, 4) xyxy, mean score and area of the connected components of ``mask``.

    ``score_image / score_divisor`` is any per-pixel strength (a contrast SNR); the mean
    over the component is returned (the division is done on the mask's pixels only). Components smaller than ``min_area_px`` or
    covering more than ``max_area_frac`` of the frame are dropped; at most
    ``max_blobs`` of the strongest come back. With ``oversized``, the boxes (x0, y0, x1, y1,
    whole pixels) of the components dropped for their area are appended to it.
    """
    h, w = mask.shape
    on = _set_pixels(mask)
    if len(on) == 0:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64)
    stats, label_of_on = _components(mask, on)
    if not len(stats):
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64)
    area = stats[:, cv2.CC_STAT_AREA]
    keep = (area >= min_area_px) & (area <= max_area_frac * mask.size)
    if oversized is not None:
        for x, y, bw, bh, _ in stats[area > max_area_frac * mask.size].tolist():
            oversized.append((x, y, x + bw, y + bh))
    # Slivers along the frame edge are encoder and filter border effects, not targets.
    touches = (
        (stats[:, 0] == 0)
        | (stats[:, 1] == 0)
        | (stats[:, 0] + stats[:, 2] >= w)
        | (stats[:, 1] + stats[:, 3] >= h)
    )
    keep &= ~(touches & (np.minimum(stats[:, 2], stats[:, 3]) <= 2))
    if not keep.any():
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64)
    # Only mask pixels carry a label: summing over them alone gives the same sums, in the
    # same raster order, as a bincount over the whole frame, at a fraction of the cost.
    weights = score_image.reshape(-1)[on].astype(np.float32, copy=False)
    if score_divisor != 1.0:
        weights = weights / score_divisor  # float32, as the whole-image division was
    sums = np.bincount(label_of_on, weights=weights, minlength=len(stats) + 1)[1:]
    mean_score = (sums / np.maximum(area, 1))[keep]
    s = stats[keep]
    boxes = np.column_stack([s[:, 0], s[:, 1], s[:, 0] + s[:, 2], s[:, 1] + s[:, 3]]).astype(
        np.float32
    )
    order = np.argsort(-mean_score * np.sqrt(area[keep]))[:max_blobs]
    return boxes[order], mean_score[order].astype(np.float32), area[keep][order]


def _set_pixels(mask: np.ndarray) -> np.ndarray:
    """Flat indices (ascending, int64) of a mask's set pixels: OpenCV's scan for an 8-bit
    mask (a third of numpy's time on a sparse 720p frame), numpy's for others."""
    if mask.dtype == np.uint8 and mask.ndim == 2 and mask.size:
        points = cv2.findNonZero(mask)
        if points is None:
            return np.zeros(0, np.int64)
        xy = points.reshape(-1, 2).astype(np.int64)
        return xy[:, 1] * mask.shape[1] + xy[:, 0]
    return np.flatnonzero(mask)


_BAND_GAP_ROWS = 16  # empty rows that end a band (fewer are scanned with it)
#: Masks with at most this many set pixels are labelled from the pixels' own coordinates
#: (:func:`_sparse_components`); more go band by band through OpenCV. On a 720p frame of
#: scattered specks the pixel graph took 0.2 ms for 300 pixels (bands 1.0) and 1.7 for
#: 6000 (bands 2.5); it holds the interpreter lock where OpenCV does not, hence the margin.
SPARSE_COMPONENT_PIXELS = 4096


def _components(mask: np.ndarray, on: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """8-connected components of a sparse (H, W) mask whose set pixels are ``on`` (flat
    indices, ascending): (K, 5) ``connectedComponentsWithStats`` rows without the
    background, in its raster order, and each ``on`` pixel's 1-based component.

    A few hundred pixels (a sky with a few blobs) are joined to their neighbours directly
    (:func:`_sparse_components`). Otherwise, since a component cannot cross an empty row,
    the mask is labelled band by band (rows holding set pixels, split where at least
    ``_BAND_GAP_ROWS`` rows are empty). Both give the components and order of one pass over
    the frame, which labelled and wrote every empty row (2.6 ms of a 720p frame).
    """
    if len(on) <= SPARSE_COMPONENT_PIXELS:
        return _sparse_components(on, *mask.shape)
    on_px = mask if mask.dtype == np.bool_ else mask != 0
    h, w = on_px.shape
    rows = np.zeros(h + 1, bool)
    rows[on // w] = True
    edges = np.flatnonzero(np.diff(rows.astype(np.int8), prepend=0))  # run starts, ends
    starts, ends = edges[0::2], edges[1::2]
    split = np.flatnonzero(starts[1:] - ends[:-1] >= _BAND_GAP_ROWS)
    # OpenCV labels two rows at a time (2x2 blocks), so its label order is the raster order
    # of row pairs: bands start on an even row to keep it.
    band_starts = np.concatenate([starts[:1], starts[split + 1]]) // 2 * 2
    band_ends = np.concatenate([ends[split], ends[-1:]])
    cuts = np.searchsorted(on, band_starts * w)
    stats_parts, labels_parts, offset = [], [], 0
    for k, (r0, r1) in enumerate(zip(band_starts, band_ends, strict=True)):
        band_on = on[cuts[k] : cuts[k + 1] if k + 1 < len(cuts) else len(on)] - r0 * w
        # 16-bit labels halve the label image and cannot overflow with fewer set pixels.
        ltype = cv2.CV_16U if len(band_on) < 65535 else cv2.CV_32S
        n, labels, stats, _ = cv2.connectedComponentsWithStats(
            on_px[r0:r1].view(np.uint8), connectivity=8, ltype=ltype
        )
        stats = stats[1:].copy()
        stats[:, cv2.CC_STAT_TOP] += r0
        stats_parts.append(stats)
        labels_parts.append(labels.reshape(-1)[band_on].astype(np.int64) + offset)
        offset += n - 1
    if not stats_parts:
        return np.zeros((0, 5), np.int32), np.zeros(0, np.int64)
    return np.concatenate(stats_parts), np.concatenate(labels_parts)


def _sparse_components(on: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_components` from the set pixels' flat indices ``on`` (ascending) alone, in
    time linear in their number rather than the frame's (see SPARSE_COMPONENT_PIXELS).

    Each pixel is joined to its set neighbours to the right and in the row below (the other
    four 8-neighbours see it from theirs); the graph's components are the mask's. OpenCV
    labels 2x2 blocks in raster order of block rows, and two components never share a block
    (any two pixels of one touch), so ordering components by their first block in that
    scan gives its labels."""
    n = len(on)
    if n == 0:
        return np.zeros((0, 5), np.int32), np.zeros(0, np.int64)
    ys, xs = np.divmod(on, w)
    # The neighbours right, below-left, below and below-right, where the frame has them.
    target = on[:, None] + np.array([1, w - 1, w, w + 1])
    inside = np.column_stack([xs < w - 1, (xs > 0) & (ys < h - 1), ys < h - 1, ys < h - 1])
    inside[:, 3] &= xs < w - 1
    at = np.minimum(np.searchsorted(on, target), n - 1)
    edge = inside & (on[at] == target)
    root = _joined(n, np.nonzero(edge)[0], at[edge])
    roots, comp = np.unique(root, return_inverse=True)
    k = len(roots)
    block = (ys // 2) * ((w + 1) // 2) + xs // 2
    first_block = np.full(k, np.iinfo(np.int64).max, np.int64)
    np.minimum.at(first_block, comp, block)
    rank = np.empty(k, np.int64)
    rank[np.argsort(first_block, kind="stable")] = np.arange(k)
    label = rank[comp]
    stats = np.empty((k, 5), np.int32)
    left, top = np.full(k, w, np.int64), np.full(k, h, np.int64)
    right, bottom = np.full(k, -1, np.int64), np.full(k, -1, np.int64)
    np.minimum.at(left, label, xs)
    np.minimum.at(top, label, ys)
    np.maximum.at(right, label, xs)
    np.maximum.at(bottom, label, ys)
    stats[:, cv2.CC_STAT_LEFT], stats[:, cv2.CC_STAT_TOP] = left, top
    stats[:, cv2.CC_STAT_WIDTH], stats[:, cv2.CC_STAT_HEIGHT] = right - left + 1, bottom - top + 1
    stats[:, cv2.CC_STAT_AREA] = np.bincount(label, minlength=k)
    return stats, label + 1


def _joined(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Each of ``n`` nodes' smallest connected node, given edges ``a[i]``-``b[i]``: roots
    hooked to the smaller root across every edge, then pointers jumped until flat; a few
    rounds for blob-shaped graphs (a scipy.sparse graph costs 0.4 ms before any work)."""
    parent = np.arange(n)
    while True:
        ra, rb = parent[a], parent[b]
        low = np.minimum(ra, rb)
        hooked = parent.copy()
        np.minimum.at(hooked, ra, low)
        np.minimum.at(hooked, rb, low)
        while True:
            flat = hooked[hooked]
            if np.array_equal(flat, hooked):
                break
            hooked = flat
        if np.array_equal(hooked, parent):
            return parent
        parent = hooked


def grow_boxes(
    boxes: np.ndarray,
    strength: np.ndarray,
    floor: float | np.ndarray | Callable[[int, int, int, int], np.ndarray],
    relative: float = 0.3,
    margin: float = 0.5,
    floor_offset: float = 0.0,
    unfound: np.ndarray | None = None,
) -> np.ndarray:
    """Grow each box over the strong-enough pixels connected to it, within a bounded window.

    A pixel is part of the object when its ``strength`` (a contrast image)
    exceeds both ``floor_offset + floor`` (a noise threshold: a scalar, a per-pixel
    image, or ``floor(y0, y1, x0, x1)`` giving that image's window, for a per-pixel
    floor too costly to compute over the whole frame; the sum is formed inside the
    windows only) and
    ``relative`` times the peak strength inside the box. The relative test
    makes the extent independent of contrast: blur and compression halos
    around a high-contrast target do not widen its box.

    The window (the box enlarged by ``margin`` of its size) keeps a blob from
    merging with unrelated texture at the low threshold; requiring the
    components to touch the box keeps stray noise pixels out. Faint parts
    joined to the target (rotor discs) are taken in.

    The result spans those components, so it may also be smaller than the box (a seed
    closed over a faint halo). A box that no component touches comes back as it is, or as
    its row of ``unfound`` where given.
    """
    out = boxes.copy() if unfound is None else unfound.astype(np.float32, copy=True)
    h, w = strength.shape
    # Python floats, math.ceil and a bincount instead of np.unique: this loop runs on every
    # box of every frame in each expert's thread, with the interpreter lock held.
    for i, box in enumerate(boxes.tolist()):
        x0, y0, x1, y1 = box
        wx0, wy0, wx1, wy1 = growth_window(box, margin, h, w)
        sub = strength[wy0:wy1, wx0:wx1]
        iy0, iy1 = int(y0) - wy0, math.ceil(y1) - wy0
        ix0, ix1 = int(x0) - wx0, math.ceil(x1) - wx0
        peak = float(sub[iy0:iy1, ix0:ix1].max()) if iy1 > iy0 and ix1 > ix0 else 0.0
        fl: float | np.ndarray
        if isinstance(floor, np.ndarray):
            fl = floor_offset + floor[wy0:wy1, wx0:wx1]
        elif callable(floor):
            fl = floor_offset + floor(wy0, wy1, wx0, wx1)
        else:
            fl = floor_offset + floor
        window = ((sub > fl) & (sub > relative * peak)).view(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(window, connectivity=8)
        if n <= 1:
            continue
        touching = np.bincount(labels[iy0:iy1, ix0:ix1].ravel(), minlength=n)[1:] > 0
        if not touching.any():
            continue
        st = stats[1:][touching]
        out[i] = [
            st[:, 0].min() + wx0,
            st[:, 1].min() + wy0,
            (st[:, 0] + st[:, 2]).max() + wx0,
            (st[:, 1] + st[:, 3]).max() + wy0,
        ]
    return out


def growth_window(box: list[float], margin: float, h: int, w: int) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) whole pixels where :func:`grow_boxes` looks for a box's extent: the
    box (x0, y0, x1, y1, pixels) enlarged by ``margin`` of its size and 2 px, inside an
    ``h`` x ``w`` frame."""
    x0, y0, x1, y1 = box
    mx, my = (x1 - x0) * margin + 2, (y1 - y0) * margin + 2
    return int(max(x0 - mx, 0)), int(max(y0 - my, 0)), int(min(x1 + mx, w)), int(min(y1 + my, h))


def merge_overlapping(boxes: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Replace groups of intersecting boxes by their union, keeping the best score."""
    boxes, scores = boxes.copy(), scores.copy()
    alive = np.ones(len(boxes), bool)
    changed = True
    while changed:
        changed = False
        for i in np.flatnonzero(alive):
            if not alive[i]:  # absorbed earlier in this pass: its union lives on elsewhere
                continue
            b = boxes[i]
            hit = (
                alive
                & (boxes[:, 0] < b[2])
                & (boxes[:, 2] > b[0])
                & (boxes[:, 1] < b[3])
                & (boxes[:, 3] > b[1])
            )
            hit[i] = False
            if hit.any():
                group = np.flatnonzero(hit)
                boxes[i] = [
                    min(b[0], boxes[group, 0].min()),
                    min(b[1], boxes[group, 1].min()),
                    max(b[2], boxes[group, 2].max()),
                    max(b[3], boxes[group, 3].max()),
                ]
                scores[i] = max(scores[i], scores[group].max())
                alive[group] = False
                changed = True
    return boxes[alive], scores[alive]


#: check_fields rule for a coarse pass: off (0), or frames shrunk by a whole factor >= 2.
COARSE_FACTOR: Rule = (
    "0 (off) or a whole shrink factor >= 2",
    lambda v: isinstance(v, int) and (v == 0 or v >= 2),
)


def shrink(gray: np.ndarray, factor: int) -> np.ndarray:
    """``gray`` shrunk by a whole ``factor`` (area averaging), at least 1x1 pixel."""
    return shrink_many(gray, (factor,))[factor]


def shrink_many(gray: np.ndarray, factors: Iterable[int]) -> dict[int, np.ndarray]:
    """``gray`` shrunk by each of ``factors`` (:func:`shrink`'s images), by factor.

    Where a factor is a multiple of a smaller one that is summed (:data:`_SUMMED_FACTORS`),
    its block sums are summed from that one's rather than from the frame: the same sums,
    so the same images, for a sixteenth of the pixels read (the 1/16 pass from the 1/4
    pass's sums took 0.02 ms a 720p frame against 0.25 ms from the frame)."""
    h, w = gray.shape
    out: dict[int, np.ndarray] = {}
    sums: dict[int, np.ndarray] = {}  # the frame's block sums (uint16), by block side
    for factor in sorted(set(factors)):
        if factor in _SUMMED_FACTORS and h % factor == 0 and w % factor == 0:
            base = max((f for f in sums if factor % f == 0), default=1)
            src = gray if base == 1 else sums[base]
            sums[factor] = _block_sums(src, factor // base)
            out[factor] = _rounded_mean(sums[factor], factor)
        else:
            out[factor] = cv2.resize(
                gray, (max(w // factor, 1), max(h // factor, 1)), interpolation=cv2.INTER_AREA
            )
    return out


#: Factors whose area average :func:`_rounded_mean` computes exactly as OpenCV does, in
#: half its time (0.23 against 0.42 ms a 720p frame at 4): OpenCV's own fast path covers 2.
#: Their block sums fit 16 bits (16 x 16 x 255 = 65280).
_SUMMED_FACTORS = frozenset({4, 8, 16})


def _block_sums(image: np.ndarray, side: int) -> np.ndarray:
    """The 16-bit sums of ``image``'s ``side`` x ``side`` blocks (``side`` dividing both of
    its sides): uint8 pixels, or the uint16 block sums of a finer grid."""
    h, w = image.shape
    rows = image.reshape(h // side, side, w).sum(axis=1, dtype=np.uint16)
    blocks = rows.reshape(h // side, w // side, side)
    sums = blocks[:, :, 0].copy()
    for k in range(1, side):
        sums += blocks[:, :, k]
    return sums


def _rounded_mean(sums: np.ndarray, factor: int) -> np.ndarray:
    """``cv2.resize(gray, INTER_AREA)`` by ``factor`` (a power of 2 up to 16) from the 16-bit
    sums of its ``factor`` x ``factor`` blocks: each divided by the block's size and rounded
    half to even, as OpenCV rounds."""
    shift = factor.bit_length() * 2 - 2  # log2(factor ** 2)
    half = np.uint16((1 << (shift - 1)) - 1)
    rounded = sums + half  # a new array: the sums may be summed again (shrink_many)
    rounded += (rounded - half >> shift) & 1  # ties go to the even quotient
    return (rounded >> shift).astype(np.uint8)


def add_coarse(
    boxes: np.ndarray,
    conf: np.ndarray,
    coarse: np.ndarray,
    coarse_conf: np.ndarray,
    factor: int,
    min_side_px: float,
    gray: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A fine pass's boxes with a coarse pass's (found on frames shrunk by ``factor``, so in
    their pixels) appended, scaled to full-resolution pixels. With the full-resolution
    frame ``gray``, each coarse box is first measured again on it (:func:`remeasured`) and
    dropped where it is not a sharp object in clear sky. Coarse boxes smaller than
    ``min_side_px`` on their longer side, or matching a fine box (IoU >= 0.5), are dropped:
    the fine pass measures those better. They are not merged with the fine boxes: a drone in
    front of a cloud the coarse pass sees whole must keep its own box."""
    from skytrace.geometry.boxes import iou_matrix, longest_side

    big = coarse.astype(np.float32) * np.float32(factor)
    big_conf = coarse_conf.astype(np.float32)
    if gray is not None and len(big):
        large = longest_side(big) >= min_side_px
        # The small ones would be dropped anyway.
        big, found = remeasured(gray, big[large], sky_plane=True)
        big, big_conf = big[found], big_conf[large][found]
    keep = longest_side(big) >= min_side_px  # a remeasured box may have shrunk below it
    if len(boxes) and keep.any():
        keep &= iou_matrix(big, boxes).max(axis=1, initial=0.0) < 0.5
    return (
        np.concatenate([boxes, big[keep]]).astype(np.float32),
        np.concatenate([conf, big_conf[keep]]).astype(np.float32),
    )


#: :func:`remeasured` looks for an object in its box enlarged by this share of its longer
#: side on every side (and at least 8 px) ...
REMEASURE_MARGIN = 0.5
#: ... takes the sky from the outer quarter of that margin (at least 2 px) ...
REMEASURE_RING = 0.25
#: ... up to this many windows, each around what the last found of the object ...
REMEASURE_TRIES = 4
#: ... and spans what joins the object on its side of the sky (darker, or brighter) by this
#: share of its contrast (the motion expert's ``extent_relative``) ...
REMEASURE_EXTENT_RELATIVE = 0.15
#: ... and keeps an object only where its contrast is reached within this many pixels of
#: its edge: a drone's body and arms are sharp, even a few pixels blurred, while a cloud's
#: or a haze patch's edge ramps over tens of pixels at 720p (on the `standard` renders'
#: coarse boxes: 3 px on the drone, a median of 10 off it).
REMEASURE_MAX_EDGE_PX = 8.0


def remeasured(
    gray: np.ndarray,
    boxes: np.ndarray,
    k_sigma: float = 5.0,
    min_abs_diff: float = 8.0,
    sky_plane: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """A coarse pass's boxes (N, 4) xyxy full-resolution pixels measured again on the
    full-resolution frame ``gray``, and (N,) bool: whether each holds an object in clear
    sky (False rows keep their box).

    Around each box a window (:data:`REMEASURE_MARGIN`) is searched for pixels that differ
    from the sky by more than ``k_sigma`` of its spread (and ``min_abs_diff`` grey levels),
    the sky being the median and median absolute deviation of the window's outer ring
    (:data:`REMEASURE_RING`). A linear gradient across the window stays within that spread.
    The object is what of those pixels touches the box; the new box spans it, to the pixel,
    and what joins it on its own side of the sky (:data:`REMEASURE_EXTENT_RELATIVE`). It
    is kept only where no pixel of the ring is over the threshold (the object lies
    in clear sky, not in broken cloud, on the horizon or in trees) and its edge is sharp
    (:data:`REMEASURE_MAX_EDGE_PX`): a coarse pass at 1/16 also boxes the soft blobs of
    cloud and glare it is blind to the edges of, and its boxes are 16 px coarse. A coarse
    box that holds only part of its object (motion's leading edge of a slow drone, or its
    ghost beside it) is searched again around what was found, up to
    :data:`REMEASURE_TRIES` windows in all. Specks under 3 px are noise, not objects.

    With ``sky_plane`` the sky is a plane fitted to the ring and each side of it (darker,
    brighter) is judged on its own (:func:`_object_around_plane`): what a coarse pass's
    large windows need, across the sky's gradient and beside bright cloud. It costs about
    five times as much a window, so the small windows of a fine pass keep one level."""
    out = boxes.astype(np.float32, copy=True)
    found = np.zeros(len(boxes), bool)
    around = _object_around_plane if sky_plane else _object_around_level
    for i, box in enumerate(boxes.tolist()):
        for _ in range(REMEASURE_TRIES):
            obj, clear, sharp = around(gray, box, k_sigma, min_abs_diff)
            if obj is None or clear:
                break
            box = obj  # the ring holds part of the object: look again around all of it
        if obj is not None and clear and sharp:
            out[i], found[i] = obj, True
    return out, found


def _remeasure_window(
    gray: np.ndarray, box: list[float]
) -> tuple[np.ndarray, np.ndarray, tuple[int, int], int, tuple[int, int, int, int]] | None:
    """The window :func:`remeasured` searches around ``box`` (xyxy pixels of ``gray``): the
    grey window, the mask of its inner part (False on the ring), its corner (x0, y0) in the
    frame, the ring's width and the box in window pixels; None where the window is too
    small to hold a ring around an inner part."""
    h, w = gray.shape
    x0, y0, x1, y1 = box
    margin = max(REMEASURE_MARGIN * max(x1 - x0, y1 - y0), 8.0)
    wx0, wy0 = int(max(math.floor(x0 - margin), 0)), int(max(math.floor(y0 - margin), 0))
    wx1, wy1 = int(min(math.ceil(x1 + margin), w)), int(min(math.ceil(y1 + margin), h))
    window = gray[wy0:wy1, wx0:wx1]
    t = max(2, int(REMEASURE_RING * margin))
    if window.shape[0] <= 2 * t or window.shape[1] <= 2 * t:
        return None
    inner = np.zeros(window.shape, bool)
    inner[t:-t, t:-t] = True
    inside = (
        max(int(x0) - wx0, 0),
        max(int(y0) - wy0, 0),
        math.ceil(x1) - wx0,
        math.ceil(y1) - wy0,
    )
    return window, inner, (wx0, wy0), t, inside


def _object_around_plane(
    gray: np.ndarray, box: list[float], k_sigma: float, min_abs_diff: float
) -> tuple[list[float] | None, bool, bool]:
    """For :func:`remeasured` with ``sky_plane``: the box (xyxy, whole pixels) of what
    stands out from the sky and touches ``box``, or None; whether the window's ring is clear
    sky; and whether the object's edge is sharp (measured only where the ring is clear).

    The sky is the plane fitted to the window's ring (:func:`_sky_plane`), so a window
    hundreds of pixels tall across the sky's gradient, with cloud in its ring, keeps a
    threshold that the sky's noise sets. An object is darker than the sky or brighter, and
    each side is judged on its own: clouds are brighter than the sky beside them, so a dark
    drone in front of broken cloud stands in clear sky on the dark side. Of the sides whose
    object is clear and sharp, the one with more of the box's pixels over the threshold
    wins; where neither is, the answer is that of the side with more such pixels. Judged
    on a single grey level for the sky and on both sides at once, the cloud and the gradient
    in the ring set the threshold past the drone's own contrast (an M300 at 9 m over
    scattered cumulus, 200 px wide, lost every box the 1/16 pass gave it)."""
    around = _remeasure_window(gray, box)
    if around is None:
        return None, False, False
    window, inner, (wx0, wy0), t, inside_box = around
    sky, spread = _sky_plane(window, inner)
    signed = window.astype(np.float32) - sky
    thresh = max(k_sigma * spread, min_abs_diff)
    bx0, by0, bx1, by1 = inside_box
    box_signed = signed[by0:by1, bx0:bx1]
    over = {-1: np.count_nonzero(box_signed < -thresh), 1: np.count_nonzero(box_signed > thresh)}
    # The side with more of the box over the threshold first (the darker on a tie): the
    # first side that passes wins, and where none does, the first side's answer stands.
    first = None
    for side in sorted(over, key=over.__getitem__, reverse=True):
        if not over[side]:
            continue
        off_sky = np.clip(side * signed, 0, 255).astype(np.uint8)
        answer = _object_on_side(window, off_sky, inner, inside_box, t, thresh, min_abs_diff)
        if answer is None:
            continue
        if answer[1] and answer[2]:
            return _in_frame(answer, wx0, wy0)
        first = first or answer
    return (None, False, False) if first is None else _in_frame(first, wx0, wy0)


def _in_frame(
    answer: tuple[list[float], bool, bool], wx0: int, wy0: int
) -> tuple[list[float] | None, bool, bool]:
    """An :func:`_object_on_side` answer with its box moved from window to frame pixels."""
    (x0, y0, x1, y1), clear, sharp = answer
    return [x0 + wx0, y0 + wy0, x1 + wx0, y1 + wy0], clear, sharp


def _object_on_side(
    window: np.ndarray,
    off_sky: np.ndarray,
    inner: np.ndarray,
    box: tuple[int, int, int, int],
    t: int,
    thresh: float,
    min_abs_diff: float,
    signed: np.ndarray | None = None,
) -> tuple[list[float], bool, bool] | None:
    """The object of :func:`remeasured`'s window ``window`` (its ring where ``inner`` is
    False, ``box`` its box in window pixels, ``t`` the ring's width): ``off_sky`` (uint8)
    how far each pixel lies beyond the sky, on one side of it, or on both with ``signed``
    (each pixel less the sky, whose sign then says on which side the object's extent is
    measured). The object's box (window pixels), whether the ring is clear and whether the
    edge is sharp; None where nothing over ``thresh`` touches the box."""
    bx0, by0, bx1, by1 = box
    over = off_sky > thresh
    if not over[by0:by1, bx0:bx1].any():
        return None
    n, labels, stats, _ = cv2.connectedComponentsWithStats(over.view(np.uint8), connectivity=8)
    solid = stats[1:, cv2.CC_STAT_AREA] >= 3  # a speck of noise over the threshold is no object
    touching = solid & (np.bincount(labels[by0:by1, bx0:bx1].ravel(), minlength=n)[1:] > 0)
    if not touching.any():
        return None
    ox0, oy0, ox1, oy1 = _span(stats[1:][touching])
    obj_box = [float(ox0), float(oy0), float(ox1), float(oy1)]
    if (solid & (np.bincount(labels[~inner], minlength=n)[1:] > 0)).any():
        return obj_box, False, False
    obj = np.isin(labels[oy0:oy1, ox0:ox1], np.flatnonzero(touching) + 1)
    contrast = float(np.percentile(off_sky[oy0:oy1, ox0:ox1][obj], 90))
    # The object's edge: its pixels with a neighbour off it. The ring is clear of it, so
    # the patch a pixel around it lies inside the window.
    patch = window[oy0 - 1 : oy1 + 1, ox0 - 1 : ox1 + 1].astype(np.float32)
    held = np.pad(obj, 1).view(np.uint8)
    edge = held > cv2.erode(held, np.ones((3, 3), np.uint8))
    gx = cv2.Sobel(patch, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(patch, cv2.CV_32F, 0, 1, ksize=3)
    slope = float(np.percentile(np.hypot(gx, gy)[edge], 75)) / 8.0  # grey levels a pixel
    if contrast > REMEASURE_MAX_EDGE_PX * slope:
        return obj_box, True, False
    # Its extent: what joins it on its own side of the sky at a share of its contrast. Over
    # broken cloud the ring's spread puts the first threshold high, and it left out faint
    # parts (rotor discs at a fifth of the body's contrast: boxes 0.67 of the drone's width
    # on the `standard` renders).
    strength: np.ndarray = off_sky
    if signed is not None:
        side = -1 if np.median(signed[oy0:oy1, ox0:ox1][obj]) < 0 else 1
        strength = np.clip(side * signed, 0, None)
    peak = float(np.percentile(strength[oy0:oy1, ox0:ox1][obj], 99))
    joined = (strength > max(REMEASURE_EXTENT_RELATIVE * peak, min_abs_diff)).view(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(joined, connectivity=8)
    parts = np.unique(labels[oy0:oy1, ox0:ox1][obj & (joined[oy0:oy1, ox0:ox1] > 0)])
    st = stats[parts[parts > 0].astype(np.intp)]
    if len(st):
        ex0, ey0, ex1, ey1 = _span(st)
        inside = ex0 >= t and ey0 >= t and ex1 <= window.shape[1] - t and ey1 <= window.shape[0] - t
        if inside:  # one that runs into the ring has joined the sky's own shading: not kept
            obj_box = [float(ex0), float(ey0), float(ex1), float(ey1)]
    return obj_box, True, True


def _object_around_level(
    gray: np.ndarray, box: list[float], k_sigma: float, min_abs_diff: float
) -> tuple[list[float] | None, bool, bool]:
    """For :func:`remeasured` without ``sky_plane``: the box (xyxy, whole pixels) of what
    stands out from the sky (one grey level, the ring's median) on either side and touches
    ``box``, or None; whether the window's ring is clear sky; and whether the object's edge
    is sharp (measured only where the ring is clear)."""
    around = _remeasure_window(gray, box)
    if around is None:
        return None, False, False
    window, inner, (wx0, wy0), t, inside_box = around
    # The ring's grey-level histogram (the window's less the inner part's): its median and
    # spread without sorting its pixels.
    ring = _histogram(window) - _histogram(window[t:-t, t:-t])
    sky = int(_weighted_median(_LEVELS, ring))
    spread = 1.4826 * _weighted_median(np.abs(_LEVELS - sky), ring)
    thresh = max(k_sigma * spread, min_abs_diff)
    off_sky = cv2.absdiff(window, np.full_like(window, sky))
    signed = window.astype(np.int16) - np.int16(sky)
    answer = _object_on_side(
        window, off_sky, inner, inside_box, t, thresh, min_abs_diff, signed=signed
    )
    return (None, False, False) if answer is None else _in_frame(answer, wx0, wy0)


#: :func:`_sky_plane` fits the ring's pixels on a grid of about this many, and drops from
#: each fit the pixels off the last by more than SKY_PLANE_CLIP of its robust spread.
SKY_PLANE_POINTS = 1024
SKY_PLANE_CLIP = 3.0


def _sky_plane(window: np.ndarray, inner: np.ndarray) -> tuple[np.ndarray, float]:
    """The sky of ``window`` (grey) as the plane a + b·x + c·y fitted to its pixels outside
    ``inner`` (the ring), by least squares with those off the last fit by more than
    :data:`SKY_PLANE_CLIP` robust spreads left out (clouds, other objects), three times:
    the plane over the window (float32) and the spread of the ring's pixels kept about it
    (1.4826 MAD, grey levels). A sky's brightness changes smoothly with elevation and
    towards the sun, so across a window of a few hundred pixels it is a plane, not a
    level."""
    h, w = window.shape
    ring = int(np.count_nonzero(~inner))
    step = max(1, int(math.sqrt(ring / SKY_PLANE_POINTS)))
    gy, gx = np.mgrid[0:h:step, 0:w:step]
    on_ring = ~inner[0:h:step, 0:w:step]
    ys, xs = gy[on_ring], gx[on_ring]
    v = window[ys, xs].astype(np.float64)
    # Coordinates scaled to about [-1/2, 1/2] keep the normal equations well conditioned.
    a = np.column_stack([np.ones(len(v)), (xs - w / 2) / w, (ys - h / 2) / h])
    coef = np.array([float(np.median(v)), 0.0, 0.0])
    kept = np.ones(len(v), bool)
    spread = 0.5
    for _ in range(3):
        res = v - a @ coef
        centre = float(np.median(res[kept]))
        spread = max(1.4826 * float(np.median(np.abs(res[kept] - centre))), 0.5)
        kept = np.abs(res - centre) <= SKY_PLANE_CLIP * spread
        if kept.sum() < 3:
            break
        ak = a[kept]
        coef = np.linalg.solve(ak.T @ ak + 1e-9 * np.eye(3), ak.T @ v[kept])
    res = v[kept] - a[kept] @ coef
    if len(res):
        spread = 1.4826 * float(np.median(np.abs(res - np.median(res))))
    cols = ((np.arange(w, dtype=np.float32) - w / 2) / w)[None, :]
    rows = ((np.arange(h, dtype=np.float32) - h / 2) / h)[:, None]
    plane = np.float32(coef[0]) + np.float32(coef[1]) * cols + np.float32(coef[2]) * rows
    return plane, spread


def _span(stats: np.ndarray) -> tuple[int, int, int, int]:
    """The box (x0, y0, x1, y1, whole pixels, x1 and y1 past the end) spanning connected
    components given by their rows of ``cv2.connectedComponentsWithStats`` stats."""
    x0, y0 = int(stats[:, cv2.CC_STAT_LEFT].min()), int(stats[:, cv2.CC_STAT_TOP].min())
    x1 = int((stats[:, cv2.CC_STAT_LEFT] + stats[:, cv2.CC_STAT_WIDTH]).max())
    y1 = int((stats[:, cv2.CC_STAT_TOP] + stats[:, cv2.CC_STAT_HEIGHT]).max())
    return x0, y0, x1, y1


def logistic(x: np.ndarray, midpoint: float, scale: float) -> np.ndarray:
    return (1.0 / (1.0 + np.exp(-(np.asarray(x, dtype=np.float64) - midpoint) / scale))).astype(
        np.float32
    )


def build_experts(
    names: Sequence[str], options: dict[str, dict[str, Any]] | None = None
) -> list[Expert]:
    """One expert per name, from the ``experts`` registry (built-ins and entry points);
    ``options[name]`` fills fields of that expert's config (see :mod:`skytrace.config`)."""
    from skytrace.config import expert_from_options

    chosen = options or {}
    return [
        expert_from_options(name, chosen[name])
        if chosen.get(name)
        else registry.create("experts", name)
        for name in names
    ]
