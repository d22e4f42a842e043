"""Per-frame fusion of expert boxes (paper Sec. III-B).

Boxes whose IoU is at least τ' are linked and the connected groups form
clusters; a cluster is kept only when at least two distinct experts support
it; among kept clusters the one with the highest mean confidence wins and its
boxes are averaged into the fused box.

One departure from a plain average: an expert that carries its box's size over from the
consensus instead of measuring it (``measures_extent = False``, the correlation tracker)
gives the fused box its centre but not its size. Averaged in, its stale size fed back
into the consensus it re-initialises from, and the fused box lagged a drone's growth:
a rendered Avata closing from 10 to 6 m kept 16 px of its 24 px height.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection
from dataclasses import dataclass

import numpy as np

from skytrace.geometry.boxes import iou_matrix
from skytrace.types import AT_LEAST_ONE, NON_NEGATIVE, SHARE, Detections, FusedBox, check_fields


@dataclass(frozen=True, kw_only=True)
class FusionConfig:
    iou_threshold: float = 0.5  # τ' (paper Sec. IV-A)
    min_support: int = 2  # |C| ≥ 2 distinct experts
    # Boxes compared as if at least this many pixels a side, around their centres (0: as
    # they are, the paper's). Two 4 px boxes of one speck, a pixel apart in x and in y,
    # have an IoU of 0.39; at 8 px a side ±1.5 px in both axes passes τ' = 0.5, and specks
    # 8 px apart still do not touch. Measured at 8: halmstad-train distant drones 0.80 ->
    # 0.83 of frames in the box, but the standard bench's medium scenes 9.1 -> 11.0 m
    # (fragments and wrong objects fuse as readily), so it is off by default.
    min_match_px: float = 0.0
    # The paper's plain average, where a box whose expert carries its size over from the
    # consensus (the tracker) counts towards the fused size too (see the module docstring).
    average_carried_sizes: bool = False
    # Where several clusters compete and a crop classifier weighs them (skytrace's fusion,
    # not the paper's), the one that overlaps the last frame's fused box has its weight
    # multiplied by this (1: off): a newcomer must then look that much more like a drone to
    # take the track over. At 2 on the `standard` bench the classifier-fusion row went
    # 2.58 -> 2.53 m (seed 1) and 3.14 -> 3.00 m (seed 0), the RTS row 5.00 -> 4.88 and
    # 7.22 -> 7.19 m (a medium Avata's boxes on the drone 0.75 -> 0.95, not on a bird beside
    # a cloud), but seed 0's no-type row 5.68 -> 5.98 m (one M300's type vote flipped, its
    # boxes on the drone as before) and paper row 9.62 -> 9.87 m, so it is off by default.
    continuity_weight: float = 1.0

    def __post_init__(self) -> None:
        check_fields(
            self,
            iou_threshold=SHARE,
            min_support=AT_LEAST_ONE,
            min_match_px=NON_NEGATIVE,
            continuity_weight=NON_NEGATIVE,
        )


#: Frames with at most this many boxes are clustered in plain Python: a frame's handful of
#: boxes cost 0.26 ms a frame in numpy calls (0.12 in Python), on the labelling process's
#: interpreter lock.
SMALL_FRAME_BOXES = 32


def cluster_labels(xyxy_px: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Connected components of the graph "IoU ≥ threshold"; (N,) labels 0..C-1, numbered
    in the order of each component's first box. Boxes linked to nothing, not even
    themselves (no area, or not finite), share the last label."""
    n = len(xyxy_px)
    if n < 2:
        return np.arange(n)
    if n <= SMALL_FRAME_BOXES:
        boxes = np.asarray(xyxy_px, np.float64).tolist()
        # Finite sum, finite boxes (a sum that overflows only sends them the numpy way).
        if math.isfinite(sum(map(sum, boxes))):
            return np.asarray(_small_cluster_labels(boxes, iou_threshold))
    return _propagated_labels(xyxy_px, iou_threshold)


def _propagated_labels(xyxy_px: np.ndarray, iou_threshold: float) -> np.ndarray:
    """:func:`cluster_labels` in numpy, for frames of many boxes (or any not finite)."""
    n = len(xyxy_px)
    labels = np.arange(n)
    linked = iou_matrix(xyxy_px, xyxy_px) >= iou_threshold
    # Label propagation to the minimum index converges in at most n steps and
    # stays vectorized.
    for _ in range(n):
        new = np.where(linked, labels[None, :], n).min(axis=1)
        if np.array_equal(new, labels):
            break
        labels = new
    _, dense = np.unique(labels, return_inverse=True)
    return dense


def _small_cluster_labels(boxes: list[list[float]], iou_threshold: float) -> list[int]:
    """:func:`cluster_labels` of a few finite boxes, by a search over the links. Each IoU
    is :func:`skytrace.geometry.boxes.iou_matrix`'s, the same float64 operations in the
    same order, so the same links."""
    n = len(boxes)
    area = [max(x1 - x0, 0.0) * max(y1 - y0, 0.0) for x0, y0, x1, y1 in boxes]
    touching_links = 0.0 >= iou_threshold  # an IoU of 0 links only at a threshold of 0
    links: list[list[int]] = [[] for _ in range(n)]
    for i in range(n):
        ax0, ay0, ax1, ay1 = boxes[i]
        for j in range(i, n):
            bx0, by0, bx1, by1 = boxes[j]
            w = min(ax1, bx1) - max(ax0, bx0)
            h = min(ay1, by1) - max(ay0, by0)
            if w > 0.0 and h > 0.0:
                inter = w * h
                union = area[i] + area[j] - inter
                linked = (inter / union if union > 0 else 0.0) >= iou_threshold
            else:
                linked = touching_links
            if linked:
                links[i].append(j)
                if j != i:
                    links[j].append(i)
    component = [-1] * n
    count = 0
    for first in range(n):  # components are found in the order of their first box
        if component[first] >= 0 or not links[first]:
            continue
        component[first] = count
        todo = [first]
        while todo:
            for j in links[todo.pop()]:
                if component[j] < 0:
                    component[j] = count
                    todo.append(j)
        count += 1
    return [count if c < 0 else c for c in component]


def at_least(xyxy_px: np.ndarray, side_px: float) -> np.ndarray:
    """(N, 4) the boxes grown about their centres to at least ``side_px`` wide and high."""
    if side_px <= 0 or not len(xyxy_px):
        return xyxy_px
    boxes = np.asarray(xyxy_px, np.float64)
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2
    half = np.maximum(boxes[:, 2:] - boxes[:, :2], side_px) / 2
    return np.concatenate([centre - half, centre + half], axis=1)


def fuse_frame(
    dets: Detections,
    config: FusionConfig = FusionConfig(),
    prefer: Callable[[np.ndarray], np.ndarray] | None = None,
    carried_size: Collection[str] = (),
    previous: np.ndarray | None = None,
) -> FusedBox:
    """The fused box of one frame, or an empty ``FusedBox`` when no cluster has enough support.

    Within a cluster each expert contributes its most confident box, so one
    expert firing twice cannot inflate support or weight. Ties in mean
    confidence go to the larger support, then to the earliest box. When several
    clusters qualify and ``prefer`` is given, it maps their averaged boxes (C, 4) to
    weights (C,) in [0, 1] (a crop classifier's p(drone)) that multiply the clusters'
    confidences, so a confident bird loses to a drone.

    ``previous`` is the last frame's fused box (xyxy pixels, None where it had none): with
    ``prefer`` and ``config.continuity_weight``, a competing cluster that overlaps it is
    weighed that many times.

    ``carried_size`` names the experts whose box size is carried over, not measured: the
    fused box is centred on the mean of every chosen box, and sized by the mean of the
    others' where a cluster has any (unless ``config.average_carried_sizes``).
    """
    none = FusedBox(dets.frame_index, dets.t_s, np.full(4, np.nan), 0.0, 0)
    if len(dets) < config.min_support:
        return none
    labels = cluster_labels(at_least(dets.xyxy_px, config.min_match_px), config.iou_threshold)
    members: dict[int, list[int]] = {}
    for i, c in enumerate(labels.tolist()):
        members.setdefault(c, []).append(i)
    names, confidence = dets.expert.tolist(), dets.confidence.tolist()
    candidates: list[tuple[np.ndarray, float, int, int]] = []
    # Plain Python over a frame's handful of boxes: in numpy, these checks and choices were
    # most of fusion's time. Clusters in label order, as before.
    for c in sorted(members):
        idx = members[c]
        # Clusters of fewer boxes than min_support cannot have that many experts: most of a
        # frame's clusters are single boxes.
        if len(idx) < config.min_support:
            continue
        # Most confident box of each expert in this cluster: the first on ties, and the
        # first NaN over any number (as numpy's argmax).
        best_of: dict[str, int] = {}
        for i in idx:
            e, p = names[i], confidence[i]
            if e not in best_of:
                best_of[e] = i
            elif p > (q := confidence[best_of[e]]) or (p != p and q == q):
                best_of[e] = i
        if len(best_of) < config.min_support:
            continue
        chosen = np.array(sorted(best_of.values()))
        score = float(dets.confidence[chosen].mean())
        box = dets.xyxy_px[chosen].astype(np.float64).mean(axis=0)
        if carried_size and not config.average_carried_sizes:
            box = _measured_size(box, dets.xyxy_px[chosen], dets.expert[chosen], carried_size)
        candidates.append((box, score, len(best_of), int(chosen[0])))
    if not candidates:
        return none
    weights = np.ones(len(candidates))
    if prefer is not None and len(candidates) > 1:
        boxes = np.stack([c[0] for c in candidates])
        weights = np.asarray(prefer(boxes), np.float64)
        if previous is not None and config.continuity_weight != 1.0:
            touch = (
                (boxes[:, 0] < previous[2])
                & (boxes[:, 2] > previous[0])
                & (boxes[:, 1] < previous[3])
                & (boxes[:, 3] > previous[1])
            )
            weights = np.where(touch, weights * config.continuity_weight, weights)
    best = max(
        range(len(candidates)),
        key=lambda i: (candidates[i][1] * weights[i], candidates[i][2], -candidates[i][3]),
    )
    box, score, support, _ = candidates[best]
    return FusedBox(dets.frame_index, dets.t_s, box, score, support)


def _measured_size(
    box: np.ndarray, chosen: np.ndarray, experts: np.ndarray, carried: Collection[str]
) -> np.ndarray:
    """(4,) ``box`` (xyxy pixels, the mean of ``chosen``) resized to the mean size of the
    chosen boxes whose experts are not in ``carried``; as it is where all are."""
    measured = np.array([e not in carried for e in experts.tolist()])
    if measured.all() or not measured.any():
        return box
    sides = chosen[measured].astype(np.float64)
    half = (sides[:, 2:] - sides[:, :2]).mean(axis=0) / 2
    centre = (box[:2] + box[2:]) / 2
    return np.concatenate([centre - half, centre + half])


def carried_size_experts(experts: Collection[object]) -> frozenset[str]:
    """Names of the ``experts`` whose boxes carry their size over from the consensus
    (``measures_extent = False``) instead of measuring it."""
    return frozenset(
        str(getattr(e, "name", "")) for e in experts if not getattr(e, "measures_extent", True)
    )
