"""The corpus dataset on disk: Parquet tables ``clips`` and ``frames``, a manifest, a card.

Layout of a dataset folder (``skytrace acquire`` makes the first three)::

    catalog.sqlite                 working state (not part of the published dataset)
    clips/<clip>.mp4               the static-view clips
    labels/<clip>/                 skytrace label's files for each clip
    tables/clips/<clip>.parquet    one row per clip (provenance, label, prior, intrinsics, ...)
    tables/frames/<clip>.parquet   one row per frame of that clip (boxes, 3D state, covariance)
    manifest.json                  schema version, and bytes + sha256 of every file above
    README.md                      the dataset card

Each clip's tables are written when it is labelled, atomically and whole (a part per
clip, so parallel and resumed runs never rewrite another clip's file); a reader sees the
folders ``tables/clips`` and ``tables/frames`` as one table each (``pyarrow.dataset``,
Hugging Face ``datasets``, DuckDB, Spark). The manifest is written last, when a run ends:
it lists only complete files.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from skytrace import __version__
from skytrace.io.dataset import UNITS, table_metadata, trajectory_columns
from skytrace.io.files import atomic_path, file_sha256, stale_temporaries, write_json
from skytrace.types import LabelResult, SkytraceError

#: Version of the tables' layout and columns; readers refuse a newer one.
DATASET_SCHEMA_VERSION = 1

MANIFEST = "manifest.json"
CARD = "README.md"
TABLES = ("clips", "frames")

#: Units of the ``frames`` columns beyond the trajectory's (covariance: m², m²/s, m²/s²).
FRAME_UNITS = {
    **UNITS,
    "clip_id": "catalog clip id",
    "covariance": "SI (state X,Y,Z m; VX,VY,VZ m/s), row-major 6x6",
}


def part_name(clip_id: int) -> str:
    return f"clip-{clip_id:07d}.parquet"


def part_path(root: str | os.PathLike[str], table: str, clip_id: int) -> Path:
    return Path(root) / "tables" / table / part_name(clip_id)


def frames_table(result: LabelResult, clip_id: int) -> Any:
    """One row per frame: the trajectory columns, the 6x6 covariance and each expert's boxes."""
    import pyarrow as pa

    from skytrace.io.files import arrow_table

    cols = trajectory_columns(result)
    n = result.frames
    table = arrow_table(
        {"clip_id": np.full(n, clip_id, np.int64), **cols},
        units=FRAME_UNITS,
        metadata=table_metadata(result) | {"clip_id": clip_id},
    )
    cov = np.asarray(result.track3d.covariance, np.float64).reshape(-1)
    covariance = pa.FixedSizeListArray.from_arrays(pa.array(cov, mask=np.isnan(cov)), 36)
    table = table.append_column(
        pa.field("covariance", covariance.type, metadata={"unit": FRAME_UNITS["covariance"]}),
        covariance,
    )
    return table.append_column("expert_boxes", _expert_boxes(result, np.asarray(cols["frame"])))


def _expert_boxes(result: LabelResult, frame: np.ndarray) -> Any:
    """``list<struct<expert, x0, y0, x1, y1, confidence>>`` per frame (pixels)."""
    import pyarrow as pa

    eb = result.expert_boxes
    if eb is None:
        raise SkytraceError("this LabelResult has no expert boxes (made by an older skytrace)")
    order = np.argsort(eb.frame_index, kind="stable")
    at = eb.frame_index[order]
    # Frames are sorted, so frame i's boxes are rows [offsets[i], offsets[i + 1]).
    end = np.searchsorted(at, frame[-1], "right") if len(frame) else 0
    offsets = np.append(np.searchsorted(at, frame, "left"), end).astype(np.int32)
    xyxy = eb.xyxy_px[order].astype(np.float32)
    values = pa.StructArray.from_arrays(
        [
            pa.array(eb.expert[order].astype(str)),
            *(pa.array(xyxy[:, i]) for i in range(4)),
            pa.array(eb.confidence[order].astype(np.float32)),
        ],
        names=["expert", "x0", "y0", "x1", "y1", "confidence"],
    )
    return pa.ListArray.from_arrays(pa.array(offsets), values)


def clips_table(row: dict[str, Any]) -> Any:
    """One clip's row; nested values (dicts, lists) are stored as JSON text."""
    import pyarrow as pa

    flat = {
        k: json.dumps(v, sort_keys=True) if isinstance(v, dict | list) else v
        for k, v in row.items()
    }
    return pa.Table.from_pylist([flat], schema=_clips_schema(flat))


_CLIP_TYPES = {
    "clip_id": "int64",
    "video_id": "int64",
    "start_s": "float64",
    "end_s": "float64",
    "duration_s": "float64",
    "width": "int64",
    "height": "int64",
    "fps": "float64",
    "frames": "int64",
    "frames_with_box": "int64",
    "frames_measured_3d": "int64",
    "category_confidence": "float64",
    "class_confidence": "float64",
    "prior_width_m": "float64",
    "prior_height_m": "float64",
    "fx": "float64",
    "fy": "float64",
    "cx": "float64",
    "cy": "float64",
    "score_samples": "int64",
    "score_kept": "int64",
    "mean_relevance": "float64",
    "mean_static_confidence": "float64",
    "median_distance_m": "float64",
    "mean_support": "float64",
    "label_seconds": "float64",
}


def _clips_schema(row: dict[str, Any]) -> Any:
    import pyarrow as pa

    return pa.schema(
        [pa.field(k, pa.type_for_alias(_CLIP_TYPES.get(k, "string"))) for k in row],
        metadata={"skytrace": json.dumps({"schema_version": DATASET_SCHEMA_VERSION})},
    )


def write_parts(root: str | os.PathLike[str], clip_id: int, clips: Any, frames: Any) -> list[Path]:
    """Write one clip's two part files, each atomically (frames first: a clips row says done)."""
    import pyarrow.parquet as pq

    written = []
    for table, data in (("frames", frames), ("clips", clips)):
        final = part_path(root, table, clip_id)
        if final.parent.exists():  # what a run killed while writing this clip left behind
            for stale in stale_temporaries(final.parent, final.name):
                stale.unlink(missing_ok=True)
        with atomic_path(final) as tmp:
            pq.write_table(data, tmp, compression="zstd")
        written.append(final)
    return written


# -- the manifest ---------------------------------------------------------------------------


def _published(root: Path) -> Iterable[Path]:
    """The files a dataset publishes: tables, clip videos, label files and the card."""
    for folder in ("tables", "clips", "labels"):
        base = root / folder
        if base.exists():
            yield from (
                p for p in sorted(base.rglob("*")) if p.is_file() and not p.name.startswith(".")
            )
    if (root / CARD).exists():
        yield root / CARD


def write_manifest(root: str | os.PathLike[str]) -> dict[str, Any]:
    """``manifest.json``: schema version and, per published file, bytes and sha256.

    A file whose size and mtime match the previous manifest keeps its hash, so a run over
    a large corpus hashes only what it wrote.
    """
    base = Path(root)
    old = _read_manifest(base) or {}
    known = old.get("files", {})
    files = {}
    for p in _published(base):
        rel = p.relative_to(base).as_posix()
        st = p.stat()
        prev = known.get(rel)
        same = prev and prev["bytes"] == st.st_size and prev.get("mtime_ns") == st.st_mtime_ns
        sha = prev["sha256"] if same else file_sha256(p)
        files[rel] = {"bytes": st.st_size, "sha256": sha, "mtime_ns": st.st_mtime_ns}
    doc = {
        "schema_version": DATASET_SCHEMA_VERSION,
        "skytrace_version": __version__,
        "tables": {t: f"tables/{t}" for t in TABLES},
        "files": files,
    }
    write_json(base / MANIFEST, doc)
    return doc


def _read_manifest(root: Path) -> dict[str, Any] | None:
    path = root / MANIFEST
    if not path.exists():
        return None
    try:
        doc: dict[str, Any] = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SkytraceError(f"{path}: unreadable manifest ({exc})") from None
    return doc


def verify_manifest(root: str | os.PathLike[str]) -> list[str]:
    """Problems with the manifest's files (missing, other size, other sha256); empty if none."""
    base = Path(root)
    doc = _read_manifest(base)
    if doc is None:
        return [f"{base}: no {MANIFEST}"]
    problems = []
    for rel, entry in doc["files"].items():
        p = base / rel
        if not p.exists():
            problems.append(f"{rel}: missing")
        elif p.stat().st_size != entry["bytes"] or file_sha256(p) != entry["sha256"]:
            problems.append(f"{rel}: checksum differs")
    return problems


# -- reading ---------------------------------------------------------------------------------


def clip_frames(
    root: str | os.PathLike[str], clip_id: int, columns: list[str] | None = None
) -> Any:
    """One clip's rows of the ``frames`` table (only ``columns``, if given): a corpus
    too large for memory is read a clip at a time."""
    import pyarrow.parquet as pq

    return pq.read_table(part_path(root, "frames", clip_id), columns=columns)


@dataclass(frozen=True)
class Dataset:
    """The tables of a dataset folder: ``clips`` (a row per clip), ``frames`` (a row per frame)."""

    root: Path
    clips: Any  # pyarrow.Table, or pandas.DataFrame with as_pandas
    frames: Any
    manifest: dict[str, Any] | None


def open_dataset(
    path: str | os.PathLike[str], *, as_pandas: bool = False, verify: bool = False
) -> Dataset:
    """The ``clips`` and ``frames`` tables of a dataset written by ``skytrace run``.

    Rows are in clip id, then frame order. ``verify`` checks every file's checksum against
    the manifest first. ``as_pandas`` returns ``pandas.DataFrame`` (empty values as NaN).
    Both tables are read into memory; for a corpus larger than that, scan
    ``pyarrow.dataset.dataset(path / "tables" / "frames")`` lazily or read a clip at a
    time with :func:`clip_frames`.
    """
    root = _tables_root(path)
    manifest = _read_manifest(root)
    if manifest and manifest.get("schema_version", 0) > DATASET_SCHEMA_VERSION:
        raise SkytraceError(
            f"{root}: dataset schema {manifest['schema_version']} is newer than this "
            f"skytrace reads ({DATASET_SCHEMA_VERSION}); upgrade skytrace"
        )
    if verify:
        problems = verify_manifest(root)
        if problems:
            raise SkytraceError(f"{root}: {len(problems)} file(s) fail the manifest: {problems[0]}")
    tables = {name: _read_table(root, name) for name in TABLES}
    if as_pandas:
        try:
            tables = {k: v.to_pandas() for k, v in tables.items()}
        except ImportError:
            raise SkytraceError("as_pandas needs pandas: pip install 'skytrace[pandas]'") from None
    return Dataset(root, tables["clips"], tables["frames"], manifest)


def read_clips(root: str | os.PathLike[str]) -> Any:
    """The ``clips`` table alone (small: a row per clip), in clip id order."""
    return _read_table(_tables_root(root), "clips")


def _tables_root(path: str | os.PathLike[str]) -> Path:
    """``path`` as a dataset folder that has tables (else the one-line error that says how)."""
    root = Path(path)
    if not (root / "tables").is_dir():
        raise SkytraceError(
            f"{root}: no tables here; label the dataset first with 'skytrace run {root}'"
        )
    return root


def _read_table(root: Path, name: str) -> Any:
    import pyarrow as pa
    import pyarrow.parquet as pq

    parts = sorted((root / "tables" / name).glob("clip-*.parquet"))  # clip id order
    read = [pq.read_table(p) for p in parts]
    if not read:
        return pa.table({})
    return pa.concat_tables(read, promote_options="default").replace_schema_metadata(None)
