"""Label a whole dataset: every cut clip in the catalog, on one core, a pool, or Ray.

A run registers in the catalog, then claims clips one at a time as its workers free up
(:meth:`~skytrace.acquisition.catalog.Catalog.claim_clip`), so any number of runs, on
any number of machines sharing the dataset folder, label each clip once; a run that is
killed loses its claims to the next (its process is gone, or it stopped heartbeating).
Workers only compute (:func:`label_task` returns the :class:`~skytrace.types.LabelResult`);
this process writes every file, atomically, and commits each clip to the catalog after
its files are complete. A clip's failure is recorded with its reason and the run goes on.

At the end the dataset card and the manifest are rewritten (:mod:`skytrace.io.tables`).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from skytrace import __version__
from skytrace.acquisition.catalog import Catalog, ClipRow
from skytrace.run.acquire import failure_reason
from skytrace.run.label import LabelConfig
from skytrace.types import POSITIVE, LabelResult, SkytraceError, check_fields

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    executor: str = "local"  # local | process | ray, or a plugin in the "executors" registry
    workers: int | None = (
        None  # None: 1 locally, every core with process, the cluster's CPUs with ray
    )
    address: str | None = None  # an existing Ray cluster ("auto", "ray://host:10001")
    lease_s: float = 300.0  # a run silent this long (seconds) loses its claims to other runs
    heartbeat_s: float = 10.0
    max_clips: int | None = None  # stop after this many clips (None: all)
    label: LabelConfig = field(default_factory=LabelConfig)
    # With Ray, the crop classifier as one actor batching crops from every task ("actor"),
    # or a copy in each task ("task"). "auto": an actor for the networks that want a GPU
    # (clip); the small patch network and the HTTP-bound vlm stay in the tasks.
    serve_classifier: Literal["auto", "actor", "task"] = "auto"
    classifier_gpus: float | None = None  # the actor's GPUs (None: 1 if the cluster has one)

    def __post_init__(self) -> None:
        check_fields(self, lease_s=POSITIVE, heartbeat_s=POSITIVE, max_clips=POSITIVE)
        if self.serve_classifier not in ("auto", "actor", "task"):
            raise SkytraceError(
                f"serve_classifier must be auto | actor | task, got {self.serve_classifier!r}"
            )
        if self.serve_classifier == "actor" and self.executor != "ray":
            raise SkytraceError("a classifier actor needs --executor ray")
        if self.heartbeat_s >= self.lease_s:
            raise SkytraceError(
                f"RunConfig: heartbeat_s ({self.heartbeat_s}) must be shorter than lease_s "
                f"({self.lease_s}), or live runs would lose their claims"
            )


@dataclass(frozen=True)
class ClipTask:
    """What a worker needs: the clip's id, its file, and the labelling config."""

    clip_id: int
    path: str
    config: LabelConfig
    classifier: Any = None  # a served classifier (skytrace.run.serving), or None: build one


def label_task(task: ClipTask) -> LabelResult:
    """Label one clip (runs in a worker: computes, writes nothing)."""
    from skytrace.run.label import label_video

    return label_video(task.path, task.config, classifier=task.classifier)


_SERVED_BY_DEFAULT = ("clip",)


def served_classifier(cfg: RunConfig, executor: Any) -> Any:
    """The classifier actor the tasks share, when ``cfg`` asks for one (Ray only)."""
    name = cfg.label.classify.classifier
    wanted = cfg.serve_classifier == "actor" or (
        cfg.serve_classifier == "auto" and name in _SERVED_BY_DEFAULT
    )
    if not name or not wanted or executor.name != "ray":
        return None
    return executor.serve_classifier(
        name, cfg.label.classify.classifier_options, cfg.classifier_gpus
    )


@dataclass(frozen=True)
class RunProgress:
    clips_done: int
    clips_total: int
    failed: int
    frames: int
    frames_per_s: float
    eta_s: float | None  # from the video seconds left at the rate so far


@dataclass(frozen=True)
class RunReport:
    executor: str
    workers: int
    labelled: int
    failed: int
    frames: int
    video_s: float
    wall_s: float
    failures: tuple[tuple[int, str, str], ...]  # (clip id, clip file, reason)
    left: int  # clips still to label (another run holds them, or max_clips stopped us)
    model_batches: tuple[tuple[int, int], ...] = ()  # served classifier: (calls, crops) per batch

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def clips_per_hour(self) -> float:
        return 3600.0 * (self.labelled + self.failed) / self.wall_s if self.wall_s > 0 else 0.0


def run_corpus(
    root: str | Path,
    cfg: RunConfig = RunConfig(),
    *,
    progress: Callable[[RunProgress], None] | None = None,
    catalog: Catalog | None = None,
) -> RunReport:
    """Label every clip of the dataset at ``root`` that is not labelled yet.

    ``catalog``: an already open catalog of ``root`` (``skytrace acquire --label``).
    """
    from skytrace.run.executors import make_executor

    base = Path(root)
    path = base / "catalog.sqlite"
    if catalog is None:
        if not path.exists():
            raise SkytraceError(
                f"{base}: no catalog here (expected {path}); run 'skytrace acquire --out {base}' "
                "first"
            )
        with Catalog(path) as own:
            return run_corpus(root, cfg, progress=progress, catalog=own)

    executor = make_executor(cfg.executor, cfg.workers, cfg.address)
    try:
        served = served_classifier(cfg, executor)
    except BaseException:
        executor.close()
        raise
    run_id = catalog.start_run(executor.name, executor.workers)
    stop = threading.Event()
    beat = threading.Thread(
        target=_heartbeat, args=(path, run_id, cfg.heartbeat_s, stop), daemon=True
    )
    beat.start()
    t0 = time.perf_counter()
    total = catalog.claimable_clips(cfg.lease_s)
    if cfg.max_clips is not None:
        total = min(total, cfg.max_clips)
    todo_s = catalog.claimable_seconds(cfg.lease_s)
    done_s = 0.0
    labelled = frames = 0
    failures: list[tuple[int, str, str]] = []
    claimed: dict[int, ClipRow] = {}

    def tasks() -> Iterator[ClipTask]:
        for _ in range(total):
            clip = catalog.claim_clip(run_id, cfg.lease_s)
            if clip is None:
                return
            claimed[clip.id] = clip
            yield ClipTask(clip.id, str(clip_file(base, clip)), cfg.label, served)

    def fail(clip: ClipRow, name: str, exc: BaseException) -> None:
        reason = failure_reason(exc) if isinstance(exc, Exception) else repr(exc)
        log.warning("%s: %s", name, reason)
        catalog.finish_clip(clip.id, run_id, label_dir=None, frames=0, reason=reason)
        failures.append((clip.id, name, reason))

    try:
        for task, outcome in executor.map_unordered(label_task, tasks()):
            clip = claimed.pop(task.clip_id)
            done_s += clip.end_s - clip.start_s
            name = Path(task.path).name
            if isinstance(outcome, BaseException):
                fail(clip, name, outcome)
            else:
                try:
                    out = write_clip(base, catalog, clip, outcome)
                except Exception as exc:  # a full disk, a bad path: this clip's, not the run's
                    fail(clip, name, exc)
                else:
                    if catalog.finish_clip(
                        clip.id, run_id, label_dir=str(out), frames=outcome.frames, reason=None
                    ):
                        labelled += 1
                        frames += outcome.frames
            if progress is not None:
                wall = time.perf_counter() - t0
                rate = done_s / wall if wall > 0 else 0.0
                progress(
                    RunProgress(
                        labelled + len(failures),
                        total,
                        len(failures),
                        frames,
                        frames / wall if wall > 0 else 0.0,
                        (todo_s - done_s) / rate if rate > 0 else None,
                    )
                )
    finally:
        stop.set()
        batches: tuple[tuple[int, int], ...] = ()
        if served is not None:
            with contextlib.suppress(Exception):  # the stats are a nicety; the labels are done
                batches = tuple((int(n), int(c)) for n, c in served.batches())
            served.stop()
        executor.close()
        catalog.finish_run(run_id)
        beat.join(timeout=5)
    wall = time.perf_counter() - t0
    finish_dataset(base, catalog)
    return RunReport(
        executor.name,
        executor.workers,
        labelled,
        len(failures),
        frames,
        done_s,
        wall,
        tuple(failures),
        catalog.claimable_clips(cfg.lease_s),
        batches,
    )


def _heartbeat(path: Path, run_id: int, every_s: float, stop: threading.Event) -> None:
    """Keep this run's claims alive from a thread of its own (its own connection, too)."""
    with Catalog(path) as own:
        while not stop.wait(every_s):
            try:
                own.heartbeat(run_id)
            except Exception as exc:  # a locked catalog: the next beat will do
                log.debug("heartbeat: %s", exc)


def clip_file(root: Path, clip: ClipRow) -> Path:
    """The clip's video: under ``root/clips`` (the dataset may have moved), else as recorded."""
    if clip.path is None:
        raise SkytraceError(f"clip {clip.id} has no file (it was never cut)")
    inside = root / "clips" / Path(clip.path).name
    return inside if inside.exists() else Path(clip.path)


def write_clip(root: Path, catalog: Catalog, clip: ClipRow, result: LabelResult) -> Path:
    """Write one labelled clip: ``labels/<clip>/`` and its rows of the two tables."""
    from skytrace.io import tables
    from skytrace.io.dataset import write_outputs

    out = root / "labels" / Path(clip.path or f"clip{clip.id}").stem
    write_outputs(result, result.parameters, out)
    row = clip_record(catalog, clip, result)
    tables.write_parts(root, clip.id, tables.clips_table(row), tables.frames_table(result, clip.id))
    return out


def clip_record(catalog: Catalog, clip: ClipRow, result: LabelResult) -> dict[str, Any]:
    """The ``clips`` table's row: provenance, segment, label, prior, intrinsics, scores."""
    from skytrace.io.dataset import label_document

    video = catalog.video(clip.video_id)
    decision = catalog.decision(clip.video_id)
    scores = catalog.scores(clip.video_id)
    doc = label_document(result, result.parameters)
    k = result.intrinsics
    t2, t3 = result.track2d, result.track3d
    has_box = t2.measured
    z = t3.state[t3.measured, 2]
    return {
        "clip_id": clip.id,
        "video_id": clip.video_id,
        "clip_file": f"clips/{Path(clip.path or '').name}",
        "source": video.source,
        "source_key": video.source_key,
        "platform": video.platform,
        "url": video.url,
        "title": video.title,
        "uploader": video.uploader,
        "license": video.license,
        "upload_date": video.upload_date,
        "query": video.query,
        "start_s": clip.start_s,
        "end_s": clip.end_s,
        "duration_s": result.video.duration_s,
        "width": result.video.width,
        "height": result.video.height,
        "fps": result.video.fps,
        "frames": result.frames,
        "frames_with_box": int(has_box.sum()),
        "frames_measured_3d": int(t3.measured.sum()),
        "mean_support": float(t2.support[has_box].mean()) if has_box.any() else None,
        "median_distance_m": float(np.median(z)) if len(z) else None,
        "category": result.label.category,
        "category_confidence": result.label.category_confidence,
        "class": result.label.drone_class,
        "class_confidence": result.label.confidence,
        "class_source": result.label.source,
        "prior_width_m": doc["size_prior"]["W_real_m"],
        "prior_height_m": doc["size_prior"]["H_real_m"],
        "size_prior": doc["size_prior"],
        "fx": k.fx,
        "fy": k.fy,
        "cx": k.cx,
        "cy": k.cy,
        "intrinsics_source": k.source,
        "score_samples": len(scores),
        "score_kept": sum(s.kept for s in scores),
        "mean_relevance": float(np.mean([s.relevance for s in scores])) if scores else None,
        "mean_static_confidence": (
            float(np.mean([s.static_confidence for s in scores])) if scores else None
        ),
        "decider": decision.decider if decision else None,
        "decision_reason": decision.reason if decision else None,
        "votes": result.label.votes,
        "parameters": result.parameters,
        "skytrace_version": __version__,
        "label_seconds": result.seconds.get("total"),
    }


def finish_dataset(root: Path, catalog: Catalog) -> None:
    """Rewrite the dataset card and then the manifest (which lists the card too)."""
    from skytrace.io import tables

    if not (root / "tables").exists():
        return
    write_card(root, catalog)
    tables.write_manifest(root)


def write_card(root: Path, catalog: Catalog) -> None:
    """``README.md`` of the dataset: what it holds, how it was made, its sources' licences."""
    from skytrace.io.dataset import FRAME_CONVENTION
    from skytrace.io.files import atomic_path
    from skytrace.io.tables import FRAME_UNITS

    labelled = catalog.clips(state="labelled")
    videos = {c.video_id: catalog.video(c.video_id) for c in labelled}
    licences = Counter((v.license or "unknown") for v in videos.values())
    sources = Counter(v.source for v in videos.values())
    seconds = sum(c.end_s - c.start_s for c in labelled)
    frames = sum(c.frames or 0 for c in labelled)
    lines = [
        "# skytrace dataset",
        "",
        f"{_count(len(labelled), 'static-view clip')} ({seconds:.1f} s, {frames} frames) from "
        f"{_count(len(videos), 'source video')}, labelled by skytrace {__version__} without manual "
        "annotation: a per-frame 2D box fused from several detection experts, a 3D "
        "trajectory in the camera frame with its covariance, and a drone category and type.",
        "These are pseudo-labels: check them before treating them as ground truth.",
        "",
        "## Files",
        "",
        "- `tables/clips/*.parquet`: one row per clip (provenance, segment, category, class, "
        "size prior, intrinsics, acquisition scores and decision, every parameter used).",
        "- `tables/frames/*.parquet`: one row per frame (each expert's boxes, the fused box "
        "and its support, the smoothed centre, 3D state, 6x6 covariance, `measured` flag).",
        "- `clips/*.mp4`: the clip videos; `labels/<clip>/`: per-clip CSV, Parquet and "
        "`label.json`.",
        "- `manifest.json`: schema version, and the size and sha256 of every file.",
        "",
        f"Frames: {FRAME_CONVENTION}.",
        "",
        "| column | unit |",
        "| --- | --- |",
        *(f"| `{k}` | {u} |" for k, u in FRAME_UNITS.items()),
        "",
        "## Loading",
        "",
        "```python",
        "import skytrace",
        f"ds = skytrace.open_dataset({str(root)!r})  # ds.clips, ds.frames: pyarrow tables",
        "",
        "import datasets  # Hugging Face",
        'frames = datasets.load_dataset("parquet", data_files="tables/frames/*.parquet", split="train")',
        'clips = datasets.load_dataset("parquet", data_files="tables/clips/*.parquet", split="train")',
        "```",
        "",
        "## Sources and licences",
        "",
        "Each clip keeps its source's licence; the `clips` table gives every clip's URL, "
        "uploader and licence. Respect them when you redistribute clips or frames.",
        "",
        "| licence | videos |",
        "| --- | --- |",
        *(f"| {_md(name)} | {n} |" for name, n in licences.most_common()),
        "",
        "| source | videos |",
        "| --- | --- |",
        *(f"| {_md(name)} | {n} |" for name, n in sources.most_common()),
        "",
    ]
    with atomic_path(root / "README.md") as tmp:
        tmp.write_text("\n".join(lines), encoding="utf-8")


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def _md(text: str) -> str:
    """A table cell: uploader-written text must not break the Markdown table."""
    return text.replace("|", "\\|").replace("\n", " ")
