"""The ``skytrace`` command. Thin: each command calls into the library.

User errors (``SkytraceError``) print one line and exit with code 2.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import typer

from skytrace.types import SkytraceError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Turn videos of flying drones into 3D trajectories and drone-type labels.")


def _fail(message: str) -> None:
    typer.echo(f"skytrace: error: {message}", err=True)
    raise typer.Exit(2)


@app.command()
def label(
    video: Path = typer.Argument(..., help="Video file (any container/codec FFmpeg reads)."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder."),
    drone_class: str | None = typer.Option(None, "--drone-class", help="Drone type slug (see 'skytrace drones')."),
    intrinsics: str | None = typer.Option(None, "--intrinsics", help="fx,fy,cx,cy in pixels, or a JSON file."),
    hfov: float | None = typer.Option(None, "--hfov", help="Horizontal field of view prior in degrees (default 65)."),
    refine_method: str = typer.Option("rts", "--refine", help="ekf | rts | none"),
    observation: str = typer.Option("box", "--observation", help="box (w,h from 3D shape) | paper (h only) | width"),
    camera_pitch: float = typer.Option(0.0, "--camera-pitch", help="Camera tilt above the horizon, degrees."),
    experts: str = typer.Option("motion,sky-contrast,tracker", "--experts", help="Comma-separated expert names."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Label one video: per-frame box and 3D trajectory (trajectory.csv/.parquet, label.json)."""
    from skytrace.refine.ekf import RefineConfig
    from skytrace.run.label import LabelConfig, label_video, write_outputs

    if refine_method not in ("ekf", "rts", "none"):
        _fail(f"--refine must be ekf, rts or none, got {refine_method!r}")
    if observation not in ("box", "paper", "width"):
        _fail(f"--observation must be box, paper or width, got {observation!r}")
    given, file = (None, None)
    if intrinsics:
        (file, given) = (intrinsics, None) if Path(intrinsics).suffix == ".json" else (None, intrinsics)
    cfg = LabelConfig(
        experts=tuple(e.strip() for e in experts.split(",") if e.strip()),
        drone_class=drone_class, intrinsics=given, intrinsics_file=file, hfov_deg=hfov,
        refine=RefineConfig(method=refine_method,  # type: ignore[arg-type]
                            observation=observation, camera_pitch_deg=camera_pitch),  # type: ignore[arg-type]
    )
    with _progress(quiet, f"labelling {video.name}") as progress:
        result = label_video(video, cfg, progress=progress)
    paths = write_outputs(result, cfg, out)
    n, found = result.frames, int(result.track2d.measured.sum())
    if not quiet:
        typer.echo(f"{video.name}: {n} frames, box in {found} ({found / max(n, 1):.0%}), "
                   f"{n / max(result.seconds['total'], 1e-9):.1f} frames/s; intrinsics from "
                   f"{result.intrinsics.source}, class {result.label.drone_class} ({result.label.source})")
        for p in paths.values():
            typer.echo(f"  wrote {p}")


@app.command()
def drones() -> None:
    """List the drone types of the catalog with their sizes."""
    from rich.console import Console
    from rich.table import Table

    from skytrace.label import drones as catalog

    table = Table(title="drone catalog (metres)")
    for col in ("slug", "name", "length", "width", "height", "diagonal", "prop"):
        table.add_column(col)
    for d in catalog.catalog():
        table.add_row(d.slug, d.name, f"{d.length_m:.3f}", f"{d.width_m:.3f}", f"{d.height_m:.3f}",
                      f"{d.diagonal_m:.3f}", f"{d.prop_m:.3f}")
    Console().print(table)


@app.command()
def render(
    out: Path = typer.Argument(..., help="Output mp4."),
    drone: str = typer.Option("dji-mavic-3", "--drone"),
    duration: float = typer.Option(10.0, "--duration"),
    seed: int = typer.Option(0, "--seed"),
    width: int = typer.Option(1280, "--width"),
    height: int = typer.Option(720, "--height"),
    min_range: float = typer.Option(8.0, "--min-range"),
    max_range: float = typer.Option(40.0, "--max-range"),
) -> None:
    """Render a synthetic clip with exact ground truth (<out>.truth.csv/json)."""
    from skytrace.eval.synth import SceneConfig
    from skytrace.eval.synth import render as do_render
    from skytrace.label import drones as catalog

    catalog.get(drone)
    do_render(out, SceneConfig(drone=drone, duration_s=duration, seed=seed, width_px=width,
                               height_px=height, min_range_m=min_range, max_range_m=max_range))
    typer.echo(f"wrote {out} and its ground truth")


@app.command()
def demo(out: Path = typer.Option(Path("demo_out"), "--out"),
         duration: float = typer.Option(10.0, "--duration")) -> None:
    """Render a Mavic 3 clip with known truth, label it, print its errors (offline, no GPU)."""
    from skytrace.eval.demo import run_demo

    run_demo(out, duration_s=duration, echo=typer.echo)


def _progress(quiet: bool, description: str):  # type: ignore[no-untyped-def]
    import contextlib

    if quiet or not sys.stderr.isatty():
        return contextlib.nullcontext(None)
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    @contextlib.contextmanager
    def bar():  # type: ignore[no-untyped-def]
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                      TimeRemainingColumn(), transient=True) as p:
            task = p.add_task(description, total=None)

            def update(done: int, total: int) -> None:
                p.update(task, completed=done, total=total or None)

            yield update

    return bar()


def main() -> None:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        app()  # standalone: usage errors print their message and exit 2
    except SkytraceError as exc:
        typer.echo(f"skytrace: error: {exc}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.echo("skytrace: aborted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
