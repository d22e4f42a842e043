"""The fast paths give the slow paths' answers: histogram MAD, sparse blob sums, threads,
decode-ahead (issue 9's speed work must not move a single box)."""

from __future__ import annotations

import os
import threading
from pathlib import Path
from unittest import mock

import cv2
import numpy as np
import pytest
from conftest import render_small
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from skytrace.experts.base import blobs_from_mask, build_experts, robust_sigma
from skytrace.io.video import iter_frames, prefetch
from skytrace.labelling.fusion import FusionConfig
from skytrace.labelling.track2d import detect_and_fuse
from skytrace.types import Detections, Frame, SkytraceError


@settings(max_examples=200, deadline=None)
@given(arrays(np.uint8, st.integers(1, 400)), st.integers(1, 9))
def test_uint8_robust_sigma_equals_the_sorting_one(values, stride):
    sample = values.reshape(-1)[::stride].astype(np.float32)
    expected = max(1.4826 * float(np.median(np.abs(sample - np.median(sample)))), 0.5)
    assert robust_sigma(values, stride) == expected


def _reference_blobs(mask, score, **kw):
    """The former implementation: a bincount over every pixel of the frame."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    sums = np.bincount(labels.reshape(-1), weights=score.reshape(-1), minlength=n)[1:]
    return n, stats[1:], sums


def test_sparse_blob_sums_equal_the_whole_frame_ones(rng):
    for density in (0.0, 0.001, 0.02, 0.3):
        mask = rng.random((120, 200)) < density
        score = rng.random((120, 200)).astype(np.float32) * 20
        boxes, mean, area = blobs_from_mask(
            mask, score, min_area_px=1, max_area_frac=1.0, max_blobs=10**6
        )
        n, stats, sums = _reference_blobs(mask, score)
        if n <= 1:
            assert len(boxes) == 0
            continue
        # Every reported blob's mean is the reference mean of the component with its box.
        ref = {
            (int(s[0]), int(s[1]), int(s[0] + s[2]), int(s[1] + s[3])): sums[i] / s[4]
            for i, s in enumerate(stats)
        }
        for b, m, a in zip(boxes.astype(int), mean, area, strict=True):
            assert np.float32(ref[tuple(b)]) == m and a >= 1
        # uint8 scores divided inside give the float32 the caller's division gave.
        u8 = (score * 10).astype(np.uint8)
        _, inside, _ = blobs_from_mask(
            mask, u8, min_area_px=1, max_area_frac=1.0, max_blobs=10**6, score_divisor=3.7
        )
        _, outside, _ = blobs_from_mask(
            mask, u8.astype(np.float32) / 3.7, min_area_px=1, max_area_frac=1.0, max_blobs=10**6
        )
        assert np.array_equal(inside, outside)


def test_an_experts_boxes_share_one_name_object_across_frames():
    """A clip's record of raw boxes keeps every row's name: one shared str, not a copy a
    box (np.full made one per row, 60 bytes each for the whole clip)."""
    import pickle

    from skytrace.types import Detections, ExpertBoxes

    # Names unpickled frame by frame (as an expert process sends them) are new objects.
    names = [pickle.loads(pickle.dumps("sky-contrast")) for _ in range(5)]
    frames = [
        Detections.from_boxes(np.zeros((3, 4)), np.ones(3), n, i) for i, n in enumerate(names)
    ]
    column = ExpertBoxes.from_frames(frames).expert
    assert list(column) == ["sky-contrast"] * 15
    assert len({id(n) for n in column}) == 1


@settings(max_examples=150, deadline=None)
@given(
    arrays(np.bool_, st.tuples(st.integers(1, 90), st.integers(1, 40))),
    st.lists(st.integers(0, 89), max_size=6),
)
def test_band_by_band_and_pixel_graph_components_equal_one_pass_over_the_frame(mask, empty_rows):
    """Labelling the rows that hold set pixels band by band, or joining the set pixels to
    their neighbours, gives one full-frame pass's components, stats and raster order, and
    each set pixel its component."""
    from skytrace.experts import base

    mask = mask.copy()
    for r in empty_rows:  # runs of empty rows, long and short, split the bands
        mask[r : r + r % 23] = False
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.view(np.uint8), connectivity=8)
    on = np.flatnonzero(mask)
    for most_sparse_pixels in (-1, mask.size):  # bands only; pixel graph only
        with mock.patch.object(base, "SPARSE_COMPONENT_PIXELS", most_sparse_pixels):
            ours, label_of_on = base._components(mask, on)
        np.testing.assert_array_equal(ours, stats[1:])
        np.testing.assert_array_equal(label_of_on, labels.reshape(-1)[on])


@pytest.mark.parametrize("most_sparse_pixels", [-1, 10**7])
def test_band_by_band_and_pixel_graph_components_equal_one_pass_on_720p_masks(
    rng, monkeypatch, most_sparse_pixels
):
    """The same on frame-sized masks, where OpenCV labels stripes in parallel, and with
    the 8-bit mask's pixels found by OpenCV's scan (blobs_from_mask's way)."""
    from skytrace.experts import base

    monkeypatch.setattr(base, "SPARSE_COMPONENT_PIXELS", most_sparse_pixels)
    for density in (0.0005, 0.01, 0.2):
        mask = cv2.dilate((rng.random((720, 1280)) < density).view(np.uint8), np.ones((3, 3)))
        mask[rng.integers(0, 700) :][: rng.integers(0, 300)] = 0
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        on = base._set_pixels(mask)
        np.testing.assert_array_equal(on, np.flatnonzero(mask))
        for as_given in (mask.astype(bool), mask):
            ours, label_of_on = base._components(as_given, on)
            np.testing.assert_array_equal(ours, stats[1:])
            np.testing.assert_array_equal(label_of_on, labels.reshape(-1)[on])


def test_threads_and_decode_ahead_leave_the_boxes_alone(tmp_path):
    clip = render_small(tmp_path / "c.mp4", duration_s=3.0, birds=2, seed=11)
    names = ("motion", "sky-contrast", "tracker")

    def run(threads, ahead):
        frames = iter_frames(clip, "gray")
        frames = prefetch(frames, 3) if ahead else frames
        fused, counts = detect_and_fuse(
            frames, build_experts(names), FusionConfig(), threads=threads
        )
        return np.array([b.xyxy_px for b in fused]), np.array([b.confidence for b in fused]), counts

    serial = run(1, False)
    for threads, ahead in ((None, True), (2, False), (3, True)):
        other = run(threads, ahead)
        assert np.array_equal(serial[0], other[0], equal_nan=True)
        assert np.array_equal(serial[1], other[1]) and serial[2] == other[2]
    assert np.isfinite(serial[0]).any()


class _Quiet:
    """An expert that never reports anything; ``runs_ahead`` like motion and sky-contrast.
    It fails at ``fail_at``, or stops after ``stop_after`` frames."""

    runs_ahead = True

    def __init__(self, name: str, fail_at: int = -1, stop_after: int = -1) -> None:
        self.name, self.fail_at, self.stop_after = name, fail_at, stop_after
        self.seen: list[int] = []

    def detect(self, frames, consensus):
        for f in frames:
            if f.index == self.fail_at:
                raise ValueError(f"frame {f.index} is broken")
            if f.index == self.stop_after:
                return
            self.seen.append(f.index)
            yield Detections.empty(f.index, f.t_s)


def test_a_run_ahead_expert_that_fails_or_stops_short_fails_the_clip_in_the_caller():
    frames = [Frame(i, i / 30, np.zeros((8, 8), np.uint8)) for i in range(40)]
    with pytest.raises(ValueError, match="frame 5 is broken"):
        detect_and_fuse(
            iter(frames), [_Quiet("a", fail_at=5), _Quiet("b")], FusionConfig(), threads=2
        )
    with pytest.raises(SkytraceError, match="'a' stopped before the clip ended"):
        detect_and_fuse(
            iter(frames), [_Quiet("a", stop_after=7), _Quiet("b")], FusionConfig(), threads=2
        )
    # Every frame reaches both, in order, and the threads are gone afterwards.
    a, b = _Quiet("a"), _Quiet("b")
    fused, _ = detect_and_fuse(iter(frames), [a, b], FusionConfig(), threads=2)
    assert len(fused) == 40 and a.seen == b.seen == list(range(40))
    mine = ("skytrace-a", "skytrace-b", "skytrace-expert")
    assert not [t for t in threading.enumerate() if t.name.startswith(mine)]


@settings(max_examples=60, deadline=None)
@given(
    st.sampled_from([2, 3, 4, 8, 16]),
    st.integers(1, 12),
    st.integers(1, 12),
    st.integers(0, 2**32 - 1),
    st.booleans(),
)
def test_shrink_equals_opencvs_area_average(factor, rows, cols, seed, extremes):
    from skytrace.experts.base import shrink

    rng = np.random.default_rng(seed)
    shape = (rows * factor + (seed % 2) * (factor > 2), cols * factor)  # some not divisible
    image = rng.integers(0, 256, shape).astype(np.uint8)
    if extremes:  # blocks of 0 and 255 only: the sums land on halves, where rounding differs
        image = (image > 127).astype(np.uint8) * 255
    want = cv2.resize(
        image,
        (max(shape[1] // factor, 1), max(shape[0] // factor, 1)),
        interpolation=cv2.INTER_AREA,
    )
    np.testing.assert_array_equal(shrink(image, factor), want)


@settings(max_examples=40, deadline=None)
@given(
    st.sets(st.sampled_from([2, 3, 4, 8, 16]), min_size=1, max_size=4),
    st.integers(1, 4),
    st.integers(1, 4),
    st.integers(0, 2**32 - 1),
    st.booleans(),
)
def test_shrinking_to_several_factors_at_once_equals_each_alone(
    factors, rows, cols, seed, extremes
):
    """The 1/16 image summed from the 1/4 image's block sums is the one from the frame."""
    from skytrace.experts.base import shrink_many

    rng = np.random.default_rng(seed)
    shape = (rows * 16 + (seed % 2) * 4, cols * 16)  # some not divisible by 16, all by 4
    image = rng.integers(0, 256, shape).astype(np.uint8)
    if extremes:
        image = (image > 127).astype(np.uint8) * 255
    got = shrink_many(image, factors)
    assert sorted(got) == sorted(factors)
    for factor, small in got.items():
        want = cv2.resize(
            image,
            (max(shape[1] // factor, 1), max(shape[0] // factor, 1)),
            interpolation=cv2.INTER_AREA,
        )
        np.testing.assert_array_equal(small, want, err_msg=f"factor {factor}")


def _rings() -> set[str]:
    from skytrace.experts.worker import _shared_dir

    # This process's rings only: other tests' labellers may map theirs meanwhile.
    return {p.name for p in Path(_shared_dir()).glob(f"skytrace-frames-{os.getpid()}-*")}


def test_experts_in_child_processes_give_the_boxes_of_threads_and_leave_nothing(tmp_path):
    clip = render_small(tmp_path / "c.mp4", duration_s=3.0, birds=2, seed=12)
    names = ("motion", "sky-contrast", "tracker")
    before = _rings()

    def run(processes):
        raw = []
        fused, counts = detect_and_fuse(
            prefetch(iter_frames(clip, "gray"), 3),
            # Motion reading 15 frames ahead (its future cut): a child answering late too.
            build_experts(names, {"motion": {"cut_to_future": True}}),
            FusionConfig(),
            threads=2,
            record=raw,
            processes=processes,
        )
        return np.array([b.xyxy_px for b in fused]), raw, counts

    threads = run(0)
    for processes in (1, 2):  # motion alone, then motion and sky-contrast, in children
        other = run(processes)
        assert np.array_equal(threads[0], other[0], equal_nan=True)
        assert threads[2] == other[2]
        for a, b in zip(threads[1], other[1], strict=True):
            assert np.array_equal(a.xyxy_px, b.xyxy_px) and list(a.expert) == list(b.expert)
            assert np.array_equal(a.confidence, b.confidence)
    assert np.isfinite(threads[0]).any() and threads[2]["motion"] > 0
    assert _rings() == before


class _Late:
    """An expert that answers frame t only after it has taken frame t + ``delay_frames``
    (as the motion expert's future cut does), boxing each frame where its index says."""

    runs_ahead = True

    def __init__(self, delay: int) -> None:
        self.name, self.delay_frames = "late", delay

    def detect(self, frames, consensus):
        waiting: list[Frame] = []
        for f in frames:
            waiting.append(f)
            if len(waiting) > self.delay_frames:
                yield self._found(waiting.pop(0))
        for f in waiting:
            yield self._found(f)

    @staticmethod
    def _found(f: Frame) -> Detections:
        box = np.array([[f.index, 0, f.index + 4, 4]], np.float32)
        return Detections.from_boxes(box, np.ones(1, np.float32), "late", f.index, f.t_s)


def test_an_expert_that_answers_late_gets_every_frame_fused_in_order(rng):
    """Lock-step (one thread) or not, each frame's detections are that frame's, the last
    frames' included, with other experts beside it."""
    frames = [Frame(i, i / 30, rng.integers(0, 255, (24, 32), dtype=np.uint8)) for i in range(30)]
    for threads in (1, 2):
        raw: list[Detections] = []
        fused, counts = detect_and_fuse(
            iter(frames),
            [_Late(7), _Quiet("b")],
            FusionConfig(min_support=1),
            threads=threads,
            record=raw,
        )
        assert counts["late"] == 30 and [d.frame_index for d in raw] == list(range(30))
        for d in raw:
            np.testing.assert_array_equal(d.xyxy_px[:, 0], [d.frame_index])


def test_motions_future_cut_gives_the_same_boxes_in_lock_step_threads_and_alone(tmp_path):
    """The motion expert that reads 15 frames ahead: the driver with one thread or more
    gives the boxes the expert gives pulled alone over the same frames (and the clip's
    head)."""
    from skytrace.experts.motion import MotionConfig, MotionExpert

    clip = render_small(tmp_path / "c.mp4", duration_s=3.0, birds=2, seed=12)
    options = {"motion": {"cut_to_future": True}}

    def run(threads, processes):
        raw: list[Detections] = []
        detect_and_fuse(
            iter_frames(clip, "gray"),
            build_experts(("motion", "sky-contrast", "tracker"), options),
            FusionConfig(),
            threads=threads,
            record=raw,
            processes=processes,
        )
        return [d[np.array([e == "motion" for e in d.expert], bool)] for d in raw]

    class _Head:
        def __init__(self, head):
            self._head = head

        def latest(self):
            return None

        def head(self):
            return self._head

    frames = list(iter_frames(clip, "gray"))
    expert = MotionExpert(MotionConfig(cut_to_future=True))
    alone = list(expert.detect(iter(frames), _Head(frames[: expert.lookahead_frames])))
    assert sum(len(d) for d in alone) > 0
    # In a child process too: test_experts_in_child_processes_give_the_boxes_of_threads_...
    # runs it there (one test making rings at a time).
    for threads, processes in ((1, 0), (2, 0)):
        driven = run(threads, processes)
        assert len(driven) == len(alone)
        for a, b in zip(alone, driven, strict=True):
            assert a.frame_index == b.frame_index
            np.testing.assert_array_equal(a.xyxy_px, b.xyxy_px)
            np.testing.assert_array_equal(a.confidence, b.confidence)


def test_label_moves_experts_into_processes_on_long_clips_only_with_the_same_result(
    tmp_path, monkeypatch
):
    from skytrace.experts import worker
    from skytrace.labelling import track2d
    from skytrace.run.label import (
        EXPERT_PROCESS_MIN_FRAMES,
        LabelConfig,
        expert_processes,
        label_video,
    )

    long = EXPERT_PROCESS_MIN_FRAMES
    assert expert_processes(None, long - 1, 3) == 0 and expert_processes(None, long, 3) == 3
    assert expert_processes(0, 10 * long, 3) == 0 and expert_processes(1, 5, 3) == 1
    with pytest.raises(SkytraceError, match="expert_processes must be >= 0"):
        LabelConfig(expert_processes=-1)
    started = []

    class Counted(worker.ExpertProcess):
        def __init__(self, expert, *args):
            started.append(expert.name)
            super().__init__(expert, *args)

    monkeypatch.setattr(track2d, "ExpertProcess", Counted)
    monkeypatch.setattr(cv2, "getNumThreads", lambda: 2)  # as on the 2 cores CI has
    clip = render_small(tmp_path / "c.mp4", duration_s=2.0, seed=13)
    here, there = (
        label_video(clip, LabelConfig(drone_class="dji-mavic-3", expert_processes=n))
        for n in (0, 2)
    )
    assert np.array_equal(here.track3d.state, there.track3d.state, equal_nan=True)
    assert here.detections_per_expert == there.detections_per_expert
    assert started == ["motion", "sky-contrast"]  # the tracker reads the consensus: it stays
    assert np.isfinite(here.track3d.state).any()


class _ThreadsSeen:
    """An expert that reads the consensus (so it stays in the driver) and notes how many
    threads OpenCV has in the driver at each frame."""

    name = "threads-seen"

    def __init__(self) -> None:
        self.seen: list[int] = []

    def detect(self, frames, consensus):
        for f in frames:
            self.seen.append(cv2.getNumThreads())
            yield Detections.empty(f.index, f.t_s)


def test_the_driver_gives_opencvs_threads_to_its_children_while_they_run():
    frames = [Frame(i, i / 30, np.zeros((8, 8), np.uint8)) for i in range(12)]
    before = cv2.getNumThreads()
    cv2.setNumThreads(4)  # as on 4 cores: 2 children leave the driver 2
    try:
        for processes, expected in ((0, 4), (1, 3), (2, 2)):
            seen = _ThreadsSeen()
            detect_and_fuse(
                iter(frames),
                [_Quiet("a"), _Quiet("b"), seen],
                FusionConfig(),
                threads=3,
                processes=processes,
            )
            assert set(seen.seen) == {expected}, processes
            assert cv2.getNumThreads() == 4  # given back after the clip
        cv2.setNumThreads(2)  # 2 cores, 2 children: one thread, never none
        seen = _ThreadsSeen()
        detect_and_fuse(
            iter(frames), [_Quiet("a"), _Quiet("b"), seen], FusionConfig(), threads=2, processes=2
        )
        assert set(seen.seen) == {1} and cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(before)


class _HeadSeen(_Quiet):
    """Looks ahead at nothing; notes, frame by frame, how many head frames the driver holds."""

    def __init__(self) -> None:
        super().__init__("head-seen")
        self.held: list[int] = []

    def detect(self, frames, consensus):
        for f in frames:
            self.held.append(len(consensus.head()))
            yield Detections.empty(f.index, f.t_s)


def test_the_driver_lets_the_head_go_at_once_when_only_its_children_look_ahead(rng):
    from skytrace.experts.motion import MotionExpert

    # Frames past the head and the window fed ahead (motion reads 15 frames ahead) are fed
    # after the head is let go, whoever holds it.
    frames = [Frame(i, i / 30, rng.integers(0, 256, (48, 64), dtype=np.uint8)) for i in range(120)]
    for processes, first_held in ((1, 0), (0, 60)):  # motion's head: 2 x 30 frames
        seen = _HeadSeen()
        detect_and_fuse(
            iter(frames), [MotionExpert(), seen], FusionConfig(), threads=2, processes=processes
        )
        assert seen.held[0] == first_held and seen.held[-1] == 0, processes


class _Exits(_Quiet):
    """Ends its process at ``exit_at`` (a crash the child cannot report)."""

    def __init__(self, name: str, exit_at: int) -> None:
        super().__init__(name)
        self.exit_at = exit_at

    def detect(self, frames, consensus):
        for f in frames:
            if f.index == self.exit_at:
                os._exit(3)
            yield Detections.empty(f.index, f.t_s)


def test_an_expert_that_fails_in_its_process_fails_the_clip_in_the_caller():
    from skytrace.experts.worker import can_move

    frames = [Frame(i, i / 30, np.full((8, 8), i, np.uint8)) for i in range(40)]
    assert can_move(_Quiet("a")) and not can_move(build_experts(["tracker"])[0])
    cases = [
        (_Quiet("a", fail_at=5), ValueError, "frame 5 is broken"),
        (_Quiet("a", stop_after=7), SkytraceError, "'a' stopped before the clip ended"),
        (_Exits("a", exit_at=9), SkytraceError, "'a': its process ended without an answer"),
    ]
    before = _rings()
    with mock.patch("skytrace.experts.worker._shared_dir", return_value="/nonexistent/shm"):
        with pytest.raises(SkytraceError, match="cannot map a ring of .* expert_processes = 0"):
            detect_and_fuse(
                iter(frames), [_Quiet("a"), _Quiet("b")], FusionConfig(), threads=2, processes=2
            )
    for expert, error, message in cases:
        with pytest.raises(error, match=message):
            detect_and_fuse(
                iter(frames), [expert, _Quiet("b")], FusionConfig(), threads=2, processes=2
            )
    assert _rings() == before


def test_prefetch_keeps_order_raises_where_the_producer_failed_and_stops_early():
    assert list(prefetch(iter(range(100)), 2)) == list(range(100))

    def failing():
        yield 1
        yield 2
        raise ValueError("frame 3 is broken")

    got = []
    with pytest.raises(ValueError, match="frame 3"):
        for x in prefetch(failing(), 4):
            got.append(x)
    assert got == [1, 2]

    produced = []

    def endless():
        i = 0
        while True:
            produced.append(i)
            yield i
            i += 1

    stream = prefetch(endless(), 2)
    assert [next(stream) for _ in range(5)] == [0, 1, 2, 3, 4]
    stream.close()  # the producer thread ends instead of decoding forever
    assert not any(t.name == "skytrace-decode" for t in threading.enumerate())
    assert len(produced) <= 5 + 2 + 2


def test_crop_sampler_classifies_in_batches_with_the_same_answers(rng):
    from skytrace.labelling.classify import CropSampler, make_classifier
    from skytrace.types import Frame, FusedBox

    classifier = make_classifier("patch")
    frames = [Frame(i, i / 30, rng.integers(0, 255, (120, 160), dtype=np.uint8)) for i in range(40)]
    boxes = [
        FusedBox(f.index, f.t_s, np.array([40.0 + i, 50, 60 + i, 62]), 0.9, 2)
        for i, f in enumerate(frames)
    ]

    def run(batch: int):
        sampler = CropSampler(classifier, sample_hz=15.0, batch=batch)
        for f, b in zip(frames, boxes, strict=True):
            sampler(f, b)
        assert len(sampler.crops) < batch  # classified as they came
        return sampler.predictions()

    whole, batched = run(10**6), run(3)
    assert len(whole) == len(batched) == 20
    for a, b in zip(whole, batched, strict=True):
        assert (a.frame_index, a.t_s) == (b.frame_index, b.t_s)
        assert np.array_equal(a.category_p, b.category_p) and np.array_equal(a.type_p, b.type_p)


def test_frame_sized_buffers_come_from_the_heap_once_freed_memory_is_kept():
    """After :func:`reuse_freed_memory`, an 8 MB buffer (a 4K float frame) is served from
    glibc's heap, not a fresh mmap: mallinfo2's count of mmapped blocks does not grow."""
    import ctypes

    from skytrace.run.heap import reuse_freed_memory

    try:
        libc = ctypes.CDLL(None)
        mallinfo2 = libc.mallinfo2
    except (OSError, AttributeError):
        pytest.skip("not glibc >= 2.33")

    class MallInfo2(ctypes.Structure):
        _fields_ = [
            (name, ctypes.c_size_t)
            for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks")
            + ("fsmblks", "uordblks", "fordblks", "keepcost")
        ]

    mallinfo2.restype = MallInfo2
    assert reuse_freed_memory() is True
    before = mallinfo2().hblks
    buffers = [np.ones(8 << 20, np.uint8) for _ in range(3)]
    assert mallinfo2().hblks <= before
    del buffers


def test_freed_frames_kept_for_reuse_go_back_to_the_os_when_released():
    """A clip's head freed under :func:`reuse_freed_memory` stays resident until
    :func:`release_freed_memory` (linux: VmRSS)."""
    from pathlib import Path

    from skytrace.run.heap import release_freed_memory, reuse_freed_memory

    status = Path("/proc/self/status")
    if not status.exists() or not reuse_freed_memory():
        pytest.skip("needs glibc's malloc and /proc")

    def rss_mb() -> float:
        line = next(x for x in status.read_text().splitlines() if x.startswith("VmRSS:"))
        return int(line.split()[1]) / 1024

    head = [np.full((720, 1280), i, np.uint8) for i in range(60)]  # 55 MB, pages touched
    with_head = rss_mb()
    del head
    kept = rss_mb()
    assert release_freed_memory()
    released = rss_mb()
    assert kept > with_head - 10  # freed, but kept for the next frames
    assert released < kept - 30


def test_recorder_packs_frames_into_the_columns_a_list_would_give(rng):
    from skytrace.types import Detections, ExpertBoxes, ExpertBoxesRecorder

    frames = [
        Detections(
            rng.uniform(0, 100, (k, 4)), rng.random(k), rng.choice(["motion", "tracker"], k), i
        )
        for i, k in enumerate(rng.integers(0, 4, 23))
    ]
    whole = ExpertBoxes.from_frames(frames)
    for chunk in (1, 5, 100):
        recorder = ExpertBoxesRecorder(chunk)
        for d in frames:
            recorder.append(d)
        packed = recorder.boxes()
        for name in ("frame_index", "xyxy_px", "confidence", "expert"):
            assert np.array_equal(getattr(packed, name), getattr(whole, name)), name
        assert len(recorder.boxes()) == len(whole)  # asking twice changes nothing
    assert len(ExpertBoxesRecorder().boxes()) == 0


@settings(max_examples=150, deadline=None)
@given(
    arrays(np.uint8, st.tuples(st.integers(2, 40), st.integers(2, 60))),
    st.floats(0.0, 8.0),
    st.integers(0, 2**31 - 1),
)
def test_clutter_at_pixels_and_in_windows_equals_the_whole_frame_map(background, shift, seed):
    """The motion expert's |∇B|·shift, computed at chosen pixels (edges and corners
    included) or in a window, is the whole-frame map's float32 number there, bit for bit."""
    from skytrace.experts.motion import clutter_at, clutter_map, clutter_window

    whole = clutter_map(background, shift)
    h, w = background.shape
    rng = np.random.default_rng(seed)
    ys = np.concatenate([[0, h - 1, 0, h - 1], rng.integers(0, h, 20)]).astype(np.int32)
    xs = np.concatenate([[0, 0, w - 1, w - 1], rng.integers(0, w, 20)]).astype(np.int32)
    np.testing.assert_array_equal(clutter_at(background, xs, ys, shift), whole[ys, xs])
    y0, x0 = int(rng.integers(0, h)), int(rng.integers(0, w))
    y1, x1 = int(rng.integers(y0 + 1, h + 1)), int(rng.integers(x0 + 1, w + 1))
    np.testing.assert_array_equal(
        clutter_window(background, shift, y0, y1, x0, x1), whole[y0:y1, x0:x1]
    )


@settings(max_examples=150, deadline=None)
@given(
    arrays(np.uint8, st.tuples(st.integers(2, 40), st.integers(2, 60))),
    st.integers(0, 2**31 - 1),
    st.floats(0.0, 40.0),
    st.floats(0.0, 8.0),
)
def test_clutter_candidates_hold_every_pixel_that_passes_the_exact_test(
    background, seed, thresh, shift
):
    """The 8-bit bound of the dense path never drops a pixel with diff > thresh + |∇B|·shift
    (the whole-frame float32 map), and the exact test on its candidates gives that mask."""
    from skytrace.experts.motion import clutter_at, clutter_candidates, clutter_map

    rng = np.random.default_rng(seed)
    diff = rng.integers(0, 256, background.shape).astype(np.uint8)
    diff[rng.random(diff.shape) < 0.5] = np.uint8(min(int(thresh) + 1, 255))  # near the edge
    exact = diff.astype(np.float32) > clutter_map(background, shift) + np.float32(thresh)
    _, over = cv2.threshold(diff, thresh, 255, cv2.THRESH_BINARY)
    candidates = clutter_candidates(diff, background, over, thresh, shift) > 0
    assert not (exact & ~candidates).any()
    ys, xs = np.nonzero(candidates)
    passed = diff[ys, xs].astype(np.float32) > clutter_at(background, xs, ys, shift) + np.float32(
        thresh
    )
    tested = np.zeros_like(exact)
    tested[ys[passed], xs[passed]] = True
    np.testing.assert_array_equal(tested, exact)


def test_motion_boxes_are_the_same_with_the_clutter_map_computed_whole_or_sparse(rng, monkeypatch):
    """Frames with a few moving specks over textured and flat background: the motion
    expert's boxes and scores with the clutter term computed at the changed pixels only
    (the default below SPARSE_CLUTTER_FRACTION) equal those with the whole-frame map."""
    from skytrace.experts import motion

    background = cv2.GaussianBlur(rng.integers(0, 255, (180, 320)).astype(np.uint8), (0, 0), 3)
    background[:, :160] = 120  # half flat sky, half texture
    cases = []
    for k in range(12):
        frame = cv2.add(background, rng.normal(0, 2, background.shape).astype(np.int8), dtype=0)
        for _ in range(4):
            y, x = rng.integers(2, 170), rng.integers(2, 310)
            frame[y : y + 5, x : x + 6] = rng.integers(0, 60)
        frame[0, k * 20 : k * 20 + 8] = 0  # a speck on the frame's edge
        cases.append(frame)
    cfg = motion.MotionConfig()

    def boxes(fraction):
        monkeypatch.setattr(motion, "SPARSE_CLUTTER_FRACTION", fraction)
        return [
            motion._changed(f, background, cfg, cfg.max_blobs, cfg.max_area_frac) for f in cases
        ]

    sparse, dense = boxes(1.0), boxes(-1.0)
    assert sum(len(b) for b, _ in dense) >= len(cases)  # the specks are found
    for (bs, ss), (bd, sd) in zip(sparse, dense, strict=True):
        np.testing.assert_array_equal(bs, bd)
        np.testing.assert_array_equal(ss, sd)


def test_box_model_linearize_equals_its_prediction_jacobian_and_noise(rng):
    """One pass for the filter's h, H and R gives what the three separate calls give."""
    from skytrace.labelling import drones
    from skytrace.refine.config import RefineConfig
    from skytrace.refine.observation import BoxShapeModel
    from skytrace.types import Intrinsics

    model = BoxShapeModel(
        Intrinsics(1000.0, 1000.0, 640.0, 360.0, 1280, 720),
        drones.get("dji-mavic-3"),
        RefineConfig(),
    )
    for _ in range(20):
        x = np.concatenate([rng.normal(0, 5, 2), rng.uniform(5, 80, 1), rng.normal(0, 4, 3)])
        zhat, jac, noise = model.linearize(x)
        np.testing.assert_allclose(zhat, model.h(x), rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(jac, model.jacobian(x), rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(noise, model.noise(x), rtol=1e-12, atol=1e-9)


class _FrameSpy:
    """An expert that finds nothing and notes each frame it is given in ``events``."""

    name = "frame-spy"
    events: list[str] = []

    def detect(self, frames, consensus):
        for frame in frames:
            _FrameSpy.events.append(f"frame {frame.index}")
            yield Detections.empty(frame.index, frame.t_s)


def test_the_later_stages_are_imported_after_the_first_frame_not_during_the_head(monkeypatch):
    """The background import of the refinement's scipy modules holds the interpreter lock
    while the clip's head decodes and the expert processes start: it waits for the first
    fused frame, and is done when labelling returns."""
    import types

    import skytrace.run.label as label
    from skytrace import registry
    from skytrace.labelling.classify import ClassifyConfig

    events = _FrameSpy.events = []
    monkeypatch.setitem(registry._BUILTIN["experts"], "frame-spy", f"{__name__}:_FrameSpy")
    fake = types.SimpleNamespace(import_module=lambda name: events.append(f"import {name}"))
    monkeypatch.setattr(label, "importlib", fake)
    frames = [np.full((48, 64), 120, np.uint8) for _ in range(12)]
    cfg = label.LabelConfig(
        experts=("frame-spy", "sky-contrast"),
        classify=ClassifyConfig(classifier=None),
        expert_processes=0,
        expert_threads=1,
    )
    label.label_frames(frames, 30.0, cfg)
    imports = [i for i, e in enumerate(events) if e.startswith("import")]
    assert [events[i] for i in imports] == [f"import {m}" for m in label.LATER_IMPORTS]
    assert events.index("frame 0") < imports[0]
    assert not [t for t in threading.enumerate() if t.name == "skytrace-imports"]
