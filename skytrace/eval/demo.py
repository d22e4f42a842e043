"""``skytrace demo``: the whole method on rendered clips with exact truth, offline.

1. A folder of rendered 1280x720 clips, good and bad (two tripod shots of a DJI
   Mavic 3, a panning camera, an empty sky) and a stray text file;
2. ``skytrace acquire`` on it: scores at 2 Hz, decisions, static-view clips cut;
3. ``skytrace label`` on every accepted clip (class and camera tilt given, as a
   user who filmed a known drone would pass them);
4. the labels compared with the renderer's truth, and on the first clip the
   paper's configuration beside skytrace's default;
5. the HTML report of the dataset (overlay videos, trajectories, scores, provenance).

No network, no GPU, no keys: intrinsics come from the videos' metadata.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from skytrace.eval.metrics import trajectory_errors
from skytrace.eval.synth import SceneConfig, load_truth, render
from skytrace.eval.synth.truth import truth_for_clip
from skytrace.refine.config import RefineConfig
from skytrace.run.label import LabelConfig, label_video
from skytrace.types import LabelResult

DEMO_SCENE = SceneConfig(
    drone="dji-mavic-3",
    width_px=1280,
    height_px=720,
    fps=30.0,
    duration_s=10.0,
    min_range_m=8.0,
    max_range_m=40.0,
    seed=7,
)

DEMO_FOLDER = {  # name: (scene, what the filter should do)
    "mavic3_tripod_clear.mp4": (DEMO_SCENE, "accept"),
    "mavic3_tripod_skyline.mp4": (
        replace(
            DEMO_SCENE,
            seed=21,
            horizon=True,
            clouds=0.35,
            pitch_deg=10.0,
            min_range_m=10.0,
            max_range_m=30.0,
        ),
        "accept",
    ),
    "mavic3_panning.mp4": (
        replace(DEMO_SCENE, seed=22, camera_motion="pan", horizon=True),
        "reject",
    ),
    "empty_sky.mp4": (replace(DEMO_SCENE, seed=23, draw_drone=False, horizon=True), "reject"),
}


def evaluate(
    video: Path, configs: dict[str, LabelConfig]
) -> tuple[dict[str, dict[str, float | int]], dict[str, LabelResult]]:
    """Errors against the truth per configuration, and the results they came from."""
    truth = load_truth(video)
    rows, results = {}, {}
    for name, cfg in configs.items():
        result = results[name] = label_video(video, cfg)
        errors = trajectory_errors(result.track3d.position_m, truth.position_cam_m)
        rows[name] = {
            **errors.as_dict(),
            "fps": result.frames / result.seconds["total"],
            "box_rate": float(result.track2d.measured.mean()),
        }
    return rows, results


def _render(args: tuple[Path, SceneConfig]) -> None:
    render(*args)


def run_demo(out: Path, duration_s: float = 10.0, echo: Callable[[str], None] = print) -> None:
    import pyarrow.csv as pacsv

    from skytrace.acquisition.catalog import Catalog
    from skytrace.acquisition.sources import FolderSource
    from skytrace.run.acquire import AcquireConfig, acquire

    videos = out / "videos"
    videos.mkdir(parents=True, exist_ok=True)
    scenes = {
        name: replace(scene, duration_s=duration_s) for name, (scene, _) in DEMO_FOLDER.items()
    }
    echo(
        f"1/4 rendering {len(scenes)} clips ({duration_s:.0f} s, 1280x720, 30 fps) with exact truth into {videos}"
    )
    with ProcessPoolExecutor(max_workers=2) as pool:
        list(pool.map(_render, [(videos / name, scene) for name, scene in scenes.items()]))
    (videos / "README.txt").write_text("not a video: acquisition skips it with a warning\n")

    pitch = DEMO_SCENE.pitch_deg
    label_cfg = LabelConfig(drone_class="dji-mavic-3", refine=RefineConfig(camera_pitch_deg=pitch))
    dataset = out / "dataset"
    echo(
        f"2/4 skytrace acquire --folder {videos} --out {dataset} --label --drone-class dji-mavic-3 "
        f"--camera-pitch {pitch:g}"
    )
    report = acquire(
        dataset, [FolderSource(videos)], AcquireConfig(label=True, label_config=label_cfg)
    )
    with Catalog(dataset / "catalog.sqlite") as cat:
        rows = [
            (v, cat.decision(v.id), [c for c in cat.clips(v.id) if c.state == "labelled"])
            for v in cat.videos()
        ]
    for v, d, clips in rows:
        name = Path(v.path or "").name
        expect = DEMO_FOLDER.get(name, (None, "?"))[1]
        spans = (
            ", ".join(f"{c.start_s:.1f}-{c.end_s:.1f} s ({c.method})" for c in clips) or "no clip"
        )
        verdict = d.decision if d else v.state
        echo(f"    {name:28s} {verdict:8s} (expected {expect}) {spans}")
        echo(f"      {d.reason if d else v.reason}")
    echo(
        f"    {report.clips} clip(s), {report.accepted_seconds:.1f} s accepted; catalog: skytrace catalog {dataset}"
    )

    echo("3/4 labels of the accepted clips against the renderer's truth (camera frame, metres)")
    header = f"    {'clip (from)':36s} {'D_x':>6s} {'D_y':>6s} {'D_z':>6s} {'e3D':>6s} {'e3D/range':>9s} {'boxes':>6s}"
    echo(header)
    first_clip = None
    for v, _, clips in rows:
        for c in clips:
            table = pacsv.read_csv(Path(c.label_dir or "") / "trajectory.csv")
            est = np.column_stack(
                [table[k].to_numpy(zero_copy_only=False) for k in ("X", "Y", "Z")]
            ).astype(float)
            truth = truth_for_clip(load_truth(Path(v.path or "")), c.start_s, len(est))
            e = trajectory_errors(est, truth)
            boxes = float(np.mean(table["measured"].to_numpy(zero_copy_only=False)))
            label = f"{c.start_s:.1f}-{c.end_s:.1f} s of {Path(v.path or '').stem}"
            echo(
                f"    {label:36s} {e.D_x_m:6.2f} {e.D_y_m:6.2f} {e.D_z_m:6.2f} {e.e3d_mean_m:6.2f} "
                f"{e.e3d_mean_m / e.mean_range_m:9.1%} {boxes:6.0%}"
            )
            first_clip = first_clip or Path(v.path or "")
    if first_clip is None:
        echo("    no clip was accepted; nothing to label")
        return

    echo(f"4/4 the paper's configuration beside skytrace's default, on all of {first_clip.name}")
    configs = {
        "raw depth cue (paper h)": replace(
            label_cfg, refine=replace(label_cfg.refine, method="none", observation="paper")
        ),
        "paper EKF (h only)": replace(
            label_cfg, refine=replace(label_cfg.refine, method="ekf", observation="paper")
        ),
        "default (box model + RTS)": label_cfg,
    }
    results, _ = evaluate(first_clip, configs)
    header = f"    {'configuration':28s} {'D_x':>6s} {'D_y':>6s} {'D_z':>6s} {'e3D':>6s} {'e3D/range':>9s} {'fps':>6s}"
    echo(header)
    for name, r in results.items():
        echo(
            f"    {name:28s} {r['D_x_m']:6.2f} {r['D_y_m']:6.2f} {r['D_z_m']:6.2f} {r['e3d_mean_m']:6.2f} "
            f"{r['e3d_mean_m'] / r['mean_range_m']:9.1%} {r['fps']:6.1f}"
        )
    echo(f"errors in metres over frames with an estimate; outputs under {dataset}/labels/")
    from skytrace.report.html import build_report

    index = build_report(dataset, out / "report")
    echo(f"report (opens from disk, no network): {index.resolve()}")
