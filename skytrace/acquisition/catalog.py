"""The SQLite catalog of an acquisition dataset: every video, score, decision and clip.

One file, ``DATASET/catalog.sqlite``, in WAL mode. A video moves through

    discovered → downloaded → scored → accepted | rejected → labelled
                       ↘ failed (with a reason) from any step

and each clip of an accepted video ``pending → cut → labelling → labelled`` (or
``failed``). ``labelling`` is a claim held by one run (table ``runs``): a run that
stops heartbeating, or whose process is gone, loses its claims to the next run, so
corpus runs on many machines never label one clip twice and a killed run resumes.

and each step commits its outputs together with the state change in one
transaction, so a killed run leaves every video in the last state it fully
reached and a re-run picks up from there. Rows are keyed by where a video
came from (``source_key``), so discovering the same video twice adds nothing.
Secrets never enter the catalog: callers store metadata and scores only.
"""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from skytrace.types import SkytraceError

SCHEMA_VERSION = 2  # 2: clip claims (runs table, clips.run_id/claimed_at/frames/attempts)

STATES = ("discovered", "downloaded", "scored", "accepted", "rejected", "labelled", "failed")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS videos (
    id INTEGER PRIMARY KEY,
    source_key TEXT NOT NULL UNIQUE,      -- platform:id, or file:/abs/path
    source TEXT NOT NULL,                 -- folder | urls | youtube | bilibili | ...
    platform TEXT, remote_id TEXT, url TEXT, uploader TEXT, license TEXT,
    upload_date TEXT, title TEXT, query TEXT,
    path TEXT,                            -- the local file once downloaded
    content_hash TEXT,                    -- sha256 of the file, for de-duplication
    duration_s REAL, width INTEGER, height INTEGER, fps REAL,
    state TEXT NOT NULL DEFAULT 'discovered',
    reason TEXT,                          -- why it failed or was rejected
    attempts INTEGER NOT NULL DEFAULT 0,
    created_at REAL NOT NULL, updated_at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS videos_state ON videos(state);
CREATE INDEX IF NOT EXISTS videos_hash ON videos(content_hash);
CREATE TABLE IF NOT EXISTS scores (
    video_id INTEGER NOT NULL REFERENCES videos(id),
    scorer TEXT NOT NULL,
    t_s REAL NOT NULL,                    -- sample time in the video, seconds
    relevance REAL, visibility_margin REAL, drone_visible INTEGER,
    static_confidence REAL, kept INTEGER NOT NULL,
    PRIMARY KEY (video_id, scorer, t_s)
);
CREATE TABLE IF NOT EXISTS decisions (
    id INTEGER PRIMARY KEY,
    video_id INTEGER NOT NULL REFERENCES videos(id),
    decider TEXT NOT NULL,                -- rules | chat:<model> | limits | dedup
    decision TEXT NOT NULL,               -- accept | reject
    reason TEXT NOT NULL,
    fallback INTEGER NOT NULL DEFAULT 0,  -- 1: the chat model failed and the rules decided
    inputs TEXT NOT NULL,                 -- JSON: the summary the decider saw
    created_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS clips (
    id INTEGER PRIMARY KEY,
    video_id INTEGER NOT NULL REFERENCES videos(id),
    start_s REAL NOT NULL, end_s REAL NOT NULL,   -- in the source video
    path TEXT, method TEXT,               -- copy | reencode
    state TEXT NOT NULL DEFAULT 'pending',  -- pending | cut | labelling | labelled | failed
    reason TEXT, label_dir TEXT,
    run_id INTEGER,                       -- the run holding or last holding its claim
    claimed_at REAL, frames INTEGER,
    label_attempts INTEGER NOT NULL DEFAULT 0,
    UNIQUE (video_id, start_s)
);
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY,
    host TEXT NOT NULL, pid INTEGER NOT NULL,
    executor TEXT NOT NULL, workers INTEGER NOT NULL,
    started_at REAL NOT NULL, heartbeat_at REAL NOT NULL, finished_at REAL
);
CREATE TABLE IF NOT EXISTS queries (
    id INTEGER PRIMARY KEY,
    text TEXT NOT NULL, platform TEXT NOT NULL, proposer TEXT NOT NULL,
    results INTEGER, created_at REAL NOT NULL,
    UNIQUE (text, platform)
);
"""

# Columns a schema-1 catalog lacks (ALTER TABLE adds them; SQLite cannot add them in CREATE).
_CLIP_COLUMNS_V2 = {
    "run_id": "INTEGER",
    "claimed_at": "REAL",
    "frames": "INTEGER",
    "label_attempts": "INTEGER NOT NULL DEFAULT 0",
}


class CatalogError(SkytraceError):
    """The catalog file cannot be used."""


@dataclass(frozen=True)
class VideoRow:
    id: int
    source_key: str
    source: str
    platform: str | None
    remote_id: str | None
    url: str | None
    uploader: str | None
    license: str | None
    upload_date: str | None
    title: str | None
    query: str | None
    path: str | None
    content_hash: str | None
    duration_s: float | None
    width: int | None
    height: int | None
    fps: float | None
    state: str
    reason: str | None
    attempts: int
    created_at: float
    updated_at: float


@dataclass(frozen=True)
class ScoreRow:
    """One scored sample of a video (times in seconds from the video's first frame)."""

    video_id: int
    scorer: str
    t_s: float
    relevance: float
    visibility_margin: float
    drone_visible: bool
    static_confidence: float
    kept: bool


@dataclass(frozen=True)
class DecisionRow:
    """The accept/reject decision of a video and the summary its decider saw (``inputs``)."""

    id: int
    video_id: int
    decider: str
    decision: str
    reason: str
    fallback: bool
    inputs: dict[str, Any]
    created_at: float


@dataclass(frozen=True)
class ClipRow:
    """A static-view segment of a video (seconds in the source video) and its cut file."""

    id: int
    video_id: int
    start_s: float
    end_s: float
    path: str | None
    method: str | None  # copy | reencode
    state: str  # pending | cut | labelling | labelled | failed
    reason: str | None
    label_dir: str | None
    run_id: int | None = None
    claimed_at: float | None = None
    frames: int | None = None
    label_attempts: int = 0


@dataclass(frozen=True)
class QueryRow:
    """A search query the agent issued, and how many videos it found."""

    id: int
    text: str
    platform: str
    proposer: str
    results: int | None
    created_at: float


_VIDEO_COLUMNS = tuple(VideoRow.__dataclass_fields__)


def _score_row(r: sqlite3.Row) -> ScoreRow:
    return ScoreRow(
        r["video_id"],
        r["scorer"],
        r["t_s"],
        r["relevance"],
        r["visibility_margin"],
        bool(r["drone_visible"]),
        r["static_confidence"],
        bool(r["kept"]),
    )


def _decision_row(r: sqlite3.Row) -> DecisionRow:
    return DecisionRow(
        r["id"],
        r["video_id"],
        r["decider"],
        r["decision"],
        r["reason"],
        bool(r["fallback"]),
        json.loads(r["inputs"]),
        r["created_at"],
    )


class Catalog:
    """A handle on ``catalog.sqlite``. Holds the connection (real state); use as a context manager."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._db = sqlite3.connect(str(self.path), timeout=30.0, isolation_level=None)
            self._db.row_factory = sqlite3.Row
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._db.executescript(_SCHEMA)  # creates only what is missing
            found = self._db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            if found is not None and int(found[0]) > SCHEMA_VERSION:
                raise CatalogError(
                    f"{self.path}: written by a newer skytrace (schema {found[0]}); upgrade skytrace"
                )
            if found is None or int(found[0]) < SCHEMA_VERSION:
                with self.transaction():
                    have = {r[1] for r in self._db.execute("PRAGMA table_info(clips)")}
                    for name, kind in _CLIP_COLUMNS_V2.items():
                        if name not in have:
                            self._db.execute(f"ALTER TABLE clips ADD COLUMN {name} {kind}")
                    self._db.execute(
                        "INSERT OR REPLACE INTO meta VALUES ('schema_version', ?)",
                        (str(SCHEMA_VERSION),),
                    )
        except sqlite3.DatabaseError as exc:
            raise CatalogError(
                f"{self.path}: not a usable skytrace catalog ({exc}); "
                "move it aside or choose another --out"
            ) from None

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> Catalog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- transactions ---------------------------------------------------------------

    def transaction(self) -> _Transaction:
        return _Transaction(self._db)

    def _exec(self, sql: str, args: Sequence[Any] = ()) -> sqlite3.Cursor:
        return self._db.execute(sql, tuple(args))

    # -- videos -----------------------------------------------------------------------

    def add_video(self, *, source_key: str, source: str, **fields: Any) -> tuple[int, bool]:
        """Insert a discovered video unless its ``source_key`` is known. Returns (id, new)."""
        now = time.time()
        cols = ["source_key", "source", "created_at", "updated_at", *fields]
        cur = self._exec(
            f"INSERT OR IGNORE INTO videos ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
            [source_key, source, now, now, *fields.values()],
        )
        if cur.rowcount:
            return int(cur.lastrowid or 0), True
        row = self._exec("SELECT id FROM videos WHERE source_key=?", [source_key]).fetchone()
        return int(row[0]), False

    def update_video(self, video_id: int, **fields: Any) -> None:
        if "state" in fields and fields["state"] not in STATES:
            raise ValueError(f"unknown state {fields['state']!r}")
        fields["updated_at"] = time.time()
        sets = ", ".join(f"{k}=?" for k in fields)
        self._exec(f"UPDATE videos SET {sets} WHERE id=?", [*fields.values(), video_id])

    def fail(self, video_id: int, reason: str) -> None:
        self.update_video(video_id, state="failed", reason=reason)

    def video(self, video_id: int) -> VideoRow:
        row = self._exec(
            f"SELECT {', '.join(_VIDEO_COLUMNS)} FROM videos WHERE id=?", [video_id]
        ).fetchone()
        if row is None:
            raise KeyError(video_id)
        return VideoRow(*row)

    def videos(self, state: str | None = None) -> list[VideoRow]:
        sql = f"SELECT {', '.join(_VIDEO_COLUMNS)} FROM videos"
        rows = (
            self._exec(sql + " WHERE state=? ORDER BY id", [state])
            if state
            else self._exec(sql + " ORDER BY id")
        )
        return [VideoRow(*r) for r in rows]

    def find_hash(self, content_hash: str, not_id: int) -> int | None:
        row = self._exec(
            "SELECT id FROM videos WHERE content_hash=? AND id<>? AND state<>'failed' "
            "ORDER BY id LIMIT 1",
            [content_hash, not_id],
        ).fetchone()
        return None if row is None else int(row[0])

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(STATES, 0)
        for state, n in self._exec("SELECT state, COUNT(*) FROM videos GROUP BY state"):
            out[state] = int(n)
        return out

    # -- scores, decisions, clips -------------------------------------------------------

    def replace_scores(self, video_id: int, scorer: str, rows: Sequence[dict[str, Any]]) -> None:
        self._exec("DELETE FROM scores WHERE video_id=? AND scorer=?", [video_id, scorer])
        self._db.executemany(
            "INSERT INTO scores VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            [
                (
                    video_id,
                    scorer,
                    r["t_s"],
                    r["relevance"],
                    r["visibility_margin"],
                    int(r["drone_visible"]),
                    r["static_confidence"],
                    int(r["kept"]),
                )
                for r in rows
            ],
        )

    def scores(self, video_id: int) -> list[ScoreRow]:
        rows = self._exec("SELECT * FROM scores WHERE video_id=? ORDER BY scorer, t_s", [video_id])
        return [_score_row(r) for r in rows]

    def add_decision(
        self,
        video_id: int,
        *,
        decider: str,
        decision: str,
        reason: str,
        inputs: dict[str, Any],
        fallback: bool = False,
    ) -> None:
        self._exec("DELETE FROM decisions WHERE video_id=?", [video_id])  # one decision per video
        self._exec(
            "INSERT INTO decisions (video_id, decider, decision, reason, fallback, inputs, created_at) "
            "VALUES (?, ?, ?, ?, ?, ?, ?)",
            [
                video_id,
                decider,
                decision,
                reason,
                int(fallback),
                json.dumps(inputs, sort_keys=True),
                time.time(),
            ],
        )

    def decision(self, video_id: int) -> DecisionRow | None:
        row = self._exec("SELECT * FROM decisions WHERE video_id=?", [video_id]).fetchone()
        return None if row is None else _decision_row(row)

    def decisions(self) -> list[DecisionRow]:
        return [_decision_row(r) for r in self._exec("SELECT * FROM decisions ORDER BY video_id")]

    def add_clip(self, video_id: int, start_s: float, end_s: float) -> int:
        self._exec(
            "INSERT OR IGNORE INTO clips (video_id, start_s, end_s) VALUES (?, ?, ?)",
            [video_id, round(start_s, 3), round(end_s, 3)],
        )
        row = self._exec(
            "SELECT id FROM clips WHERE video_id=? AND start_s=?", [video_id, round(start_s, 3)]
        ).fetchone()
        return int(row[0])

    def update_clip(self, clip_id: int, **fields: Any) -> None:
        sets = ", ".join(f"{k}=?" for k in fields)
        self._exec(f"UPDATE clips SET {sets} WHERE id=?", [*fields.values(), clip_id])

    def clips(self, video_id: int | None = None, state: str | None = None) -> list[ClipRow]:
        sql, args = "SELECT * FROM clips WHERE 1=1", list[Any]()
        if video_id is not None:
            sql, args = sql + " AND video_id=?", [*args, video_id]
        if state is not None:
            sql, args = sql + " AND state=?", [*args, state]
        return [ClipRow(**dict(r)) for r in self._exec(sql + " ORDER BY video_id, start_s", args)]

    def add_query(self, text: str, platform: str, proposer: str) -> bool:
        cur = self._exec(
            "INSERT OR IGNORE INTO queries (text, platform, proposer, created_at) VALUES (?, ?, ?, ?)",
            [text, platform, proposer, time.time()],
        )
        return bool(cur.rowcount)

    def set_query_results(self, text: str, platform: str, results: int) -> None:
        self._exec(
            "UPDATE queries SET results=? WHERE text=? AND platform=?", [results, text, platform]
        )

    def queries(self) -> list[QueryRow]:
        return [QueryRow(**dict(r)) for r in self._exec("SELECT * FROM queries ORDER BY id")]

    def accepted_seconds(self) -> float:
        row = self._exec(
            "SELECT COALESCE(SUM(end_s - start_s), 0) FROM clips WHERE state IN ('cut', 'labelling', 'labelled')"
        )
        return float(row.fetchone()[0])

    # -- corpus runs and clip claims ------------------------------------------------------

    def start_run(self, executor: str, workers: int) -> int:
        """Register a labelling run of this process; its claims live while it heartbeats."""
        now = time.time()
        cur = self._exec(
            "INSERT INTO runs (host, pid, executor, workers, started_at, heartbeat_at) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            [socket.gethostname(), os.getpid(), executor, workers, now, now],
        )
        return int(cur.lastrowid or 0)

    def heartbeat(self, run_id: int) -> None:
        self._exec("UPDATE runs SET heartbeat_at=? WHERE id=?", [time.time(), run_id])

    def finish_run(self, run_id: int) -> None:
        """End a run; a clip it still claims (an interrupted one) goes back to ``cut``."""
        with self.transaction():
            self._exec(
                "UPDATE clips SET state='cut', run_id=NULL WHERE state='labelling' AND run_id=?",
                [run_id],
            )
            self._exec("UPDATE runs SET finished_at=? WHERE id=?", [time.time(), run_id])

    def _claimable(self, lease_s: float) -> tuple[str, list[int]]:
        """The WHERE clause (and its arguments) of clips a run may claim: cut, or held by a
        run that finished, has been silent for ``lease_s``, or (on this host) is gone."""
        host, now, lost = socket.gethostname(), time.time(), []
        for r in self._exec("SELECT id, host, pid, heartbeat_at, finished_at FROM runs"):
            gone = r["host"] == host and r["pid"] != os.getpid() and not _alive(r["pid"])
            if r["finished_at"] is not None or now - r["heartbeat_at"] > lease_s or gone:
                lost.append(int(r["id"]))
        marks = ",".join("?" * len(lost)) or "NULL"
        where = f"state='cut' OR (state='labelling' AND (run_id IS NULL OR run_id IN ({marks})))"
        return where, lost

    def claim_clip(self, run_id: int, lease_s: float) -> ClipRow | None:
        """Claim the next clip to label for ``run_id`` (see :meth:`_claimable`); None when
        nothing is left."""
        with self.transaction():
            where, args = self._claimable(lease_s)
            row = self._exec(f"SELECT id FROM clips WHERE {where} ORDER BY id LIMIT 1", args)
            found = row.fetchone()
            if found is None:
                return None
            self._exec(
                "UPDATE clips SET state='labelling', run_id=?, claimed_at=?, "
                "label_attempts=label_attempts+1 WHERE id=?",
                [run_id, time.time(), found[0]],
            )
            return self.clip(int(found[0]))

    def claimable_clips(self, lease_s: float) -> int:
        where, args = self._claimable(lease_s)
        return int(self._exec(f"SELECT COUNT(*) FROM clips WHERE {where}", args).fetchone()[0])

    def claimable_seconds(self, lease_s: float) -> float:
        """Seconds of source video in the clips :meth:`claimable_clips` counts."""
        where, args = self._claimable(lease_s)
        sql = f"SELECT COALESCE(SUM(end_s - start_s), 0) FROM clips WHERE {where}"
        return float(self._exec(sql, args).fetchone()[0])

    def clip(self, clip_id: int) -> ClipRow:
        row = self._exec("SELECT * FROM clips WHERE id=?", [clip_id]).fetchone()
        if row is None:
            raise KeyError(clip_id)
        return ClipRow(**dict(row))

    def finish_clip(
        self, clip_id: int, run_id: int, *, label_dir: str | None, frames: int, reason: str | None
    ) -> bool:
        """Record a claimed clip as labelled (``reason`` None) or failed; its video is
        labelled once every clip is. False when ``run_id`` no longer held the claim."""
        with self.transaction():
            state = "labelled" if reason is None else "failed"
            cur = self._exec(
                "UPDATE clips SET state=?, reason=?, label_dir=?, frames=? "
                "WHERE id=? AND state='labelling' AND run_id=?",
                [state, reason, label_dir, frames, clip_id, run_id],
            )
            if not cur.rowcount:
                return False
            video_id = self.clip(clip_id).video_id
            open_clips = self._exec(
                "SELECT COUNT(*) FROM clips WHERE video_id=? AND state NOT IN ('labelled', 'failed')",
                [video_id],
            ).fetchone()[0]
            if not open_clips:
                self.update_video(video_id, state="labelled")
            return True


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


class _Transaction:
    """``with catalog.transaction():`` — BEGIN IMMEDIATE … COMMIT, or ROLLBACK on error."""

    def __init__(self, db: sqlite3.Connection) -> None:
        self._db = db

    def __enter__(self) -> None:
        self._db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type: object, *rest: object) -> None:
        self._db.execute("COMMIT" if exc_type is None else "ROLLBACK")


def iter_json_rows(catalog: Catalog) -> Iterator[dict[str, Any]]:
    """One JSON-ready object per video: id, source, state, decision, reason, scores summary, clips."""
    for v in catalog.videos():
        decision = catalog.decision(v.id)
        scores = catalog.scores(v.id)
        yield {
            "id": v.id,
            "source": v.source,
            "source_key": v.source_key,
            "platform": v.platform,
            "url": v.url,
            "title": v.title,
            "uploader": v.uploader,
            "license": v.license,
            "upload_date": v.upload_date,
            "path": v.path,
            "duration_s": v.duration_s,
            "state": v.state,
            "reason": v.reason,
            "decision": None
            if decision is None
            else {
                k: getattr(decision, k)
                for k in ("decider", "decision", "reason", "fallback", "inputs")
            },
            "scores": {
                "samples": len(scores),
                "kept": sum(s.kept for s in scores),
                "per_sample": [
                    {k: v for k, v in asdict(s).items() if k not in ("video_id", "scorer")}
                    for s in scores
                ],
            },
            "clips": [
                {k: v for k, v in asdict(c).items() if k not in ("video_id", "reason")}
                for c in catalog.clips(v.id)
            ],
        }
