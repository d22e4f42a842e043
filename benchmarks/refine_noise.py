"""Where the depth error comes from, measured on rendered truth: the evidence behind RefineConfig.

python benchmarks/refine_noise.py [--suite standard] [--seed 1] [--limit N] [--work DIR]

Renders (or reuses) a bench suite, then on every frame whose fused box lies on the drone
compares the box's height with the rendered truth box and the depth cue ẑ = f_y·H/h with
the true depth. It prints:

- the per-sequence bias of log(h_box / h_true) and of log(ẑ / Z): its spread over
  sequences is the size-scale uncertainty no filter can remove (``size_scale_sigma``);
- the median box minus the box model's silhouette hull at the true state, in pixels, by
  box size: what the experts add to or miss of a drone's extent (``box_offset_w_px``,
  ``box_offset_h_px``);
- the per-frame scatter around that bias, relative to h (``r_size_rel``) and in pixels;
- the autocorrelation of that scatter at lags of 1, 5 and 15 frames: an EKF assumes white
  measurement noise, so a correlated error is averaged down as if independent and the
  filter's σ shrinks while its error does not;
- for every method of the standard table: NEES of the position (3 for a calibrated
  filter) and the share of per-axis errors within 1σ (0.683).

Calibrate on a seed the bench does not report (the default seed 1), check on seed 0.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from skytrace.eval.bench import (
    TABLE_I_METHODS,
    Method,
    SequenceRun,
    _on_target,
    _track2d,
    refine_run,
    run_suite,
    sigma_coverage,
    suite,
)
from skytrace.experts import DEFAULT_EXPERTS
from skytrace.geometry.boxes import sizes
from skytrace.geometry.camera import project
from skytrace.labelling.depth import raw_depth
from skytrace.refine.config import RefineConfig
from skytrace.refine.observation import BoxShapeModel
from skytrace.types import Track2D


def before(config: RefineConfig) -> RefineConfig:
    """The filters' noise before this measurement: every model on the paper's fixed R."""
    return replace(
        config,
        r_center_box_px=0.5,
        r_size_rel=0.0,
        r_size_floor_px=5.0,
        size_scale_sigma=0.0,
        center_bias_u_px=0.0,
        center_bias_v_px=0.0,
    )


def _autocorrelation(series: list[np.ndarray], lag: int) -> float:
    """Pooled autocorrelation at ``lag`` of zero-mean series (NaN gaps skipped)."""
    num = den = 0.0
    for r in series:
        if len(r) <= lag:
            continue
        a, b = r[:-lag], r[lag:]
        ok = np.isfinite(a) & np.isfinite(b)
        num += float((a[ok] * b[ok]).sum())
        den += float(np.nansum(r**2) * ok.sum() / max(np.isfinite(r).sum(), 1))
    return num / den if den > 0 else float("nan")


def _robust_sd(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) if len(x) else float("nan")


def nees(method: Method, runs: list) -> tuple[float, float, float, float]:
    """Median position NEES over frames and sequences, the 1σ per-axis coverage (all
    frames, and frames whose box is on the drone), and the RMS over sequences of the median
    log(Ẑ/Z) on frames with a box on the drone (a common bias counts: σ must cover it)."""
    values, covered, biases, on_covered = [], [], [], []
    for run in runs:
        track, t3 = refine_run(run, method)
        err = t3.position_m - run.truth.position_cam_m
        cov = t3.covariance[:, :3, :3]
        ok = np.all(np.isfinite(err), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
        if not ok.any():
            continue
        e, c = err[ok], cov[ok]
        values.append(np.einsum("ni,nij,nj->n", e, np.linalg.inv(c), e))
        covered.append(sigma_coverage(t3.position_m, t3.sigma_m, run.truth.position_cam_m)[0])
        on = _on_target(track, run.truth.box_xyxy_px) & ok
        sig = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
        on_covered.append(np.abs(err[on]) <= sig[on])
        if on.sum() >= 10:
            biases.append(np.median(np.log(t3.position_m[on, 2] / run.truth.position_cam_m[on, 2])))
    all_nees = np.concatenate(values) if values else np.array([np.nan])
    both = np.concatenate(on_covered) if on_covered else np.zeros((0, 3), bool)
    print(f"    on drone, per axis X, Y, Z: {', '.join(f'{v:.2f}' for v in both.mean(axis=0))}")
    on_cov = float(both.mean()) if len(both) else float("nan")
    return (
        float(np.median(all_nees)),
        float(np.nanmean(covered)),
        on_cov,
        float(np.sqrt(np.mean(np.square(biases)))) if biases else float("nan"),
    )


def box_and_hull(run: SequenceRun, track: Track2D, on: np.ndarray) -> np.ndarray:
    """(N, 4) box w, h and the box model's bare hull w, h at the true state (pixels) on the
    frames ``on``: what the experts add to or miss of the drone's extent."""
    hull_model = replace(
        RefineConfig(),
        box_offset_w_px=0.0,
        box_offset_h_px=0.0,
        camera_pitch_deg=run.truth.camera_pitch_deg,
    )
    model = BoxShapeModel(run.truth.intrinsics, run.seq.drone, hull_model)
    hull = model.sizes(np.column_stack([run.truth.position_cam_m, run.truth.velocity_cam_mps]))
    return np.column_stack([sizes(track.xyxy_px)[on], hull[on]])


def print_box_offsets(rows: list[np.ndarray]) -> None:
    """Median (box - box model's hull at the true state) in pixels, width and height, by
    hull height: constant across sizes is an offset in pixels (RefineConfig.box_offset_*),
    growing with size a relative bias. ``rows``: :func:`box_and_hull` of each sequence."""
    if not rows:
        return
    box_w, box_h, hull_w, hull_h = np.concatenate(rows).T
    print(
        "box minus the box model's hull at the true state (median px; RefineConfig.box_offset_*):"
    )
    for lo, hi in ((0, 10), (10, 20), (20, 40), (40, np.inf)):
        s = (hull_h >= lo) & (hull_h < hi)
        if s.sum() >= 20:
            print(
                f"    hull height {lo:3.0f}-{hi:<4.0f} px, {s.sum():5d} frames: "
                f"width {np.median(box_w[s] - hull_w[s]):+.2f}, height {np.median(box_h[s] - hull_h[s]):+.2f}"
            )
    print(
        f"    all sizes, {len(box_w)} frames: width {np.median(box_w - hull_w):+.2f}, "
        f"height {np.median(box_h - hull_h):+.2f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--suite", default="standard")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--work", type=Path)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--limit", type=int, help="only the suite's first N sequences")
    ap.add_argument(
        "--before",
        action="store_true",
        help="score the filters with the noise before it was measured (R fixed at the "
        "paper's 0.5 px and 5 px for every model, no scale or centre-offset term)",
    )
    args = ap.parse_args()
    work = args.work or Path("bench_work") / f"{args.suite}-{args.seed}"
    seqs = suite(args.suite, args.seed)[: args.limit]
    runs = run_suite(seqs, work, DEFAULT_EXPERTS, workers=args.workers)

    box_bias, cue_bias, rel_resid, px_resid, centre_resid = [], [], [], [], []
    offset_rows = []
    for run in runs:
        track = _track2d(run, Method(name="boxes"))
        truth_box = run.truth.box_xyxy_px
        on = _on_target(track, truth_box) & run.truth.visible
        if on.any():
            offset_rows.append(box_and_hull(run, track, on))
        if on.sum() < 10:
            continue
        h_box = track.xyxy_px[:, 3] - track.xyxy_px[:, 1]
        h_true = truth_box[:, 3] - truth_box[:, 1]
        log_h = np.where(on, np.log(h_box / h_true), np.nan)
        z_cue = raw_depth(track, run.truth.intrinsics, run.seq.drone, "height")
        log_z = np.where(on, np.log(z_cue / run.truth.position_cam_m[:, 2]), np.nan)
        box_bias.append(np.nanmedian(log_h))
        cue_bias.append(np.nanmedian(log_z))
        rel_resid.append(log_h - np.nanmedian(log_h))
        px_resid.append(np.where(on, h_box - h_true * np.exp(np.nanmedian(log_h)), np.nan))
        # The projected 3D centre is what the filter's (u, v) predicts.
        uv_true = project(run.truth.position_cam_m, run.truth.intrinsics)
        centre_resid.append(np.where(on[:, None], track.observed_center_px - uv_true, np.nan))

    print_box_offsets(offset_rows)
    rel = np.concatenate(rel_resid)
    px = np.concatenate(px_resid)
    print(
        f"suite {args.suite} seed {args.seed}: {len(box_bias)} sequences with >= 10 on-target frames"
    )
    print(
        f"per-sequence bias of log(h_box/h_true): median {np.median(box_bias):+.3f}, "
        f"spread (robust sd) {_robust_sd(np.array(box_bias)):.3f}, sd {np.std(box_bias):.3f}"
    )
    print(
        f"per-sequence bias of log(z_cue/Z):      median {np.median(cue_bias):+.3f}, "
        f"spread (robust sd) {_robust_sd(np.array(cue_bias)):.3f}, sd {np.std(cue_bias):.3f}"
    )
    print(
        f"per-frame scatter around the bias: {_robust_sd(rel):.3f} of h (robust sd), "
        f"{_robust_sd(px):.2f} px"
    )
    centre = np.concatenate(centre_resid)
    rho_c = _autocorrelation([c[:, 0] - np.nanmedian(c[:, 0]) for c in centre_resid], 1)
    offsets = np.array([np.nanmedian(c, axis=0) for c in centre_resid])
    print(
        f"per-sequence centre offset (median u, v error): robust sd {_robust_sd(offsets[:, 0]):.2f}, "
        f"{_robust_sd(offsets[:, 1]):.2f} px (RefineConfig.center_bias_px)"
    )
    print(
        f"centre (u, v) error against the projected 3D centre: robust sd {_robust_sd(centre[:, 0]):.2f}, "
        f"{_robust_sd(centre[:, 1]):.2f} px; lag-1 autocorrelation of u {rho_c:.2f} "
        "(RefineConfig.r_center_px is the paper's 0.5)"
    )
    rho = _autocorrelation(rel_resid, 1)
    print(
        "autocorrelation of the per-frame scatter: "
        + ", ".join(f"lag {k}: {_autocorrelation(rel_resid, k):.2f}" for k in (1, 5, 15))
    )
    # An AR(1) error with lag-1 correlation ρ carries as much information over many frames
    # as white noise (1 + ρ) / (1 - ρ) times larger in variance.
    inflation = np.sqrt((1 + rho) / (1 - rho)) if 0 <= rho < 1 else float("nan")
    print(
        f"white-noise equivalent of the size scatter: {_robust_sd(rel) * inflation:.3f} of h "
        f"(x{inflation:.2f} for the correlation; RefineConfig.r_size_rel)"
    )
    print(
        f"{'method':45s} {'NEES med':>9s} {'1σ cov':>7s} {'on drone':>9s} {'scale sd':>9s}   "
        "(calibrated: 2.37, 0.68, 0.68; on drone: frames whose box is on it; scale sd: the "
        "RMS over sequences of their median log(Ẑ/Z))"
    )
    for method in TABLE_I_METHODS:
        if method.refine.method == "none":
            continue
        if args.before:
            method = replace(method, refine=before(method.refine))
        med, cov, on_cov, spread = nees(method, runs)
        print(f"{method.name:45s} {med:9.2f} {cov:7.2f} {on_cov:9.2f} {spread:9.3f}")


if __name__ == "__main__":
    main()
