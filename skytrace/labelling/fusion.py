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

    def __post_init__(self) -> None:
        check_fields(self, iou_threshold=SHARE, min_support=AT_LEAST_ONE, min_match_px=NON_NEGATIVE)


def cluster_labels(xyxy_px: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Connected components of the graph "IoU ≥ threshold"; (N,) labels 0..C-1."""
    n = len(xyxy_px)
    labels = np.arange(n)
    if n < 2:
        return labels
    linked = iou_matrix(xyxy_px, xyxy_px) >= iou_threshold
    # Label propagation to the minimum index converges in at most n steps and
    # stays vectorized; n is the number of boxes in one frame (tens at most).
    for _ in range(n):
        new = np.where(linked, labels[None, :], n).min(axis=1)
        if np.array_equal(new, labels):
            break
        labels = new
    _, dense = np.unique(labels, return_inverse=True)
    return dense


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
) -> FusedBox:
    """The fused box of one frame, or an empty ``FusedBox`` when no cluster has enough support.

    Within a cluster each expert contributes its most confident box, so one
    expert firing twice cannot inflate support or weight. Ties in mean
    confidence go to the larger support, then to the earliest box. When several
    clusters qualify and ``prefer`` is given, it maps their averaged boxes (C, 4) to
    weights (C,) in [0, 1] (a crop classifier's p(drone)) that multiply the clusters'
    confidences, so a confident bird loses to a drone.

    ``carried_size`` names the experts whose box size is carried over, not measured: the
    fused box is centred on the mean of every chosen box, and sized by the mean of the
    others' where a cluster has any (unless ``config.average_carried_sizes``).
    """
    none = FusedBox(dets.frame_index, dets.t_s, np.full(4, np.nan), 0.0, 0)
    if len(dets) < config.min_support:
        return none
    labels = cluster_labels(at_least(dets.xyxy_px, config.min_match_px), config.iou_threshold)
    candidates: list[tuple[np.ndarray, float, int, int]] = []
    # Clusters of fewer boxes than min_support cannot have that many experts: most of a
    # frame's clusters are single boxes, and their checks were most of fusion's time.
    for c in np.flatnonzero(np.bincount(labels) >= config.min_support):
        idx = np.flatnonzero(labels == c)
        experts = dets.expert[idx]
        unique = np.unique(experts)
        if len(unique) < config.min_support:
            continue
        # Most confident box of each expert in this cluster (first on ties).
        chosen = np.sort(
            np.asarray(
                [idx[experts == e][np.argmax(dets.confidence[idx[experts == e]])] for e in unique]
            )
        )
        score = float(dets.confidence[chosen].mean())
        box = dets.xyxy_px[chosen].astype(np.float64).mean(axis=0)
        if carried_size and not config.average_carried_sizes:
            box = _measured_size(box, dets.xyxy_px[chosen], dets.expert[chosen], carried_size)
        candidates.append((box, score, len(unique), int(chosen[0])))
    if not candidates:
        return none
    weights = np.ones(len(candidates))
    if prefer is not None and len(candidates) > 1:
        weights = np.asarray(prefer(np.stack([c[0] for c in candidates])), np.float64)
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
    measured = ~np.isin(experts, list(carried))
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
