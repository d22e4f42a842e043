"""The 2D track of one clip: K experts in lock-step, fused per frame, smoothed (paper III-B, IV-A).

:func:`detect_and_fuse` runs the experts over one stream of decoded frames, fuses each
frame's boxes (:mod:`skytrace.labelling.fusion`) and feeds the latest consensus back to
experts that re-initialise from it (the tracker). :func:`track_from_fused` turns the
fused boxes into a :class:`~skytrace.types.Track2D` with B-spline-smoothed centres and
sizes (:mod:`skytrace.labelling.spline`).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import itertools
import queue
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol

import cv2
import numpy as np

from skytrace.experts.base import Expert
from skytrace.experts.worker import ExpertProcess, FrameRing, can_move
from skytrace.geometry import boxes
from skytrace.io.video import replayed
from skytrace.labelling.fusion import FusionConfig, carried_size_experts, fuse_frame
from skytrace.labelling.spline import SplineConfig, jumps, smooth_track
from skytrace.run.heap import release_freed_memory
from skytrace.types import Detections, Frame, FusedBox, SkytraceError, Track2D

Progress = Callable[[int, int], None]  # (frames done, frames in all)


class DetectionsSink(Protocol):
    """Where every frame's raw detections go: a list, or an ExpertBoxesRecorder."""

    def append(self, detections: Detections, /) -> None: ...


class _LatestConsensus:
    """Holds the last fused box with support, for experts that re-initialise from it, and
    the head of the clip for experts that look ahead (:func:`skytrace.experts.base.head_frames`)."""

    def __init__(self, head: Sequence[Frame] = ()) -> None:
        self.box: FusedBox | None = None
        self.raw: Detections | None = None
        self._head = head

    def latest(self) -> FusedBox | None:
        return self.box

    def previous(self) -> Detections | None:
        return self.raw

    def head(self) -> Sequence[Frame]:
        return self._head

    def forget_head(self) -> None:
        """Experts take the head when they start; past it, it is only memory (60 frames at
        4K are 500 MB of grey)."""
        self._head = ()


class _Slot:
    """One-frame hand-over so every expert sees the same decoded frame in lock-step."""

    frame: Frame | None = None

    def stream(self) -> Iterator[Frame]:
        while self.frame is not None:
            yield self.frame


def detect_and_fuse(
    frames: Iterator[Frame],
    experts: Sequence[Expert],
    fusion: FusionConfig,
    progress: Progress | None = None,
    total: int = 0,
    record: DetectionsSink | None = None,
    on_fused: Callable[[Frame, FusedBox], None] | None = None,
    prefer: Callable[[Frame, np.ndarray], np.ndarray] | None = None,
    threads: int | None = 1,
    backfill_frames: int = 0,
    backfill_max_bytes: int | None = None,
    processes: int = 0,
) -> tuple[list[FusedBox], dict[str, int]]:
    """Run the experts in lock-step over ``frames`` and fuse each frame's boxes.

    With ``record``, every frame's raw detections (all experts) are appended to it,
    so studies can re-fuse subsets of experts without running them again. ``on_fused``
    sees every frame with its fused box while the frame is still decoded (crops for the
    classifier are cut there, so no frame has to be kept). ``prefer(frame, boxes)`` weighs
    competing clusters (see :func:`skytrace.labelling.fusion.fuse_frame`), each frame's
    against the last frame's fused box where ``fusion.continuity_weight`` asks (the frames
    the backfill fuses again are weighed without it).

    With ``backfill_frames``, the last that many frames are kept (the images of those
    without a box, up to ``backfill_max_bytes`` of them), and where a box is fused
    after frames without one, experts with ``track_back`` follow it back through them
    (:class:`_Backfill`); those frames are fused again with the boxes they add. Their raw
    detections reach ``record`` once they leave that window, ``on_fused`` sees only the
    forward pass, and no frame after the gap changes.

    Up to ``processes`` of the experts that run ahead run each in a child process, given
    the frames through shared memory (:mod:`skytrace.experts.worker`): the same
    detections, without their share of this process's interpreter lock. An expert with
    ``delay_frames`` (it answers a frame once it has read that many later ones) always
    runs ahead, in a thread where no child takes it, and is fed that many frames further
    ahead: the frames held grow by as many.
    """
    slot = _Slot()
    # None: one thread per expert, at most as many as OpenCV's own threads (the cores; 1 in
    # a worker process of a parallel run, where the workers already fill the cores).
    workers = min(len(experts), cv2.getNumThreads()) if threads is None else max(1, threads)
    batched = [i for i, e in enumerate(experts) if callable(getattr(e, "detect_batch", None))]
    # Experts that look ahead get the clip's first frames before the lock-step starts; the
    # same frames are then replayed to every expert, so only this many are ever held.
    lookahead = max((int(getattr(e, "lookahead_frames", 0)) for e in experts), default=0)
    # Experts with ``detect_batch`` (learned detectors: no state across frames) see frames
    # in chunks of their ``batch_size``, run before the frame-by-frame experts step through
    # the chunk; those keep their lock-step and their per-frame consensus.
    chunk = max((int(getattr(experts[i], "batch_size", 1)) for i in batched), default=1)
    # Experts that never read the consensus (``runs_ahead``) need not wait for fusion: with
    # threads to spare each runs in its own thread, up to RUN_AHEAD_FRAMES ahead, so a slow
    # one no longer holds every frame's fusion and the other experts back.
    # An expert that answers frame t only after later frames (``delay_frames``) cannot step
    # in lock-step: it runs ahead whatever the threads, fed that many frames further ahead.
    delays = {i: int(getattr(e, "delay_frames", 0)) for i, e in enumerate(experts)}
    delay = max(delays.values(), default=0)
    ahead_ix = [
        i
        for i, e in enumerate(experts)
        if i not in batched and (delays[i] > 0 or (workers > 1 and getattr(e, "runs_ahead", False)))
    ]
    # Checked (each pickled once) only where children are wanted.
    moved = [i for i in ahead_ix if can_move(experts[i])][:processes] if processes > 0 else []
    # A child's frame slot is written again this many frames later: after the frames fed
    # ahead of the one fused, and a batch pulled at once, have all been answered.
    fed_ahead = RUN_AHEAD_FRAMES + delay
    ring = FrameRing(fed_ahead + chunk + 1)
    ahead: dict[int, _RunAhead | ExpertProcess] = {}
    children: dict[int, ExpertProcess] = {}
    try:
        # The children start first: they import while this process decodes the head.
        for i in moved:
            children[i] = ExpertProcess(experts[i], ring)
        frames = iter(frames)
        head = list(itertools.islice(frames, lookahead))
        consensus = _LatestConsensus(head)
        # The consensus holds the head until forget_head; the replay lets go frame by frame.
        frames = replayed(list(head), frames)
        del head
        for i in ahead_ix:
            if i in children:
                children[i].start(consensus.head())
                ahead[i] = children[i]
            else:
                ahead[i] = _RunAhead(experts[i], consensus)
        # Where only children looked ahead, they have their copies: from here on the head's
        # frames go as they are replayed, not all at its end (55 MB at 720p held meanwhile).
        if not any(
            getattr(e, "lookahead_frames", 0) for i, e in enumerate(experts) if i not in children
        ):
            consensus.forget_head()
    except BaseException:
        for a in {**children, **ahead}.values():
            a.close()
        ring.close()
        raise
    # Each child keeps a core busy; OpenCV's threads in this process would only contend
    # with them for the rest (2 cores, 2 children: 1.3 ms less CPU a frame on one thread,
    # 8-13 % more frames/s). Given back when the clip is done.
    cv_threads = cv2.getNumThreads()
    if moved:
        cv2.setNumThreads(max(1, cv_threads - len(moved)))
    streaming = [i for i in range(len(experts)) if i not in batched and i not in ahead]
    streams = [experts[i].detect(slot.stream(), consensus) for i in streaming]
    fused: list[FusedBox] = []
    counts = {e.name: 0 for e in experts}
    # The lock-step experts run side by side (OpenCV and numpy release the GIL). Each
    # expert's generator runs on one thread at a time and every expert has answered a
    # frame before it is fused, so the result is the sequential one.
    pool = (
        ThreadPoolExecutor(min(workers, len(streams)), "skytrace-expert")
        if workers > 1 and len(streams) > 1
        else None
    )
    step = (lambda: list(pool.map(next, streams))) if pool else (lambda: [next(s) for s in streams])

    def fed(frames: Iterator[Frame]) -> Iterator[Frame]:
        """The frames, each handed to the run-ahead experts that many frames earlier."""
        window: collections.deque[Frame] = collections.deque()
        for frame in frames:
            for a in ahead.values():
                a.feed(frame)
            window.append(frame)
            if len(window) > fed_ahead:
                yield window.popleft()
        # No more frames: an expert that answers late answers its last frames now.
        for a in ahead.values():
            a.finish()
        yield from window

    def in_order() -> Iterator[tuple[Frame, list[Detections]]]:
        """Each frame with every expert's detections, in the experts' order."""
        it = fed(frames) if ahead else iter(frames)
        while True:
            block = list(itertools.islice(it, chunk))
            if not block:
                return
            by_batch = {i: list(experts[i].detect_batch(block)) for i in batched}  # type: ignore[attr-defined]
            for j, frame in enumerate(block):
                slot.frame = frame
                mine = iter(step())
                yield (
                    frame,
                    [
                        by_batch[i][j]
                        if i in by_batch
                        else ahead[i].result(frame)
                        if i in ahead
                        else next(mine)
                        for i in range(len(experts))
                    ],
                )

    carried = carried_size_experts(experts)
    backward = [e for e in experts if callable(getattr(e, "track_back", None))]
    backfill = (
        _Backfill(
            backward,
            fused,
            counts,
            fusion,
            prefer,
            record,
            backfill_frames,
            carried,
            backfill_max_bytes,
        )
        if backward and backfill_frames > 0
        else None
    )
    last_box: np.ndarray | None = None
    try:
        for n, (frame, parts) in enumerate(in_order(), start=1):
            if n == lookahead + 1:
                consensus.forget_head()
                if lookahead:
                    release_freed_memory()  # the head, which nothing will reuse
            for e, d in zip(experts, parts, strict=True):
                counts[e.name] += len(d)
            raw = dataclasses.replace(
                Detections.concat(parts), frame_index=frame.index, t_s=frame.t_s
            )
            consensus.raw = raw
            box = _fused(frame, raw, fusion, prefer, carried, last_box)
            last_box = box.xyxy_px if box.found else None
            if box.found:
                consensus.box = box
            fused.append(box)
            if backfill is not None:
                backfill.add(frame, raw)
            elif record is not None:
                record.append(raw)
            if on_fused is not None:
                on_fused(frame, box)
            if progress is not None:
                progress(n, total)
        if backfill is not None:
            backfill.flush()
    finally:
        for a in ahead.values():
            a.close()
        ring.close()
        cv2.setNumThreads(cv_threads)
        if pool is not None:
            pool.shutdown()
        slot.frame = None
        for s in streams:
            close = getattr(s, "close", None)  # a generator-based expert: let it clean up now
            if close is not None:
                close()
    return fused, counts


def _fused(
    frame: Frame,
    raw: Detections,
    fusion: FusionConfig,
    prefer: Callable[[Frame, np.ndarray], np.ndarray] | None,
    carried_size: frozenset[str] = frozenset(),
    previous: np.ndarray | None = None,
) -> FusedBox:
    """The fused box of ``frame`` from its raw detections, stamped with the frame's index
    and time; ``prefer`` weighs competing clusters (see :func:`detect_and_fuse`), and the
    experts in ``carried_size`` do not size it (see :func:`fuse_frame`)."""
    rank = None if prefer is None else functools.partial(prefer, frame)
    box = fuse_frame(raw, fusion, rank, carried_size, previous)
    return FusedBox(frame.index, frame.t_s, box.xyxy_px, box.confidence, box.support)


#: How many frames a run-ahead expert may be given before the frame being fused: enough
#: to ride out one slow frame, few enough to hold little (a 720p frame is 0.9 MB grey).
#: An expert with ``delay_frames`` is given that many more.
RUN_AHEAD_FRAMES = 4


class _RunAhead:
    """An expert that never reads the consensus, in a thread of its own: frames go in as
    they are decoded, detections come out in order. The caller keeps at most
    ``RUN_AHEAD_FRAMES`` frames in flight, so neither queue needs a bound, and the expert
    never blocks the caller except when the caller needs a frame it has not finished."""

    _END = object()

    def __init__(self, expert: Expert, consensus: _LatestConsensus) -> None:
        self._frames: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._found: queue.SimpleQueue[Detections | BaseException] = queue.SimpleQueue()
        self._finished = False
        self._thread = threading.Thread(
            target=self._run, args=(expert, consensus), name=f"skytrace-{expert.name}", daemon=True
        )
        self._thread.start()

    def _run(self, expert: Expert, consensus: _LatestConsensus) -> None:
        def frames() -> Iterator[Frame]:
            while (frame := self._frames.get()) is not self._END:
                yield frame  # type: ignore[misc]

        try:
            for found in expert.detect(frames(), consensus):
                self._found.put(found)
            # Raised only if a frame is still wanted: an expert that stopped short.
            self._found.put(SkytraceError(f"expert {expert.name!r} stopped before the clip ended"))
        except BaseException as error:  # handed to the caller, raised where it waits
            self._found.put(error)

    def feed(self, frame: Frame) -> None:
        self._frames.put(frame)

    def result(self, frame: Frame | None = None) -> Detections:
        """The next frame's detections (waits for them); the expert's error, if it failed.
        ``frame`` is not needed here (the thread saw the same frames); a child checks it."""
        found = self._found.get()
        if isinstance(found, BaseException):
            raise found
        return found

    def finish(self) -> None:
        """The clip has no more frames (the expert's stream ends once it has taken these)."""
        if not self._finished:
            self._finished = True
            self._frames.put(self._END)

    def close(self) -> None:
        self.finish()
        self._thread.join()


@dataclasses.dataclass
class _Kept:
    """One frame of the backfill window: its place in ``fused``, its raw detections, and
    the frame itself while it has no fused box (only those are ever followed back into)."""

    place: int
    raw: Detections
    frame: Frame | None


class _Backfill:
    """The last frames of a clip's forward pass, so a track can be followed back into them.

    When a frame is fused after frames without a box, every expert with ``track_back``
    follows that box back through the kept frames, newest first, until it reaches a frame
    that has a box; each of those frames is fused again with the boxes it adds (in place
    of its forward ones there), and the new fused box is sent back to the expert. Raw
    detections go to ``record`` as entries leave the window, with what the backward pass
    added. Only frames without a box keep their image, so a clip whose drone is tracked
    throughout holds almost none.
    """

    def __init__(
        self,
        experts: Sequence[Expert],
        fused: list[FusedBox],
        counts: dict[str, int],
        fusion: FusionConfig,
        prefer: Callable[[Frame, np.ndarray], np.ndarray] | None,
        record: DetectionsSink | None,
        frames: int,
        carried_size: frozenset[str] = frozenset(),
        max_bytes: int | None = None,
    ) -> None:
        self.experts, self.fused, self.counts = experts, fused, counts
        self.fusion, self.prefer, self.record, self.frames = fusion, prefer, record, frames
        self.carried_size = carried_size
        self.kept: collections.deque[_Kept] = collections.deque()
        self.max_bytes = max_bytes  # None: as many images as the window has frames
        self.held_bytes = 0  # of the images kept, which only frames without a box hold

    def add(self, frame: Frame, raw: Detections) -> None:
        """The frame just fused (the last of ``fused``) and its raw detections."""
        place = len(self.fused) - 1
        found = self.fused[place].found
        if found and self.kept and self.kept[-1].frame is not None:
            for expert in self.experts:
                self._follow_back(expert, frame)
        self.kept.append(_Kept(place, raw, None))
        if not found:
            self._hold(self.kept[-1], frame)
        if len(self.kept) > self.frames:
            self._release()

    def flush(self) -> None:
        while self.kept:
            self._release()

    def _hold(self, entry: _Kept, frame: Frame) -> None:
        """Keep ``frame``'s image on ``entry``; past ``max_bytes``, the oldest held images
        go first (a gap is then followed back only as far as the newest of them)."""
        entry.frame = frame
        self.held_bytes += frame.image.nbytes
        if self.max_bytes is None:
            return
        for old in self.kept:
            if self.held_bytes <= self.max_bytes:
                break
            self._let_go(old)

    def _let_go(self, entry: _Kept) -> None:
        if entry.frame is not None:
            self.held_bytes -= entry.frame.image.nbytes
            entry.frame = None

    def _release(self) -> None:
        entry = self.kept.popleft()
        self._let_go(entry)
        if self.record is not None:
            self.record.append(entry.raw)

    def _follow_back(self, expert: Expert, start_frame: Frame) -> None:
        gap: dict[int, tuple[_Kept, Frame]] = {}  # frame index: entry, newest first
        for entry in reversed(self.kept):  # up to the last frame with a box
            if entry.frame is None:
                break
            gap[entry.frame.index] = (entry, entry.frame)
        steps = expert.track_back(  # type: ignore[attr-defined]
            self.fused[-1], start_frame.image, (frame for _, frame in gap.values())
        )
        try:
            found = next(steps)
            while True:
                entry, frame = gap[found.frame_index]
                # The expert's own forward boxes in the gap give way to its backward ones: no
                # consensus anchored them (it coasted, or followed one expert's chain), and
                # with both in one cluster its more confident forward box (a lock on a
                # fragment of the drone, say) would stand in for the backward one.
                own = entry.raw.expert == expert.name
                entry.raw = dataclasses.replace(
                    Detections.concat([entry.raw[~own], found]),
                    frame_index=frame.index,
                    t_s=frame.t_s,
                )
                self.counts[expert.name] += len(found) - int(own.sum())
                box = _fused(frame, entry.raw, self.fusion, self.prefer, self.carried_size)
                if box.found:
                    self.fused[entry.place] = box
                    self._let_go(entry)  # it has a box now: not followed back into again
                found = steps.send(box if box.found else None)
        except StopIteration:
            return


def without_boxes(track: Track2D) -> Track2D:
    """The same frames with no box at all (a track that is not a drone is dropped whole)."""
    nan = np.full_like(track.xyxy_px, np.nan)
    return Track2D(
        track.frame_index,
        track.t_s,
        nan,
        np.zeros_like(track.confidence),
        np.zeros_like(track.support),
        np.full_like(track.center_px, np.nan),
        np.full_like(track.size_px, np.nan),
    )


def track_from_fused(fused: Sequence[FusedBox], spline: SplineConfig) -> Track2D:
    """The per-frame 2D track of fused boxes, centre and size smoothed by the B-spline (IV-A)."""
    n = len(fused)
    frame_index = np.array([b.frame_index for b in fused], dtype=np.int64)
    t_s = np.array([b.t_s for b in fused], dtype=np.float64)
    xyxy = np.array([b.xyxy_px for b in fused], dtype=np.float64).reshape(n, 4)
    conf = np.array([b.confidence for b in fused], dtype=np.float64)
    support = np.array([b.support for b in fused], dtype=np.int64)
    valid = support > 0
    cxcywh = boxes.to_cxcywh(xyxy)
    moved = jumps(frame_index, cxcywh, valid, spline.max_jump_sides)
    both = smooth_track(frame_index, cxcywh, valid, spline, starts_anew=moved)
    return Track2D(frame_index, t_s, xyxy, conf, support, both[:, :2], both[:, 2:])
