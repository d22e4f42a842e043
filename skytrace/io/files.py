"""Atomic file writes, video encoding and trajectory tables (CSV, Parquet, JSON)."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it over ``path`` only on success.

    A killed process therefore never leaves a half-written file under the
    final name.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=final.suffix, dir=final.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, final)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_json(path: str | os.PathLike[str], obj: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def write_table(
    columns: dict[str, np.ndarray], csv_path: Path | None, parquet_path: Path | None
) -> None:
    """Write equal-length columns as CSV (empty cell for NaN) and/or Parquet (null for NaN)."""
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    arrays = {}
    for name, values in columns.items():
        values = np.asarray(values)
        if values.dtype.kind == "f":
            arrays[name] = pa.array(values, mask=np.isnan(values))
        else:
            arrays[name] = pa.array(values)
    table = pa.table(arrays)
    if csv_path is not None:
        # pyarrow quotes header names whatever quoting_style says; plain names read better.
        with atomic_path(csv_path) as tmp, tmp.open("wb") as fh:
            fh.write((",".join(table.column_names) + "\n").encode())
            pacsv.write_csv(
                table, fh, pacsv.WriteOptions(include_header=False, quoting_style="none")
            )
    if parquet_path is not None:
        with atomic_path(parquet_path) as tmp:
            pq.write_table(table, tmp)


class VideoWriter:
    """Encode RGB (H, W, 3) uint8 frames to H.264 in an mp4, atomically.

    ``metadata`` goes into the container's tags (skytrace stores intrinsics
    of rendered clips under ``comment``); ``rotation_deg`` sets the display
    rotation flag as phones do.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        width: int,
        height: int,
        fps: float = 30.0,
        *,
        crf: int = 23,
        preset: str = "veryfast",
        metadata: dict[str, str] | None = None,
        rotation_deg: int = 0,
        bitrate: int | None = None,
        keyint: int | None = None,
    ) -> None:
        from fractions import Fraction

        import av

        self._cm = atomic_path(path)
        self._tmp = self._cm.__enter__()
        self._container = av.open(str(self._tmp), "w", format="mp4")
        for key, value in (metadata or {}).items():
            self._container.metadata[key] = value
        rate = Fraction(fps).limit_denominator(1001)
        self._stream = self._container.add_stream("libx264", rate=rate)
        self._stream.width = width
        self._stream.height = height
        self._stream.pix_fmt = "yuv420p"
        options: dict[str, object] = {"preset": preset}
        if bitrate:
            self._stream.bit_rate = bitrate
        else:
            options["crf"] = str(crf)
        if (
            keyint
        ):  # a keyframe exactly every `keyint` frames (x264's default: up to 250, at scene cuts)
            options["x264-params"] = f"keyint={keyint}:min-keyint={keyint}:scenecut=0"
        self._stream.options = options
        if rotation_deg:
            self._stream.set_display_rotation(rotation_deg)
        self._av = av

    def write(self, rgb: np.ndarray) -> None:
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
        self._cm.__exit__(None, None, None)

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            self._container.close()
        self._cm.__exit__(RuntimeError, RuntimeError("aborted"), None)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
