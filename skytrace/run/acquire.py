"""Acquisition end to end: discover → fetch → score at 2 Hz → decide → cut clips (→ label).

Every video is a small task recorded in the catalog; each step commits its
result and the new state together, so the run can be killed at any moment
and started again with the same command: finished steps are not redone,
unfinished ones are redone from their start, and half-written files never
carry a final name (they live under ``.tmp`` or a dot-name until renamed).
A dataset has one writer at a time (a lock file).

Layout of ``DATASET/``: ``catalog.sqlite``, ``videos/`` (downloads, named by
catalog id), ``clips/`` (accepted static-view segments), ``labels/<clip>/``
(``skytrace label`` outputs, with ``--label``), and
with ``--label`` or ``skytrace run`` the dataset tables (:mod:`skytrace.io.tables`).
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import shutil
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from skytrace.acquisition.aggregate import FilterConfig, is_kept, summarize
from skytrace.acquisition.catalog import Catalog, VideoRow
from skytrace.acquisition.decide import decide
from skytrace.acquisition.queries import ChatQueries, QueryProposer, TemplateQueries
from skytrace.acquisition.sample import SampleStats, sample_bursts
from skytrace.acquisition.score import FrameScorer, make_scorer
from skytrace.acquisition.sources import (
    DownloadPolicy,
    FetchError,
    PlatformSearchSource,
    Source,
    SourceError,
    download,
)
from skytrace.io.files import file_sha256
from skytrace.io.video import probe
from skytrace.models.chat import ChatConfig, ChatModel, OpenAIChat
from skytrace.types import (
    AT_LEAST_ONE,
    NON_NEGATIVE,
    POSITIVE,
    FrameScore,
    SkytraceError,
    check_fields,
    error_line,
)

if TYPE_CHECKING:
    from skytrace.run.label import LabelConfig

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]  # (what, done, total)


@dataclass(frozen=True, kw_only=True)
class AcquireConfig:
    filter: FilterConfig = field(default_factory=FilterConfig)
    policy: DownloadPolicy = field(default_factory=DownloadPolicy)
    scorer: str = "offline"  # a name in the "scorers" registry: offline | clip | open-clip | plugin
    scorer_options: tuple[
        tuple[str, Any], ...
    ] = ()  # e.g. (("model", "openai/clip-vit-base-patch32"),)
    chat: ChatConfig | None = None  # None: offline (template queries, rule policy)
    target_seconds: float | None = None  # agent: stop once this many accepted seconds are cut
    queries_per_round: int = 4
    max_rounds: int = 5
    per_query: int = 10
    label: bool = False  # label every cut clip (skytrace label)
    label_config: LabelConfig | None = None  # None: skytrace label's defaults

    def __post_init__(self) -> None:
        check_fields(
            self,
            target_seconds=POSITIVE,
            queries_per_round=AT_LEAST_ONE,
            max_rounds=NON_NEGATIVE,
            per_query=AT_LEAST_ONE,
        )


@dataclass(frozen=True)
class AcquireReport:
    counts: dict[str, int]
    accepted_seconds: float
    clips: int
    new_videos: int


@dataclass(frozen=True)
class DatasetPaths:
    root: Path

    @property
    def catalog(self) -> Path:
        return self.root / "catalog.sqlite"

    @property
    def videos(self) -> Path:
        return self.root / "videos"

    @property
    def clips(self) -> Path:
        return self.root / "clips"

    @property
    def labels(self) -> Path:
        return self.root / "labels"

    @property
    def tmp(self) -> Path:
        return self.root / ".tmp"


@contextlib.contextmanager
def locked_dataset(root: str | Path) -> Iterator[tuple[DatasetPaths, Catalog]]:
    """Lock the dataset for this process, clear what a killed run left half-done, open the catalog."""
    paths = DatasetPaths(Path(root))
    if paths.root.exists() and not paths.root.is_dir():
        raise SkytraceError(f"{paths.root}: exists and is not a folder")
    paths.root.mkdir(parents=True, exist_ok=True)
    lock = (paths.root / ".lock").open("w")
    try:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SkytraceError(
                f"{paths.root}: another skytrace acquire is using this dataset"
            ) from None
        shutil.rmtree(paths.tmp, ignore_errors=True)
        for folder in (paths.clips, paths.videos):  # atomic_path temporaries of a killed write
            for stale in folder.glob(".*") if folder.exists() else ():
                stale.unlink(missing_ok=True)
        paths.tmp.mkdir()
        with Catalog(paths.catalog) as catalog:
            yield paths, catalog
    finally:
        lock.close()


@dataclass(frozen=True)
class StepContext:
    """What every step of one run shares: the dataset, its catalog, the config and the models."""

    paths: DatasetPaths
    catalog: Catalog
    cfg: AcquireConfig
    scorer: FrameScorer
    chat: ChatModel | None
    sources: dict[str, Source]


def acquire(
    root: str | Path,
    sources: Sequence[Source],
    cfg: AcquireConfig = AcquireConfig(),
    *,
    topic: str | None = None,
    platform: str | None = None,
    search: Callable[[str], Source] | None = None,
    progress: Progress | None = None,
) -> AcquireReport:
    """Run acquisition into ``root``. With ``topic``/``platform`` the query agent searches too.

    ``search`` turns one query into a source (default: yt-dlp search on ``platform``).
    """
    chat: ChatModel | None = OpenAIChat(cfg.chat) if cfg.chat else None
    with locked_dataset(root) as (paths, catalog):
        before = len(catalog.videos())
        ctx = StepContext(
            paths,
            catalog,
            cfg,
            make_scorer(cfg.scorer, **dict(cfg.scorer_options)),
            chat,
            {s.name: s for s in sources},
        )
        for source in sources:
            discover_into(catalog, source)
        process_pending(ctx, progress)
        if topic or platform:
            if not (topic and platform):
                raise SkytraceError("the query agent needs both --topic/--query and --platform")
            proposer: QueryProposer = ChatQueries(chat) if chat else TemplateQueries()
            search = search or (
                lambda q: PlatformSearchSource(platform, (q,), cfg.per_query, cfg.policy)
            )
            run_agent(ctx, proposer, topic, platform, search, progress)
        if cfg.label:
            label_clips(ctx, progress)
        return AcquireReport(
            catalog.counts(),
            catalog.accepted_seconds(),
            sum(len(catalog.clips(state=s)) for s in ("cut", "labelling", "labelled")),
            len(catalog.videos()) - before,
        )


def discover_into(catalog: Catalog, source: Source) -> int:
    new = 0
    for cand in source.discover():
        _, added = catalog.add_video(
            source_key=cand.source_key, source=cand.source, **cand.catalog_fields()
        )
        new += added
    log.info("%s: %d new video(s)", source.name, new)
    return new


def run_agent(
    ctx: StepContext,
    proposer: QueryProposer,
    topic: str,
    platform: str,
    search: Callable[[str], Source],
    progress: Progress | None,
) -> None:
    """Propose queries, search, filter; stop at the target seconds, the round limit, or when no query is new."""
    catalog, cfg = ctx.catalog, ctx.cfg
    for round_no in range(cfg.max_rounds):
        if cfg.target_seconds is not None and catalog.accepted_seconds() >= cfg.target_seconds:
            log.info("target of %.0f accepted seconds reached", cfg.target_seconds)
            return
        used = [q.text for q in catalog.queries() if q.platform == platform]
        queries = [
            q
            for q in proposer.propose(topic, platform, cfg.queries_per_round, used)
            if catalog.add_query(q, platform, proposer.name)
        ]
        if not queries:
            log.info("no new queries after %d round(s)", round_no)
            return
        for q in queries:
            source = search(q)
            try:
                catalog.set_query_results(q, platform, discover_into(catalog, source))
            except SourceError as exc:
                raise SkytraceError(str(exc)) from None
            process_pending(replace(ctx, sources={source.name: source}), progress)


_ACTIVE = ("discovered", "downloaded", "scored", "accepted")


def process_pending(ctx: StepContext, progress: Progress | None) -> None:
    """Take every unfinished video one step at a time to a final state (depth first)."""
    todo = [v for v in ctx.catalog.videos() if v.state in _ACTIVE]
    for i, video in enumerate(todo):
        name = Path(video.path).name if video.path else (video.url or video.source_key)
        if progress:
            progress(f"{video.state} {name[:40]}", i, len(todo))
        for step in (fetch_step, score_step, decide_step, cut_step):
            video = ctx.catalog.video(video.id)
            if video.state in ("failed", "rejected"):
                break
            step(ctx, video)
    if progress:
        progress("done", len(todo), len(todo))


def failure_reason(exc: Exception) -> str:
    """One line for the catalog: a user-facing error as it is, anything else with its type."""
    written_for_users = isinstance(exc, SkytraceError | FetchError)
    if not written_for_users:
        log.debug("unexpected failure", exc_info=exc)
    return error_line(exc, with_type=not written_for_users)


def fetch_step(ctx: StepContext, video: VideoRow) -> None:
    """discovered → downloaded: file present, readable, within limits, not a duplicate."""
    paths, catalog, cfg = ctx.paths, ctx.catalog, ctx.cfg
    if video.state != "discovered":
        return
    catalog.update_video(video.id, attempts=video.attempts + 1)
    try:
        source = ctx.sources.get(video.source)
        if video.path and Path(video.path).exists() and video.source == "folder":
            local, prov = Path(video.path), dict[str, Any]()
        elif source is not None:
            local, prov = source.fetch(
                video.path or video.url or "", video.id, paths.videos, paths.tmp
            )
        elif video.url:
            local, prov = download(video.url, video.id, paths.videos, paths.tmp, cfg.policy)
        else:
            raise FetchError("nothing to fetch: no path and no URL")
        info = probe(local)
    except Exception as exc:  # any source's failure is this video's, never the run's
        catalog.fail(video.id, failure_reason(exc))
        return
    lim = cfg.policy.limits
    too = None
    if info.duration_s > lim.max_duration_s:
        too = f"duration {info.duration_s:.0f} s > limit {lim.max_duration_s:.0f} s"
    elif min(info.width, info.height) < lim.min_height_px:
        too = f"resolution {info.width}x{info.height} below {lim.min_height_px} px"
    digest = file_sha256(local)
    fields = {k: v for k, v in prov.items() if getattr(video, k, None) in (None, "")}
    with catalog.transaction():
        catalog.update_video(
            video.id,
            path=str(local),
            content_hash=digest,
            duration_s=info.duration_s,
            width=info.width,
            height=info.height,
            fps=info.fps,
            state="downloaded",
            **fields,
        )
        twin = catalog.find_hash(digest, video.id)
        if too or twin is not None:
            reason = too or f"same content as video {twin}"
            catalog.add_decision(
                video.id,
                decider="limits" if too else "dedup",
                decision="reject",
                reason=reason,
                inputs={
                    "duration_s": info.duration_s,
                    "width": info.width,
                    "height": info.height,
                    "content_hash": digest,
                },
            )
            catalog.update_video(video.id, state="rejected", reason=reason)


def score_step(ctx: StepContext, video: VideoRow) -> None:
    """downloaded → scored: frames at 2 Hz by seeking, each scored; all scores in one commit."""
    catalog, cfg, scorer = ctx.catalog, ctx.cfg, ctx.scorer
    if video.state != "downloaded":
        return
    stats = SampleStats()
    try:
        bursts = sample_bursts(
            video.path or "", cfg.filter.sample_hz, burst_frames=scorer.burst_frames, stats=stats
        )
        scores = list(scorer.score(bursts))
    except Exception as exc:
        catalog.fail(video.id, failure_reason(exc))
        return
    rows = [
        {
            "t_s": s.t_s,
            "relevance": s.relevance,
            "visibility_margin": s.visibility_margin,
            "drone_visible": s.drone_visible,
            "static_confidence": s.static_confidence,
            "kept": is_kept(s, cfg.filter),
        }
        for s in scores
    ]
    with catalog.transaction():
        catalog.replace_scores(video.id, scorer.name, rows)
        catalog.update_video(
            video.id,
            state="scored" if rows else "failed",
            reason=None if rows else "no frame could be sampled",
        )
    log.info(
        "%s: %d samples, %d frames decoded, %d seeks",
        video.path,
        len(rows),
        stats.decoded,
        stats.seeks,
    )


def frame_scores(catalog: Catalog, video_id: int) -> list[FrameScore]:
    return [
        FrameScore(r.t_s, r.relevance, r.drone_visible, r.visibility_margin, r.static_confidence)
        for r in catalog.scores(video_id)
    ]


def decide_step(ctx: StepContext, video: VideoRow) -> None:
    """scored → accepted | rejected, with the decision, its inputs and the clip rows in one commit."""
    catalog, cfg = ctx.catalog, ctx.cfg
    if video.state != "scored":
        return
    summary = summarize(frame_scores(catalog, video.id), cfg.filter)
    attempts = cfg.chat.attempts if cfg.chat else ChatConfig().attempts
    verdict = decide(video, summary, cfg.filter, ctx.chat, attempts)
    decision, reason = verdict.decision, verdict.reason
    segments = summary.qualifying
    with catalog.transaction():
        catalog.add_decision(
            video.id,
            decider=verdict.decider,
            decision=decision,
            reason=reason,
            inputs=verdict.inputs,
            fallback=verdict.fallback,
        )
        if decision == "accept":
            for seg in segments:
                end_s = min(seg.end_s, video.duration_s) if video.duration_s else seg.end_s
                catalog.add_clip(video.id, seg.start_s, end_s)
        catalog.update_video(
            video.id,
            state="accepted" if decision == "accept" else "rejected",
            reason=None if decision == "accept" else reason,
        )


def clip_name(video_id: int, start_s: float, end_s: float) -> str:
    return f"v{video_id:06d}_{start_s:07.2f}-{end_s:07.2f}.mp4".replace(" ", "0")


def cut_step(ctx: StepContext, video: VideoRow) -> None:
    """Cut every pending clip of an accepted video (stream copy at a keyframe, else re-encode)."""
    paths, catalog = ctx.paths, ctx.catalog
    from skytrace.io.cut import cut_clip

    if video.state != "accepted":
        return
    for clip in catalog.clips(video.id, state="pending"):
        dst = paths.clips / clip_name(video.id, clip.start_s, clip.end_s)
        try:
            res = cut_clip(video.path or "", dst, clip.start_s, clip.end_s)
        except Exception as exc:
            catalog.update_clip(clip.id, state="failed", reason=failure_reason(exc))
            continue
        catalog.update_clip(
            clip.id,
            path=str(res.path),
            method=res.method,
            start_s=round(res.start_s, 3),
            end_s=round(res.end_s, 3),
            state="cut",
        )


def label_clips(ctx: StepContext, progress: Progress | None = None) -> None:
    """With ``label``: label every cut clip through the corpus runner, in this process."""
    from skytrace.run.corpus import RunConfig, RunProgress, run_corpus
    from skytrace.run.label import LabelConfig

    def report(p: RunProgress) -> None:
        if progress is not None:
            progress(f"labelling, {p.frames_per_s:.0f} frames/s", p.clips_done, p.clips_total)

    cfg = RunConfig(label=ctx.cfg.label_config or LabelConfig())
    run_corpus(ctx.paths.root, cfg, catalog=ctx.catalog, progress=report)
