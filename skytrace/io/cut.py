"""Cut a segment out of a video: stream copy from a keyframe when one is close, else re-encode.

Stream copy keeps the original bits (no quality loss, ~100× faster) but can
only start on a keyframe, so it is used when a keyframe lies within
``snap_s`` after the requested start; the clip then starts there. Otherwise
the segment is decoded and re-encoded (H.264). Container metadata — where
skytrace keeps intrinsics — is carried over either way. Output is atomic.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

from skytrace.io.files import FASTSTART, VideoWriter, atomic_path
from skytrace.io.video import iter_frames, keyframe_times, open_container, probe

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CutResult:
    path: Path
    start_s: float  # actual start and end in the source, seconds
    end_s: float
    method: str  # "copy" | "reencode"
    frames: int


def cut_clip(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    start_s: float,
    end_s: float,
    *,
    snap_s: float = 0.5,
    crf: int = 18,
) -> CutResult:
    info = probe(src)
    if info.duration_s > 0:  # a segment's last sample window may reach past the end
        end_s = min(end_s, info.duration_s)
    keys = keyframe_times(src)
    after = keys[(keys >= start_s - 1e-6) & (keys <= start_s + snap_s)]
    if len(after) and info.rotation_deg == 0 and end_s - after[0] > 0.5:
        try:
            return _copy(src, Path(dst), float(after[0]), end_s)
        except Exception as exc:  # noqa: BLE001 - an odd stream that will not remux: re-encode instead
            log.info("%s: stream copy failed (%s); re-encoding", src, exc)
    return _reencode(src, Path(dst), start_s, end_s, info.fps, info.metadata, crf)


def _copy(src: str | os.PathLike[str], dst: Path, start_s: float, end_s: float) -> CutResult:
    import av

    container = open_container(src)
    frames = 0
    try:
        stream = container.streams.video[0]
        tb = stream.time_base
        first_pts = stream.start_time or 0
        start_pts = first_pts + int(round(start_s / float(tb)))
        end_pts = first_pts + int(round(end_s / float(tb)))
        container.seek(start_pts, stream=stream, backward=True, any_frame=False)
        with atomic_path(dst) as tmp:
            out = av.open(str(tmp), "w", format="mp4", options=FASTSTART)
            try:
                for key, value in container.metadata.items():
                    out.metadata[key] = value
                ostream = out.add_stream_from_template(stream)
                offset = None
                for packet in container.demux(stream):
                    if packet.pts is None or packet.dts is None:
                        continue
                    if offset is None:
                        if packet.pts < start_pts - 1 or not packet.is_keyframe:
                            continue
                        offset = packet.dts
                    if packet.pts >= end_pts and packet.is_keyframe:
                        break
                    if packet.pts >= end_pts:
                        continue
                    packet.pts -= offset
                    packet.dts -= offset
                    packet.stream = ostream
                    out.mux(packet)
                    frames += 1
            finally:
                out.close()
            if frames == 0:
                raise ValueError("no packets in range")
    finally:
        container.close()
    return CutResult(dst, start_s, end_s, "copy", frames)


def _reencode(
    src: str | os.PathLike[str],
    dst: Path,
    start_s: float,
    end_s: float,
    fps: float,
    metadata: dict[str, str],
    crf: int,
) -> CutResult:
    frames = 0
    writer: VideoWriter | None = None
    first_t = last_t = start_s
    keep = {
        k: v
        for k, v in metadata.items()
        if k
        in (
            "comment",
            "title",
            "artist",
            "copyright",
            "description",
            "creation_time",
            "location",
            "make",
            "model",
        )
    }
    try:
        for frame in iter_frames(src, "rgb24", start_s=start_s, end_s=end_s):
            if writer is None:
                h, w = frame.image.shape[:2]
                writer = VideoWriter(dst, w - w % 2, h - h % 2, fps, crf=crf, metadata=keep)
                first_t = frame.t_s
            writer.write(
                frame.image[: frame.image.shape[0] // 2 * 2, : frame.image.shape[1] // 2 * 2]
            )
            last_t = frame.t_s
            frames += 1
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    if writer is None:
        raise ValueError(f"no frames between {start_s:.2f} and {end_s:.2f} s")
    writer.close()
    return CutResult(dst, first_t, last_t + 1.0 / fps, "reencode", frames)
