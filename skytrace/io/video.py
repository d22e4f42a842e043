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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from skytrace.types import SkytraceError

log = logging.getLogger(__name__)

PixelFormat = Literal["gray", "rgb24"]


@dataclass(frozen=True)
class Frame:
    """One decoded frame: ``image`` is (H, W) uint8 gray or (H, W, 3) uint8 RGB."""

    index: int
    t_s: float
    image: np.ndarray


@dataclass(frozen=True)
class VideoInfo:
    path: str
    width: int  # pixels, after rotation
    height: int
    fps: float  # nominal (average) frame rate
    duration_s: float
    frame_count: int  # from the container when it knows, else estimated from duration
    rotation_deg: int  # display rotation applied to frames, counter-clockwise
    codec: str
    metadata: dict[str, str] = field(default_factory=dict)


class VideoError(SkytraceError):
    """A video that cannot be opened or decoded."""


def _open(path: str | os.PathLike[str]):  # type: ignore[no-untyped-def]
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
    except av.error.InvalidDataError as exc:  # type: ignore[attr-defined]
        raise VideoError(f"{p}: not a readable video ({exc.strerror or exc})") from None
    except av.error.FFmpegError as exc:  # type: ignore[attr-defined]
        raise VideoError(f"{p}: cannot open ({exc})") from None
    if not container.streams.video:
        container.close()
        raise VideoError(f"{p}: has no video stream")
    return container


def _rotation_of(stream, first_frame=None) -> int:  # type: ignore[no-untyped-def]
    """Display rotation in degrees (0, 90, 180, 270), counter-clockwise as FFmpeg reports it."""
    rot = 0.0
    if first_frame is not None and getattr(first_frame, "rotation", None) is not None:
        rot = float(first_frame.rotation)
    elif "rotate" in stream.metadata:  # legacy tag written by old muxers
        rot = -float(stream.metadata["rotate"])
    return int(round(rot / 90.0)) % 4 * 90


def _apply_rotation(image: np.ndarray, rotation_deg: int) -> np.ndarray:
    # FFmpeg's display-matrix angle is counter-clockwise; a viewer undoes it by
    # rotating the decoded picture by the same angle counter-clockwise.
    k = rotation_deg // 90
    return np.ascontiguousarray(np.rot90(image, k=k)) if k else image


def probe(path: str | os.PathLike[str]) -> VideoInfo:
    """Read a video's size, rate, duration and metadata, decoding at most one frame."""
    import av

    container = _open(path)
    try:
        stream = container.streams.video[0]
        first = None
        try:
            first = next(container.decode(stream))
        except (StopIteration, av.error.FFmpegError):  # type: ignore[attr-defined]
            pass
        if first is None:
            raise VideoError(f"{path}: no decodable video frame")
        rotation = _rotation_of(stream, first)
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

    container = _open(path)
    try:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        time_base = float(stream.time_base) if stream.time_base else 1.0 / 30
        t0: float | None = None
        rotation: int | None = None
        index = -1
        decoder = container.decode(stream)
        while True:
            try:
                frame = next(decoder)
            except StopIteration:
                break
            except av.error.FFmpegError as exc:  # type: ignore[attr-defined]
                if index < 0:
                    raise VideoError(f"{path}: cannot decode ({exc})") from None
                log.warning("%s: decoding stopped after frame %d: %s", path, index, exc)
                break
            index += 1
            pts = frame.pts if frame.pts is not None else frame.dts
            t_abs = pts * time_base if pts is not None else index / float(stream.average_rate or 30)
            if t0 is None:
                t0 = t_abs
                rotation = _rotation_of(stream, frame)
            t_s = t_abs - t0
            if t_s < start_s - 1e-9:
                continue
            if end_s is not None and t_s >= end_s:
                break
            image = frame.to_ndarray(format=pixel_format)
            yield Frame(index, float(t_s), _apply_rotation(image, rotation or 0))
        if index < 0:
            raise VideoError(f"{path}: no decodable video frame")
    finally:
        container.close()


def keyframe_times(path: str | os.PathLike[str]) -> np.ndarray:
    """Presentation times (s, from the first frame) of the video stream's keyframes; demux only."""
    container = _open(path)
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


@dataclass(frozen=True)
class Burst:
    """``frames``: consecutive frames ending at the sample time ``t_s`` (the last one)."""

    t_s: float
    frames: tuple[Frame, ...]


@dataclass
class SampleStats:
    """What sampling cost: frames decoded, frames converted to arrays, seeks."""

    decoded: int = 0
    converted: int = 0
    seeks: int = 0


def sample_bursts(
    path: str | os.PathLike[str],
    rate_hz: float = 2.0,
    *,
    burst_frames: int = 1,
    pixel_format: PixelFormat = "rgb24",
    start_s: float = 0.0,
    end_s: float | None = None,
    stats: SampleStats | None = None,
) -> Iterator[Burst]:
    """Frames at ``rate_hz`` (each with the ``burst_frames - 1`` frames before it), by seeking.

    A keyframe index is read first (demuxing only, no decoding). When a
    keyframe lies between the current position and the next burst, the reader
    seeks to the last keyframe before the burst instead of decoding the gap;
    otherwise it decodes forward (H.264 cannot decode a frame without the
    frames since its keyframe). So sparse sampling of a long video decodes
    about samples × (GOP/2 + burst) frames, and only burst frames are
    converted to arrays. Times are seconds from the first frame, as in
    :func:`iter_frames`.
    """
    import av

    stats = stats if stats is not None else SampleStats()

    try:
        keyframes = keyframe_times(path)
    except av.error.FFmpegError:  # type: ignore[attr-defined]
        keyframes = np.zeros(0)  # a damaged index: decode forward, as far as the file goes
    container = _open(path)
    try:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        time_base = float(stream.time_base) if stream.time_base else 1.0 / 30
        fps = float(stream.average_rate or stream.guessed_rate or 30)
        t0 = float(stream.start_time * time_base) if stream.start_time is not None else 0.0
        info_end = None
        if stream.duration is not None:
            info_end = float(stream.duration * time_base)
        elif container.duration is not None:
            info_end = container.duration / 1_000_000
        stop = min(x for x in (end_s, info_end, float("inf")) if x is not None)
        span = (burst_frames - 1) / fps
        step = 1.0 / rate_hz
        target = max(start_s, span)
        rotation: int | None = None
        position = -1.0  # time of the last decoded frame
        decoder = None
        window: list[Frame] = []
        index = -1
        while target < stop + 1e-9:
            want_from = target - span - 0.5 / fps
            skippable = np.any((keyframes > position + 1e-6) & (keyframes <= want_from + 1e-6))
            if decoder is None or skippable or (want_from < position - 1e-6 and not window):
                container.seek(
                    int(max(want_from, 0.0) / time_base + t0 / time_base),
                    stream=stream,
                    backward=True,
                    any_frame=False,
                )
                stats.seeks += 1
                decoder = container.decode(stream)
                window = []
            produced = None
            while produced is None:
                try:
                    frame = next(decoder)
                except StopIteration:
                    return
                except av.error.FFmpegError as exc:  # type: ignore[attr-defined]
                    if stats.decoded == 0:
                        raise VideoError(f"{path}: cannot decode ({exc})") from None
                    log.warning("%s: sampling stopped at %.2f s: %s", path, position, exc)
                    return
                stats.decoded += 1
                pts = frame.pts if frame.pts is not None else frame.dts
                t = (pts * time_base - t0) if pts is not None else position + 1.0 / fps
                position = t
                if rotation is None:
                    rotation = _rotation_of(stream, frame)
                if t < want_from:
                    continue
                index = int(round(t * fps))
                stats.converted += 1
                image = _apply_rotation(frame.to_ndarray(format=pixel_format), rotation)
                window.append(Frame(index, float(t), image))
                window = window[-burst_frames:]
                if t >= target - 0.5 / fps and len(window) == burst_frames:
                    produced = Burst(float(t), tuple(window))
            yield produced
            target += step
            # Frames already decoded past the next burst's start are reused, not re-decoded.
            window = [f for f in window if f.t_s >= target - span - 0.5 / fps]
    finally:
        container.close()
