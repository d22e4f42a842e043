"""An expert in a process of its own: experts side by side past the interpreter lock.

In one process the experts share one interpreter lock. On 2 cores at 720p the default
three held it about 5 ms a frame (numpy's small calls, and the Python between OpenCV's
calls), so their threads ran little faster than one thread. An expert that never reads
the consensus (``runs_ahead``) needs nothing of the driver but the frames, so it can run
in a child process of its own.

The driver writes each decoded frame once into a ring of frame-sized slots in a file
mapped by both processes (in ``/dev/shm``, so memory, not disk) and tells the child which
slot holds which frame; the child copies the frame out (0.1 ms at 720p) and answers one
:class:`~skytrace.types.Detections` a frame, in order. A slot is written again only after
the child has answered for the frame it held, so it has copied it by then.

The child is a plain ``python -m skytrace.experts.worker``, not multiprocessing's spawn,
which would import the caller's ``__main__`` again: requests go pickled on its stdin,
answers come back pickled on its stdout, and anything else it prints goes to stderr.
"""

from __future__ import annotations

import mmap
import os
import pickle
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from skytrace.io.video import replayed
from skytrace.types import Detections, Frame, SkytraceError


def can_move(expert: object) -> bool:
    """Whether ``expert`` can run in a child: it never reads the consensus, and pickles by
    reference to a module the child can import (not a class defined in ``__main__``)."""
    if not getattr(expert, "runs_ahead", False) or type(expert).__module__ == "__main__":
        return False
    try:
        pickle.dumps(expert)
    except Exception:  # any object may refuse pickling in its own way
        return False
    return True


def _shared_dir() -> str:
    """Where the ring's file lives: memory-backed where the system has it."""
    if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK):
        return "/dev/shm"
    return tempfile.gettempdir()


class _Ring:
    """``slots`` frame-sized buffers in one file mapped by the driver and its children."""

    def __init__(self, shape: tuple[int, ...], slots: int, path: str | None = None) -> None:
        self.shape, self.slots = tuple(shape), slots
        size = int(np.prod(self.shape)) * slots
        if path is None:
            # The driver's pid in the name: whose ring a file left behind was.
            fd, path = tempfile.mkstemp(prefix=f"skytrace-frames-{os.getpid()}-", dir=_shared_dir())
            os.ftruncate(fd, size)
        else:
            fd = os.open(path, os.O_RDWR)
        self.path = path
        try:
            self._map = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        self.images = np.frombuffer(self._map, np.uint8).reshape(slots, *self.shape)

    def close(self, unlink: bool = False) -> None:
        del self.images
        self._map.close()
        if unlink:
            Path(self.path).unlink(missing_ok=True)


class FrameRing:
    """The driver's ring of frames for all its children: each frame is written once.

    ``slots`` bounds how many frames may be fed before their answers are taken (the
    driver's run-ahead window and batch): a frame's slot is written again only ``slots``
    frames later, when every child has answered for it, so has copied it out.
    """

    def __init__(self, slots: int) -> None:
        self.slots = max(2, slots)
        self._ring: _Ring | None = None
        self._slot = -1  # where the last frame written is
        self._last: Frame | None = None

    def put(self, frame: Frame) -> tuple[str, tuple[int, ...], int, int]:
        """Write ``frame`` (once, however many children are fed it); the ring's file,
        frame shape and slot count, and the frame's slot."""
        if frame is not self._last:
            image = frame.image
            if self._ring is None:
                try:
                    self._ring = _Ring(image.shape, self.slots)
                except OSError as error:
                    raise SkytraceError(
                        f"cannot map a ring of {self.slots} frames in {_shared_dir()} for the "
                        f"expert processes ({error}); [label] expert_processes = 0 keeps "
                        "every expert in this process"
                    ) from None
            if image.shape != self._ring.shape:
                raise SkytraceError(
                    f"frame {frame.index} is {image.shape}, the first was {self._ring.shape}"
                )
            self._slot = (self._slot + 1) % self.slots
            self._ring.images[self._slot] = image
            self._last = frame
        assert self._ring is not None
        return self._ring.path, self._ring.shape, self.slots, self._slot

    def close(self) -> None:
        if self._ring is not None:
            self._ring.close(unlink=True)
            self._ring = None
        self._last = None


class ExpertProcess:
    """The driver's side of one expert in a child: frames in, detections out, in order.

    The same interface as the driver's run-ahead thread; frames go through ``ring``, which
    the driver shares among its children and closes after them.
    """

    def __init__(self, expert: Any, ring: FrameRing) -> None:
        """Start the child and hand it ``expert``; :meth:`start` gives it the clip's head.

        A child takes about 0.3 s to import what it runs, so the driver starts its children
        before it decodes the head, and they start side by side."""
        self.name = str(getattr(expert, "name", type(expert).__name__))
        self._wanted = int(getattr(expert, "lookahead_frames", 0))
        self._ring = ring
        self._ring_sent = False
        env = dict(os.environ)
        # The child finds skytrace where this process did (a checkout on sys.path, say).
        env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
        self._child = subprocess.Popen(
            [sys.executable, "-m", "skytrace.experts.worker"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
        )
        assert self._child.stdin is not None and self._child.stdout is not None
        self._requests: IO[bytes] = self._child.stdin
        self._answers: IO[bytes] = self._child.stdout
        self._send("expert", expert)  # a few hundred bytes: the pipe takes them at once

    def start(self, head: Sequence[Frame] = ()) -> None:
        """The clip's first frames, for an expert that looks ahead, sent whole once (this
        waits for the child to start reading: the first answer would wait for it anyway)."""
        if self._wanted > 0:
            self._send("head", list(head[: self._wanted]))

    def _send(self, kind: str, value: object) -> None:
        try:
            pickle.dump((kind, value), self._requests, protocol=pickle.HIGHEST_PROTOCOL)
            self._requests.flush()
        except (BrokenPipeError, ValueError):
            pass  # the child has died: result() says how

    def feed(self, frame: Frame) -> None:
        path, shape, slots, slot = self._ring.put(frame)
        if not self._ring_sent:
            self._send("ring", (path, shape, slots))
            self._ring_sent = True
        self._send("frame", (frame.index, frame.t_s, slot))

    def finish(self) -> None:
        """The clip has no more frames: an expert that answers late answers the rest."""
        self._send("end", None)

    def result(self, frame: Frame | None = None) -> Detections:
        """The next frame's detections (waits for them); the child's error, if it failed.
        With ``frame``, they must be that frame's."""
        try:
            kind, value = pickle.load(self._answers)
        except (EOFError, pickle.UnpicklingError, OSError, ValueError):
            code = self._child.wait()
            raise SkytraceError(
                f"expert {self.name!r}: its process ended without an answer (exit code "
                f"{code}; its messages, if any, are above)"
            ) from None
        if kind == "error":
            raise value
        if kind == "end":
            raise SkytraceError(f"expert {self.name!r} stopped before the clip ended")
        found = _unpacked(value)
        if frame is not None and found.frame_index != frame.index:
            raise SkytraceError(
                f"expert {self.name!r} answered for frame {found.frame_index}, expected "
                f"frame {frame.index}"
            )
        return found

    def close(self) -> None:
        """Stop the child and wait for it (the driver closes the ring after)."""
        # End of input: the child's expert sees the clip end. Every answer wanted has been
        # read, so closing their pipe too only stops a child that runs on after an error.
        for pipe in (self._requests, self._answers):
            try:
                pipe.close()
            except OSError:
                pass
        try:
            self._child.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self._child.kill()
            self._child.wait()


def _packed(found: Detections) -> tuple[Any, ...]:
    """Detections as raw bytes (a tenth of pickling the arrays); the expert names once
    where every row has the same one, as an expert's rows do."""
    names = found.expert
    one = len(names) > 0 and all(n == names[0] for n in names)
    return (
        found.frame_index,
        found.t_s,
        found.xyxy_px.tobytes(),
        found.confidence.tobytes(),
        str(names[0]) if one else list(names),
    )


def _unpacked(value: tuple[Any, ...]) -> Detections:
    index, t_s, xyxy, conf, names = value
    boxes = np.frombuffer(xyxy, np.float32).reshape(-1, 4)
    scores = np.frombuffer(conf, np.float32)
    if isinstance(names, str):
        return Detections.from_boxes(boxes, scores, names, index, t_s)
    return Detections(boxes, scores, np.array(names, dtype=object), index, t_s)


class _Head:
    """The consensus feed a child offers its expert: the clip's head, nothing else."""

    def __init__(self, head: list[Frame]) -> None:
        self._head = head

    def latest(self) -> None:
        return None

    def head(self) -> list[Frame]:
        return self._head


def _serve(requests: IO[bytes], answers: IO[bytes]) -> None:
    """The child's side: frames in from the ring, one answer per frame out."""
    import cv2

    from skytrace.run.heap import release_freed_memory, reuse_freed_memory

    cv2.setNumThreads(1)  # one core's worth: the driver and its other children share the rest
    reuse_freed_memory()

    def send(kind: str, value: object) -> None:
        pickle.dump((kind, value), answers, protocol=pickle.HIGHEST_PROTOCOL)
        answers.flush()

    def received() -> Iterator[tuple[str, Any]]:
        while True:
            try:
                yield pickle.load(requests)
            except EOFError:
                return

    messages = received()
    ring: _Ring | None = None
    head: list[Frame] = []

    def frames() -> Iterator[Frame]:
        nonlocal ring
        # The head's frames stand in for the same frames from the ring, as they do in the
        # driver (where the head and the stream are the same frames): a second copy of them
        # was 28 MB at 720p while motion's history filled.
        replay: dict[int, Frame] = {}
        for kind, value in messages:
            if kind == "head":
                head.extend(value)
                replay = {f.index: f for f in value}
            elif kind == "ring":
                ring = _Ring(value[1], value[2], value[0])
            elif kind == "end":
                return  # the clip has no more frames
            elif kind == "frame" and ring is not None:
                index, t_s, slot = value
                kept = replay.pop(index, None)
                yield kept if kept is not None else Frame(index, t_s, ring.images[slot].copy())

    try:
        kind, expert = next(messages)
        # The expert reads the head when it starts, so the first frame (and the head,
        # sent before it) must be in before it does.
        stream = frames()
        first = next(stream, None)
        if first is None:
            return
        feed = _Head(head)
        # One head's length of frames after the head has been streamed, an expert that
        # looked ahead holds none of the head (its history is no longer than its
        # lookahead): what it freed is then given back, as malloc would keep it for the
        # whole clip.
        release_after = 2 * len(head) + 1 if head else 0
        opened = replayed([first], stream)
        del first  # the replay holds it only until it is passed on
        for sent, found in enumerate(expert.detect(opened, feed), 1):
            send("detections", _packed(found))
            # Taken when the expert started; past that, only memory (55 MB at 720p).
            feed._head = head = []
            if sent == release_after:
                release_freed_memory()
        send("end", None)  # read only if a frame is still wanted: an expert that stopped short
    except BrokenPipeError:
        return  # the driver has stopped listening
    except BaseException as error:
        try:
            pickle.dumps(error)
        except Exception:
            error = SkytraceError(f"{type(error).__name__}: {error}")
        try:
            send("error", error)
        except BrokenPipeError:
            pass
    finally:
        if ring is not None:
            ring.close()


def main() -> None:
    # Answers go on the real stdout; anything else the child prints lands on stderr.
    answers = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    _serve(sys.stdin.buffer, answers)


if __name__ == "__main__":
    main()
