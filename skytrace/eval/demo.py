"""``skytrace demo``: render a clip with exact truth, label it, print the errors.

Offline, no GPU, no keys: the video carries its intrinsics in its metadata
(as a user's calibrated camera would through ``--intrinsics``), the drone
type is given, and the labels are compared with the renderer's truth.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from skytrace.eval.metrics import trajectory_errors
from skytrace.eval.synth import SceneConfig, load_truth, render
from skytrace.refine.ekf import RefineConfig
from skytrace.run.label import LabelConfig, LabelResult, label_video, write_outputs

DEMO_SCENE = SceneConfig(drone="dji-mavic-3", width_px=1280, height_px=720, fps=30.0,
                         duration_s=10.0, min_range_m=8.0, max_range_m=40.0, seed=7)


def evaluate(video: Path, configs: dict[str, LabelConfig]
             ) -> tuple[dict[str, dict[str, float | int]], dict[str, LabelResult]]:
    """Errors against the truth per configuration, and the results they came from."""
    truth = load_truth(video)
    rows, results = {}, {}
    for name, cfg in configs.items():
        result = results[name] = label_video(video, cfg)
        errors = trajectory_errors(result.track3d.position_m, truth.position_cam_m)
        rows[name] = {**errors.as_dict(), "fps": result.frames / result.seconds["total"],
                      "box_rate": float(result.track2d.measured.mean())}
    return rows, results


def run_demo(out: Path, duration_s: float = 10.0, echo: Callable[[str], None] = print) -> None:
    out.mkdir(parents=True, exist_ok=True)
    video = out / "demo_mavic3.mp4"
    scene = replace(DEMO_SCENE, duration_s=duration_s)
    echo(f"rendering {duration_s:.0f} s of a DJI Mavic 3 at {scene.min_range_m:.0f}-"
         f"{scene.max_range_m:.0f} m, {scene.width_px}x{scene.height_px} @ {scene.fps:.0f} fps -> {video}")
    truth = render(video, scene)
    base = LabelConfig(drone_class=scene.drone,
                       refine=RefineConfig(camera_pitch_deg=truth.camera_pitch_deg))
    configs = {
        "raw depth cue (paper h)": replace(base, refine=replace(base.refine, method="none", observation="paper")),
        "paper EKF (h only)": replace(base, refine=replace(base.refine, method="ekf", observation="paper")),
        "default (box model + RTS)": base,
    }
    echo("labelling (intrinsics from the video's metadata, class given) ...")
    rows, results = evaluate(video, configs)
    paths = write_outputs(results["default (box model + RTS)"], base, out / "label")
    header = f"{'configuration':28s} {'D_x':>6s} {'D_y':>6s} {'D_z':>6s} {'e3D':>6s} {'e3D/range':>9s} {'boxes':>6s} {'fps':>6s}"
    echo(header)
    echo("-" * len(header))
    for name, r in rows.items():
        echo(f"{name:28s} {r['D_x_m']:6.2f} {r['D_y_m']:6.2f} {r['D_z_m']:6.2f} {r['e3d_mean_m']:6.2f} "
             f"{r['e3d_mean_m'] / r['mean_range_m']:9.1%} {r['box_rate']:6.0%} {r['fps']:6.1f}")
    echo(f"errors in metres over frames with an estimate; mean range {rows[next(iter(rows))]['mean_range_m']:.1f} m")
    echo(f"outputs: {paths['csv']}, {paths['parquet']}, {paths['label']}")
