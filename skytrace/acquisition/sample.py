"""Frames at 2 Hz for the frame scorers (paper IV-A), by seeking rather than decoding everything.

The acquisition stage scores a few frames per second of every candidate video; this
module reads exactly those, through PyAV, and hands them on as :class:`Burst` values
(the sampled frame and, for scorers that need motion, the frames just before it).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from skytrace.io.video import (
    PixelFormat,
    VideoError,
    apply_rotation,
    keyframe_times,
    open_container,
    rotation_of,
)
from skytrace.types import Burst, Frame

log = logging.getLogger(__name__)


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
    """Frames at ``rate_hz`` (each with the ``burst_frames - 1`` frames before it, or as many
    as the video has before the first ones), by seeking.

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
    except av.error.FFmpegError:
        keyframes = np.zeros(0)  # a damaged index: decode forward, as far as the file goes
    container = open_container(path)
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
        # Samples keep the rate's grid whatever the burst: one near the start of the video
        # holds the frames there are (a scorer that looks back gets fewer, not a later time).
        target = start_s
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
                except av.error.FFmpegError as exc:
                    if stats.decoded == 0:
                        raise VideoError(f"{path}: cannot decode ({exc})") from None
                    log.warning("%s: sampling stopped at %.2f s: %s", path, position, exc)
                    return
                stats.decoded += 1
                pts = frame.pts if frame.pts is not None else frame.dts
                t = (pts * time_base - t0) if pts is not None else position + 1.0 / fps
                position = t
                if rotation is None:
                    rotation = rotation_of(stream, frame)
                if t < want_from:
                    continue
                index = int(round(t * fps))
                stats.converted += 1
                image = apply_rotation(frame.to_ndarray(format=pixel_format), rotation)
                window.append(Frame(index, float(t), image))
                window = window[-burst_frames:]
                at_start = window[0].t_s <= 0.5 / fps  # the video's first frame is in it
                if t >= target - 0.5 / fps and (len(window) == burst_frames or at_start):
                    produced = Burst(float(t), tuple(window))
            yield produced
            target += step
            # Frames already decoded past the next burst's start are reused, not re-decoded.
            window = [f for f in window if f.t_s >= target - span - 0.5 / fps]
    finally:
        container.close()
