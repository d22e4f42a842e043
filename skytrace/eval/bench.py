"""``skytrace bench``: rendered suites with exact truth, scored like the paper's Table I.

A suite is a list of sequences drawn deterministically from a seed (the seed
and every scene are recorded). Each sequence is rendered once and its experts
run once; their raw per-frame detections are cached (``<work>/<seq>.npz``),
so every configuration, ablation and sensitivity study re-fuses and re-refines
from the cache in seconds instead of re-running detection.

Suites: ``quick`` (3 short sequences, CI-sized), ``standard`` (50 sequences,
the five MMAUD drone types × three difficulty levels), ``hard`` (20 hard ones).
Difficulty sets range, speed, field of view, tilt, clutter and distractors.
"""

from __future__ import annotations

import functools
import hashlib
import json
import time
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from skytrace.eval.metrics import center_in_box, trajectory_errors
from skytrace.eval.synth import GroundTruth, SceneConfig, load_truth, render, save_mmaud
from skytrace.geometry import boxes
from skytrace.geometry.camera import from_hfov
from skytrace.labelling import drones
from skytrace.labelling.classify import (
    CATEGORIES,
    ClassifyConfig,
    CropPrediction,
    CropSampler,
    drone_preference,
    make_classifier,
    verdict,
    without_non_drone_boxes,
)
from skytrace.labelling.fusion import FusionConfig, fuse_frame
from skytrace.refine.config import RefineConfig
from skytrace.refine.ekf import refine, type_source_of
from skytrace.types import Detections, FusedBox, Intrinsics, SkytraceError, Track2D, Track3D

SUITES = ("quick", "standard", "hard")
DIFFICULTIES = ("easy", "medium", "hard")


@dataclass(frozen=True)
class BenchSequence:
    name: str
    drone: str
    difficulty: str
    scene: SceneConfig


def _scene(
    rng: np.random.Generator,
    drone: str,
    difficulty: str,
    seed: int,
    duration_s: float,
    size: tuple[int, int],
) -> SceneConfig:
    u = rng.uniform
    common: dict[str, Any] = {
        "drone": drone,
        "seed": seed,
        "duration_s": duration_s,
        "width_px": size[0],
        "height_px": size[1],
        "fps": 30.0,
    }
    if difficulty == "easy":
        extra: dict[str, Any] = {
            "hfov_deg": u(50, 65),
            "pitch_deg": u(5, 20),
            "min_range_m": 5.0,
            "max_range_m": 25.0,
            "max_speed_mps": 6.0,
            "clouds": u(0.0, 0.3),
            "horizon": bool(rng.random() < 0.3),
        }
    elif difficulty == "medium":
        extra = {
            "hfov_deg": u(55, 80),
            "pitch_deg": u(0, 30),
            "min_range_m": 8.0,
            "max_range_m": 40.0,
            "max_speed_mps": 10.0,
            "clouds": u(0.2, 0.6),
            "horizon": bool(rng.random() < 0.5),
            "birds": 1,
            "motion_blur": True,
            "haze": u(0.0, 0.2),
        }
    else:
        extra = {
            "hfov_deg": u(60, 90),
            "pitch_deg": u(0, 35),
            "min_range_m": 15.0,
            "max_range_m": 60.0,
            "max_speed_mps": 12.0,
            "clouds": u(0.4, 0.8),
            "horizon": bool(rng.random() < 0.7),
            "birds": 3,
            "insects": 1,
            "sun_glare": u(0.3, 0.8),
            "haze": u(0.1, 0.4),
            "exposure_flicker": 0.1,
            "motion_blur": True,
            "bitrate_kbps": 4000 if size[0] >= 1920 else 2500,
        }
    return SceneConfig(**common, **extra)


def suite(name: str, seed: int = 0) -> list[BenchSequence]:
    """The sequences of a suite; the same ``seed`` gives the same scenes."""
    rng = np.random.default_rng([seed, SUITES.index(name) if name in SUITES else 99])
    types = drones.MMAUD_TYPES
    out = []
    if name == "quick":
        plan = [("dji-mavic-3", "easy"), ("dji-phantom-4", "medium"), ("dji-m300", "hard")]
        for i, (drone, diff) in enumerate(plan):
            out.append(
                BenchSequence(
                    f"quick_{i:02d}_{drone}_{diff}",
                    drone,
                    diff,
                    _scene(rng, drone, diff, int(rng.integers(2**31)), 4.0, (1280, 720)),
                )
            )
    elif name == "standard":
        for i in range(50):
            drone, diff = types[i % 5], DIFFICULTIES[(i // 5) % 3]
            size = (1920, 1080) if diff == "hard" or (diff == "medium" and i % 2) else (1280, 720)
            out.append(
                BenchSequence(
                    f"std_{i:02d}_{drone}_{diff}",
                    drone,
                    diff,
                    _scene(rng, drone, diff, int(rng.integers(2**31)), 8.0, size),
                )
            )
    elif name == "hard":
        for i in range(20):
            drone = types[i % 5]
            out.append(
                BenchSequence(
                    f"hard_{i:02d}_{drone}",
                    drone,
                    "hard",
                    _scene(rng, drone, "hard", int(rng.integers(2**31)), 10.0, (1920, 1080)),
                )
            )
    else:
        raise SkytraceError(f"unknown suite {name!r}; choose {', '.join(SUITES)} or halmstad")
    return out


# -- running a sequence once ---------------------------------------------------------------------


@dataclass
class SequenceRun:
    """What one expensive pass over a sequence leaves behind (cached on disk)."""

    seq: BenchSequence
    truth: GroundTruth
    raw: list[Detections]  # per frame, all experts
    fused: list[FusedBox]  # the paper's fusion (highest mean confidence)
    fps: float
    detect_s: float
    ranked: list[FusedBox]  # fusion with competing clusters weighed by the crops' p(drone)
    predictions: list[CropPrediction]  # the classifier on every ranked fused box
    drone_types: tuple[str, ...]  # the classifier's type order
    experts: tuple[str, ...] = ()  # every expert that ran, boxes or not


ExpertOptions = tuple[tuple[str, tuple[tuple[str, Any], ...]], ...]


def _cache_key(
    seq: BenchSequence,
    experts: Sequence[str],
    options: ExpertOptions = (),
    classify: ClassifyConfig | None = None,
) -> str:
    return json.dumps(
        {
            "scene": asdict(seq.scene),
            "experts": list(experts),
            "expert_options": [[n, [list(kv) for kv in o]] for n, o in options],
            "classifier": classifier_fingerprint(classify or ClassifyConfig()),
            "v": 16,  # bumped whenever the renderer or the experts change what they give
        },
        default=str,
        sort_keys=True,
    )


def bench_classifier_name(classify: ClassifyConfig) -> str:
    """The crop classifier a bench run uses: the config's, or ``patch`` where it is off
    (the accuracy and classifier-prior rows need one)."""
    return classify.classifier or "patch"


def classifier_fingerprint(classify: ClassifyConfig) -> dict[str, Any]:
    """What identifies the bench's crop classifier in its cache key: name, options and, for
    ``patch``, a hash of the weights it loads (rebuilt weights re-run the suite)."""
    from skytrace.models.patch import WEIGHTS, weights_dir

    name = bench_classifier_name(classify)
    opts = dict(classify.classifier_options)
    found: dict[str, Any] = {
        "name": name,
        "options": sorted((k, str(v)) for k, v in opts.items()),
        "other_flying_weight": classify.other_flying_weight,  # changes the ranked clusters
    }
    if name == "patch":
        onnx = (Path(opts["folder"]) if opts.get("folder") else weights_dir()) / WEIGHTS
        found["weights"] = (
            hashlib.sha256(onnx.read_bytes()).hexdigest()[:16] if onnx.exists() else None
        )
    return found


def run_sequence(
    seq: BenchSequence,
    work: Path,
    experts: Sequence[str],
    options: ExpertOptions = (),
    classify: ClassifyConfig | None = None,
) -> Path:
    """Render (if needed) and run the experts over ``seq`` (``options``: per expert, fields of
    its config, as ``LabelConfig.expert_options``; ``classify``: the crop classifier, as
    ``LabelConfig.classify``, default the shipped ``patch``); write ``<work>/<name>.npz``."""
    from skytrace.experts.base import build_experts
    from skytrace.io.video import iter_frames
    from skytrace.labelling.track2d import detect_and_fuse
    from skytrace.run.label import LabelConfig, wants_rgb

    work.mkdir(parents=True, exist_ok=True)
    video = work / f"{seq.name}.mp4"
    cache = work / f"{seq.name}.npz"
    classify = classify or ClassifyConfig()
    key = _cache_key(seq, experts, options, classify)
    stamp = work / f"{seq.name}.key.json"
    if cache.exists() and stamp.exists() and stamp.read_text() == key:
        return cache
    classifier = make_classifier(
        bench_classifier_name(classify), **dict(classify.classifier_options)
    )
    n_types = len(classifier.drone_types)  # loads it: a missing model fails before the render
    truth = render(video, seq.scene)
    save_mmaud(truth, work / f"{seq.name}.mmaud")
    raw: list[Detections] = []
    label = LabelConfig()  # the window labelling follows gaps back through
    every_frame = CropSampler(
        classifier, sample_hz=1e6, align=classify.lag_alignment
    )  # a crop of every fused box
    t0 = time.perf_counter()
    fused, _ = detect_and_fuse(
        iter_frames(video, "rgb24" if wants_rgb(experts, options) else "gray"),
        build_experts(experts, {n: dict(o) for n, o in options}),
        FusionConfig(),
        record=raw,
        on_fused=every_frame,
        prefer=drone_preference(classifier, every_frame.history, classify.other_flying_weight),
        backfill_frames=label.backfill_frames,
        backfill_max_bytes=label.backfill_max_bytes,
    )
    detect_s = time.perf_counter() - t0
    cls_frame, _, cls_category, cls_type = every_frame.columns()
    names = sorted(set(experts))
    frame = np.repeat(np.arange(len(raw)), [len(d) for d in raw]).astype(np.int32)
    np.savez_compressed(
        cache,
        frame=frame,
        xyxy=np.concatenate([d.xyxy_px for d in raw]) if raw else np.zeros((0, 4), np.float32),
        conf=np.concatenate([d.confidence for d in raw]) if raw else np.zeros(0, np.float32),
        expert=np.array([names.index(e) for d in raw for e in d.expert], np.int8),
        experts=np.array(names),
        n_frames=len(raw),
        detect_s=detect_s,
        t_s=np.array([f.t_s for f in fused]),
        ranked_xyxy=np.array([f.xyxy_px for f in fused], np.float64).reshape(-1, 4),
        ranked_conf=np.array([f.confidence for f in fused], np.float64),
        ranked_support=np.array([f.support for f in fused], np.int64),
        cls_frame=cls_frame.astype(np.int64),
        cls_category=cls_category.astype(np.float32).reshape(-1, len(CATEGORIES)),
        cls_type=cls_type.astype(np.float32).reshape(-1, n_types),
        cls_types=np.array(classifier.drone_types),
    )
    stamp.write_text(key)
    return cache


def load_run(seq: BenchSequence, work: Path) -> SequenceRun:
    z = np.load(work / f"{seq.name}.npz", allow_pickle=False)
    names = [str(n) for n in z["experts"]]
    n = int(z["n_frames"])
    t_s = z["t_s"]
    order = np.argsort(z["frame"], kind="stable")
    frame, xyxy, conf, exp = (
        z["frame"][order],
        z["xyxy"][order],
        z["conf"][order],
        z["expert"][order],
    )
    bounds = np.searchsorted(frame, np.arange(n + 1))
    raw = [
        Detections(
            xyxy[a:b], conf[a:b], np.array([names[e] for e in exp[a:b]], object), i, float(t_s[i])
        )
        for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True))
    ]
    carried = _carried_size(tuple(names))
    fused = [_fuse(d, FusionConfig(), carried) for d in raw]
    detect_s = float(z["detect_s"])
    ranked = [
        FusedBox(i, float(t_s[i]), z["ranked_xyxy"][i], float(z["ranked_conf"][i]), int(s))
        for i, s in enumerate(z["ranked_support"])
    ]
    preds = [
        CropPrediction(int(f), float(t_s[int(f)]), c, k)
        for f, c, k in zip(z["cls_frame"], z["cls_category"], z["cls_type"], strict=True)
    ]
    return SequenceRun(
        seq,
        load_truth(work / f"{seq.name}.mp4"),
        raw,
        fused,
        n / max(detect_s, 1e-9),
        detect_s,
        ranked,
        preds,
        tuple(str(t) for t in z["cls_types"]),
        tuple(names),
    )


def _fuse(
    d: Detections,
    cfg: FusionConfig,
    carried: frozenset[str],
    keep: Sequence[str] | None = None,
) -> FusedBox:
    """One frame fused as labelling fuses it; ``carried``: :func:`_carried_size` of the
    run's experts."""
    if keep is not None:
        d = d[np.isin(d.expert, list(keep))]
    box = fuse_frame(d, cfg, carried_size=carried)
    return FusedBox(d.frame_index, d.t_s, box.xyxy_px, box.confidence, box.support)


@functools.cache
def _carried_size(names: tuple[str, ...]) -> frozenset[str]:
    """Which of the named experts carry their box size over (see fusion.fuse_frame)."""
    from skytrace import registry
    from skytrace.labelling.fusion import carried_size_experts

    known = [n for n in names if n in registry.available("experts")]
    return carried_size_experts([registry.resolve("experts", n) for n in known])


def run_suite(
    seqs: Sequence[BenchSequence],
    work: Path,
    experts: Sequence[str],
    workers: int = 2,
    progress: Callable[[int, int, str], None] | None = None,
    expert_options: ExpertOptions = (),
    classify: ClassifyConfig | None = None,
) -> list[SequenceRun]:
    """Every sequence rendered and detected (in ``workers`` processes), then loaded from the
    cache. ``classify`` chooses the crop classifier (see :func:`run_sequence`)."""
    if workers > 1 and len(seqs) > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = [
                pool.submit(run_sequence, s, work, tuple(experts), expert_options, classify)
                for s in seqs
            ]
            for i, (f, s) in enumerate(zip(futures, seqs, strict=True), 1):
                f.result()
                if progress:
                    progress(i, len(seqs), s.name)
    else:
        for i, s in enumerate(seqs, 1):
            run_sequence(s, work, experts, expert_options, classify)
            if progress:
                progress(i, len(seqs), s.name)
    return [load_run(s, work) for s in seqs]


# -- scoring ------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Method:
    """One row of the table: how boxes become a 3D track."""

    name: str
    refine: RefineConfig = field(default_factory=RefineConfig)
    experts: tuple[str, ...] | None = None  # None: all; a subset re-fuses the cached detections
    intrinsics: str = "given"  # given | fov-prior (65°)
    oracle: str | None = None  # None | "boxes" | "centres" | "sizes": truth replaces that part
    rank_clusters: bool = False  # fusion weighs competing clusters by the crops' p(drone)
    # ... and a box whose crop has p(drone) below this is none (as ``skytrace label``; 0: off),
    # judged over the boxes of the same object within this span (ClassifyConfig's)
    box_min_drone_p: float = 0.0
    box_check_span_s: float = field(default_factory=lambda: ClassifyConfig().box_check_span_s)
    # ... and the boxes of an object far less drone-like than the clip's most drone-like one
    # are none (ClassifyConfig.object_min_drone_ratio; 0: off)
    object_min_drone_ratio: float = 0.0
    size_prior: str = "truth"  # truth | classifier (the type the crop vote chose)


#: The bench row that fuses as ``skytrace label`` does (with the truth's type), summarised
#: per sequence beside the first row.
LABEL_ROW = "skytrace + classifier fusion (type given)"

TABLE_I_METHODS = (
    Method(name="skytrace (box model + RTS)"),
    Method(name="skytrace (box model + EKF)", refine=RefineConfig(method="ekf")),
    # The paper's filter as the paper has it: its R, no second try of a gated box, and a
    # restart where the gate has rejected too many boxes, not from the first of them.
    Method(
        name="paper (h + EKF)",
        refine=RefineConfig(
            method="ekf", observation="paper", manoeuvre_q_scale=0.0, restart_at_first_gated=False
        ),
    ),
    Method(
        name="raw depth cue (h, no filter)", refine=RefineConfig(method="none", observation="paper")
    ),
    Method(
        name=LABEL_ROW,
        rank_clusters=True,
        box_min_drone_p=ClassifyConfig().box_min_drone_p,
        object_min_drone_ratio=ClassifyConfig().object_min_drone_ratio,
    ),
    Method(
        name="skytrace + classifier (no type given)",
        rank_clusters=True,
        box_min_drone_p=ClassifyConfig().box_min_drone_p,
        object_min_drone_ratio=ClassifyConfig().object_min_drone_ratio,
        size_prior="classifier",
    ),
)


def table_methods(classify: ClassifyConfig | None = None) -> tuple[Method, ...]:
    """:data:`TABLE_I_METHODS`, with the rows that fuse as ``label`` does checking boxes as
    ``classify`` (a config's ``[label.classify]``) says; the defaults without one."""
    if classify is None:
        return TABLE_I_METHODS
    return tuple(
        replace(
            m,
            box_min_drone_p=classify.box_min_drone_p,
            box_check_span_s=classify.box_check_span_s,
            object_min_drone_ratio=classify.object_min_drone_ratio,
        )
        if m.rank_clusters
        else m
        for m in TABLE_I_METHODS
    )


def _track2d(run: SequenceRun, method: Method):
    from skytrace.labelling.spline import SplineConfig
    from skytrace.labelling.track2d import track_from_fused

    fused = run.ranked if method.rank_clusters else run.fused
    if method.rank_clusters and (method.box_min_drone_p > 0 or method.object_min_drone_ratio > 0):
        # The cache holds the classifier's answer on every ranked box (but not which crops
        # lacked their older frames, which `label` exempts: a clip's first 0.24 s).
        fused, _ = without_non_drone_boxes(
            fused,
            run.predictions,
            method.box_min_drone_p,
            method.box_check_span_s,
            object_min_ratio=method.object_min_drone_ratio,
        )
    if method.experts is not None:
        cfg = FusionConfig(min_support=min(2, len(method.experts)))
        carried = _carried_size(tuple(method.experts))
        fused = [_fuse(d, cfg, carried, method.experts) for d in run.raw]
    if method.oracle:
        tb = run.truth.box_xyxy_px
        out = []
        for b, truth in zip(fused, tb, strict=True):
            if not np.all(np.isfinite(truth)):
                out.append(FusedBox(b.frame_index, b.t_s, np.full(4, np.nan), 0.0, 0))
                continue
            est = b.xyxy_px
            if method.oracle == "boxes" or not b.found:
                box = truth if method.oracle == "boxes" else est
            elif method.oracle == "centres":  # truth centre, estimated size
                c, half = (truth[:2] + truth[2:]) / 2, (est[2:] - est[:2]) / 2
                box = np.concatenate([c - half, c + half])
            else:  # "sizes": estimated centre, truth size
                c, half = (est[:2] + est[2:]) / 2, (truth[2:] - truth[:2]) / 2
                box = np.concatenate([c - half, c + half])
            found = method.oracle == "boxes" or b.found
            out.append(
                FusedBox(
                    b.frame_index,
                    b.t_s,
                    box if found else np.full(4, np.nan),
                    1.0 if found else 0.0,
                    3 if found else 0,
                )
            )
        fused = out
    return track_from_fused(fused, SplineConfig())


def _intrinsics(run: SequenceRun, method: Method) -> Intrinsics:
    k = run.truth.intrinsics
    if method.intrinsics == "fov-prior":
        return from_hfov(k.width_px, k.height_px, 65.0)
    return k


def refine_run(run: SequenceRun, method: Method) -> tuple[Track2D, Track3D]:
    """The 2D track ``method`` makes of a cached run, and its refinement (the scene's true
    camera pitch, the method's intrinsics and size prior)."""
    return _refined(run, method, prior_type(run, method))


def _refined(run: SequenceRun, method: Method, slug: str) -> tuple[Track2D, Track3D]:
    """:func:`refine_run` with the size prior's type ``slug`` already chosen."""
    track = _track2d(run, method)
    cfg = replace(method.refine, camera_pitch_deg=run.truth.camera_pitch_deg)
    # The true type stands for a user's --drone-class; the vote's is generic where it failed.
    source = type_source_of(slug, given=method.size_prior == "truth")
    return track, refine(track, _intrinsics(run, method), slug, run.seq.scene.fps, cfg, source)


def prior_type(run: SequenceRun, method: Method) -> str:
    """The catalog type whose size prior ``method`` gives ``run``'s depth: the true one, or
    what the crop vote picked (``generic`` where it failed)."""
    return run.seq.drone if method.size_prior == "truth" else voted_type(run)


def score_method(run: SequenceRun, method: Method) -> dict[str, Any]:
    slug = prior_type(run, method)  # the crop vote, where the row takes its type: once
    t0 = time.perf_counter()
    track, t3 = _refined(run, method, slug)
    traj_s = time.perf_counter() - t0
    err = trajectory_errors(t3.position_m, run.truth.position_cam_m)
    covered, scored = sigma_coverage(t3.position_m, t3.sigma_m, run.truth.position_cam_m)
    vis = run.truth.visible
    n = len(track)
    on = _on_target(track, run.truth.box_xyxy_px)
    # The same over frames whose box is on the drone: a box on a bird carries the bird's σ.
    covered_on, scored_on = sigma_coverage(
        t3.position_m[on], t3.sigma_m[on], run.truth.position_cam_m[on]
    )
    hits = chunk_hits(run)
    return {
        **err.as_dict(),
        "frames": n,
        "box_rate": float(track.measured[vis].mean()) if vis.any() else 0.0,
        "on_target_rate": float(on.sum() / max(track.measured.sum(), 1)),
        "fps_trajectory": n / max(traj_s, 1e-9),
        "fps_end_to_end": n / max(traj_s + run.detect_s, 1e-9),
        "z_est": t3.position_m[:, 2],
        "z_cue": t3.raw_depth_m,
        "h_est": np.where(track.measured, track.xyxy_px[:, 3] - track.xyxy_px[:, 1], np.nan),
        "on_target": on,
        "chunks": len(hits),
        "chunks_correct": int(sum(hits)),
        "sigma_coverage": covered,
        "sigma_scored": scored,
        "sigma_coverage_on_target": covered_on,
        "sigma_scored_on_target": scored_on,
        "drone": run.seq.drone,
        "size_prior": slug,
    }


def sigma_coverage(
    estimate_m: np.ndarray, sigma_m: np.ndarray, truth_m: np.ndarray
) -> tuple[float, int]:
    """Share of (frame, axis) errors within the reported 1σ, and how many were scored.

    For a calibrated Gaussian the share is 0.683; less means the ``sigma_*`` columns are
    too confident, more that they are too cautious.
    """
    err = np.abs(np.asarray(estimate_m, float) - np.asarray(truth_m, float))
    s = np.asarray(sigma_m, float)
    ok = np.isfinite(err) & np.isfinite(s) & (s > 0)
    n = int(ok.sum())
    return (float((err[ok] <= s[ok]).mean()) if n else float("nan")), n


def voted_type(run: SequenceRun) -> str:
    """The drone type the labeller's vote picks from crops at its sample rate (or generic)."""
    cfg = ClassifyConfig()
    step = max(int(round(run.seq.scene.fps / cfg.sample_hz)), 1)
    sampled = [p for p in run.predictions if p.frame_index % step == 0]
    return verdict(sampled, run.drone_types, cfg).drone_type.label


def chunk_hits(run: SequenceRun, frames: int = 30) -> list[bool]:
    """Per 30-frame piece of the sequence (the paper's clip-level accuracy, Sec. IV-B): does
    the majority of the crops' type votes name the true type? A piece without crops misses."""
    n = len(run.fused)
    votes: dict[int, list[str]] = {}
    for p in run.predictions:
        votes.setdefault(p.frame_index // frames, []).append(
            run.drone_types[int(np.argmax(p.type_p))]
        )
    hits = []
    for c in range(max((n + frames - 1) // frames, 0)):
        v = votes.get(c, [])
        # most_common breaks ties by first appearance: the same answer in every process.
        hits.append(bool(v) and Counter(v).most_common(1)[0][0] == run.seq.drone)
    return hits


def _on_target(track, truth_xyxy: np.ndarray) -> np.ndarray:
    """(T,) the fused box's centre lies inside the true box (the experts found the drone, not a bird)."""
    return track.measured & center_in_box(boxes.centers(track.xyxy_px), truth_xyxy)


_ARRAYS = ("z_est", "z_cue", "h_est", "on_target")
_ERR_KEYS = ("D_x_m", "D_y_m", "D_z_m", "e3d_mean_m", "e3d_rmse_m", "e3d_paper_m2")


def aggregate(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Frame-weighted means of the per-sequence errors (RMSE and paper MSE pooled correctly)."""
    w = np.array([r["frames_scored"] for r in rows], float)
    if w.sum() == 0:  # the drone was never found: every column present, none made up
        nan = float("nan")
        return {
            k: nan
            for k in (*_ERR_KEYS, "depth_rel", "mean_range_m", "fps_trajectory", "fps_end_to_end")
        } | {
            "frames_scored": 0,
            "accuracy": _accuracy(rows),
            "box_rate": float(np.mean([r.get("box_rate", 0.0) for r in rows])) if rows else 0.0,
            "on_target_rate": 0.0,
            "sigma_coverage": nan,
            "sigma_coverage_on_target": nan,
        }
    out: dict[str, Any] = {}
    frames_w = np.array([r["frames"] for r in rows], float)
    for k in (
        "D_x_m",
        "D_y_m",
        "D_z_m",
        "e3d_mean_m",
        "e3d_paper_m2",
        "depth_rel",
        "mean_range_m",
        "box_rate",
        "on_target_rate",
    ):
        v = np.array([r.get(k, np.nan) for r in rows], float)
        wk = (
            frames_w if k in ("box_rate", "on_target_rate") else w
        )  # detection rates: per frame of video
        ok = np.isfinite(v) & (wk > 0)
        out[k] = float((v[ok] * wk[ok]).sum() / wk[ok].sum()) if ok.any() else float("nan")
    out["e3d_rmse_m"] = float(np.sqrt(out["e3d_paper_m2"]))  # RMSE² is the mean squared norm
    for share, scored in (
        ("sigma_coverage", "sigma_scored"),
        ("sigma_coverage_on_target", "sigma_scored_on_target"),
    ):
        cov = np.array([r.get(share, np.nan) for r in rows], float)
        n_cov = np.array([r.get(scored, 0) for r in rows], float)
        ok = np.isfinite(cov) & (n_cov > 0)
        out[share] = (
            float((cov[ok] * n_cov[ok]).sum() / n_cov[ok].sum()) if ok.any() else float("nan")
        )
    frames = sum(r["frames"] for r in rows)
    traj = sum(r["frames"] / r["fps_trajectory"] for r in rows)
    e2e = sum(r["frames"] / r["fps_end_to_end"] for r in rows)
    out.update(
        frames_scored=int(w.sum()),
        fps_trajectory=frames / max(traj, 1e-9),
        fps_end_to_end=frames / max(e2e, 1e-9),
        accuracy=_accuracy(rows),
    )
    return out


def _accuracy(rows: list[dict[str, Any]]) -> float | str:
    """Share of 30-frame pieces whose crop vote names the true type; n/a without crops."""
    chunks = sum(r.get("chunks", 0) for r in rows)
    return sum(r.get("chunks_correct", 0) for r in rows) / chunks if chunks else "n/a"


def table(runs: list[SequenceRun], methods: Sequence[Method]) -> dict[str, Any]:
    """{method: {"overall": {...}, "per_type": {slug: {...}}, "per_difficulty": {...}}}."""
    out: dict[str, Any] = {}
    if runs:
        score_method(runs[0], methods[0])  # warm-up (imports, caches) outside the timed calls
    for m in methods:
        rows = [(r, score_method(r, m)) for r in runs]
        entry = {"overall": aggregate([x for _, x in rows]), "per_type": {}, "per_difficulty": {}}
        for slug in sorted({r.seq.drone for r in runs}):
            entry["per_type"][slug] = aggregate([x for r, x in rows if r.seq.drone == slug])
        for diff in DIFFICULTIES:
            sel = [x for r, x in rows if r.seq.difficulty == diff]
            if sel:
                entry["per_difficulty"][diff] = aggregate(sel)
        entry["per_sequence"] = {
            r.seq.name: {k: v for k, v in x.items() if k not in _ARRAYS}
            | {"difficulty": r.seq.difficulty}
            for r, x in rows
        }
        out[m.name] = entry
    return out


PAPER_OURS = {
    "D_x_m": 0.17,
    "D_y_m": 0.15,
    "D_z_m": 0.44,
    "e3d": 0.30,
    "accuracy": 0.960,
    "fps": 23.50,
}


def sequence_summary(result: dict[str, Any]) -> list[str]:
    """Lines on the first method's sequences, and on :data:`LABEL_ROW`'s where the result
    has it, per difficulty: depth error over range (|ΔZ|/Z, mean and median over sequences)
    and the least share of frames with a box, with how many sequences have none; a mean
    over frames hides a sequence gone blind."""
    if not result:
        return []
    names = [next(iter(result))]
    if LABEL_ROW in result and LABEL_ROW not in names:
        names.append(LABEL_ROW)
    lines: list[str] = []
    for name in names:
        seqs = result[name].get("per_sequence", {})
        lines.append(f"per sequence ({name}), by difficulty:")
        for diff in DIFFICULTIES:
            sel = {n: q for n, q in seqs.items() if q.get("difficulty") == diff}
            if not sel:
                continue
            rel = np.array([q["depth_rel"] for q in sel.values()], float)
            rel = rel[np.isfinite(rel)]
            least = min(sel, key=lambda n: sel[n]["box_rate"])
            blind = sum(q["box_rate"] == 0 for q in sel.values())
            depth = (
                f"|ΔZ|/Z mean {rel.mean():.3f}, median {np.median(rel):.3f}"
                if len(rel)
                else "|ΔZ|/Z n/a"
            )
            lines.append(
                f"  {diff:8s} {len(sel):2d} sequences: {depth}; frames with a box: least "
                f"{sel[least]['box_rate']:.2f} ({least}), {blind} at zero"
            )
    for name, entry in result.items():
        line = type_vote_summary(name, entry.get("per_sequence", {}))
        if line:
            lines.append(line)
    return lines


def type_vote_summary(name: str, per_sequence: dict[str, dict[str, Any]]) -> str | None:
    """One line on a row whose size prior is the crop vote's: on how many sequences it named
    the true type, fell back to the generic prior, or named another, the costliest of those
    first (its e_3D); None for a row given the true type."""
    voted = {n: q for n, q in per_sequence.items() if "size_prior" in q and "drone" in q}
    if not voted or all(q["size_prior"] == q["drone"] for q in voted.values()):
        return None
    right = sum(q["size_prior"] == q["drone"] for q in voted.values())
    generic = sum(q["size_prior"] == "generic" for q in voted.values())
    wrong = sorted(
        (n for n, q in voted.items() if q["size_prior"] not in (q["drone"], "generic")),
        key=lambda n: -float(voted[n].get("e3d_mean_m", 0.0)),
    )
    named = ", ".join(
        f"{n} ({voted[n]['drone']} as {voted[n]['size_prior']}, "
        f"{float(voted[n].get('e3d_mean_m', float('nan'))):.1f} m)"
        for n in wrong[:3]
    )
    return (
        f"size prior from the type vote ({name}): the true type on {right}, generic on "
        f"{generic}, another on {len(wrong)} of {len(voted)} sequences"
        + (f"; costliest: {named}" if wrong else "")
    )


def format_table(result: dict[str, Any], title: str) -> str:
    head = f"{'method':38s} {'D_x':>6s} {'D_y':>6s} {'D_z':>6s} {'e3D':>6s} {'RMSE':>6s} {'MSE':>7s} {'Acc':>5s} {'1σ cov':>6s} {'on-tgt':>6s} {'FPS traj':>9s} {'FPS e2e':>8s}"
    lines = [title, head, "-" * len(head)]

    def row(name: str, r: dict[str, Any]) -> str:
        acc = r["accuracy"]
        acc_text = f"{acc:5.2f}" if isinstance(acc, float) else f"{acc:>5s}"
        return (
            f"{name:38s} {r['D_x_m']:6.2f} {r['D_y_m']:6.2f} {r['D_z_m']:6.2f} {r['e3d_mean_m']:6.2f} "
            f"{r['e3d_rmse_m']:6.2f} {r['e3d_paper_m2']:7.2f} {acc_text} "
            f"{r.get('sigma_coverage', float('nan')):6.2f} "
            f"{r.get('sigma_coverage_on_target', float('nan')):6.2f} {r['fps_trajectory']:9.0f} "
            f"{r['fps_end_to_end']:8.1f}"
        )

    for name, entry in result.items():
        lines.append(row(name, entry["overall"]))
    p = PAPER_OURS
    lines.append(
        f"{'paper Table I, Ours (MMAUD)':38s} {p['D_x_m']:6.2f} {p['D_y_m']:6.2f} {p['D_z_m']:6.2f} "
        f"{p['e3d']:6.2f} {'':>6s} {'':>7s} {p['accuracy']:5.2f} {'':>6s} {'':>6s} {p['fps']:9.1f}"
    )
    for name, entry in list(result.items())[:1] + list(result.items())[-1:]:
        lines.append("")
        lines.append(f"per drone type ({name}):")
        for slug, r in entry["per_type"].items():
            lines.append(row(f"  {slug}", r))
        lines.append("per difficulty:")
        for diff, r in entry["per_difficulty"].items():
            lines.append(row(f"  {diff}", r))
    lines += ["", *sequence_summary(result)]
    lines.append(
        "errors in metres (MSE: the paper's e_3D formula, mean squared norm, m²); Acc: share of "
        "30-frame pieces whose crop vote names the true type (the crop classifier, every row); "
        "1σ cov: share of per-axis errors within the reported sigma_X/Y/Z (0.68 if calibrated); "
        "on-tgt: the same over frames whose fused box is on the drone (not on a bird or cloud); "
        "FPS traj: spline + refinement only; e2e: with the experts and the classifier"
    )
    return "\n".join(lines)
