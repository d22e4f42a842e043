from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from skytrace.geometry.boxes import iou_matrix
from skytrace.labelling.fusion import FusionConfig, cluster_labels, fuse_frame
from skytrace.types import Detections


def dets(rows):
    """rows: (x0, y0, x1, y1, confidence, expert)."""
    if not rows:
        return Detections.empty(0, 0.0)
    arr = np.array([r[:5] for r in rows], float)
    return Detections(arr[:, :4], arr[:, 4], [r[5] for r in rows], 0, 0.0)


def test_two_experts_agreeing_are_averaged():
    f = fuse_frame(dets([(10, 10, 20, 20, 0.8, "a"), (11, 11, 21, 21, 0.6, "b")]))
    assert f.support == 2
    np.testing.assert_allclose(f.xyxy_px, [10.5, 10.5, 20.5, 20.5])
    assert np.isclose(f.confidence, 0.7)


def test_one_expert_alone_never_fuses_even_with_many_boxes():
    f = fuse_frame(dets([(10, 10, 20, 20, 0.9, "a"), (10, 10, 20, 20, 0.9, "a")]))
    assert not f.found and f.support == 0 and np.isnan(f.xyxy_px).all()


def test_empty_frame():
    assert not fuse_frame(dets([])).found


def test_iou_below_threshold_does_not_cluster():
    # IoU of these two is 1/3 < 0.5.
    f = fuse_frame(dets([(0, 0, 10, 10, 0.9, "a"), (5, 0, 15, 10, 0.9, "b")]))
    assert not f.found


def test_highest_mean_confidence_cluster_wins():
    rows = [
        (0, 0, 10, 10, 0.9, "a"),
        (0, 0, 10, 10, 0.9, "b"),  # mean 0.9, support 2
        (50, 50, 60, 60, 0.8, "a"),
        (50, 50, 60, 60, 0.8, "b"),
        (50, 50, 60, 60, 0.8, "c"),
    ]
    f = fuse_frame(dets(rows))
    np.testing.assert_allclose(f.xyxy_px, [0, 0, 10, 10])


def test_tie_in_confidence_goes_to_larger_support_then_earlier_box():
    rows = [
        (0, 0, 10, 10, 0.5, "a"),
        (0, 0, 10, 10, 0.5, "b"),
        (50, 50, 60, 60, 0.5, "a"),
        (50, 50, 60, 60, 0.5, "b"),
        (50, 50, 60, 60, 0.5, "c"),
    ]
    assert fuse_frame(dets(rows)).support == 3
    rows = [
        (0, 0, 10, 10, 0.5, "a"),
        (0, 0, 10, 10, 0.5, "b"),
        (50, 50, 60, 60, 0.5, "a"),
        (50, 50, 60, 60, 0.5, "b"),
    ]
    np.testing.assert_allclose(fuse_frame(dets(rows)).xyxy_px, [0, 0, 10, 10])


def test_an_expert_contributes_its_best_box_once():
    rows = [(0, 0, 10, 10, 0.9, "a"), (1, 1, 11, 11, 0.1, "a"), (0, 0, 10, 10, 0.7, "b")]
    f = fuse_frame(dets(rows))
    assert f.support == 2 and np.isclose(f.confidence, 0.8)
    np.testing.assert_allclose(f.xyxy_px, [0, 0, 10, 10])


def test_min_support_is_configurable():
    f = fuse_frame(dets([(0, 0, 10, 10, 0.9, "a")]), FusionConfig(min_support=1))
    assert f.support == 1


boxes = st.lists(
    st.tuples(st.floats(0, 100), st.floats(0, 100), st.floats(1, 50), st.floats(1, 50)),
    min_size=1,
    max_size=8,
).map(lambda rs: np.array([[x, y, x + w, y + h] for x, y, w, h in rs]))


@given(boxes, boxes)
@settings(max_examples=60, deadline=None)
def test_iou_symmetric_and_bounded(a, b):
    m = iou_matrix(a, b)
    np.testing.assert_allclose(m, iou_matrix(b, a).T, atol=1e-12)
    assert np.all((m >= 0) & (m <= 1 + 1e-12))
    np.testing.assert_allclose(np.diag(iou_matrix(a, a)), 1.0)


@given(
    boxes,
    st.lists(st.sampled_from("abc"), min_size=8, max_size=8),
    st.lists(st.floats(0, 1), min_size=8, max_size=8),
)
@settings(max_examples=80, deadline=None)
def test_fusion_never_invents_a_box_two_experts_do_not_support(b, experts, conf):
    n = len(b)
    d = Detections(b, conf[:n], experts[:n], 0, 0.0)
    f = fuse_frame(d)
    if not f.found:
        return
    labels = cluster_labels(d.xyxy_px, 0.5)
    # The fused box is the mean of boxes from one linked cluster with >= 2 distinct experts.
    members = [np.flatnonzero(labels == c) for c in range(labels.max() + 1)]
    ok = False
    for idx in members:
        if len(set(d.expert[idx])) >= 2:
            lo, hi = d.xyxy_px[idx].min(axis=0), d.xyxy_px[idx].max(axis=0)
            ok |= bool(np.all(f.xyxy_px >= lo - 1e-3) and np.all(f.xyxy_px <= hi + 1e-3))
    assert ok and f.support >= 2


def test_a_speck_two_experts_see_a_pixel_apart_fuses_and_specks_apart_do_not():
    # Two 4 px boxes of one distant drone, 1 px apart in x and y: IoU 9/23 = 0.39.
    same = dets([(100, 50, 104, 54, 0.9, "a"), (101, 51, 105, 55, 0.8, "b")])
    assert iou_matrix(same.xyxy_px[:1], same.xyxy_px[1:])[0, 0] < 0.5
    assert not fuse_frame(same).found  # the paper's IoU alone (the default)
    f = fuse_frame(same, FusionConfig(min_match_px=8))
    assert f.found and f.support == 2
    np.testing.assert_allclose(f.xyxy_px, [100.5, 50.5, 104.5, 54.5])  # the boxes as they are
    # Two specks 8 px apart are two objects at any size floor this small.
    apart = dets([(100, 50, 104, 54, 0.9, "a"), (108, 50, 112, 54, 0.8, "b")])
    assert not fuse_frame(apart, FusionConfig(min_match_px=8)).found


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(0, 500), st.floats(0, 500), st.floats(0.5, 60), st.floats(0.5, 60)),
        min_size=1,
        max_size=8,
    ),
    st.floats(0, 20),
)
def test_grown_boxes_keep_their_centre_and_only_grow_to_the_floor(rows, side):
    from skytrace.labelling.fusion import at_least

    xyxy = np.array([[x, y, x + w, y + h] for x, y, w, h in rows])
    grown = at_least(xyxy, side)
    np.testing.assert_allclose((grown[:, :2] + grown[:, 2:]) / 2, (xyxy[:, :2] + xyxy[:, 2:]) / 2)
    size, before = grown[:, 2:] - grown[:, :2], xyxy[:, 2:] - xyxy[:, :2]
    np.testing.assert_allclose(size, np.maximum(before, side), atol=1e-9)


def test_an_expert_that_carries_its_size_over_centres_the_box_but_does_not_size_it():
    boxes = dets([(10, 10, 40, 30, 0.9, "motion"), (12, 11, 36, 28, 0.8, "tracker")])
    f = fuse_frame(boxes, carried_size={"tracker"})
    assert f.support == 2
    np.testing.assert_allclose(f.xyxy_px, [9.5, 9.75, 39.5, 29.75])  # mean centre, motion's size
    plain = fuse_frame(boxes, FusionConfig(average_carried_sizes=True), carried_size={"tracker"})
    np.testing.assert_allclose(plain.xyxy_px, fuse_frame(boxes).xyxy_px)  # the paper's mean
    both = dets([(10, 10, 40, 30, 0.9, "tracker"), (12, 11, 36, 28, 0.8, "other")])
    np.testing.assert_allclose(  # nobody measured the size: the plain mean stands
        fuse_frame(both, carried_size={"tracker", "other"}).xyxy_px, fuse_frame(both).xyxy_px
    )


def test_only_the_tracker_among_the_builtin_experts_carries_its_size_over():
    from skytrace.experts.base import build_experts
    from skytrace.labelling.fusion import carried_size_experts

    built = build_experts(["motion", "sky-contrast", "tracker"])
    assert carried_size_experts(built) == {"tracker"}


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, 12), st.integers(0, 12), st.integers(0, 6), st.integers(0, 6)),
        min_size=2,
        max_size=12,
    ),
    st.sampled_from([0.0, 0.3, 0.5, 1.0]),
    st.floats(0.5, 2.0),
)
def test_a_frames_few_boxes_cluster_as_the_numpy_propagation_does(rows, threshold, scale):
    # Small integer boxes scaled: duplicates, touching edges, zero areas and exact ties.
    from skytrace.labelling.fusion import _propagated_labels

    xyxy = np.array([[x, y, x + w, y + h] for x, y, w, h in rows], np.float32) * np.float32(scale)
    np.testing.assert_array_equal(
        cluster_labels(xyxy, threshold), _propagated_labels(xyxy, threshold)
    )


def test_boxes_that_are_not_finite_cluster_as_the_numpy_propagation_does():
    from skytrace.labelling.fusion import _propagated_labels

    xyxy = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [np.nan, 0, 5, 5], [0, 0, 0, 0]], float)
    np.testing.assert_array_equal(cluster_labels(xyxy, 0.5), _propagated_labels(xyxy, 0.5))
    assert cluster_labels(xyxy, 0.5).tolist() == [0, 0, 1, 1]  # unlinked boxes share the last


def _reference_fused(d: Detections, min_support: int = 2) -> tuple[list[float], float, int]:
    """The paper's fusion written the plain numpy way, to check the fast one against."""
    labels = cluster_labels(d.xyxy_px, 0.5)
    best = None
    for c in range(len(labels) and labels.max() + 1):
        idx = np.flatnonzero(labels == c)
        unique = np.unique(d.expert[idx])
        if len(unique) < min_support:
            continue
        chosen = np.sort(
            [
                idx[d.expert[idx] == e][np.argmax(d.confidence[idx[d.expert[idx] == e]])]
                for e in unique
            ]
        )
        key = (float(d.confidence[chosen].mean()), len(unique), -int(chosen[0]))
        if best is None or key > best[0]:
            best = (key, d.xyxy_px[chosen].astype(np.float64).mean(axis=0).tolist())
    return ([np.nan] * 4, 0.0, 0) if best is None else (best[1], best[0][0], best[0][1])


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 6),  # near one another: clusters of several boxes
            st.integers(0, 6),
            st.integers(3, 8),
            st.integers(3, 8),
            st.sampled_from([0.5, 1.0]),  # ties in confidence
            st.sampled_from("abc"),
        ),
        max_size=12,
    )
)
def test_fusion_picks_what_the_plain_numpy_fusion_picks(rows):
    d = dets([(x, y, x + w, y + h, p, e) for x, y, w, h, p, e in rows])
    f = fuse_frame(d)
    box, score, support = _reference_fused(d)
    np.testing.assert_array_equal(f.xyxy_px, box)
    assert (f.confidence, f.support) == (score, support)


def _two_clusters():
    """A cluster at (0, 0) of confidence 0.6 and one at (50, 50) of 0.5, two experts each."""
    rows = [
        (0, 0, 10, 10, 0.6, "a"),
        (0, 0, 10, 10, 0.6, "b"),
        (50, 50, 60, 60, 0.5, "a"),
        (50, 50, 60, 60, 0.5, "b"),
    ]
    return dets(rows)


def test_a_weighed_cluster_that_continues_the_last_box_is_preferred_by_the_continuity_weight():
    """With a classifier's weights (0.5 each here), the cluster that overlaps the previous
    frame's fused box counts ``continuity_weight`` times: it wins at 2 against a cluster
    of a higher confidence, not at 1 (off), and a far stronger newcomer still wins."""
    level = lambda boxes: np.full(len(boxes), 0.5)  # noqa: E731
    last = np.array([48.0, 52.0, 58.0, 61.0])  # overlaps the (50, 50) cluster only
    on, off = FusionConfig(continuity_weight=2.0), FusionConfig(continuity_weight=1.0)
    np.testing.assert_allclose(
        fuse_frame(_two_clusters(), on, level, previous=last).xyxy_px, [50, 50, 60, 60]
    )
    np.testing.assert_allclose(
        fuse_frame(_two_clusters(), off, level, previous=last).xyxy_px, [0, 0, 10, 10]
    )
    np.testing.assert_allclose(fuse_frame(_two_clusters(), on, level).xyxy_px, [0, 0, 10, 10])
    # The classifier calls the newcomer a drone (0.9) and the continuing one not (0.2).
    says = lambda boxes: np.where(boxes[:, 0] < 25, 0.9, 0.2)  # noqa: E731
    np.testing.assert_allclose(
        fuse_frame(_two_clusters(), on, says, previous=last).xyxy_px, [0, 0, 10, 10]
    )


def test_the_continuity_weight_needs_competing_weighed_clusters():
    """Without a classifier's weights (the paper's fusion), or with one cluster, the
    previous box changes nothing."""
    last = np.array([50.0, 50.0, 60.0, 60.0])
    on = FusionConfig(continuity_weight=2.0)
    np.testing.assert_allclose(
        fuse_frame(_two_clusters(), on, previous=last).xyxy_px, [0, 0, 10, 10]
    )
    one = dets([(50, 50, 60, 60, 0.5, "a"), (50, 50, 60, 60, 0.5, "b")])
    assert fuse_frame(one, on, lambda b: np.zeros(len(b)), previous=last).found


def test_detect_and_fuse_weighs_each_frame_against_the_last_fused_box():
    """Two experts see two objects in every frame; the classifier's weights favour the
    object at (0, 0) on frame 0 only and are level after. With the continuity weight the
    track stays on it; without, it goes to the more confident object at (50, 50)."""
    from skytrace.labelling.track2d import detect_and_fuse
    from skytrace.types import Frame

    class Two:
        def __init__(self, name):
            self.name = name

        def detect(self, frames, consensus):
            for f in frames:
                yield Detections(
                    np.array([[0, 0, 10, 10], [50, 50, 60, 60]], np.float32),
                    np.array([0.5, 0.6], np.float32),
                    [self.name] * 2,
                    f.index,
                    f.t_s,
                )

    def prefer(frame, boxes):
        near_origin = boxes[:, 0] < 25
        if frame.index == 0:
            return np.where(near_origin, 1.0, 0.1)
        return np.full(len(boxes), 0.5)

    frames = [Frame(i, i / 30, np.zeros((80, 80), np.uint8)) for i in range(6)]
    for weight, x0 in ((2.0, 0.0), (1.0, 50.0)):
        fused, _ = detect_and_fuse(
            iter(frames),
            [Two("a"), Two("b")],
            FusionConfig(continuity_weight=weight),
            prefer=prefer,
        )
        assert fused[0].xyxy_px[0] == 0.0
        assert [f.xyxy_px[0] for f in fused[1:]] == [x0] * 5
