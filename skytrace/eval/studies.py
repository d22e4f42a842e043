"""Studies over a cached bench suite, each a table plus JSON and, where it helps, a PNG.

- ``experts``: every subset of the experts, re-fused from the cached detections
  (paper Table III). A single expert cannot reach support 2, so single-expert
  rows use support 1. The tracker's detections were made with the full
  consensus, so its subsets are approximate.
- ``refinement``: raw depth cue vs EKF vs RTS, per axis, for both observation models.
- ``sensitivity``: e_3D over γ_Q,z × γ_R,h in [0.5, 2] (the paper's heatmap), paper model + EKF.
- ``intrinsics``: the true intrinsics vs the 65° field-of-view prior.
- ``distance``: depth error against range and against box height, beside the
  Cramér–Rao bound of depth from box size, σ_Z ≥ Z·σ_h/h (one frame, σ_h measured).
- ``stages``: where the error comes from: truth boxes, truth centres, truth sizes, and the
  truth boxes with the box model grown to the drawn pixels' box (:data:`DRAWN_GROWTH_PX`):
  what the refinement alone leaves, given boxes exactly as the truth draws them.
- ``extents``: how wide and tall each expert's box on the drone is against the true box,
  and the fused boxes and the box model's prediction at the true state beside them: the
  log ratio per frame (a ratio of 0.9 reads −0.105, and moves the depth from that side
  about 10 % too far), its median, robust spread and tails, per difficulty. Beside the
  box model's prediction (heading unknown, its default) and the same model flying nose
  first (``heading="travel"``), the silhouette at the true attitude (the renderer's
  heading and tilt), drawn as the truth is: what of the model's error is the attitude it
  infers.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from skytrace.eval.bench import DIFFICULTIES, Method, SequenceRun, aggregate, score_method
from skytrace.eval.metrics import center_in_box
from skytrace.eval.synth.sky import TRUTH_BOX_MIN_COVER
from skytrace.geometry.boxes import centers, iou_matrix, sizes
from skytrace.refine.config import RefineConfig
from skytrace.report import plots
from skytrace.types import Detections, FusedBox

STUDIES = (
    "experts",
    "refinement",
    "sensitivity",
    "intrinsics",
    "distance",
    "stages",
    "extents",
)


def _rows(runs: list[SequenceRun], methods: list[Method]) -> dict[str, dict[str, Any]]:
    return {m.name: aggregate([score_method(r, m) for r in runs]) for m in methods}


def _fmt(rows: dict[str, dict[str, Any]], title: str) -> str:
    """Errors in metres; boxes: share of frames with the drone visible that got a box; on drone: share
    of those boxes whose centre lies inside the true box (the rest are on birds, clouds, insects)."""
    head = f"{'':36s} {'D_x':>6s} {'D_y':>6s} {'D_z':>6s} {'e3D':>6s} {'RMSE':>6s} {'boxes':>6s} {'on drone':>8s}"
    out = [title, head]
    for name, r in rows.items():
        out.append(
            f"{name:36s} {r['D_x_m']:6.2f} {r['D_y_m']:6.2f} {r['D_z_m']:6.2f} {r['e3d_mean_m']:6.2f} "
            f"{r['e3d_rmse_m']:6.2f} {r['box_rate']:6.2f} {r['on_target_rate']:8.2f}"
        )
    return "\n".join(out)


def experts(runs: list[SequenceRun], out: Path) -> str:
    # Every expert that ran (the config's), also one that found nothing.
    names = sorted(
        {e for r in runs for e in r.experts} | {e for r in runs for d in r.raw for e in d.expert}
    ) or [
        "motion",
        "sky-contrast",
        "tracker",
    ]
    methods = [
        Method(name=" + ".join(c), experts=c)
        for k in range(1, len(names) + 1)
        for c in itertools.combinations(names, k)
    ]
    rows = _rows(runs, methods)
    plots.bar_chart(
        rows, out / "study_experts.png", "Expert ablation (default refinement)", "e3d_mean_m"
    )
    return _save(out, "experts", rows, _fmt(rows, "expert ablation (paper Table III shape)"))


def refinement(runs: list[SequenceRun], out: Path) -> str:
    methods = [
        Method(name=f"{obs} / {meth}", refine=RefineConfig(method=meth, observation=obs))
        for obs in ("paper", "box")
        for meth in ("none", "ekf", "rts")
    ]
    rows = _rows(runs, methods)
    plots.bar_chart(
        rows, out / "study_refinement.png", "Refinement ablation (observation / method)", "D_z_m"
    )
    return _save(out, "refinement", rows, _fmt(rows, "refinement ablation (observation / method)"))


def sensitivity(runs: list[SequenceRun], out: Path) -> str:
    grid = np.round(np.geomspace(0.5, 2.0, 5), 3)
    e = np.zeros((len(grid), len(grid)))
    for i, gq in enumerate(grid):
        for j, gr in enumerate(grid):
            m = Method(
                name="",
                refine=RefineConfig(
                    method="ekf", observation="paper", gamma_q_z=float(gq), gamma_r_h=float(gr)
                ),
            )
            e[i, j] = aggregate([score_method(r, m) for r in runs])["e3d_mean_m"]
    plots.sensitivity_heatmap(e, grid, out / "study_sensitivity.png")
    best = np.unravel_index(int(np.nanargmin(e)), e.shape)
    text = [
        "sensitivity: mean e3D (m), rows γ_Q,z, columns γ_R,h",
        "        " + " ".join(f"{g:6g}" for g in grid),
    ]
    text += [f"{gq:6g}  " + " ".join(f"{v:6.2f}" for v in e[i]) for i, gq in enumerate(grid)]
    text.append(
        f"best: γ_Q,z {grid[best[0]]:g}, γ_R,h {grid[best[1]]:g} -> {e[best]:.2f} m "
        f"(paper default 1, 1 -> {e[2, 2]:.2f} m)"
    )
    return _save(
        out, "sensitivity", {"gamma": grid.tolist(), "e3d_mean_m": e.tolist()}, "\n".join(text)
    )


def intrinsics(runs: list[SequenceRun], out: Path) -> str:
    rows = _rows(
        runs, [Method(name="true intrinsics"), Method(name="65° FOV prior", intrinsics="fov-prior")]
    )
    hfov = [r.seq.scene.hfov_deg for r in runs]
    text = _fmt(
        rows,
        f"intrinsics given vs estimated from the FOV prior (true HFOV {min(hfov):.0f}-{max(hfov):.0f}°)",
    )
    return _save(out, "intrinsics", rows, text)


#: The true box spans the pixels the drone covers by at least ``TRUTH_BOX_MIN_COVER`` (c),
#: so it is wider and taller than the outline it is drawn from. An edge at a uniformly
#: random place in its pixel adds (1 - c)^2 / 2 where that pixel counts and takes c^2 / 2
#: where it does not, 1/2 - c on average: 1 - 2c pixels a side pair, 0.8 px at c = 0.1.
DRAWN_GROWTH_PX = 1.0 - 2.0 * TRUTH_BOX_MIN_COVER


def _drawn(refine: RefineConfig) -> RefineConfig:
    """``refine`` with the box model predicting the drawn pixels' box, not the outline."""
    return replace(refine, box_offset_w_px=DRAWN_GROWTH_PX, box_offset_h_px=DRAWN_GROWTH_PX)


def stages(runs: list[SequenceRun], out: Path) -> str:
    methods = [
        Method(name="fused boxes (as run)"),
        Method(name="truth centres, fused sizes", oracle="centres"),
        Method(name="fused centres, truth sizes", oracle="sizes"),
        Method(name="truth boxes", oracle="boxes"),
        Method(name="truth boxes, model drawn", oracle="boxes", refine=_drawn(RefineConfig())),
        Method(name="fused boxes, model drawn", refine=_drawn(RefineConfig())),
    ]
    rows = _rows(runs, methods)
    return _save(out, "stages", rows, _fmt(rows, "stage attribution (default refinement)"))


def distance(runs: list[SequenceRun], out: Path) -> str:
    z_true, z_est, z_cue, h_est, h_true, on = [], [], [], [], [], []
    m = Method(name="default")
    for r in runs:
        s = score_method(r, m)
        tb = r.truth.box_xyxy_px
        z_true.append(r.truth.position_cam_m[:, 2])
        z_est.append(s["z_est"])
        z_cue.append(s["z_cue"])
        h_est.append(s["h_est"])
        h_true.append(tb[:, 3] - tb[:, 1])
        on.append(s["on_target"])
    zt, ze, zc, he, ht = (np.concatenate(a) for a in (z_true, z_est, z_cue, h_est, h_true))
    target = np.concatenate(on)
    ok = np.isfinite(zt) & np.isfinite(ze) & np.isfinite(ht) & (ht > 0)
    # The bound needs the noise of boxes that are on the drone; boxes on a bird are another failure.
    box_ok = ok & np.isfinite(he) & target
    dh = he[box_ok] - ht[box_ok]
    sigma_h = _mad_sigma(dh) if box_ok.any() else float("nan")
    edges_z = np.quantile(zt[ok], np.linspace(0, 1, 9))
    edges_h = np.quantile(ht[ok], np.linspace(0, 1, 9))

    def binned(x: np.ndarray, edges: np.ndarray) -> dict[str, list[float]]:
        idx = np.clip(np.digitize(x, edges[1:-1]), 0, len(edges) - 2)
        res: dict[str, list[float]] = {
            "centre": [],
            "refined": [],
            "refined_on_drone": [],
            "raw_cue": [],
            "crb": [],
            "n": [],
        }
        for b in range(len(edges) - 1):
            sel = ok & (idx == b)
            res["centre"].append(float(np.median(x[sel])) if sel.any() else float("nan"))
            res["refined"].append(
                float(np.mean(np.abs(ze[sel] - zt[sel]))) if sel.any() else float("nan")
            )
            st = sel & target
            res["refined_on_drone"].append(
                float(np.mean(np.abs(ze[st] - zt[st]))) if st.any() else float("nan")
            )
            sc = sel & np.isfinite(zc)
            res["raw_cue"].append(
                float(np.mean(np.abs(zc[sc] - zt[sc]))) if sc.any() else float("nan")
            )
            # One-frame CRB of Z = f H / h with σ_h noise: σ_Z = Z σ_h / h; E|error| = σ √(2/π).
            res["crb"].append(
                float(np.mean(zt[sel] * sigma_h / ht[sel])) * np.sqrt(2 / np.pi)
                if sel.any()
                else float("nan")
            )
            res["n"].append(int(sel.sum()))
        return res

    by_z, by_h = binned(zt, edges_z), binned(ht, edges_h)
    plots.distance_curves(by_z, by_h, sigma_h, out / "study_distance.png")
    text = [
        f"depth error by range and by box height (σ_h of fused box heights on the drone, robust = "
        f"{sigma_h:.2f} px; boxes on the drone in {target[ok].mean():.0%} of frames)"
    ]
    for label, res in (("Z bin (m)", by_z), ("h bin (px)", by_h)):
        text.append(
            f"{label:>10s} {'raw cue':>8s} {'refined':>8s} {'on drone':>8s} {'CRB 1-fr':>8s} {'frames':>7s}"
        )
        text += [
            f"{c:10.1f} {a:8.2f} {b:8.2f} {e:8.2f} {d:8.2f} {n:7d}"
            for c, a, b, e, d, n in zip(
                res["centre"],
                res["raw_cue"],
                res["refined"],
                res["refined_on_drone"],
                res["crb"],
                res["n"],
                strict=True,
            )
        ]
    return _save(
        out,
        "distance",
        {"sigma_h_px": sigma_h, "by_range": by_z, "by_box_height": by_h},
        "\n".join(text),
    )


def _mad_sigma(values: np.ndarray) -> float:
    """The standard deviation a Gaussian with ``values``' median absolute deviation has
    (1.4826 MAD): a spread that a few boxes on a bird do not inflate."""
    return float(1.4826 * np.median(np.abs(values - np.median(values))))


#: An expert's box is on the drone where its IoU with the true box is at least this; of
#: several, the most confident is the expert's measurement of the drone in that frame.
EXTENT_MIN_IOU = 0.3


def extent_log_ratios(xyxy_px: np.ndarray, truth_xyxy_px: np.ndarray) -> np.ndarray:
    """(N, 2) log(w / w_true) and log(h / h_true) of boxes (N, 4) against true boxes (N, 4),
    xyxy pixels; NaN rows where either box is missing or has no area."""
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = sizes(np.asarray(xyxy_px, float)) / sizes(np.asarray(truth_xyxy_px, float))
        return np.where(ratio > 0, np.log(np.where(ratio > 0, ratio, 1.0)), np.nan)


def expert_boxes_on_target(
    raw: list[Detections], truth_xyxy_px: np.ndarray, min_iou: float = EXTENT_MIN_IOU
) -> dict[str, np.ndarray]:
    """Per expert, (T, 4) its most confident box per frame with IoU ≥ ``min_iou`` against
    the true box (pixels); NaN rows where it has none there or the drone is not visible."""
    names = sorted({str(e) for d in raw for e in d.expert})
    out = {e: np.full((len(raw), 4), np.nan) for e in names}
    for t, d in enumerate(raw):
        truth = np.asarray(truth_xyxy_px[t], float)
        if not len(d) or not np.all(np.isfinite(truth)):
            continue
        iou = iou_matrix(d.xyxy_px.astype(np.float64), truth[None])[:, 0]
        for e in {str(x) for x in d.expert}:
            rows = np.flatnonzero((d.expert == e) & (iou >= min_iou))
            if len(rows):
                out[e][t] = d.xyxy_px[rows[np.argmax(d.confidence[rows])]]
    return out


def fused_boxes_on_target(fused: list[FusedBox], truth_xyxy_px: np.ndarray) -> np.ndarray:
    """(T, 4) the fused boxes whose centre lies inside the true box; NaN rows elsewhere."""
    boxes = np.array([b.xyxy_px for b in fused], float).reshape(-1, 4)
    on = center_in_box(centers(boxes), truth_xyxy_px)
    return np.where(on[:, None], boxes, np.nan)


def summarise_log_ratios(ratios: np.ndarray) -> dict[str, float | int]:
    """Frames, and per side the median, robust σ (1.4826 MAD) and the 10th and 90th
    percentiles of (N, 2) log ratios (NaN rows left out)."""
    r = np.asarray(ratios, float).reshape(-1, 2)
    r = r[np.all(np.isfinite(r), axis=1)]
    out: dict[str, float | int] = {"frames": len(r)}
    for k, side in enumerate(("w", "h")):
        v = r[:, k]
        med = float(np.median(v)) if len(v) else float("nan")
        out[f"{side}_median"] = med
        out[f"{side}_sigma"] = _mad_sigma(v) if len(v) else med
        out[f"{side}_p10"], out[f"{side}_p90"] = (
            (float(np.percentile(v, 10)), float(np.percentile(v, 90))) if len(v) else (med, med)
        )
    return out


def predicted_boxes(run: SequenceRun, refine: RefineConfig = RefineConfig()) -> np.ndarray:
    """(T, 4) the box model's box at the true state (position, velocity, the scene's camera
    pitch), centred on the true box: what it would predict if the filter knew the truth.
    ``refine`` sets the model (its heading law, tilt and offsets)."""
    from skytrace.refine.observation import BoxShapeModel

    truth = run.truth
    cfg = replace(refine, camera_pitch_deg=truth.camera_pitch_deg)
    model = BoxShapeModel(truth.intrinsics, run.seq.drone, cfg)
    wh = model.sizes(np.column_stack([truth.position_cam_m, truth.velocity_cam_mps]))
    c = centers(truth.box_xyxy_px)
    return np.concatenate([c - wh / 2, c + wh / 2], axis=1)


def true_attitude_boxes(run: SequenceRun) -> np.ndarray:
    """(T, 4) the catalog silhouette at the true position and attitude (the heading the
    renderer flew, tilted by its law from the true velocity), projected through the full
    perspective model, grown by :data:`DRAWN_GROWTH_PX` and centred on the true box: the
    true box as the box model's geometry draws it. NaN rows where the drone is not visible;
    all NaN for a moving camera or an aircraft the catalog lacks."""
    from skytrace.eval.synth.scene import attitude
    from skytrace.geometry.camera import project
    from skytrace.labelling import drones
    from skytrace.types import SkytraceError

    truth = run.truth
    out = np.full((len(truth.frame), 4), np.nan)
    try:
        points = drones.silhouette_points(truth.drone)
    except SkytraceError:  # an airplane or a helicopter: no catalog silhouette
        return out
    if not truth.camera_static:
        return out
    world_from_cam = truth.world_from_camera[:3, :3]
    velocity_world = truth.velocity_cam_mps @ world_from_cam.T
    centre = centers(truth.box_xyxy_px)
    for t in np.flatnonzero(truth.visible & np.all(np.isfinite(truth.box_xyxy_px), axis=1)):
        body_to_cam = world_from_cam.T @ attitude(float(truth.yaw_rad[t]), velocity_world[t])
        uv = project(points @ body_to_cam.T + truth.position_cam_m[t], truth.intrinsics)
        half = (np.ptp(uv, axis=0) + DRAWN_GROWTH_PX) / 2
        out[t] = np.concatenate([centre[t] - half, centre[t] + half])
    return out


def extents(runs: list[SequenceRun], out: Path) -> str:
    rows: dict[str, dict[str, list[np.ndarray]]] = {}

    def add(name: str, difficulty: str, ratios: np.ndarray) -> None:
        by = rows.setdefault(name, {})
        by.setdefault(difficulty, []).append(ratios)
        by.setdefault("all", []).append(ratios)

    for r in runs:
        truth = r.truth.box_xyxy_px
        for e, b in expert_boxes_on_target(r.raw, truth).items():
            add(e, r.seq.difficulty, extent_log_ratios(b, truth))
        for name, b in (
            ("fused (paper)", fused_boxes_on_target(r.fused, truth)),
            ("fused (label)", fused_boxes_on_target(r.ranked, truth)),
            ("box model at the truth", predicted_boxes(r)),
            ("box model, nose first", predicted_boxes(r, RefineConfig(heading="travel"))),
            ("true attitude, drawn", true_attitude_boxes(r)),
        ):
            add(name, r.seq.difficulty, extent_log_ratios(b, truth))
    data = {
        name: {diff: summarise_log_ratios(np.concatenate(parts)) for diff, parts in by.items()}
        for name, by in rows.items()
    }
    order = ("all", *DIFFICULTIES)
    text = [
        "box extents on the drone against the true box (the drawn pixels, coverage >= 10 %): "
        "log(w/w_true), log(h/h_true); median, robust sigma, [p10, p90]"
    ]
    text.append(f"{'':24s} {'set':7s} {'frames':>7s} {'width':>32s} {'height':>32s}")
    for name, by in data.items():
        for diff in (d for d in order if d in by):
            s = by[diff]
            text.append(
                f"{name:24s} {diff:7s} {s['frames']:7d} "
                + " ".join(
                    f"{s[f'{k}_median']:+7.3f} {s[f'{k}_sigma']:6.3f} "
                    f"[{s[f'{k}_p10']:+6.3f}, {s[f'{k}_p90']:+6.3f}]"
                    for k in ("w", "h")
                )
            )
    plots.extent_spread(data, out / "study_extents.png")
    return _save(out, "extents", data, "\n".join(text))


def _save(out: Path, name: str, data: Any, text: str) -> str:
    out.mkdir(parents=True, exist_ok=True)
    (out / f"study_{name}.json").write_text(json.dumps(data, indent=2, default=float))
    (out / f"study_{name}.txt").write_text(text + "\n")
    return text


def run(name: str, runs: list[SequenceRun], out: Path) -> str:
    fn = {
        "experts": experts,
        "refinement": refinement,
        "sensitivity": sensitivity,
        "intrinsics": intrinsics,
        "distance": distance,
        "stages": stages,
        "extents": extents,
    }.get(name)
    if fn is None:
        from skytrace.types import SkytraceError

        raise SkytraceError(f"unknown study {name!r}; choose {', '.join(STUDIES)}")
    out.mkdir(parents=True, exist_ok=True)
    return fn(runs, out)
