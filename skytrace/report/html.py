"""``skytrace report``: a static HTML report of a labelled dataset that opens from disk.

``OUT/index.html`` has the summary (clips, seconds, category and class histograms, the
acquisition funnel from the catalog) and a gallery of every clip (thumbnail, label,
length, distance, support), sortable and filterable in the page. ``OUT/clips/<id>.html``
has one clip: its overlay video, an interactive 3D trajectory (drag to rotate, wheel to
zoom), the per-axis and top/side plots, the scores and the decision that let it in, and
where it came from. No network: the scripts and styles are skytrace's own files under
``OUT/assets`` (no third-party library), media under ``OUT/media``.

Everything that came from the Internet (titles, uploaders, descriptions, URLs, licences)
is untrusted: it enters the HTML only through :func:`html.escape`, data for the scripts
only as JSON inside ``<script type="application/json">`` with ``<``, ``>`` and ``&``
escaped, links only for ``http(s)`` URLs, and the scripts write text with
``textContent``, never ``innerHTML``.
"""

from __future__ import annotations

import html
import json
import logging
import os
import shutil
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np

from skytrace import __version__
from skytrace.types import SkytraceError

log = logging.getLogger(__name__)

ASSETS = Path(__file__).parent / "assets"


def esc(value: object) -> str:
    """Text for HTML content or a quoted attribute; ``None`` is empty."""
    return "" if value is None else html.escape(str(value), quote=True)


def script_json(value: object) -> str:
    """JSON safe inside ``<script type="application/json">``: no ``</script>``, no ``<!--``."""
    text = json.dumps(value, ensure_ascii=False, allow_nan=False, default=_plain)
    return text.replace("&", "\\u0026").replace("<", "\\u003c").replace(">", "\\u003e")


def _plain(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot serialise {type(value).__name__}")


def safe_link(url: str | None, text: str | None = None) -> str:
    """An ``<a>`` for an http(s) URL; anything else (``javascript:``, ``data:``) as text."""
    if not url:
        return ""
    scheme = urlparse(url).scheme.lower()
    if scheme not in ("http", "https"):
        return esc(url)
    return f'<a href="{esc(url)}" rel="noopener noreferrer nofollow">{esc(text or url)}</a>'


@dataclass(frozen=True)
class ReportConfig:
    overlays: bool = True  # the overlay video of every clip (the slowest part)
    overlay_height: int = 480  # pixels; overlays larger than this are scaled down
    plots: bool = True


def build_report(
    dataset: str | os.PathLike[str],
    out: str | os.PathLike[str],
    cfg: ReportConfig = ReportConfig(),
    *,
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Write the report of ``dataset`` into ``out``; returns ``out/index.html``.

    ``workers`` > 1 renders the clips' media and pages in that many processes.
    """
    from skytrace.acquisition.catalog import Catalog
    from skytrace.io.tables import read_clips

    base, dest = Path(dataset), Path(out)
    clips = read_clips(base).to_pylist()
    if not clips:
        raise SkytraceError(f"{base}: no labelled clip; run 'skytrace run {base}' first")
    if not (base / "catalog.sqlite").exists():
        raise SkytraceError(f"{base}: no catalog.sqlite beside the tables")
    for sub in ("clips", "media", "assets"):
        (dest / sub).mkdir(parents=True, exist_ok=True)
    for asset in ASSETS.iterdir():
        shutil.copyfile(asset, dest / "assets" / asset.name)
    jobs = [(base, dest, clip, cfg) for clip in clips]
    if workers > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            thumbs = []
            for n, thumb in enumerate(pool.map(_clip_job, jobs), start=1):
                thumbs.append(thumb)
                if progress is not None:
                    progress(n, len(clips))
    else:
        thumbs = []
        for n, job in enumerate(jobs, start=1):
            thumbs.append(_clip_job(job))
            if progress is not None:
                progress(n, len(clips))
    for clip, thumb in zip(clips, thumbs, strict=True):
        clip["_thumb"] = thumb
    with Catalog(base / "catalog.sqlite") as cat:
        funnel = acquisition_funnel(cat)
    index = dest / "index.html"
    _write(index, index_page(base, clips, funnel))
    return index


def _clip_job(job: tuple[Path, Path, dict[str, Any], ReportConfig]) -> str | None:
    """One clip's media and page (runs in a worker with ``workers`` > 1); its thumbnail."""
    from skytrace.acquisition.catalog import Catalog
    from skytrace.io.tables import clip_frames

    base, dest, clip, cfg = job
    with Catalog(base / "catalog.sqlite") as cat:
        video = cat.video(clip["video_id"])
        decision = cat.decision(clip["video_id"])
        scores = cat.scores(clip["video_id"])
    frames = clip_frames(base, clip["clip_id"])
    truth = _truth(clip, video, np.asarray(frames["time_s"].to_numpy(zero_copy_only=False), float))
    media = _clip_media(base, dest, clip, frames, truth, cfg)
    page = clip_page(clip, frames, truth, decision, scores, media)
    _write(dest / "clips" / f"{clip['clip_id']}.html", page)
    return media.get("thumb")


def _write(path: Path, text: str) -> None:
    from skytrace.io.files import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


# -- summary -----------------------------------------------------------------------------


def acquisition_funnel(cat: Any) -> list[tuple[str, int]]:
    """How many videos reached each step, and how many clips were cut and labelled."""
    videos = cat.videos()
    decisions = {d.video_id: d for d in cat.decisions()}
    clips = cat.clips()
    scored = sum(bool(cat.scores(v.id)) for v in videos)
    return [
        ("videos found", len(videos)),
        ("downloaded and readable", sum(v.content_hash is not None for v in videos)),
        ("scored at 2 Hz", scored),
        ("accepted", sum(d.decision == "accept" for d in decisions.values())),
        ("clips cut", sum(c.path is not None for c in clips)),
        ("clips labelled", sum(c.state == "labelled" for c in clips)),
    ]


def _histogram(title: str, counts: Counter[str]) -> str:
    top = max(counts.values(), default=1)
    rows = "".join(
        f'<tr><td>{esc(k)}</td><td class="bar"><span style="width:{100 * n / top:.0f}%"></span>'
        f"</td><td>{n}</td></tr>"
        for k, n in counts.most_common()
    )
    return f'<table class="hist"><caption>{esc(title)}</caption>{rows}</table>'


def _num(value: object, fmt: str) -> str:
    return "" if value is None else format(float(value), fmt)  # type: ignore[arg-type]


def index_page(root: Path, clips: list[dict[str, Any]], funnel: list[tuple[str, int]]) -> str:
    seconds = sum(float(c["end_s"]) - float(c["start_s"]) for c in clips)
    frames = sum(int(c["frames"] or 0) for c in clips)
    top = max(n for _, n in funnel) or 1
    funnel_rows = "".join(
        f'<tr><td>{esc(k)}</td><td class="bar"><span style="width:{100 * n / top:.0f}%"></span>'
        f"</td><td>{n}</td></tr>"
        for k, n in funnel
    )
    categories = sorted({str(c["category"]) for c in clips})
    classes = sorted({str(c["class"]) for c in clips})
    cards = "\n".join(_card(c) for c in clips)
    options = lambda values: "".join(  # noqa: E731
        f'<option value="{esc(v)}">{esc(v)}</option>' for v in values
    )
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>skytrace report: {esc(root.name)}</title>
<link rel="stylesheet" href="assets/report.css">
</head><body>
<header><h1>skytrace report: {esc(root.name)}</h1>
<p>{len(clips)} clips, {seconds:.1f} s, {frames} frames; skytrace {esc(__version__)}.
Pseudo-labels: check them before treating them as ground truth.</p></header>
<section class="summary">
<table class="hist"><caption>acquisition funnel</caption>{funnel_rows}</table>
{_histogram("category", Counter(str(c["category"]) for c in clips))}
{_histogram("class (drone type)", Counter(str(c["class"]) for c in clips))}
</section>
<section class="controls" id="controls">
<label>sort <select id="sort">
<option value="clip">clip id</option><option value="confidence">class confidence</option>
<option value="category_confidence">category confidence</option>
<option value="length">length</option><option value="distance">distance</option>
<option value="support">support</option><option value="boxes">frames with a box</option>
</select></label>
<label><input type="checkbox" id="descending"> descending</label>
<label>category <select id="category"><option value="">all</option>{options(categories)}</select></label>
<label>class <select id="class"><option value="">all</option>{options(classes)}</select></label>
<label>confidence ≥ <input id="min-confidence" type="number" min="0" max="1" step="0.05" value="0"></label>
<label>search <input id="search" type="search" placeholder="title, uploader, file"></label>
<span id="shown"></span>
</section>
<main class="gallery" id="gallery">
{cards}
</main>
<script src="assets/report.js"></script>
</body></html>
"""


def _card(c: dict[str, Any]) -> str:
    length = float(c["end_s"]) - float(c["start_s"])
    boxes = (c["frames_with_box"] or 0) / max(int(c["frames"] or 1), 1)
    text = " ".join(str(c.get(k) or "") for k in ("title", "uploader", "clip_file")).lower()
    attrs = {
        "data-clip": c["clip_id"],
        "data-category": c["category"],
        "data-class": c["class"],
        "data-confidence": _num(c["class_confidence"], ".4f"),
        "data-category_confidence": _num(c["category_confidence"], ".4f"),
        "data-length": f"{length:.3f}",
        "data-distance": _num(c["median_distance_m"], ".3f"),
        "data-support": _num(c["mean_support"], ".3f"),
        "data-boxes": f"{boxes:.4f}",
        "data-text": text,
    }
    attr = " ".join(f'{k}="{esc(v)}"' for k, v in attrs.items())
    thumb = c.get("_thumb")
    img = (
        f'<img src="{esc(thumb)}" alt="" loading="lazy" width="320" height="180">'
        if thumb
        else '<div class="nothumb">no frame</div>'
    )
    dist = "" if c["median_distance_m"] is None else f"{float(c['median_distance_m']):.1f} m"
    return (
        f'<a class="card" href="clips/{c["clip_id"]}.html" {attr}>{img}'
        f'<div class="title">{esc(c.get("title") or Path(c["clip_file"]).stem)}</div>'
        f'<div class="meta">{esc(c["category"])} {_num(c["category_confidence"], ".2f")} · '
        f"{esc(c['class'])} {_num(c['class_confidence'], '.2f')}</div>"
        f'<div class="meta">{length:.1f} s · {esc(dist)} · box in {boxes:.0%} · support '
        f"{_num(c['mean_support'], '.1f')}</div></a>"
    )


# -- one clip --------------------------------------------------------------------------


def _clip_media(
    root: Path, dest: Path, clip: dict[str, Any], frames: Any, truth: Any, cfg: ReportConfig
) -> dict[str, str]:
    """Thumbnail, overlay and plots of one clip, relative to the clip page's folder."""
    from skytrace.report.overlay import from_dataset, write_overlay

    cid = clip["clip_id"]
    media = dest / "media"
    out: dict[str, str] = {}
    source = root / clip["clip_file"]
    data = from_dataset(frames, clip)
    try:
        _thumbnail(source, data, media / f"{cid}.jpg")
        out["thumb"] = f"media/{cid}.jpg"
        if cfg.overlays:
            write_overlay(source, data, media / f"{cid}.mp4", max_height=cfg.overlay_height)
            out["overlay"] = f"../media/{cid}.mp4"
    except SkytraceError as exc:  # a clip file gone or unreadable: the page says so
        log.warning("clip %s: %s", cid, exc)
        out["error"] = str(exc)
    if cfg.plots:
        from skytrace.report import plots

        series = _series(clip, frames, truth)
        plots.trajectory_figures(series, media / f"{cid}", _clip_name(clip), formats=("png", "svg"))
        for kind in ("axes", "views", "3d"):
            out[kind] = f"../media/{cid}_{kind}.png"
            out[kind + "_svg"] = f"../media/{cid}_{kind}.svg"
    return out


def _clip_name(clip: dict[str, Any]) -> str:
    return Path(clip["clip_file"]).stem


def _thumbnail(video: Path, data: Any, path: Path) -> None:
    """The middle frame with a box, drawn like the overlay, 320 px wide, as JPEG."""
    import cv2

    from skytrace.io.video import iter_frames
    from skytrace.report.overlay import _Painter

    f = data.frames
    with_box = np.flatnonzero(np.isfinite(f["raw_x0"]))
    target = int(f["frame"][with_box[len(with_box) // 2]]) if len(with_box) else 0
    for frame in iter_frames(video, "rgb24"):
        if frame.index < target:
            continue
        image = np.ascontiguousarray(frame.image)
        row = int(np.searchsorted(f["frame"], frame.index))
        scale = 320 / image.shape[1]
        small = cv2.resize(
            image, (320, int(round(image.shape[0] * scale))), interpolation=cv2.INTER_AREA
        )
        sel = np.flatnonzero(data.expert_frame == frame.index)
        _Painter(data, scale, small.shape[0]).draw(
            small, row if row < len(f["frame"]) else None, sel
        )
        ok, jpg = cv2.imencode(".jpg", small[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])
        if ok:
            _write_bytes(path, jpg.tobytes())
        return


def _write_bytes(path: Path, data: bytes) -> None:
    from skytrace.io.files import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def _series(clip: dict[str, Any], frames: Any, truth: Any) -> list[Any]:
    """Raw cue, the refined track and, for a rendered source with a truth sidecar, truth."""
    from skytrace.report import plots

    cols = {
        c: np.asarray(frames[c].to_numpy(zero_copy_only=False), dtype=float)
        for c in ("time_s", "u", "v", "z_cue", "X", "Y", "Z", "sigma_X", "sigma_Y", "sigma_Z")
    }
    params = json.loads(clip.get("parameters") or "{}")
    method = str(params.get("refine", {}).get("method", "refined")).upper()
    k = {n: float(clip[n]) for n in ("fx", "fy", "cx", "cy")}
    out = [plots.raw_cue_series(cols, k), plots.table_series(method, cols)]
    return out if truth is None else [truth, *out]


def _truth(clip: dict[str, Any], video: Any, t_s: np.ndarray) -> Any:
    """The renderer's truth of the source video over this clip's span (a plot Series), if
    the source has a truth sidecar."""
    from skytrace.eval.synth.truth import load_truth, sidecar, truth_for_clip, truth_path
    from skytrace.report.plots import Series

    if not video.path or not sidecar(truth_path(Path(video.path)), ".csv").exists():
        return None
    try:
        truth = load_truth(Path(video.path))
    except Exception:  # no sidecar, or not ours: no truth line
        return None
    return Series("truth", t_s, truth_for_clip(truth, float(clip["start_s"]), len(t_s)))


def clip_page(
    clip: dict[str, Any],
    frames: Any,
    truth_series: Any,
    decision: Any,
    scores: Iterable[Any],
    media: dict[str, str],
) -> str:
    cid = clip["clip_id"]
    truth = (
        None
        if truth_series is None
        else {
            a: [round(float(v), 4) if np.isfinite(v) else None for v in truth_series.xyz_m[:, j]]
            for j, a in enumerate("XYZ")
        }
    )
    name = clip.get("title") or _clip_name(clip)
    cols = {
        c: [None if v is None else round(float(v), 4) for v in frames[c].to_pylist()]
        for c in ("time_s", "X", "Y", "Z", "sigma_Z", "z_cue", "u", "v")
    }
    k = {n: clip[n] for n in ("fx", "fy", "cx", "cy")}
    video_html = (
        f'<video id="overlay" controls muted playsinline preload="metadata" width="100%" '
        f'src="{esc(media["overlay"])}"></video>'
        if "overlay" in media
        else f'<p class="warn">no overlay video{": " + esc(media["error"]) if "error" in media else ""}</p>'
    )
    plots_html = "".join(
        f'<figure><a href="{esc(media[kind + "_svg"])}"><img src="{esc(media[kind])}" '
        f'alt="{esc(kind)} plot"></a></figure>'
        for kind in ("axes", "views")
        if kind in media
    )
    score_rows = "".join(
        f"<tr><td>{s.t_s:.1f}</td><td>{s.relevance:.2f}</td><td>{s.visibility_margin:.2f}</td>"
        f"<td>{'yes' if s.drone_visible else 'no'}</td><td>{s.static_confidence:+.2f}</td>"
        f"<td>{'kept' if s.kept else ''}</td></tr>"
        for s in scores
    )
    prior = json.loads(clip.get("size_prior") or "{}")
    votes = json.loads(clip.get("votes") or "{}")
    provenance = [
        ("source", esc(clip.get("source"))),
        ("URL", safe_link(clip.get("url"))),
        ("title", esc(clip.get("title"))),
        ("uploader", esc(clip.get("uploader"))),
        ("licence", esc(clip.get("license"))),
        ("upload date", esc(clip.get("upload_date"))),
        ("search query", esc(clip.get("query"))),
        ("source key", esc(clip.get("source_key"))),
        ("segment", f"{float(clip['start_s']):.2f}–{float(clip['end_s']):.2f} s of the source"),
        ("clip file", esc(clip.get("clip_file"))),
    ]
    label = [
        ("category", f"{esc(clip['category'])} ({_num(clip['category_confidence'], '.2f')})"),
        (
            "class",
            f"{esc(clip['class'])} ({_num(clip['class_confidence'], '.2f')}, "
            f"{esc(clip['class_source'])})",
        ),
        ("votes", esc(", ".join(f"{k}: {v}" for k, v in votes.items()) or "none")),
        (
            "size prior",
            f"{esc(prior.get('name'))}: W {_num(prior.get('W_real_m'), '.3f')} m, "
            f"H {_num(prior.get('H_real_m'), '.3f')} m ({esc(prior.get('from'))})",
        ),
        (
            "intrinsics",
            f"fx {float(k['fx']):.1f}, fy {float(k['fy']):.1f}, cx {float(k['cx']):.1f}, "
            f"cy {float(k['cy']):.1f} px ({esc(clip.get('intrinsics_source'))})",
        ),
        (
            "frames",
            f"{clip['frames']}, box in {clip['frames_with_box']}, 3D in {clip['frames_measured_3d']}",
        ),
        ("median distance", f"{_num(clip['median_distance_m'], '.1f')} m"),
    ]
    dl = lambda rows: "".join(f"<dt>{k}</dt><dd>{v or '—'}</dd>" for k, v in rows)  # noqa: E731
    decided = (
        f"{esc(decision.decision)} by {esc(decision.decider)}"
        f"{' (fallback)' if decision.fallback else ''}: {esc(decision.reason)}"
        if decision
        else "no decision recorded"
    )
    data = {"columns": cols, "intrinsics": k, "name": str(name), "truth": truth}
    params = json.dumps(json.loads(clip.get("parameters") or "{}"), indent=1, sort_keys=True)
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{esc(name)} · skytrace clip {cid}</title>
<link rel="stylesheet" href="../assets/report.css">
</head><body>
<nav><a href="../index.html" id="back">← gallery</a></nav>
<h1 id="clip-title">{esc(name)}</h1>
<div class="clip">
<section class="media">{video_html}
<h2>3D trajectory (camera frame, metres)</h2>
<p class="hint">drag to rotate, wheel to zoom, double-click to reset</p>
<canvas id="trajectory" width="640" height="420"></canvas>
<div id="legend"></div>
</section>
<section class="facts">
<h2>label</h2><dl>{dl(label)}</dl>
<h2>why it was let in</h2><p>{decided}</p>
<table class="scores"><caption>scores at 2 Hz</caption>
<tr><th>t (s)</th><th>relevance</th><th>margin</th><th>drone</th><th>static</th><th></th></tr>
{score_rows}</table>
<h2>provenance</h2><dl>{dl(provenance)}</dl>
<details><summary>every parameter</summary><pre>{esc(params)}</pre></details>
</section>
</div>
<section class="plots">{plots_html}</section>
<script type="application/json" id="clip-data">{script_json(data)}</script>
<script src="../assets/trajectory.js"></script>
</body></html>
"""


def serve(folder: Path, port: int, echo: Callable[[str], None] = print) -> None:
    """Serve ``folder`` on 127.0.0.1 until interrupted (the report, as a local web page)."""
    import functools
    import http.server

    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(folder))
    try:
        server = http.server.ThreadingHTTPServer(("127.0.0.1", port), handler)
    except OSError as exc:
        raise SkytraceError(f"--port {port}: cannot listen on 127.0.0.1 ({exc.strerror})") from None
    echo(f"serving {folder} at http://127.0.0.1:{server.server_address[1]}/ (Ctrl-C stops)")
    with server:
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
