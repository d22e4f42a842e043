"""Where videos come from: a local folder, a file of URLs, or a platform search (yt-dlp).

A ``Source`` discovers candidates (cheap: metadata only) and fetches one
candidate's file into the dataset. Downloaded files are named after the
catalog id (``v000042.mp4``), never after a title, and are written under a
temporary name until complete, so a killed download leaves no file that
looks finished. yt-dlp is imported on first use.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import time
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from skytrace.types import NON_NEGATIVE, POSITIVE, SkytraceError, check_fields

log = logging.getLogger(__name__)

VIDEO_EXTENSIONS = frozenset(
    {
        ".mp4",
        ".mov",
        ".m4v",
        ".mkv",
        ".webm",
        ".avi",
        ".ts",
        ".mts",
        ".m2ts",
        ".flv",
        ".wmv",
        ".3gp",
        ".mpg",
        ".mpeg",
        ".ogv",
    }
)

# yt-dlp search prefixes by platform. TikTok has no search extractor; use --urls for it.
SEARCH_PREFIX = {"youtube": "ytsearch", "bilibili": "bilisearch"}


class SourceError(SkytraceError):
    """A source that cannot be used at all (a missing folder, an unreadable URL list)."""


class FetchError(Exception):
    """One video could not be fetched; the reason goes into the catalog."""


@dataclass(frozen=True, kw_only=True)
class Candidate:
    """A discovered video: where it is and what its platform says about it."""

    source: str  # folder | urls | youtube | bilibili
    source_key: str  # unique: file:/abs/path, url:…, youtube:<id>
    url: str | None = None
    path: str | None = None  # local file, for folder sources
    platform: str | None = None
    remote_id: str | None = None
    title: str | None = None
    uploader: str | None = None
    license: str | None = None
    upload_date: str | None = None
    duration_s: float | None = None
    query: str | None = None

    def catalog_fields(self) -> dict[str, Any]:
        keys = (
            "url",
            "platform",
            "remote_id",
            "title",
            "uploader",
            "license",
            "upload_date",
            "duration_s",
            "query",
        )
        return {k: getattr(self, k) for k in keys} | ({"path": self.path} if self.path else {})


@dataclass(frozen=True, kw_only=True)
class DownloadLimits:
    max_duration_s: float = 1800.0
    max_filesize_mb: float = 2000.0
    max_height_px: int = 2160
    min_height_px: int = 240

    def __post_init__(self) -> None:
        check_fields(
            self,
            max_duration_s=POSITIVE,
            max_filesize_mb=POSITIVE,
            max_height_px=POSITIVE,
            min_height_px=NON_NEGATIVE,
        )


@dataclass(frozen=True, kw_only=True)
class DownloadPolicy:
    """Politeness and persistence for network sources."""

    retries: int = 3  # our retries around yt-dlp's own, for transient failures
    backoff_s: float = 2.0  # wait backoff_s · 2^attempt before retry `attempt`
    sleep_between_s: float = 2.0  # between downloads from a platform
    rate_limit_bytes_s: int | None = None
    socket_timeout_s: float = 30.0
    url_schemes: tuple[str, ...] = ("http", "https")  # what a URL list may fetch
    limits: DownloadLimits = field(default_factory=DownloadLimits)

    def __post_init__(self) -> None:
        check_fields(
            self,
            retries=NON_NEGATIVE,
            backoff_s=NON_NEGATIVE,
            sleep_between_s=NON_NEGATIVE,
            socket_timeout_s=POSITIVE,
            rate_limit_bytes_s=POSITIVE,
        )


class Source(Protocol):
    @property
    def name(self) -> str: ...

    def discover(self) -> Iterator[Candidate]: ...

    def fetch(
        self, url_or_path: str, video_id: int, dest_dir: Path, tmp_dir: Path
    ) -> tuple[Path, dict[str, Any]]:
        """Make the video available locally; return its path and provenance learned on the way."""
        ...


@dataclass(frozen=True)
class FolderSource:
    """Every video file under ``folder`` (by extension; other files are skipped with one warning)."""

    folder: Path
    recursive: bool = True
    name: str = "folder"

    def discover(self) -> Iterator[Candidate]:
        folder = Path(self.folder)
        if not folder.is_dir():
            raise SourceError(f"{folder}: no such folder")
        files = sorted(
            p
            for p in (folder.rglob("*") if self.recursive else folder.iterdir())
            if p.is_file() and not p.name.startswith(".")
        )
        videos = [p for p in files if p.suffix.lower() in VIDEO_EXTENSIONS]
        skipped = [p for p in files if p.suffix.lower() not in VIDEO_EXTENSIONS]
        if skipped:
            log.warning(
                "%s: skipped %d file(s) without a video extension (%s%s)",
                folder,
                len(skipped),
                ", ".join(p.name for p in skipped[:3]),
                ", …" if len(skipped) > 3 else "",
            )
        if not videos:
            raise SourceError(
                f"{folder}: no video files to acquire (looked for {', '.join(sorted(VIDEO_EXTENSIONS))})"
            )
        for p in videos:
            p = p.resolve()
            yield Candidate(source=self.name, source_key=f"file:{p}", path=str(p), title=p.stem)

    def fetch(
        self, url_or_path: str, video_id: int, dest_dir: Path, tmp_dir: Path
    ) -> tuple[Path, dict[str, Any]]:
        path = Path(url_or_path)
        if not path.is_file():
            raise FetchError(f"{path}: file has gone")
        return path, {}  # local files stay where they are


@dataclass(frozen=True)
class UrlListSource:
    """A text file with one URL per line (``#`` starts a comment); any site yt-dlp supports."""

    file: Path
    policy: DownloadPolicy = field(default_factory=DownloadPolicy)
    name: str = "urls"

    def discover(self) -> Iterator[Candidate]:
        urls = read_url_list(Path(self.file))
        if not urls:
            raise SourceError(f"{self.file}: no URLs in the list")
        for url in urls:
            yield Candidate(source=self.name, source_key=f"url:{url}", url=url)

    def fetch(
        self, url_or_path: str, video_id: int, dest_dir: Path, tmp_dir: Path
    ) -> tuple[Path, dict[str, Any]]:
        return download(url_or_path, video_id, dest_dir, tmp_dir, self.policy)


def read_url_list(path: Path) -> list[str]:
    """The URLs of a list file, UTF-8, ``#`` comments; a line that is not UTF-8 is skipped
    with a warning naming its line number (one bad byte must not hide the other lines)."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SourceError(f"{path}: cannot read URL list ({exc.strerror})") from None
    urls = []
    for number, line in enumerate(raw.splitlines(), start=1):
        try:
            text = line.decode("utf-8-sig" if number == 1 else "utf-8")
        except UnicodeDecodeError as exc:
            log.warning(
                "%s:%d: not UTF-8 text (byte 0x%02x at column %d); line skipped",
                path,
                number,
                line[exc.start],
                exc.start + 1,
            )
            continue
        url = text.split("#", 1)[0].strip()
        if url:
            urls.append(url)
    return urls


def check_scheme(url: str, allowed: tuple[str, ...]) -> None:
    """Refuse URLs outside ``allowed`` schemes (by default no ``file:``, ``ftp:``, …)."""
    scheme = urllib.parse.urlsplit(url).scheme.lower()
    if scheme not in allowed:
        raise FetchError(
            f"refused {scheme or 'scheme-less'} URL: only {', '.join(allowed)} are fetched "
            "(a local video belongs in --folder)"
        )


@dataclass(frozen=True)
class PlatformSearchSource:
    """Search results for ``queries`` on a platform yt-dlp can search (YouTube, Bilibili)."""

    platform: str
    queries: tuple[str, ...]
    per_query: int = 20
    policy: DownloadPolicy = field(default_factory=DownloadPolicy)

    @property
    def name(self) -> str:
        return self.platform

    def discover(self) -> Iterator[Candidate]:
        prefix = SEARCH_PREFIX.get(self.platform)
        if prefix is None:
            raise SourceError(
                f"no search for platform {self.platform!r}; searchable: "
                f"{', '.join(SEARCH_PREFIX)} (use --urls for other sites)"
            )
        for query in self.queries:
            yield from search(
                self.platform, f"{prefix}{self.per_query}:{query}", query, self.policy
            )

    def fetch(
        self, url_or_path: str, video_id: int, dest_dir: Path, tmp_dir: Path
    ) -> tuple[Path, dict[str, Any]]:
        return download(url_or_path, video_id, dest_dir, tmp_dir, self.policy)


# -- yt-dlp ------------------------------------------------------------------------------


class _YtdlpLog:
    """Route yt-dlp's output to logging instead of the terminal."""

    def debug(self, msg: str) -> None:
        log.debug("yt-dlp: %s", msg)

    info = debug

    def warning(self, msg: str) -> None:
        log.info("yt-dlp: %s", msg)

    def error(self, msg: str) -> None:
        log.debug("yt-dlp: %s", msg)


def _ydl_params(policy: DownloadPolicy) -> dict[str, Any]:
    lim = policy.limits
    size = f"{int(lim.max_filesize_mb)}M"
    params: dict[str, Any] = {
        "quiet": True,
        "no_warnings": True,
        "noprogress": True,
        "logger": _YtdlpLog(),
        "noplaylist": True,
        "retries": 2,
        "fragment_retries": 2,
        "socket_timeout": policy.socket_timeout_s,
        # One file with video in it, within the size and resolution limits (no ffmpeg to merge streams).
        "format": f"b[height<=?{lim.max_height_px}][filesize<?{size}]/bv*[height<=?{lim.max_height_px}][filesize<?{size}]",
        "max_filesize": int(lim.max_filesize_mb * 1024 * 1024),
        "sleep_interval_requests": 0.0,
        "overwrites": True,
        "continuedl": False,
        "nopart": False,
        "restrictfilenames": True,
        "windowsfilenames": True,
    }
    if policy.rate_limit_bytes_s:
        params["ratelimit"] = policy.rate_limit_bytes_s
    return params


_PERMANENT = re.compile(
    r"unsupported url|http error 4(0[0-4]|10)|not available|private video|"
    r"does not pass filter|larger than max-filesize|requested format is not available",
    re.IGNORECASE,
)


def _one_line(exc: BaseException) -> str:
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).replace("ERROR: ", "").strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _with_retries(what: str, policy: DownloadPolicy, call):
    from yt_dlp.utils import DownloadError

    for attempt in range(policy.retries + 1):
        try:
            return call()
        except DownloadError as exc:
            reason = _one_line(exc)
            if _PERMANENT.search(reason) or attempt == policy.retries:
                raise FetchError(reason) from None
            wait = policy.backoff_s * 2**attempt
            log.info("%s: %s; retry %d in %.1f s", what, reason, attempt + 1, wait)
            time.sleep(wait)
        except FetchError:
            raise
        except Exception as exc:  # yt-dlp raises more than DownloadError (RequestError, …)
            log.debug("%s: yt-dlp failed", what, exc_info=exc)
            raise FetchError(f"{type(exc).__name__}: {_one_line(exc)}") from None
    raise AssertionError("unreachable")


def download(
    url: str, video_id: int, dest_dir: Path, tmp_dir: Path, policy: DownloadPolicy
) -> tuple[Path, dict[str, Any]]:
    """Download ``url`` to ``dest_dir/v{id:06d}.<ext>``; return the path and its provenance."""
    check_scheme(url, policy.url_schemes)
    from yt_dlp import YoutubeDL
    from yt_dlp.utils import match_filter_func

    stem = f"v{video_id:06d}"
    work = Path(tmp_dir) / stem
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    params = _ydl_params(policy) | {
        "outtmpl": {"default": str(work / f"{stem}.%(ext)s")},
        "match_filter": match_filter_func(f"duration <=? {policy.limits.max_duration_s}"),
    }

    def run() -> dict[str, Any]:
        with YoutubeDL(params) as ydl:
            info = ydl.extract_info(url, download=True)
        if info is None:
            raise FetchError("yt-dlp returned nothing")
        return dict(info)

    try:
        info = _with_retries(url, policy, run)
        files = [
            p for p in work.iterdir() if p.is_file() and not p.name.endswith((".part", ".ytdl"))
        ]
        if not files:
            # yt-dlp skips, without an error, a video its match filter rejects.
            raise FetchError(
                f"skipped by the limits (duration > {policy.limits.max_duration_s:.0f} s?)"
            )
        dest_dir.mkdir(parents=True, exist_ok=True)
        final = dest_dir / f"{stem}{files[0].suffix or '.mp4'}"
        os.replace(files[0], final)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if policy.sleep_between_s:
        time.sleep(policy.sleep_between_s)
    return final, _provenance(info)


def _provenance(info: dict[str, Any]) -> dict[str, Any]:
    out = {
        "platform": (info.get("extractor_key") or info.get("extractor") or "").lower() or None,
        "remote_id": info.get("id"),
        "title": info.get("title"),
        "uploader": info.get("uploader"),
        "license": info.get("license"),
        "upload_date": info.get("upload_date"),
        "duration_s": info.get("duration"),
    }
    return {k: v for k, v in out.items() if v is not None}


def search(
    platform: str, search_url: str, query: str, policy: DownloadPolicy
) -> Iterator[Candidate]:
    """Candidates from a yt-dlp search URL (``ytsearch20:…``), metadata only."""
    from yt_dlp import YoutubeDL

    params = _ydl_params(policy) | {"extract_flat": "in_playlist", "skip_download": True}

    def run() -> dict[str, Any]:
        with YoutubeDL(params) as ydl:
            return dict(ydl.extract_info(search_url, download=False) or {})

    try:
        result = _with_retries(search_url, policy, run)
    except FetchError as exc:
        log.warning("search %r on %s failed: %s", query, platform, exc)
        return
    for entry in result.get("entries") or []:
        if not entry or not entry.get("id"):
            continue
        duration = entry.get("duration")
        if duration is not None and duration > policy.limits.max_duration_s:
            continue
        yield Candidate(
            source=platform,
            source_key=f"{platform}:{entry['id']}",
            platform=platform,
            remote_id=str(entry["id"]),
            url=entry.get("url") or entry.get("webpage_url"),
            title=entry.get("title"),
            uploader=entry.get("uploader") or entry.get("channel"),
            duration_s=duration,
            query=query,
        )
