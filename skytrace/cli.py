"""The ``skytrace`` command. Thin: each command calls into the library.

User errors (``SkytraceError``) print one line and exit with code 2.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
from pathlib import Path
from typing import Any, NoReturn

import typer

from skytrace.acquisition.aggregate import FilterConfig
from skytrace.acquisition.sources import DownloadLimits, DownloadPolicy
from skytrace.eval.synth.scene import SceneConfig
from skytrace.experts import DEFAULT_EXPERTS
from skytrace.geometry.camera import DEFAULT_HFOV_DEG
from skytrace.io.export import ExportConfig
from skytrace.labelling.classify import ClassifyConfig
from skytrace.models.chat import ChatConfig
from skytrace.models.train_patch import TrainConfig
from skytrace.refine.config import RefineConfig
from skytrace.run.acquire import AcquireConfig
from skytrace.types import SkytraceError, error_line

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Turn videos of flying drones into 3D trajectories and drone-type labels.",
)


@app.callback()
def _root(
    debug: bool = typer.Option(
        False, "--debug", help="Show the traceback of an error, and debug logging."
    ),
) -> None:
    """Turn videos of flying drones into 3D trajectories and drone-type labels."""


def _given(**options: Any) -> dict[str, Any]:
    """The options the user set; the others keep their config's default (the one source of them)."""
    return {k: v for k, v in options.items() if v is not None}


def _names(text: str) -> tuple[str, ...]:
    return tuple(e.strip() for e in text.split(",") if e.strip())


def _help(text: str, config: type, name: str) -> str:
    """``text`` with the config dataclass's default for field ``name``."""
    (f,) = (f for f in dataclasses.fields(config) if f.name == name)
    return _with_default(text, f.default)


def _with_default(text: str, value: object) -> str:
    return rf"{text} \[default: {value}]"  # escaped: rich would read [..] as markup


def _chat_config(
    model: str | None,
    base_url: str | None,
    key_env: str | None,
    base: ChatConfig | None = None,
) -> ChatConfig:
    """The chat model of ``--chat-model``, ``--chat-base-url`` and ``--chat-key-env``, over
    a config file's ``[chat]`` (``base``)."""
    return dataclasses.replace(
        base or ChatConfig(), **_given(model=model, base_url=base_url, api_key_env=key_env)
    )


CONFIG_OPTION = typer.Option(
    None, "--config", "-c", help="A TOML config file (see skytrace config show); flags win."
)


CHAT_MODEL_OPTION = typer.Option(
    None, "--chat-model", help="Vision chat model for --classifier vlm (e.g. gpt-4o)."
)

CAMERA_PITCH_OPTION = typer.Option(
    None,
    "--camera-pitch",
    help=_help("Camera tilt above the horizon, degrees", RefineConfig, "camera_pitch_deg"),
)

EXPERTS_OPTION = typer.Option(
    None,
    "--experts",
    help=_with_default("Comma-separated expert names", ",".join(DEFAULT_EXPERTS)),
)

CLASSIFIER_OPTION = typer.Option(
    None,
    "--classifier",
    help=_help("Crop classifier: patch | clip | vlm | none", ClassifyConfig, "classifier"),
)

CLASSIFY_HZ_OPTION = typer.Option(
    None,
    "--classify-hz",
    help=_help("Crops classified per second (paper: 0.1)", ClassifyConfig, "sample_hz"),
)

CLASSIFIER_MODEL_OPTION = typer.Option(
    None, "--classifier-model", help="Model id or folder for --classifier clip."
)

CHAT_BASE_URL_OPTION = typer.Option(
    None, "--chat-base-url", help="OpenAI-compatible endpoint, e.g. http://localhost:8000/v1."
)

CHAT_KEY_ENV_OPTION = typer.Option(
    None,
    "--chat-key-env",
    help=_help("Environment variable holding the API key", ChatConfig, "api_key_env"),
)


def _fail(message: str) -> NoReturn:
    typer.echo(f"skytrace: error: {message}", err=True)
    raise typer.Exit(2)


@app.command()
def label(
    video: Path = typer.Argument(..., help="Video file (any container/codec FFmpeg reads)."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder."),
    drone_class: str | None = typer.Option(
        None, "--drone-class", help="Drone type slug (see 'skytrace drones')."
    ),
    intrinsics: str | None = typer.Option(
        None, "--intrinsics", help="fx,fy,cx,cy in pixels, or a JSON file."
    ),
    hfov: float | None = typer.Option(
        None,
        "--hfov",
        help=_with_default("Horizontal field of view prior in degrees", f"{DEFAULT_HFOV_DEG:g}"),
    ),
    refine_method: str | None = typer.Option(
        None, "--refine", help=_help("ekf | rts | none", RefineConfig, "method")
    ),
    observation: str | None = typer.Option(
        None,
        "--observation",
        help=_help("box (w,h from 3D shape) | paper (h only) | width", RefineConfig, "observation"),
    ),
    camera_pitch: float | None = CAMERA_PITCH_OPTION,
    experts: str | None = EXPERTS_OPTION,
    classifier: str | None = CLASSIFIER_OPTION,
    classify_hz: float | None = CLASSIFY_HZ_OPTION,
    classifier_model: str | None = CLASSIFIER_MODEL_OPTION,
    config: Path | None = CONFIG_OPTION,
    chat_model: str | None = CHAT_MODEL_OPTION,
    chat_base_url: str | None = CHAT_BASE_URL_OPTION,
    chat_key_env: str | None = CHAT_KEY_ENV_OPTION,
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Label one video: per-frame box and 3D trajectory (trajectory.csv/.parquet, label.json)."""
    from skytrace.io.dataset import write_outputs
    from skytrace.io.files import ensure_output_dir
    from skytrace.run.label import label_video

    ensure_output_dir(out)
    cfg = _label_settings(
        _file_config(config),
        (classifier, classify_hz, classifier_model, chat_model, chat_base_url, chat_key_env),
        drone_class=drone_class,
        intrinsics=intrinsics or None,
        camera_pitch_deg=camera_pitch,
        experts=None if experts is None else _names(experts),
        refine=refine_method,
        observation=observation,
        hfov_deg=hfov,
    )
    with _progress(quiet, f"labelling {video.name}") as progress:
        result = label_video(video, cfg, progress=progress)
    paths = write_outputs(result, cfg.to_dict(), out)
    n, found = result.frames, int(result.track2d.measured.sum())
    if not quiet:
        typer.echo(
            f"{video.name}: {n} frames, box in {found} ({found / max(n, 1):.0%}), "
            f"{n / max(result.seconds['total'], 1e-9):.1f} frames/s; intrinsics from "
            f"{result.intrinsics.source}, {result.label.category} "
            f"({result.label.category_confidence:.2f}), class {result.label.drone_class} "
            f"({result.label.source})"
            + (f"; dropped: {result.label.dropped}" if result.label.dropped else "")
            + (
                f"; {result.label.boxes_not_drone} boxes no drone by their crops"
                if result.label.boxes_not_drone
                else ""
            )
        )
        for p in paths.values():
            typer.echo(f"  wrote {p}")


@app.command()
def drones() -> None:
    """List the drone types of the catalog with their sizes."""
    from rich.console import Console
    from rich.table import Table

    from skytrace.labelling import drones as catalog

    table = Table(title="drone catalog (metres)")
    for col in ("slug", "name", "length", "width", "height", "diagonal", "prop"):
        table.add_column(col)
    for d in catalog.catalog():
        table.add_row(
            d.slug,
            d.name,
            f"{d.length_m:.3f}",
            f"{d.width_m:.3f}",
            f"{d.height_m:.3f}",
            f"{d.diagonal_m:.3f}",
            f"{d.prop_m:.3f}",
        )
    Console().print(table)


@app.command()
def render(
    out: Path = typer.Argument(..., help="Output mp4."),
    drone: str | None = typer.Option(
        None, "--drone", help=_help("drone type", SceneConfig, "drone")
    ),
    duration: float | None = typer.Option(
        None, "--duration", help=_help("seconds", SceneConfig, "duration_s")
    ),
    seed: int | None = typer.Option(None, "--seed", help=_help("random seed", SceneConfig, "seed")),
    width: int | None = typer.Option(
        None, "--width", help=_help("pixels", SceneConfig, "width_px")
    ),
    height: int | None = typer.Option(
        None, "--height", help=_help("pixels", SceneConfig, "height_px")
    ),
    min_range: float | None = typer.Option(
        None, "--min-range", help=_help("metres", SceneConfig, "min_range_m")
    ),
    max_range: float | None = typer.Option(
        None, "--max-range", help=_help("metres", SceneConfig, "max_range_m")
    ),
    max_speed: float | None = typer.Option(
        None, "--max-speed", help=_help("m/s", SceneConfig, "max_speed_mps")
    ),
    aircraft: str | None = typer.Option(
        None,
        "--aircraft",
        help="Render an airplane or a helicopter instead of the drone (a classifier's negative;"
        " give it its ranges and --max-speed, e.g. 150-900 m and 60 m/s for an airplane).",
    ),
    span: float | None = typer.Option(
        None,
        "--span",
        help=_help("the aircraft's wingspan or rotor, metres", SceneConfig, "aircraft_span_m"),
    ),
) -> None:
    """Render a synthetic clip with exact ground truth (<out>.truth.csv/json)."""
    from skytrace.eval.synth import render as do_render
    from skytrace.labelling import drones as catalog

    cfg = SceneConfig(
        **_given(
            drone=drone,
            duration_s=duration,
            seed=seed,
            width_px=width,
            height_px=height,
            min_range_m=min_range,
            max_range_m=max_range,
            max_speed_mps=max_speed,
            aircraft=aircraft,
            aircraft_span_m=span,
        )
    )
    catalog.get(cfg.drone)
    _writable_file(out)
    do_render(out, cfg)
    typer.echo(f"wrote {out} and its ground truth")


@app.command()
def demo(
    out: Path = typer.Option(Path("demo_out"), "--out"),
    duration: float = typer.Option(10.0, "--duration"),
) -> None:
    """Render a Mavic 3 clip with known truth, label it, print its errors (offline, no GPU)."""
    from skytrace.eval.demo import run_demo
    from skytrace.io.files import ensure_output_dir

    ensure_output_dir(out)
    run_demo(out, duration_s=duration, echo=typer.echo)


@app.command()
def acquire(
    out: Path = typer.Option(
        ..., "--out", "-o", help="Dataset folder (created; re-run to resume)."
    ),
    folder: list[Path] = typer.Option([], "--folder", help="A folder of videos (repeatable)."),
    urls: list[Path] = typer.Option(
        [], "--urls", help="A file with one URL per line (any yt-dlp site)."
    ),
    topic: str | None = typer.Option(
        None, "--topic", "--query", help="What to search for, e.g. 'DJI Mavic 3'."
    ),
    platform: str | None = typer.Option(
        None, "--platform", help="youtube | bilibili (with --topic)."
    ),
    target_seconds: float | None = typer.Option(
        None, "--target-seconds", help="Stop searching once this many accepted seconds are cut."
    ),
    max_rounds: int | None = typer.Option(
        None,
        "--max-rounds",
        help=_help("Query rounds of the search agent", AcquireConfig, "max_rounds"),
    ),
    per_query: int | None = typer.Option(
        None,
        "--per-query",
        help=_help("Search results taken per query", AcquireConfig, "per_query"),
    ),
    max_duration: float | None = typer.Option(
        None,
        "--max-duration",
        help=_help("Skip videos longer than this (s)", DownloadLimits, "max_duration_s"),
    ),
    max_filesize: float | None = typer.Option(
        None,
        "--max-filesize",
        help=_help("Skip downloads larger than this (MB)", DownloadLimits, "max_filesize_mb"),
    ),
    max_height: int | None = typer.Option(
        None,
        "--max-height",
        help=_help("Download at most this resolution (px)", DownloadLimits, "max_height_px"),
    ),
    min_height: int | None = typer.Option(
        None,
        "--min-height",
        help=_help("Reject videos smaller than this (px)", DownloadLimits, "min_height_px"),
    ),
    min_clip: float | None = typer.Option(
        None,
        "--min-clip",
        help=_help("Shortest static-view clip to keep (s)", FilterConfig, "min_clip_s"),
    ),
    scorer: str | None = typer.Option(
        None, "--scorer", help=_help("offline | clip | open-clip", AcquireConfig, "scorer")
    ),
    scorer_model: str | None = typer.Option(
        None, "--scorer-model", help="Model id or folder for clip/open-clip."
    ),
    chat_model: str | None = typer.Option(
        None,
        "--chat-model",
        help="Chat model deciding accept/reject and proposing queries (offline rules if unset).",
    ),
    chat_base_url: str | None = typer.Option(
        None, "--chat-base-url", help="OpenAI-compatible endpoint, e.g. http://localhost:11434/v1."
    ),
    chat_key_env: str | None = CHAT_KEY_ENV_OPTION,
    sleep: float | None = typer.Option(
        None,
        "--sleep",
        help=_help("Seconds between downloads (politeness)", DownloadPolicy, "sleep_between_s"),
    ),
    retries: int | None = typer.Option(
        None,
        "--retries",
        help=_help(
            "Retries for transient download errors, with backoff", DownloadPolicy, "retries"
        ),
    ),
    url_schemes: str | None = typer.Option(
        None,
        "--url-schemes",
        help=_with_default(
            "URL schemes a URL list may fetch, comma-separated",
            ",".join(DownloadPolicy().url_schemes),
        ),
    ),
    label_clips: bool = typer.Option(
        False, "--label", help="Label every accepted clip (skytrace label)."
    ),
    drone_class: str | None = typer.Option(
        None, "--drone-class", help="With --label: the drone type of every clip, if known."
    ),
    camera_pitch: float | None = typer.Option(
        None,
        "--camera-pitch",
        help=_help(
            "With --label: camera tilt above the horizon, degrees", RefineConfig, "camera_pitch_deg"
        ),
    ),
    config: Path | None = CONFIG_OPTION,
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Find drone videos, keep the static-view segments with a visible drone, cut them into clips."""
    from skytrace.acquisition.sources import FolderSource, UrlListSource
    from skytrace.io.files import ensure_output_dir
    from skytrace.run.acquire import acquire as run_acquire

    if not (folder or urls or topic):
        _fail(
            "say where videos come from: --folder DIR, --urls FILE or --topic TEXT --platform NAME"
        )
    ensure_output_dir(out)
    file = _file_config(config)
    base = file.acquire or AcquireConfig()
    policy = dataclasses.replace(
        base.policy,
        **_given(
            retries=retries,
            sleep_between_s=sleep,
            url_schemes=None if url_schemes is None else _names(url_schemes.lower()),
        ),
        limits=dataclasses.replace(
            base.policy.limits,
            **_given(
                max_duration_s=max_duration,
                max_filesize_mb=max_filesize,
                max_height_px=max_height,
                min_height_px=min_height,
            ),
        ),
    )
    options = (("model", scorer_model),) if scorer_model else base.scorer_options
    chat = (
        _chat_config(chat_model, chat_base_url, chat_key_env, file.chat)
        if chat_model or file.chat
        else None
    )
    label_cfg = file.label
    if drone_class or camera_pitch is not None or file.intrinsics is not None:
        from skytrace.api import label_config

        label_cfg = label_config(
            drone_class=drone_class,
            camera_pitch_deg=camera_pitch,
            intrinsics=file.intrinsics,
            config=file.label,
        )
    cfg = dataclasses.replace(
        base,
        filter=dataclasses.replace(base.filter, **_given(min_clip_s=min_clip)),
        policy=policy,
        **_given(scorer=scorer, max_rounds=max_rounds, per_query=per_query),
        scorer_options=options,
        chat=chat,
        target_seconds=target_seconds if target_seconds is not None else base.target_seconds,
        label=label_clips or base.label,
        label_config=label_cfg,
    )
    sources = [FolderSource(f) for f in folder] + [UrlListSource(u, policy) for u in urls]
    with _progress(quiet, "acquiring") as bar:

        def progress(what: str, done: int, total: int) -> None:
            if bar is not None:
                bar(done, total, what)

        report = run_acquire(out, sources, cfg, topic=topic, platform=platform, progress=progress)
    if not quiet:
        counts = ", ".join(f"{k} {v}" for k, v in report.counts.items() if v)
        typer.echo(
            f"{out}: {counts or 'empty'}; {report.clips} clip(s), {report.accepted_seconds:.1f} s accepted "
            f"({report.new_videos} new video(s)). See: skytrace catalog {out}"
        )


def _classify_config(
    base: ClassifyConfig,
    classifier: str | None,
    classify_hz: float | None,
    classifier_model: str | None,
    chat_model: str | None,
    chat_base_url: str | None,
    chat_key_env: str | None,
    file_chat: ChatConfig | None = None,
) -> ClassifyConfig:
    """``base`` (a config file's, or the defaults) with what the flags say."""
    options = base.classifier_options
    if (classifier or base.classifier) == "vlm" and not dict(options).get("chat"):
        if not (chat_model or file_chat):
            _fail("--classifier vlm needs --chat-model (and --chat-base-url for a local server)")
        chat = _chat_config(chat_model, chat_base_url, chat_key_env, file_chat)
        options = (*options, ("chat", chat))
    elif classifier == "clip" and classifier_model:
        options = (("model", classifier_model),)
    return dataclasses.replace(
        base, **_given(sample_hz=classify_hz), classifier_options=tuple(options)
    )


ClassifyFlags = tuple[str | None, float | None, str | None, str | None, str | None, str | None]


def _label_settings(file: Any, classify_flags: ClassifyFlags, **flags: Any) -> Any:
    """The LabelConfig of ``label`` and ``run``: the config file's, then the flags.

    ``classify_flags``: (classifier, classify_hz, classifier_model, chat_model,
    chat_base_url, chat_key_env); ``flags``: keywords of :func:`skytrace.api.label_config`.
    """
    from skytrace.api import label_config
    from skytrace.run.label import LabelConfig

    base = file.label or LabelConfig()
    classify = _classify_config(base.classify, *classify_flags, file.chat)
    if flags.get("intrinsics") is None:
        flags["intrinsics"] = file.intrinsics
    return label_config(
        classifier=classify_flags[0], config=dataclasses.replace(base, classify=classify), **flags
    )


def _file_config(path: Path | None):
    """What ``--config FILE`` says (an empty FileConfig without one)."""
    from skytrace.config import FileConfig, load

    return load(path) if path is not None else FileConfig()


@app.command("run")
def run_dataset(
    dataset: Path = typer.Argument(..., help="Dataset folder written by 'skytrace acquire'."),
    executor: str | None = typer.Option(
        None, "--executor", help="local (this process) | process (a pool) | ray [default: local]"
    ),
    workers: int | None = typer.Option(
        None,
        "--workers",
        "-j",
        help="Clips labelled at once [default: 1 local, every core with process, the cluster's "
        "CPUs with ray]",
    ),
    address: str | None = typer.Option(
        None, "--address", help="An existing Ray cluster (e.g. auto, ray://head:10001)."
    ),
    max_clips: int | None = typer.Option(None, "--max-clips", help="Stop after this many clips."),
    drone_class: str | None = typer.Option(
        None, "--drone-class", help="The drone type of every clip, if known."
    ),
    camera_pitch: float | None = CAMERA_PITCH_OPTION,
    experts: str | None = EXPERTS_OPTION,
    classifier: str | None = CLASSIFIER_OPTION,
    classify_hz: float | None = CLASSIFY_HZ_OPTION,
    classifier_model: str | None = CLASSIFIER_MODEL_OPTION,
    config: Path | None = CONFIG_OPTION,
    chat_model: str | None = CHAT_MODEL_OPTION,
    chat_base_url: str | None = CHAT_BASE_URL_OPTION,
    chat_key_env: str | None = CHAT_KEY_ENV_OPTION,
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Label every clip of a dataset not labelled yet; write its tables, card and manifest.

    Resumable and safe to run twice at once: clips are claimed through the catalog.
    """
    from skytrace.run.corpus import RunConfig, RunProgress, run_corpus

    if not (dataset / "catalog.sqlite").exists():
        _fail(f"{dataset}: no catalog here; run 'skytrace acquire --out {dataset}' first")
    file = _file_config(config)
    label_cfg = _label_settings(
        file,
        (classifier, classify_hz, classifier_model, chat_model, chat_base_url, chat_key_env),
        drone_class=drone_class,
        camera_pitch_deg=camera_pitch,
        experts=None if experts is None else _names(experts),
    )
    cfg = RunConfig(
        **(
            file.run
            | _given(executor=executor, workers=workers, address=address, max_clips=max_clips)
        ),
        label=label_cfg,
    )
    with _progress(quiet, "clips") as bar:

        def progress(p: RunProgress) -> None:
            if bar is not None:
                eta = "" if p.eta_s is None else f", ETA {p.eta_s / 60:.1f} min"
                bar(p.clips_done, p.clips_total, f"{p.frames_per_s:.0f} frames/s{eta}")

        report = run_corpus(dataset, cfg, progress=progress)
    if not quiet:
        typer.echo(
            f"{dataset}: {report.labelled} clip(s) labelled, {report.failed} failed, "
            f"{report.left} left; {report.frames} frames in {report.wall_s:.1f} s "
            f"({report.frames_per_s:.1f} frames/s, {report.clips_per_hour:.0f} clips/hour, "
            f"{report.executor} x{report.workers})"
        )
        for clip_id, name, reason in report.failures:
            typer.echo(f"  failed: clip {clip_id} {name}: {reason}")
        typer.echo(f"  tables: {dataset / 'tables'}; read with skytrace.open_dataset")


@app.command("export")
def export_cmd(
    dataset: Path = typer.Argument(..., help="Dataset folder labelled by 'skytrace run'."),
    fmt: str = typer.Option(..., "--format", "-f", help="yolo | coco | mot"),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder."),
    val_fraction: float | None = typer.Option(
        None,
        "--val-fraction",
        help=_help("Share of source videos in the val split", ExportConfig, "val_fraction"),
    ),
    category: str | None = typer.Option(
        None, "--category", help="Keep clips of these categories, e.g. drone [default: all]"
    ),
    min_support: int | None = typer.Option(
        None, "--min-support", help=_help("Experts behind a box", ExportConfig, "min_support")
    ),
    min_confidence: float | None = typer.Option(
        None,
        "--min-confidence",
        help=_help("Fused-box confidence", ExportConfig, "min_confidence"),
    ),
    every: int | None = typer.Option(
        None, "--every", help=_help("Every N-th frame", ExportConfig, "every")
    ),
    box: str | None = typer.Option(
        None, "--box", help=_help("smoothed | raw (as the experts fused it)", ExportConfig, "box")
    ),
    label_by: str | None = typer.Option(
        None,
        "--label-by",
        help=_help("A box's class: category | class (drone type)", ExportConfig, "label_by"),
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Export a labelled dataset for training: YOLO, COCO or MOT, split by source video."""
    from skytrace.io.export import check_format, export_dataset
    from skytrace.io.files import ensure_output_dir

    check_format(fmt)
    cfg = ExportConfig(
        **_given(
            val_fraction=val_fraction,
            categories=None if category is None else _names(category),
            min_support=min_support,
            min_confidence=min_confidence,
            every=every,
            box=box,
            label_by=label_by,
        )
    )
    ensure_output_dir(out)
    with _progress(quiet, f"export {fmt}") as bar:
        report = export_dataset(
            dataset, fmt, out, cfg, progress=(lambda d, n: bar(d, n)) if bar else None
        )
    if not quiet:
        per = "; ".join(
            f"{s}: {report.clips[s]} clips, {report.images[s]} images, {report.boxes[s]} boxes"
            for s in ("train", "val")
        )
        skipped = ", ".join(f"{n} {why}" for why, n in report.skipped.items())
        typer.echo(
            f"{out}: {fmt}, classes {', '.join(report.names)}; {per}"
            + (f"; left out: {skipped}" if skipped else "")
        )


@app.command()
def overlay(
    clip: Path = typer.Argument(..., help="The video that was labelled."),
    labels: Path = typer.Option(..., "--labels", "-l", help="Folder 'skytrace label' wrote."),
    out: Path = typer.Option(..., "--out", "-o", help="Output video (.mp4, H.264)."),
    max_height: int | None = typer.Option(
        None, "--max-height", help="Scale the overlay down to this height in pixels."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Draw the labels on their video: expert boxes, fused box and support, trail, class, depth."""
    from skytrace.report.overlay import load_labels, write_overlay

    if out.suffix.lower() != ".mp4":
        _fail(f"--out {out}: the overlay is an H.264 .mp4; name it e.g. {out.with_suffix('.mp4')}")
    _writable_file(out)
    data = load_labels(labels)
    with _progress(quiet, f"overlay {clip.name}") as bar:
        write_overlay(clip, data, out, max_height=max_height, progress=bar)
    if not quiet:
        typer.echo(f"wrote {out}")


@app.command()
def plot(
    labels: Path = typer.Argument(..., help="Folder 'skytrace label' wrote."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder for the figures."),
    truth: Path | None = typer.Option(
        None, "--truth", help="A rendered video whose truth sidecar (VIDEO.truth.csv) to draw."
    ),
) -> None:
    """Trajectory figures (PNG and SVG): 3D, per axis with 1-σ bands, top and side views."""
    import json

    import pyarrow.parquet as pq

    from skytrace.io.files import ensure_output_dir
    from skytrace.report import plots

    path, doc_path = labels / "trajectory.parquet", labels / "label.json"
    if not path.exists() or not doc_path.exists():
        _fail(f"{labels}: no trajectory.parquet and label.json here")
    ensure_output_dir(out)
    table = pq.read_table(path)
    cols = {c: table[c].to_numpy(zero_copy_only=False).astype(float) for c in table.column_names}
    doc = json.loads(doc_path.read_text())
    method = str(doc["parameters"]["refine"]["method"]).upper()
    series = [plots.raw_cue_series(cols, doc["intrinsics"]), plots.table_series(method, cols)]
    if truth is not None:
        from skytrace.eval.synth import load_truth

        t = load_truth(truth)
        n = min(len(t.t_s), len(cols["time_s"]))
        series.insert(0, plots.Series("truth", t.t_s[:n], t.position_cam_m[:n]))
    for p in plots.trajectory_figures(series, out / labels.name, labels.name):
        typer.echo(f"wrote {p}")


@app.command()
def report(
    dataset: Path = typer.Argument(..., help="Dataset folder labelled by 'skytrace run'."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder for the HTML report."),
    overlays: bool = typer.Option(
        True, "--overlays/--no-overlays", help="Render an overlay video per clip."
    ),
    plots: bool = typer.Option(True, "--plots/--no-plots", help="Trajectory figures per clip."),
    workers: int = typer.Option(1, "--workers", "-j", help="Clips rendered at once (processes)."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """A static HTML report (opens from disk, no network): summary, gallery, a page per clip."""
    from skytrace.io.files import ensure_output_dir
    from skytrace.report.html import ReportConfig, build_report

    if workers < 1:
        _fail(f"--workers must be at least 1, got {workers}")
    ensure_output_dir(out)
    with _progress(quiet, "report") as bar:
        index = build_report(
            dataset,
            out,
            ReportConfig(overlays=overlays, plots=plots),
            workers=workers,
            progress=bar,
        )
    typer.echo(f"report: {index.resolve()}")


@app.command()
def view(
    dataset: Path = typer.Argument(..., help="Dataset folder labelled by 'skytrace run'."),
    port: int = typer.Option(8765, "--port", help="Port on 127.0.0.1."),
    out: Path | None = typer.Option(
        None, "--out", help="Report folder [default: DATASET/report, built if missing]."
    ),
) -> None:
    """Serve the dataset's HTML report on 127.0.0.1 (built first if missing or older than
    the dataset's last run)."""
    from skytrace.report.html import build_report, serve

    folder = out or dataset / "report"
    index, manifest = folder / "index.html", dataset / "manifest.json"
    stale = (
        manifest.exists() and index.exists() and manifest.stat().st_mtime > index.stat().st_mtime
    )
    if not index.exists() or stale:
        typer.echo(f"writing the report into {folder}", err=True)
        build_report(dataset, folder)
    serve(folder, port, echo=typer.echo)


config_app = typer.Typer(help="The TOML config file: see what a run will use.")
app.add_typer(config_app, name="config")


@config_app.command("show")
def config_show(
    config: Path | None = typer.Option(None, "--config", "-c", help="A TOML config file."),
) -> None:
    """Print the resolved config (the file over the defaults) as TOML, every key named."""
    from skytrace.config import as_toml
    from skytrace.models.chat import ChatConfig
    from skytrace.run.corpus import RunConfig
    from skytrace.run.label import LabelConfig

    file = _file_config(config)
    label = file.label or LabelConfig()
    if file.intrinsics is not None:
        from skytrace.api import label_config

        label = label_config(intrinsics=file.intrinsics, config=label)
    acquire = file.acquire or AcquireConfig()
    run_cfg = RunConfig(**file.run)

    def table(obj: Any, skip: tuple[str, ...] = ()) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(obj):
            if f.name in skip:
                continue
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                out[f.name] = table(value)
            elif f.name in ("classifier_options", "scorer_options"):
                # Scalars as they are (``mirror = false`` shown as "False" would read back
                # as a true string); anything else (a chat config) as its text.
                out["options" if f.name == "classifier_options" else f.name] = {
                    k: v if isinstance(v, bool | int | float | str) else str(v) for k, v in value
                }
            elif f.name == "intrinsics" and value is not None:
                k = (
                    value.to_dict()
                    if hasattr(value, "to_dict")
                    else dict(zip("fx fy cx cy".split(), value, strict=True))
                )
                out[f.name] = [k["fx"], k["fy"], k["cx"], k["cy"]]
            else:
                out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    doc: dict[str, Any] = {"label": table(label, skip=("expert_options",))}
    doc["experts"] = {name: dict(opts) for name, opts in label.expert_options}
    doc["chat"] = table(file.chat or ChatConfig())
    acq = table(acquire, skip=("label", "label_config", "chat"))
    acq["limits"] = acq.pop("policy")["limits"]
    doc["acquire"] = acq
    doc["run"] = table(run_cfg, skip=("label",))
    typer.echo(f"# resolved from {file.path or 'the defaults'}")
    typer.echo(as_toml(doc), nl=False)


@app.command()
def catalog(
    dataset: Path = typer.Argument(..., help="Dataset folder written by 'skytrace acquire'."),
    as_json: bool = typer.Option(False, "--json", help="One JSON object per video, one per line."),
) -> None:
    """Counts by state, failures with reasons, and every decision of a dataset."""
    import json

    from skytrace.acquisition.catalog import Catalog, iter_json_rows

    path = dataset / "catalog.sqlite" if dataset.is_dir() else dataset
    if not path.exists():
        _fail(
            f"{dataset}: no catalog here (expected {path}); run 'skytrace acquire --out {dataset}' first"
        )
    with Catalog(path) as cat:
        if as_json:
            for row in iter_json_rows(cat):
                typer.echo(json.dumps(row, ensure_ascii=False))
            return
        from rich.console import Console
        from rich.markup import escape
        from rich.table import Table

        console = Console()
        counts = cat.counts()
        console.print(
            "videos by state: "
            + ", ".join(f"{k} {v}" for k, v in counts.items() if v)
            + f"; accepted clips {cat.accepted_seconds():.1f} s"
        )
        failed = cat.videos("failed")
        if failed:
            table = Table(title="failures")
            for col in ("id", "video", "reason"):
                table.add_column(col)
            for v in failed:
                table.add_row(str(v.id), escape(_video_name(v)), escape(v.reason or ""))
            console.print(table)
        table = Table(title="decisions")
        for col in ("id", "video", "decision", "by", "relevance", "static", "clips"):
            table.add_column(col, no_wrap=True)
        table.add_column("reason", min_width=30)
        for v in cat.videos():
            d = cat.decision(v.id)
            if d is None:
                continue
            scores = d.inputs.get("scores", {})
            rel, sta = scores.get("relevance"), scores.get("static_confidence")
            clips = [c for c in cat.clips(v.id) if c.state in ("cut", "labelling", "labelled")]
            table.add_row(
                str(v.id),
                escape(_video_name(v)),
                d.decision,
                escape(d.decider + (" (fallback)" if d.fallback else "")),
                "" if rel is None else f"{rel:.2f}",
                "" if sta is None else f"{sta:+.2f}",
                f"{len(clips)} / {sum(c.end_s - c.start_s for c in clips):.1f} s",
                escape(d.reason),
            )
        console.print(table)


def _video_name(v) -> str:
    return Path(v.path).name if v.path else (v.url or v.source_key)


@app.command()
def bench(
    suite_name: str = typer.Option("quick", "--suite", help="quick | standard | hard | halmstad"),
    json_path: Path | None = typer.Option(None, "--json", help="Write every number as JSON here."),
    work: Path | None = typer.Option(
        None,
        "--work",
        help="Cache of rendered sequences and detections (default bench_work/<suite>-<seed>).",
    ),
    seed: int = typer.Option(0, "--seed", help="Suite seed (recorded in the JSON)."),
    config: Path | None = CONFIG_OPTION,
    folder: Path | None = typer.Option(
        None, "--folder", help="For --suite halmstad: a folder in that layout."
    ),
    workers: int = typer.Option(
        2, "--workers", help="Processes rendering and detecting in parallel."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Score skytrace on a rendered suite with exact truth, shaped like the paper's Table I.

    With --config, its [label] experts and [experts.*] options run, and its [label.classify]
    crop classifier (e.g. [label.classify.options] folder = "DIR" for other weights)."""
    import json
    import time

    from skytrace import __version__
    from skytrace.io.files import write_json

    t0 = time.perf_counter()
    if json_path:
        _writable_file(json_path)
    if suite_name == "halmstad":
        from skytrace.eval import halmstad

        root = folder or Path(__file__).resolve().parents[2] / "shared" / "data" / "halmstad"
        if not root.is_dir():
            _fail(f"{root}: no such folder; pass --folder DIR in the Halmstad layout")
        result = halmstad.suite(root)
        typer.echo(halmstad.format_suite(result))
        doc = {"suite": "halmstad", "folder": str(root), **result}
    else:
        from skytrace.eval import bench as b

        seqs = b.suite(suite_name, seed)
        work_dir = work or Path("bench_work") / f"{suite_name}-{seed}"
        experts, options = _bench_experts(config)
        with _progress(quiet, f"suite {suite_name}") as bar:
            runs = b.run_suite(
                seqs,
                work_dir,
                experts,
                workers,
                progress=(lambda d, n, name: bar(d, n, name)) if bar else None,
                expert_options=options,
                classify=_bench_classify(config),
            )
        result = b.table(runs, b.table_methods(_bench_classify(config)))
        typer.echo(
            b.format_table(
                result,
                f"suite {suite_name} (seed {seed}): {len(seqs)} sequences, "
                f"{sum(len(r.fused) for r in runs)} frames",
            )
        )
        doc = {
            "suite": suite_name,
            "seed": seed,
            "work": str(work_dir),
            "sequences": [
                {
                    "name": s.name,
                    "drone": s.drone,
                    "difficulty": s.difficulty,
                    "scene": s.scene.__dict__,
                }
                for s in seqs
            ],
            "paper_table_i_ours": b.PAPER_OURS,
            "methods": result,
        }
    doc.update(skytrace_version=__version__, seconds=round(time.perf_counter() - t0, 1))
    if json_path:
        write_json(json_path, json.loads(json.dumps(doc, default=float)))
        if not quiet:
            typer.echo(f"wrote {json_path}")


train_app = typer.Typer(no_args_is_help=True, help="Train skytrace's own learned parts.")
app.add_typer(train_app, name="train")


@train_app.command("classifier")
def train_classifier(
    data: Path = typer.Option(..., "--data", help="Training clips in the Halmstad layout."),
    out: Path = typer.Option(..., "--out", help="Folder for the ONNX model, metadata, card."),
    report_on: Path | None = typer.Option(
        None, "--report-on", help="Held-out clips (Halmstad layout) the model card reports on."
    ),
    seed: int | None = typer.Option(None, "--seed"),
    epochs: int | None = typer.Option(None, "--epochs"),
    members: int | None = typer.Option(
        None,
        "--members",
        help=_help("Networks averaged (seeds seed, seed + 1, ...)", TrainConfig, "members"),
    ),
    max_clips: int | None = typer.Option(None, "--max-clips", help="Use the first N clips."),
    init: Path | None = typer.Option(
        None,
        "--init",
        help="Start from this model folder's weights (fine-tune, e.g. skytrace/models/weights).",
    ),
    learning_rate: float | None = typer.Option(
        None,
        "--learning-rate",
        help=_help("Adam's learning rate (lower it to fine-tune)", TrainConfig, "learning_rate"),
    ),
    renders: int | None = typer.Option(
        None,
        "--renders-per-type",
        help=_help("Rendered clips per catalog type", TrainConfig, "renders_per_type"),
    ),
    render_types: str | None = typer.Option(
        None,
        "--render-types",
        help=_with_default("Catalog types to render", ",".join(TrainConfig().render_types)),
    ),
    render_aircraft: int | None = typer.Option(
        None,
        "--render-aircraft",
        help=_help(
            "Rendered clips of an airplane and of a helicopter", TrainConfig, "render_aircraft"
        ),
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Train the patch crop classifier (drone, bird, airplane, helicopter, clutter; drone type)."""
    import tempfile

    from skytrace.io.files import ensure_output_dir
    from skytrace.labelling.classify import ClassifyConfig
    from skytrace.models import train_patch as tp
    from skytrace.models.patch import PatchClassifier

    cfg = tp.TrainConfig(
        **_given(
            seed=seed,
            epochs=epochs,
            members=members,
            max_clips=max_clips,
            init_from=None if init is None else str(init),
            learning_rate=learning_rate,
            renders_per_type=renders,
            render_types=None if render_types is None else _names(render_types),
            render_aircraft=render_aircraft,
        )
    )
    ensure_output_dir(out)
    types = tuple(dict.fromkeys((*tp.halmstad_types().values(), *cfg.render_types)))
    with _progress(quiet, "crops") as bar:
        crops = tp.build_crops(data, cfg, types, (lambda w, d, n: bar(d, n, w)) if bar else None)
    if cfg.renders_per_type or cfg.render_aircraft:
        with tempfile.TemporaryDirectory() as work, _progress(quiet, "renders") as bar:
            rendered = tp.render_crops(
                cfg, types, Path(work), (lambda w, d, n: bar(d, n, w)) if bar else None
            )
        crops = tp.concat([crops, rendered])
    with _progress(quiet, "training") as bar:
        report = tp.train(crops, types, cfg, out, (lambda w, d, n: bar(d, n, w)) if bar else None)
    typer.echo(
        f"{len(crops)} crops from {report.train_clips + report.val_clips} clips; best epoch "
        f"{', '.join(str(e) for e in report.member_epochs)}, validation balanced accuracy "
        f"{report.val_balanced_accuracy:.3f} ({report.seconds:.0f} s)"
    )
    dev = (
        tp.evaluate_clips(report_on, PatchClassifier(str(out)), ClassifyConfig())
        if report_on
        else None
    )
    if dev is not None:
        typer.echo(
            f"{report_on}: clip category accuracy {dev['category_accuracy']:.3f}, negatives "
            f"voted drone {dev['negatives_called_drone']}/{dev['negatives']}, type accuracy "
            f"{dev['type_accuracy']:.3f}"
        )
    typer.echo(f"wrote {tp.write_model_card(out, data, report, dev, report_on)}")


@train_app.command("types")
def train_types(
    init: Path = typer.Option(
        ..., "--init", help="The model folder whose type head to refit (skytrace/models/weights)."
    ),
    data: Path = typer.Option(
        ..., "--data", help="The clips (Halmstad layout) those weights were trained on."
    ),
    out: Path = typer.Option(..., "--out", help="Folder for the refitted model and its card."),
    renders: int = typer.Option(20, "--renders-per-type", help="New rendered clips per type."),
    seed: int = typer.Option(1, "--seed", help="Seeds the renders, crops and render split."),
    max_clips: int | None = typer.Option(None, "--max-clips", help="Use the first N clips."),
    render_types: str | None = typer.Option(
        None,
        "--render-types",
        help=_with_default("Catalog types to render", ",".join(TrainConfig().render_types)),
    ),
    report_on: Path | None = typer.Option(
        None, "--report-on", help="Held-out clips (Halmstad layout) the model card reports on."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Refit only the drone-type head of a patch classifier on frozen features: its
    categories (drone, bird, ...) stay exactly the start's."""
    import json
    import tempfile
    from dataclasses import replace

    import numpy as np

    from skytrace.eval.halmstad import read_clips
    from skytrace.io.files import ensure_output_dir
    from skytrace.labelling.classify import CATEGORIES, ClassifyConfig
    from skytrace.models import train_patch as tp
    from skytrace.models import type_head
    from skytrace.models.patch import META, PatchClassifier

    meta_file = init / META
    if not meta_file.exists():
        raise SkytraceError(f"--init {init}: no {META} (a trained model folder)")
    start = json.loads(meta_file.read_text())
    types = tuple(start["drone_types"])
    cfg = replace(
        tp.config_of(start),
        seed=seed,
        init_from=str(init),
        renders_per_type=renders,
        # Renders add drones of every type; birds and aircraft teach categories, which stay.
        bird_renders_per_type=0,
        render_aircraft=0,
        max_clips=max_clips,
    )
    if render_types is not None:
        cfg = replace(cfg, render_types=_names(render_types))
    ensure_output_dir(out)
    card = (init / "MODEL_CARD.md").read_text() if (init / "MODEL_CARD.md").exists() else ""
    rows = read_clips(data)[:max_clips]
    real = {r["clip"]: CATEGORIES.index(r["class"].lower()) for r in rows}
    drones = {r["clip"] for r in rows if r["class"] == "DRONE"}
    with _progress(quiet, "crops") as bar:
        crops = tp.build_crops(
            data, cfg, types, (lambda w, d, n: bar(d, n, w)) if bar else None, only=drones
        )
    if renders:
        with tempfile.TemporaryDirectory() as work, _progress(quiet, "renders") as bar:
            rendered = tp.render_crops(
                replace(cfg, render_birds=0),
                types,
                Path(work),
                (lambda w, d, n: bar(d, n, w)) if bar else None,
            )
        # Named apart from the start's own renders (render_<type>_<k>), which these are not.
        names = np.array([f"render_refit{seed}_{c[len('render_') :]}" for c in rendered.clip])
        crops = tp.concat([crops, replace(rendered, clip=names.astype(object))])
    with _progress(quiet, "fitting") as bar:
        report = type_head.refit_types(
            crops, types, cfg, out, (lambda w, d, n: bar(d, n, w)) if bar else None, clips=real
        )
    typer.echo(
        f"type head refitted on {sum(report.crops.values())} drone crops from "
        f"{report.fit_clips} clips (weight decay {report.weight_decay:g}); balanced type "
        f"accuracy on {report.held_out_clips} held-out rendered clips "
        f"{report.renders_before:.3f} -> {report.renders_after:.3f}, on the start's "
        f"{report.start_validation_clips} validation clips {report.start_validation_before:.3f}"
        f" -> {report.start_validation_after:.3f} ({report.seconds:.0f} s)"
    )
    dev = None
    if report_on:
        dev = tp.evaluate_clips(report_on, PatchClassifier(str(out)), ClassifyConfig())
        typer.echo(
            f"{report_on}: clip category accuracy {dev['category_accuracy']:.3f}, negatives "
            f"voted drone {dev['negatives_called_drone']}/{dev['negatives']}, type accuracy "
            f"{dev['type_accuracy']:.3f}"
        )
    command = (
        f"skytrace train types --init {init} --data {data} --out {out} "
        f"--renders-per-type {renders} --seed {seed}"
    )
    typer.echo(f"wrote {type_head.write_card(out, card, report, command, dev, report_on)}")


@app.command()
def study(
    name: str = typer.Argument(
        ...,
        help="experts | refinement | sensitivity | intrinsics | distance | stages | extents | all",
    ),
    suite_name: str = typer.Option("quick", "--suite", help="quick | standard | hard"),
    out: Path = typer.Option(
        Path("bench_studies"), "--out", help="Folder for the tables, JSON and PNGs."
    ),
    work: Path | None = typer.Option(
        None, "--work", help="The bench cache (shared with 'skytrace bench')."
    ),
    seed: int = typer.Option(0, "--seed"),
    workers: int = typer.Option(2, "--workers"),
    config: Path | None = CONFIG_OPTION,
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """One study over a bench suite: a table (and a figure) plus JSON in --out."""
    from skytrace.eval import bench as b
    from skytrace.eval import studies
    from skytrace.io.files import ensure_output_dir

    ensure_output_dir(out)
    names = studies.STUDIES if name == "all" else (name,)
    for n in names:
        if n not in studies.STUDIES:
            _fail(f"unknown study {n!r}; choose {', '.join(studies.STUDIES)} or all")
    seqs = b.suite(suite_name, seed)
    work_dir = work or Path("bench_work") / f"{suite_name}-{seed}"
    experts, options = _bench_experts(config)
    with _progress(quiet, f"suite {suite_name}") as bar:
        runs = b.run_suite(
            seqs,
            work_dir,
            experts,
            workers,
            progress=(lambda d, n, s: bar(d, n, s)) if bar else None,
            expert_options=options,
            classify=_bench_classify(config),
        )
    for n in names:
        typer.echo(studies.run(n, runs, out / suite_name))
        typer.echo(f"  -> {out / suite_name}/study_{n}.*\n")


def _bench_experts(config: Path | None) -> tuple[tuple[str, ...], Any]:
    """The experts (and their options) a bench suite runs: the config file's [label] and
    [experts.*], else the defaults. The Table I rows keep their own refinement settings."""
    from skytrace.experts import DEFAULT_EXPERTS

    label = _file_config(config).label
    return (label.experts, label.expert_options) if label else (DEFAULT_EXPERTS, ())


def _bench_classify(config: Path | None) -> Any:
    """The crop classifier a bench suite runs (``[label.classify]`` of the config file, e.g.
    ``[label.classify.options] folder = "my-weights"``), else the shipped one."""
    from skytrace.labelling.classify import ClassifyConfig

    label = _file_config(config).label
    return label.classify if label else ClassifyConfig()


def _writable_file(path: Path) -> None:
    """Fail now, not after the work, when ``path`` cannot be written."""
    from skytrace.io.files import ensure_output_dir

    if path.is_dir():
        _fail(f"{path}: is a folder; give a file name")
    ensure_output_dir(path.parent, "folder")


def _progress(quiet: bool, description: str):
    import contextlib

    if quiet or not sys.stderr.isatty():
        return contextlib.nullcontext(None)
    from rich.markup import escape
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    @contextlib.contextmanager
    def bar():
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total}"),
            TimeRemainingColumn(),
            transient=True,
        ) as p:
            task = p.add_task(escape(description), total=None)

            def update(done: int, total: int, what: str | None = None) -> None:
                p.update(
                    task,
                    completed=done,
                    total=total or None,
                    description=escape(description if what is None else f"{description}: {what}"),
                )

            yield update

    return bar()


def run(argv: list[str], *, debug: bool = False) -> int:
    """Run the command line ``argv``; return its exit code (0 ok, 2 bad input, 1 a bug).

    Every error is one line on stderr; ``debug`` adds its traceback.
    """
    import traceback

    try:
        app(args=argv, prog_name="skytrace")  # standalone: usage errors print and exit 2
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except KeyboardInterrupt:
        typer.echo("skytrace: aborted", err=True)
        return 130
    except SkytraceError as exc:
        if debug:
            traceback.print_exc()
        typer.echo(f"skytrace: error: {exc}", err=True)
        return 2
    except OSError as exc:  # the disk or the system said no: the user can act on it
        if debug:
            traceback.print_exc()
        where = f": {exc.filename}" if exc.filename else ""
        typer.echo(f"skytrace: error: {exc.strerror or exc}{where}", err=True)
        return 2
    except Exception as exc:
        if debug:
            traceback.print_exc()
        typer.echo(
            f"skytrace: internal error: {error_line(exc)} "
            "(a bug: rerun with --debug for the traceback and report it)",
            err=True,
        )
        return 1
    return 0


def main() -> None:
    """The console script. ``--debug`` anywhere on the line: tracebacks and debug logging."""
    args = sys.argv[1:]
    debug = "--debug" in args
    logging.basicConfig(
        level=logging.DEBUG if debug else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    sys.exit(run([a for a in args if a != "--debug"], debug=debug))


if __name__ == "__main__":
    main()
