"""Streaming video reading with PyAV.

Frames are decoded one at a time, handed on and dropped, so memory does not
grow with video length. Timestamps come from the stream (presentation time in
seconds), which keeps variable-frame-rate phone videos honest; the display
rotation flag of phone videos is applied, so ``width``/``height`` and every
frame are as a viewer sees them.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np

from skytrace.types import Frame, SkytraceError, VideoInfo

log = logging.getLogger(__name__)

#: Decoder threads per video (unset: FFmpeg picks, one per core); corpus workers set 1.
DECODE_THREADS_ENV = "SKYTRACE_DECODE_THREADS"

PixelFormat = Literal["gray", "rgb24"]  # what PyAV converts each decoded frame to
T = TypeVar("T")


class VideoError(SkytraceError):
    """A video that cannot be opened or decoded."""


def open_container(path: str | os.PathLike[str]):
    import av

    p = Path(path)
    if not p.exists():
        raise VideoError(f"{p}: no such file")
    if p.is_dir():
        raise VideoError(f"{p}: is a folder, not a video file")
    if p.stat().st_size == 0:
        raise VideoError(f"{p}: file is empty")
    try:
        container = av.open(str(p), metadata_errors="ignore")
    except av.error.InvalidDataError as exc:
        if iso_media_without_index(p):
            raise VideoError(
                f"{p}: not a readable video: the mp4/mov has no index ('moov' box, which most "
                "cameras write last), so it was most likely cut off before its end and no "
                "frame can be located; re-download or re-copy it (a truncated file whose "
                "index comes first, or mkv/webm/ts, is labelled up to the cut)"
            ) from None
        raise VideoError(f"{p}: not a readable video ({exc.strerror or exc})") from None
    except av.error.FFmpegError as exc:
        raise VideoError(f"{p}: cannot open ({exc})") from None
    if not container.streams.video:
        container.close()
        raise VideoError(f"{p}: has no video stream")
    return container


def iso_media_without_index(path: Path) -> bool:
    """True for an mp4/mov (ISO base media) file whose top-level boxes hold no ``moov``."""
    try:
        with path.open("rb") as fh:
            size_total = path.stat().st_size
            offset, seen = 0, list[bytes]()
            while offset + 8 <= size_total and len(seen) < 1000:
                fh.seek(offset)
                header = fh.read(16)
                size, kind = int.from_bytes(header[:4], "big"), header[4:8]
                if size == 1 and len(header) == 16:  # 64-bit box size
                    size = int.from_bytes(header[8:16], "big")
                seen.append(kind)
                if kind == b"moov":
                    return False
                if size < 8:  # 0: the box runs to the end of the file
                    break
                offset += size
    except OSError:
        return False
    return bool(seen) and seen[0] == b"ftyp"


def rotation_of(stream, first_frame=None) -> int:
    """Display rotation in degrees (0, 90, 180, 270), counter-clockwise as FFmpeg reports it."""
    rot = 0.0
    if first_frame is not None and getattr(first_frame, "rotation", None) is not None:
        rot = float(first_frame.rotation)
    elif "rotate" in stream.metadata:  # legacy tag written by old muxers
        rot = -float(stream.metadata["rotate"])
    return int(round(rot / 90.0)) % 4 * 90


def apply_rotation(image: np.ndarray, rotation_deg: int) -> np.ndarray:
    # FFmpeg's display-matrix angle is counter-clockwise; a viewer undoes it by
    # rotating the decoded picture by the same angle counter-clockwise.
    k = rotation_deg // 90
    return np.ascontiguousarray(np.rot90(image, k=k)) if k else image


def probe(path: str | os.PathLike[str]) -> VideoInfo:
    """Read a video's size, rate, duration and metadata, decoding at most one frame."""
    import av

    container = open_container(path)
    try:
        stream = container.streams.video[0]
        first = None
        try:
            first = next(container.decode(stream))
        except (StopIteration, av.error.FFmpegError):
            pass
        if first is None:
            raise VideoError(f"{path}: no decodable video frame")
        rotation = rotation_of(stream, first)
        w, h = first.width, first.height
        if rotation in (90, 270):
            w, h = h, w
        fps = float(stream.average_rate or stream.guessed_rate or 0) or 30.0
        if stream.duration is not None and stream.time_base is not None:
            duration = float(stream.duration * stream.time_base)
        elif container.duration is not None:
            duration = container.duration / 1_000_000
        else:
            duration = 0.0
        frames = int(stream.frames) if stream.frames else int(round(duration * fps))
        meta = {str(k): str(v) for k, v in {**container.metadata, **stream.metadata}.items()}
        return VideoInfo(
            str(path), w, h, fps, duration, frames, rotation, stream.codec_context.name, meta
        )
    finally:
        container.close()


def iter_frames(
    path: str | os.PathLike[str],
    pixel_format: PixelFormat = "gray",
    *,
    start_s: float = 0.0,
    end_s: float | None = None,
) -> Iterator[Frame]:
    """Yield frames of ``path`` in presentation order, from ``start_s`` to ``end_s``.

    Decoding errors after the first frame (a truncated download, say) end the
    stream with a warning instead of an exception: what was decoded is kept.
    ``index`` counts decoded frames from the start of the video.
    """
    import av

    container = open_container(path)
    try:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        threads = os.environ.get(DECODE_THREADS_ENV)
        if threads:  # a pool worker: the workers already fill the cores
            stream.codec_context.thread_count = int(threads)
        time_base = float(stream.time_base) if stream.time_base else 1.0 / 30
        t0: float | None = None
        rotation: int | None = None
        index = -1
        decoder = container.decode(stream)
        grey = _LumaTable() if pixel_format == "gray" else None
        while True:
            try:
                frame = next(decoder)
            except StopIteration:
                break
            except av.error.FFmpegError as exc:
                if index < 0:
                    raise VideoError(f"{path}: cannot decode ({exc})") from None
                log.warning("%s: decoding stopped after frame %d: %s", path, index, exc)
                break
            index += 1
            pts = frame.pts if frame.pts is not None else frame.dts
            t_abs = pts * time_base if pts is not None else index / float(stream.average_rate or 30)
            if t0 is None:
                t0 = t_abs
                rotation = rotation_of(stream, frame)
            t_s = t_abs - t0
            if t_s < start_s - 1e-9:
                continue
            if end_s is not None and t_s >= end_s:
                break
            image = (
                grey.convert(frame) if grey is not None else frame.to_ndarray(format=pixel_format)
            )
            yield Frame(index, float(t_s), apply_rotation(image, rotation or 0))
        if index < 0:
            raise VideoError(f"{path}: no decodable video frame")
    finally:
        container.close()


#: 8-bit planar YUV: the first plane is luma, one byte a pixel.
_PLANAR_YUV8 = frozenset(
    {"yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "yuv440p", "yuvj440p"}
)


class _LumaTable:
    """Grey frames from the luma plane through a 256-entry table: what FFmpeg's scaler
    gives for ``to_ndarray("gray")`` (limited-range luma stretched to 0-255, full range
    as it is), at a fifth of its cost (0.6 -> 0.1 ms a 720p frame).

    The table is read off the scaler itself, from a frame of the stream's format, range
    and size holding every luma value, and checked against the scaler on the stream's
    first frame; any other format, or a mismatch, keeps the scaler for the stream.

    Where the table is the limited-range stretch, round((y - 16) * 255 / 219) clipped, two
    of OpenCV's vector passes (a saturating subtract, a scaled multiply) give the same
    bytes in two thirds of the table's time (0.37 -> 0.24 ms on one core): used only where
    they reproduce the table on that frame of every luma value.
    """

    #: The limited-range stretch as (offset, scale): grey = saturate((y - 16) * 255 / 219).
    STRETCH = (16, 255.0 / 219.0)

    def __init__(self) -> None:
        self._key: tuple[object, ...] | None = None
        self._table: np.ndarray | None = None
        self._stretch = False  # the table is STRETCH, by arithmetic

    def convert(self, frame: Any) -> np.ndarray:
        key = (frame.format.name, frame.color_range, frame.width, frame.height)
        if key != self._key:
            self._key, self._table = key, self._build(frame)
            self._stretch = self._table is not None and self._is_stretch(frame, self._table)
        if self._table is None:  # rows padded to the scaler's alignment are made whole
            return np.ascontiguousarray(frame.to_ndarray(format="gray"))
        if self._stretch:
            return self._stretched(self._luma(frame))
        return self._apply(frame, self._table)

    @staticmethod
    def _luma(frame: Any) -> np.ndarray:
        plane = frame.planes[0]
        luma = np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)
        return luma[:, : frame.width]

    @classmethod
    def _apply(cls, frame: Any, table: np.ndarray) -> np.ndarray:
        import cv2

        return cv2.LUT(cls._luma(frame), table)

    @classmethod
    def _stretched(cls, luma: np.ndarray) -> np.ndarray:
        import cv2

        offset, scale = cls.STRETCH
        # multiply by the scalar 1 with ``scale``: OpenCV's vector path for a scaled 8-bit
        # product, rounded and saturated as the table is.
        return cv2.multiply(cv2.subtract(luma, offset), np.ones(1), scale=scale)  # type: ignore[call-overload]

    @classmethod
    def _is_stretch(cls, frame: Any, table: np.ndarray) -> bool:
        """Whether :meth:`_stretched` gives ``table``'s bytes: on every luma value, laid
        out as a frame of this size (so vector lanes and row tails are all exercised)."""
        h, w = frame.height, frame.width
        ramp = (np.arange(h * w) % 256).astype(np.uint8).reshape(h, w)
        return bool(np.array_equal(cls._stretched(ramp), table[ramp]))

    def _build(self, frame: Any) -> np.ndarray | None:
        import av

        name, w, h = frame.format.name, frame.width, frame.height
        if name not in _PLANAR_YUV8 or w < 16 or h < 16:
            return None
        try:
            ramp = av.VideoFrame(w, h, name)
            ramp.color_range = frame.color_range
            plane = ramp.planes[0]
            luma = (np.arange(h * w) % 256).astype(np.uint8).reshape(h, w)  # w*h >= 256
            rows = np.zeros((h, plane.line_size), np.uint8)
            rows[:, :w] = luma
            plane.update(rows.tobytes())
            grey = ramp.to_ndarray(format="gray")
            table = np.zeros(256, np.uint8)
            table[luma.reshape(-1)] = grey.reshape(-1)
            if not np.array_equal(table[luma], grey):  # not one grey value per luma value
                return None
            if not np.array_equal(self._apply(frame, table), frame.to_ndarray(format="gray")):
                return None
        except (ValueError, TypeError, av.error.FFmpegError):
            return None
        return table


def keyframe_times(path: str | os.PathLike[str]) -> np.ndarray:
    """Presentation times (s, from the first frame) of the video stream's keyframes; demux only."""
    container = open_container(path)
    try:
        stream = container.streams.video[0]
        tb = float(stream.time_base)
        t0 = None
        out = []
        for packet in container.demux(stream):
            if packet.pts is None:
                continue
            t = packet.pts * tb
            t0 = t if t0 is None else min(t0, t)
            if packet.is_keyframe:
                out.append(t)
        return np.array(sorted(out)) - (t0 or 0.0)
    finally:
        container.close()


def replayed(head: list[T], rest: Iterator[T]) -> Iterator[T]:
    """The items of ``head``, then those of ``rest``, each let go as it is passed on.

    ``itertools.chain(head, rest)`` keeps ``head`` for as long as it runs: a clip's
    60-frame head (55 MB at 720p grey) stayed resident to the clip's end. ``head`` is
    emptied as it is replayed, so pass a list no one else needs."""
    head.reverse()
    while head:
        yield head.pop()
    yield from rest


def prefetch(items: Iterator[T], depth: int = 4) -> Iterator[T]:
    """``items`` produced by a background thread, at most ``depth`` ahead of the consumer.

    Decoding (FFmpeg) releases the GIL, so the next frames decode while the current one is
    processed. An exception of the producer is raised in the consumer, at the item where it
    happened; closing the consumer early stops the producer.
    """
    import queue
    import threading

    box: queue.Queue[tuple[str, Any]] = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()

    def put(entry: tuple[str, Any]) -> bool:
        while not stop.is_set():
            try:
                box.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put(("item", item)):
                    return
        except BaseException as exc:  # handed to the consumer, which raises it
            put(("error", exc))
            return
        put(("end", None))

    worker = threading.Thread(target=produce, name="skytrace-decode", daemon=True)
    worker.start()
    try:
        while True:
            kind, value = box.get()
            if kind == "end":
                return
            if kind == "error":
                raise value
            yield value
    finally:
        stop.set()
        worker.join()
