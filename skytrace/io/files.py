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

from skytrace.io.frame_size import check_frame_size
from skytrace.types import SkytraceError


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
        # mkstemp makes the file 0600; the final file gets what open() would have given it.
        tmp_path.chmod(0o666 & ~current_umask())
        os.replace(tmp_path, final)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def ensure_output_dir(path: str | os.PathLike[str], what: str = "--out") -> Path:
    """Create ``path`` if needed and prove it writable, before any work is spent on it."""
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise SkytraceError(f"{what} {folder}: exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise SkytraceError(f"{what} {folder}: cannot write there ({reason})") from None
    return folder


#: mp4 muxer options that write the index (moov atom) before the media data.
FASTSTART = {"movflags": "+faststart"}


def current_umask() -> int:
    """The process's file-mode creation mask, read without changing it where Linux allows."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)  # elsewhere: set and restore (not thread-safe, but brief)
    os.umask(mask)
    return mask


def stale_temporaries(folder: Path, *names: str) -> list[Path]:
    """The temporaries a killed :func:`atomic_path` left for ``names`` in ``folder``."""
    return [p for name in names for p in folder.glob(f".{name}.*") if p.is_file()]


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's bytes, read a MiB at a time."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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


def arrow_table(
    columns: dict[str, np.ndarray],
    *,
    units: dict[str, str] | None = None,
    metadata: dict[str, Any] | None = None,
):
    """Equal-length columns as a ``pyarrow.Table``: NaN becomes null; each field carries its
    ``unit`` and the schema carries ``metadata`` as JSON under the key ``skytrace``."""
    import pyarrow as pa

    fields, arrays = [], []
    for name, values in columns.items():
        values = np.asarray(values)
        mask = np.isnan(values) if values.dtype.kind == "f" else None
        array = pa.array(values, mask=mask)
        unit = (units or {}).get(name)
        fields.append(pa.field(name, array.type, metadata={"unit": unit} if unit else None))
        arrays.append(array)
    schema = pa.schema(
        fields,
        metadata={"skytrace": json.dumps(metadata, default=_json_default)} if metadata else None,
    )
    return pa.Table.from_arrays(arrays, schema=schema)


def write_table(
    columns: dict[str, np.ndarray],
    csv_path: Path | None,
    parquet_path: Path | None,
    *,
    units: dict[str, str] | None = None,
    metadata: dict[str, Any] | None = None,
    csv_decimals: dict[str, int] | None = None,
) -> None:
    """Write equal-length columns as CSV (empty cell for NaN) and/or Parquet (null for NaN).

    ``csv_decimals`` rounds float columns in the CSV only (``3.3``, not
    ``3.3000000000000003``); Parquet keeps full precision, the units and the metadata.
    """
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    if csv_path is not None:
        rounded = {
            name: np.round(values, csv_decimals[name])
            if csv_decimals and name in csv_decimals and np.asarray(values).dtype.kind == "f"
            else values
            for name, values in columns.items()
        }
        table = arrow_table(rounded)
        # pyarrow quotes header names whatever quoting_style says; plain names read better.
        with atomic_path(csv_path) as tmp, tmp.open("wb") as fh:
            fh.write((",".join(table.column_names) + "\n").encode())
            pacsv.write_csv(
                table, fh, pacsv.WriteOptions(include_header=False, quoting_style="none")
            )
    if parquet_path is not None:
        with atomic_path(parquet_path) as tmp:
            pq.write_table(arrow_table(columns, units=units, metadata=metadata), tmp)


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

        check_frame_size(width, height)
        self._cm = atomic_path(path)
        self._tmp = self._cm.__enter__()
        # The index (moov) first: a copy cut off in transfer still decodes up to the cut.
        self._container = av.open(str(self._tmp), "w", format="mp4", options=FASTSTART)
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
