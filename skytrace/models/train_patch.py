"""Train the ``patch`` crop classifier (``skytrace train classifier``) and export it to ONNX.

Data: a folder in the Halmstad layout (``clips.csv``, ``labels/<clip>_LABELS.csv``,
``videos/<clip>.mp4``). From every ``stride_frames``-th frame it takes a crop around each
hand-drawn box (its category from the label; its drone type from ``clips.csv`` when the
clip holds one type only) and two kinds of "clutter": random patches of object size
away from every labelled box, and what the sky-contrast expert finds away from them
(cloud edges and the like: the false boxes the labeller actually meets). With
``mine_expert_boxes`` the labeller's experts also run over each clip, and their boxes are
cropped too: on a labelled object with its class, the fused box away from every object as
clutter, so the network learns from boxes cut the way it meets them. Each crop is a stack
of the same window in the frames ``frame_lags_s`` before the current one. Clips, never
frames, are split into training and validation, stratified by category, so a clip's
near-identical frames never sit on both sides.

Torch is needed here only (``pip install 'skytrace[train]'``); the export runs through
OpenCV's dnn module at label time. Seeded: the same data, seed and thread count give the
same weights.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
import warnings
from collections import Counter
from collections.abc import Callable, Collection
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from skytrace.eval.synth.scene import AIRCRAFT
from skytrace.geometry.boxes import iou_matrix
from skytrace.labelling.classify import CATEGORIES
from skytrace.models.patch import META, STATE, WEIGHTS, crop_stack, standardise
from skytrace.types import (
    AT_LEAST_ONE,
    NON_NEGATIVE,
    Detections,
    Frame,
    FusedBox,
    SkytraceError,
    check_fields,
)

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    size: int = 40  # patch side fed to the network, pixels
    context: float = 2.0  # patch side / the box's longer side, at label time
    # Training crops take a random context in [context / jitter, context * jitter]: hand-drawn
    # boxes are looser than the experts' boxes the classifier sees when labelling, and other
    # detectors draw boxes tighter or looser still.
    context_jitter: float = 1.6
    # ... and a centre shifted by up to this fraction of the box's side: the experts' boxes sit
    # off the object's centre by a few pixels, the hand-drawn ones do not.
    center_jitter: float = 0.1
    # The frames the network sees, in seconds before the current one, oldest first (a bird
    # beats its wings a few times a second; a drone's outline holds still).
    frame_lags_s: tuple[float, ...] = (0.24, 0.12, 0.0)
    stride_frames: int = 3  # every 3rd labelled frame (neighbours are near-duplicates)
    hard_negatives_every: int = 6  # sky-contrast false boxes from every 6th frame
    # Run the labeller's experts over each clip and crop their boxes too: the classifier then
    # learns from boxes cut the way it will meet them (off-centre, a part of a helicopter, a
    # cloud edge that fusion kept), not only from hand-drawn ones.
    mine_expert_boxes: bool = True
    epochs: int = 14
    batch_size: int = 128
    learning_rate: float = 2e-3
    type_loss_weight: float = 0.5
    invert_probability: float = 0.3  # grey-level inversion, for thermal footage
    # Patches shrunk by 1.5-3x and enlarged back: footage with fewer pixels on the target
    # than the training clips (thermal cameras at 320x256, wide lenses, distant drones).
    lowres_probability: float = 0.3
    val_fraction: float = 0.2  # of the clips of each category
    seed: int = 0
    # Networks trained from seeds seed, seed + 1, ... on the same clips and split, their
    # logits averaged in the exported model: one retrain's clip-level accuracy swings by
    # 0.05-0.1 with its seed alone, and an average of several swings less.
    members: int = 1
    # A model folder (``patch_classifier.pt`` and ``.json``) whose weights each member starts
    # from instead of random ones: fine-tuning the shipped network on your own clips, with
    # fewer epochs and a lower learning rate than a training from scratch.
    init_from: str | None = None
    max_clips: int | None = None  # for quick runs and tests
    # Rendered clips per catalog type (skytrace/eval/synth): drones of every type, at ranges
    # and sizes the real clips lack, over clouds and skylines that make hard clutter.
    renders_per_type: int = 3
    render_birds: int = 4  # up to this many flapping birds per render (crops of class bird)
    # ... in the first this many renders of each drone type only: more renders of a type add
    # drones, not rendered birds (which would outnumber the real birds' crops), and aircraft
    # renders fly alone.
    bird_renders_per_type: int = 3
    render_types: tuple[str, ...] = (
        "dji-f450",
        "hubsan-h107d",
        "dji-phantom-4",
        "dji-mavic-2",
        "dji-mavic-3",
        "dji-avata",
        "dji-m300",
    )
    # Rendered clips of each other aircraft (skytrace/eval/synth: a fixed-wing airplane, a
    # helicopter), every one a new airframe at 6-90 px: the real clips' airplanes and
    # helicopters are a few dozen airframes, and a distant one seen head on looks much like
    # a drone.
    render_aircraft: int = 0

    def __post_init__(self) -> None:
        check_fields(self, members=AT_LEAST_ONE, epochs=AT_LEAST_ONE, learning_rate=NON_NEGATIVE)


@dataclass(frozen=True)
class CropSet:
    """(N, K, S, S) uint8 crop stacks (K = len(frame_lags_s)) with their category index,
    drone-type index (-1: unknown) and clip."""

    crops: np.ndarray
    category: np.ndarray
    drone_type: np.ndarray
    clip: np.ndarray

    def __len__(self) -> int:
        return len(self.crops)

    def subset(self, mask: np.ndarray) -> CropSet:
        return CropSet(
            self.crops[mask], self.category[mask], self.drone_type[mask], self.clip[mask]
        )


def halmstad_types() -> dict[str, str]:
    from skytrace.eval.halmstad import HALMSTAD_TYPES

    return HALMSTAD_TYPES


def _labels(path: Path) -> dict[int, list[tuple[str, np.ndarray]]]:
    out: dict[int, list[tuple[str, np.ndarray]]] = {}
    with path.open() as fh:
        for row in csv.DictReader(fh):
            if not row.get("x"):
                continue
            x, y, w, h = (float(row[k]) for k in ("x", "y", "width", "height"))
            out.setdefault(int(row["frame"]), []).append(
                (row["label"].lower(), np.array([x, y, x + w, y + h]))
            )
    return out


class _Crops:
    """What a crop builder has collected: one row per crop."""

    def __init__(self) -> None:
        self.crops: list[np.ndarray] = []
        self.cats: list[int] = []
        self.types: list[int] = []
        self.names: list[str] = []

    def add(self, crop: np.ndarray, label: str, type_index: int, clip: str) -> None:
        self.crops.append(crop)
        self.cats.append(CATEGORIES.index(label))
        self.types.append(type_index if label == "drone" else -1)
        self.names.append(clip)

    def crop_set(self, cfg: TrainConfig) -> CropSet:
        k, size = len(cfg.frame_lags_s), cfg.size
        return CropSet(
            np.stack(self.crops) if self.crops else np.zeros((0, k, size, size), np.uint8),
            np.array(self.cats, dtype=np.int64),
            np.array(self.types, dtype=np.int64),
            np.array(self.names, dtype=object),
        )


def build_crops(
    root: Path,
    cfg: TrainConfig,
    drone_types: tuple[str, ...],
    progress: Progress | None = None,
    only: Collection[str] | None = None,
) -> CropSet:
    """Crops of every clip in ``root`` (see the module docstring), or of the clips named
    in ``only``."""
    from skytrace.eval.halmstad import read_clips, single_type

    rng = np.random.default_rng(cfg.seed)
    clips = read_clips(root)[: cfg.max_clips]
    if only is not None:
        clips = [c for c in clips if c["clip"] in only]
    out = _Crops()
    for n, meta in enumerate(clips):
        if progress:
            progress(meta["clip"], n, len(clips))
        slug = single_type(meta)
        _clip_crops(
            root / "videos" / f"{meta['clip']}.mp4",
            _labels(root / "labels" / f"{meta['clip']}_LABELS.csv"),
            drone_types.index(slug) if slug in drone_types else -1,
            meta["clip"],
            cfg,
            rng,
            out,
        )
    if not out.crops:
        raise SkytraceError(f"{root}: no labelled boxes found")
    return out.crop_set(cfg)


def _clip_crops(
    video: Path,
    labels: dict[int, list[tuple[str, np.ndarray]]],
    type_index: int,
    clip: str,
    cfg: TrainConfig,
    rng: np.random.Generator,
    out: _Crops,
) -> None:
    """One clip's crops into ``out``: its labelled objects, clutter, the experts' boxes."""
    from skytrace.experts import DEFAULT_EXPERTS
    from skytrace.experts.base import NoConsensus, build_experts
    from skytrace.experts.sky_contrast import SkyContrastExpert
    from skytrace.io.video import iter_frames
    from skytrace.labelling.classify import FrameHistory
    from skytrace.labelling.fusion import FusionConfig
    from skytrace.labelling.track2d import detect_and_fuse

    sky = SkyContrastExpert()
    history = FrameHistory(cfg.frame_lags_s)
    record: list[Detections] = []

    def take(frame: Frame, fused: FusedBox | None) -> None:
        history.push(frame)
        raw = record.pop() if record else None
        objects = [(lab, b) for lab, b in labels.get(frame.index, []) if lab in CATEGORIES]
        if frame.index % cfg.stride_frames or not objects:
            return
        stack = history.frames()
        boxes = np.array([b for _, b in objects])
        for label, box in objects:
            out.add(_object_crop(stack, box, cfg, rng), label, type_index, clip)
        negatives: list[np.ndarray | None] = [_random_box(frame.image.shape, boxes, rng)]
        if frame.index % cfg.hard_negatives_every == 0:
            found = next(iter(sky.detect([frame], NoConsensus())))
            negatives += list(found.xyxy_px[_away(found.xyxy_px, boxes)])
        for negative in negatives:
            if negative is not None:
                out.add(crop_stack(stack, negative, cfg.size, cfg.context), "clutter", -1, clip)
        if fused is not None and raw is not None:
            for box, label in _expert_boxes(raw, fused, objects):
                crop = crop_stack(stack, box, cfg.size, cfg.context)
                out.add(crop, label, type_index, clip)

    if cfg.mine_expert_boxes:
        experts = build_experts(DEFAULT_EXPERTS, {})
        detect_and_fuse(
            iter_frames(video, "gray"), experts, FusionConfig(), record=record, on_fused=take
        )
    else:
        for frame in iter_frames(video, "gray"):
            take(frame, None)


def _expert_boxes(
    raw: Detections, fused: FusedBox, objects: list[tuple[str, np.ndarray]]
) -> list[tuple[np.ndarray, str]]:
    """The labeller's own boxes of one frame with the class they would teach: each expert's
    box and the fused box on a labelled object (IoU >= 0.2) take its label, near-copies
    (IoU > 0.9) once; a fused box away from every object is clutter."""
    boxes = np.array([b for _, b in objects])
    parts = [raw.xyxy_px, fused.xyxy_px[None]] if fused.found else [raw.xyxy_px]
    candidates = np.concatenate(parts).astype(np.float64).reshape(-1, 4)
    iou = iou_matrix(candidates, boxes)
    away = _away(candidates, boxes)
    out: list[tuple[np.ndarray, str]] = []
    for k, box in enumerate(candidates):
        if iou[k].max() >= 0.2:
            label = objects[int(np.argmax(iou[k]))][0]
        elif k == len(candidates) - 1 and fused.found and away[k]:
            label = "clutter"
        else:
            continue
        taken = np.array([b for b, _ in out]).reshape(-1, 4)
        if len(taken) and iou_matrix(box[None], taken).max() > 0.9:
            continue
        out.append((box, label))
    return out


def _away(boxes: np.ndarray, objects: np.ndarray) -> np.ndarray:
    """(N,) bool: which of ``boxes`` (N, 4) touch no object's grown box (its context)."""
    candidates = np.asarray(boxes, np.float64).reshape(-1, 4)
    return np.asarray(iou_matrix(candidates, _grown(objects)).max(axis=1) == 0)


def render_crops(
    cfg: TrainConfig, drone_types: tuple[str, ...], work: Path, progress: Progress | None = None
) -> CropSet:
    """Crops from rendered clips: the drone (truth box, its type) and sky-contrast clutter."""
    from skytrace.eval.synth import SceneConfig, render
    from skytrace.eval.synth.sky import Distractors
    from skytrace.experts.base import NoConsensus
    from skytrace.experts.sky_contrast import SkyContrastExpert
    from skytrace.io.video import iter_frames
    from skytrace.labelling.classify import FrameHistory

    rng = np.random.default_rng([cfg.seed, 7])
    sky = SkyContrastExpert()
    out = _Crops()
    jobs = [(slug, k) for slug in cfg.render_types for k in range(cfg.renders_per_type)]
    jobs += [(kind, k) for kind in AIRCRAFT for k in range(cfg.render_aircraft)]
    for n, (slug, k) in enumerate(jobs):
        name = f"render_{slug}_{k}"
        if progress:
            progress(name, n, len(jobs))
        common: dict[str, Any] = dict(
            seed=int(rng.integers(1 << 30)),
            duration_s=4.0,
            width_px=640,
            height_px=360,
            hfov_deg=float(rng.uniform(40, 80)),
            pitch_deg=float(rng.uniform(0, 30)),
            clouds=float(rng.uniform(0, 0.9)),
            horizon=bool(rng.random() < 0.5),
            birds=int(rng.integers(0, cfg.render_birds + 1)),
            bird_size_px=(2.5, 24.0),
            insects=int(rng.random() < 0.3),
        )
        if slug in AIRCRAFT or k >= cfg.bird_renders_per_type:
            common["birds"] = 0
        if slug in AIRCRAFT:
            scene = SceneConfig(**common, **_aircraft_flight(slug, common["hfov_deg"], rng))
        else:
            scene = SceneConfig(
                **common,
                drone=slug,
                min_range_m=float(rng.uniform(3, 10)),
                max_range_m=float(rng.uniform(15, 60)),
            )
        category = scene.aircraft or "drone"
        truth = render(work / f"{name}.mp4", scene)
        # The renderer's distractors, rebuilt from the scene's seed: where each bird and
        # insect is drawn (birds that beat their wings: what the frame stack is for).
        distractors = Distractors(scene, np.random.default_rng([scene.seed, 2]))
        t_index = drone_types.index(slug) if slug in drone_types else -1
        history = FrameHistory(cfg.frame_lags_s)
        for frame in iter_frames(work / f"{name}.mp4", "gray"):
            history.push(frame)
            box = truth.box_xyxy_px[frame.index] if frame.index < len(truth.visible) else None
            if frame.index % cfg.stride_frames or box is None or not np.all(np.isfinite(box)):
                continue
            stack = history.frames()
            out.add(_object_crop(stack, box, cfg, rng), category, t_index, name)
            others = distractors.boxes(float(truth.t_s[frame.index]))
            for label, where in (("bird", others["bird"]), ("clutter", others["insect"])):
                for other in where[_away(where, box[None])]:
                    out.add(_object_crop(stack, other, cfg, rng), label, -1, name)
            if frame.index % cfg.hard_negatives_every == 0:
                # Sky-contrast boxes away from the drone and from every bird and insect (a
                # bird's blob cropped as clutter would teach the opposite of its own crop).
                objects = np.concatenate([box[None], others["bird"], others["insect"]])
                found = next(iter(sky.detect([frame], NoConsensus())))
                for negative in found.xyxy_px[_away(found.xyxy_px, objects)]:
                    crop = crop_stack(stack, negative, cfg.size, cfg.context)
                    out.add(crop, "clutter", -1, name)
    return out.crop_set(cfg)


def _aircraft_flight(kind: str, hfov_deg: float, rng: np.random.Generator) -> dict[str, Any]:
    """Scene settings of a rendered airplane or helicopter: its size (wingspan 8-35 m, rotor
    8-15 m), ranges at which it spans 6-90 px of a 640 px frame, and a speed that carries it
    across 5-30 % of the view in the clip's 4 s (a helicopter half as fast, and it hovers)."""
    span = float(rng.uniform(8, 35) if kind == "airplane" else rng.uniform(8, 15))
    fx = 320.0 / math.tan(math.radians(hfov_deg) / 2)
    near, far = span * fx / 90.0, span * fx / 6.0
    middle = math.sqrt(near * far)
    speed = middle * math.radians(hfov_deg) * float(rng.uniform(0.05, 0.3)) / 4.0
    return {
        "aircraft": kind,
        "aircraft_span_m": span,
        "min_range_m": near,
        "max_range_m": far,
        "max_speed_mps": speed if kind == "airplane" else speed / 2,
    }


def concat(parts: list[CropSet]) -> CropSet:
    return CropSet(
        np.concatenate([p.crops for p in parts]),
        np.concatenate([p.category for p in parts]),
        np.concatenate([p.drone_type for p in parts]),
        np.concatenate([p.clip for p in parts]),
    )


def _object_crop(
    stack: list[np.ndarray], box: np.ndarray, cfg: TrainConfig, rng: np.random.Generator
) -> np.ndarray:
    """An object's training crop stack: random context and a centre shifted at random."""
    context = cfg.context * math.exp(rng.uniform(-1.0, 1.0) * math.log(cfg.context_jitter))
    side = float(np.max(box[2:] - box[:2]))
    shift = rng.uniform(-1.0, 1.0, 2) * cfg.center_jitter * side
    return crop_stack(stack, box + np.tile(shift, 2), cfg.size, context)


def _grown(boxes: np.ndarray) -> np.ndarray:
    """Boxes doubled around their centres: a negative must not touch an object's context."""
    c = (boxes[:, :2] + boxes[:, 2:]) / 2
    half = (boxes[:, 2:] - boxes[:, :2]).max(axis=1, keepdims=True)
    return np.concatenate([c - half, c + half], axis=1)


def _random_box(
    shape: tuple[int, ...], objects: np.ndarray, rng: np.random.Generator
) -> np.ndarray | None:
    """An object-sized box (6-60 px, log-uniform) that overlaps no grown object box."""
    h, w = shape[:2]
    for _ in range(10):
        side = math.exp(rng.uniform(math.log(6), math.log(60)))
        x, y = rng.uniform(0, w - side), rng.uniform(0, h - side)
        box = np.array([x, y, x + side, y + side])
        if _away(box[None], objects)[0]:
            return box
    return None


def split_by_clip(data: CropSet, val_fraction: float, seed: int) -> np.ndarray:
    """Boolean mask of validation crops: ``val_fraction`` of each category's clips.

    Rendered airplanes and helicopters are split after, and apart from, the clips of their
    category, so adding them leaves the split of every other clip as it was (weights trained
    before them keep their validation clips).
    """
    rng = np.random.default_rng(seed)
    rendered_aircraft = tuple(f"render_{a}_" for a in AIRCRAFT)
    clip_group: dict[str, int] = {}
    for clip, cat in zip(data.clip, data.category, strict=True):
        if cat != CATEGORIES.index("clutter"):
            aircraft = str(clip).startswith(rendered_aircraft)
            clip_group.setdefault(str(clip), int(cat) + (len(CATEGORIES) if aircraft else 0))
    val: set[str] = set()
    for group in sorted(set(clip_group.values())):
        members = sorted(c for c, k in clip_group.items() if k == group)
        take = int(round(val_fraction * len(members)))
        if len(members) > 1:
            take = min(max(take, 1), len(members) - 1)
        else:
            take = 0
        val.update(rng.choice(members, size=take, replace=False).tolist())
    return np.array([str(c) in val for c in data.clip])


def validation_mask(data: CropSet, cfg: TrainConfig) -> np.ndarray:
    """Boolean mask of validation crops. From scratch: :func:`split_by_clip`. Fine-tuning
    (``cfg.init_from``): the clips the starting weights were validated on, so that no clip
    either network learnt from is scored; clips those weights never met (new renders, your
    own clips) are split afresh."""
    if cfg.init_from is None:
        return split_by_clip(data, cfg.val_fraction, cfg.seed)
    clip = data.clip.astype(str)
    held, seen = weights_split(Path(cfg.init_from), data)
    mask = np.isin(clip, sorted(held))
    new = ~np.isin(clip, sorted(seen))
    if new.any():
        mask[new] = split_by_clip(data.subset(new), cfg.val_fraction, cfg.seed)
    return mask


def real_clips(data: CropSet) -> dict[str, int]:
    """``data``'s real (not rendered) clips and each one's category index, from its first
    crop that is not clutter: what a split by clip is drawn over."""
    real: dict[str, int] = {}
    for c, k in zip(data.clip.astype(str), data.category, strict=True):
        if not c.startswith("render_") and k != CATEGORIES.index("clutter"):
            real.setdefault(c, int(k))
    return real


def weights_split(folder: Path, data: CropSet) -> tuple[set[str], set[str]]:
    """The validation clips of the weights in ``folder`` and every clip they were trained or
    validated on (see :func:`recorded_split`), over ``data``'s real clips."""
    real = real_clips(data)
    meta = json.loads((folder / META).read_text())
    return recorded_split(meta, list(real), list(real.values()))


def recorded_split(
    meta: dict[str, Any], clips: list[str], categories: list[int]
) -> tuple[set[str], set[str]]:
    """The validation clips of the weights whose metadata is ``meta``, and all their clips:
    as the metadata records them, or, for weights from before it did, rebuilt by their
    training config's split (:func:`held_out_clips`) over these real clips (names and
    category indices) and their renders."""
    if "validation_clips" in meta:
        held = set(meta["validation_clips"])
        return held, held | set(meta["training_clips"])
    return held_out_clips(config_of(meta), clips, categories)


def config_of(meta: dict[str, Any]) -> TrainConfig:
    """The :class:`TrainConfig` a model folder's metadata records (lists as tuples; keys of
    other skytrace versions left out)."""
    known = TrainConfig.__dataclass_fields__
    config = {k: v for k, v in meta["config"].items() if k in known}
    for name in ("render_types", "frame_lags_s"):
        if name in config:
            config[name] = tuple(config[name])
    return TrainConfig(**config)


def held_out_clips(
    cfg: TrainConfig, clips: list[str], categories: list[int]
) -> tuple[set[str], set[str]]:
    """The clips a training with ``cfg`` on these real clips (names and category indices)
    and its renders holds out for validation, and all of them."""
    renders = [
        (f"render_{s}_{k}", "drone") for s in cfg.render_types for k in range(cfg.renders_per_type)
    ]
    renders += [(f"render_{a}_{k}", a) for a in AIRCRAFT for k in range(cfg.render_aircraft)]
    names = [*clips, *(n for n, _ in renders)]
    cats = [*categories, *(CATEGORIES.index(c) for _, c in renders)]
    one_each = CropSet(
        np.zeros((len(names), 1, 1, 1), np.uint8),
        np.array(cats),
        np.full(len(names), -1),
        np.array(names, dtype=object),
    )
    held = one_each.clip[split_by_clip(one_each, cfg.val_fraction, cfg.seed)]
    return {str(c) for c in held}, set(names)


def build_network(n_categories: int, n_types: int, n_frames: int = 1, members: int = 1) -> Any:
    """The CNN on (N, n_frames, S, S) stacks: category logits, then drone-type logits; with
    ``members`` > 1, that many of them whose logits are averaged (the softmax of the mean
    logit is the normalised geometric mean of the members' probabilities)."""
    import torch.nn as nn

    if members > 1:

        class Ensemble(nn.Module):
            def __init__(self, nets: list[Any]) -> None:
                super().__init__()
                self.members = nn.ModuleList(nets)

            def forward(self, x: Any) -> Any:
                # A sum over a divisor, not stack-and-mean: OpenCV 4.x's dnn (4.14 measured)
                # reads the exported mean over the stacked axis as one over the batch too,
                # and answered one row for a batch of 20.
                total = self.members[0](x)
                for m in self.members[1:]:
                    total = total + m(x)
                return total / len(self.members)

        return Ensemble([build_network(n_categories, n_types, n_frames) for _ in range(members)])

    def block(i: int, o: int, pool: bool) -> list[Any]:
        layers: list[Any] = [nn.Conv2d(i, o, 3, padding=1), nn.BatchNorm2d(o), nn.ReLU()]
        return layers + ([nn.MaxPool2d(2)] if pool else [])

    return nn.Sequential(
        *block(n_frames, 16, True),
        *block(16, 32, True),
        *block(32, 64, True),
        *block(64, 96, False),
        nn.AdaptiveAvgPool2d(1),
        nn.Flatten(),
        nn.Dropout(0.2),
        nn.Linear(96, n_categories + n_types),
    )


@dataclass(frozen=True)
class TrainReport:
    crops: dict[str, int]
    train_clips: int
    val_clips: int
    best_epoch: int  # of the first member
    val_balanced_accuracy: float  # per crop, mean of per-category recall (of the export)
    val_confusion: list[list[int]]  # rows truth, columns prediction, CATEGORIES order
    seconds: float
    # Per member (seeds seed, seed + 1, ...): its best epoch and its own balanced accuracy.
    member_epochs: list[int] = field(default_factory=list)
    member_accuracy: list[float] = field(default_factory=list)


def balanced_accuracy(truth: np.ndarray, pred: np.ndarray, n_cat: int) -> tuple[float, np.ndarray]:
    """Mean per-category recall over the categories present, and the confusion matrix."""
    confusion = np.zeros((n_cat, n_cat), np.int64)
    np.add.at(confusion, (truth, pred), 1)
    present = confusion.sum(1) > 0
    return float(np.mean(np.diag(confusion)[present] / confusion.sum(1)[present])), confusion


def train(
    data: CropSet,
    drone_types: tuple[str, ...],
    cfg: TrainConfig,
    out: Path,
    progress: Progress | None = None,
) -> TrainReport:
    """Train ``cfg.members`` networks on ``data`` (one split), each kept at the epoch with
    its best validation balanced accuracy, and export them (averaged when several)."""
    try:
        import torch
    except ImportError:
        raise SkytraceError("training needs torch: pip install 'skytrace[train]'") from None
    t0 = time.perf_counter()
    start = _initial_state(cfg, drone_types)  # first: it says what is wrong with init_from
    val = validation_mask(data, cfg)
    tr, va = data.subset(~val), data.subset(val)
    if not len(va):  # too few clips to hold any out: validate on the training clips
        va = tr
    n_cat, n_type = len(CATEGORIES), len(drone_types)
    # Standardised once for all members (N x K x S x S floats: hundreds of MB on the full set).
    train_xy = (
        torch.from_numpy(standardise(tr.crops)),
        torch.from_numpy(tr.category.astype(np.int64)),
        torch.from_numpy(tr.drone_type.astype(np.int64)),
    )
    x_va = torch.from_numpy(standardise(va.crops))
    states, epochs, accuracy = [], [], []
    for member in range(cfg.members):

        def member_progress(what: str, done: int, total: int, m: int = member) -> None:
            if progress:
                label = f"member {m + 1}/{cfg.members}, {what}" if cfg.members > 1 else what
                progress(label, m * cfg.epochs + done, cfg.members * cfg.epochs)

        state, epoch, bal = _train_member(
            tr, train_xy, x_va, va, n_type, cfg, cfg.seed + member, member_progress, start
        )
        states.append(state)
        epochs.append(epoch)
        accuracy.append(bal)
    net = build_network(n_cat, n_type, len(cfg.frame_lags_s), cfg.members)
    if cfg.members > 1:
        for m, state in zip(net.members, states, strict=True):
            m.load_state_dict(state)
    else:
        net.load_state_dict(states[0])
    net.eval()
    with torch.no_grad():
        pred = net(x_va)[:, :n_cat].argmax(1).numpy()
    bal, confusion = balanced_accuracy(va.category, pred, n_cat)
    clips = (sorted({str(c) for c in tr.clip}), sorted({str(c) for c in va.clip}))
    export(net, drone_types, cfg, out, clips)
    report = TrainReport(
        crops={c: int((data.category == i).sum()) for i, c in enumerate(CATEGORIES)},
        train_clips=len(set(tr.clip)),
        val_clips=len(set(va.clip)) if va is not tr else 0,
        best_epoch=epochs[0],
        val_balanced_accuracy=bal,
        val_confusion=confusion.tolist(),
        seconds=time.perf_counter() - t0,
        member_epochs=epochs,
        member_accuracy=accuracy,
    )
    meta = json.loads((out / META).read_text())
    meta["training"] = asdict(report)
    (out / META).write_text(json.dumps(meta, indent=2))
    return report


def _train_member(
    tr: CropSet,
    train_xy: tuple[Any, Any, Any],
    x_va: Any,
    va: CropSet,
    n_type: int,
    cfg: TrainConfig,
    seed: int,
    progress: Progress,
    start: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], int, float]:
    """One network from ``seed`` (its weights from ``start`` if given, else random), trained
    on ``tr`` as the tensors ``train_xy`` (standardised crops, categories, drone types): its
    state at its best epoch (1-based) and that accuracy."""
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    n_cat = len(CATEGORIES)
    net = build_network(n_cat, n_type, len(cfg.frame_lags_s))
    if start is not None:
        net.load_state_dict(start)
    counts = np.bincount(tr.category, minlength=n_cat).astype(np.float64)
    weight = torch.tensor(counts.sum() / np.maximum(counts, 1) / n_cat, dtype=torch.float32)
    cat_loss = torch.nn.CrossEntropyLoss(weight=weight)
    type_loss = torch.nn.CrossEntropyLoss(ignore_index=-1)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.learning_rate)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.epochs, 1))
    x_tr, y_tr, t_tr = train_xy
    best: tuple[float, int, dict[str, Any]] | None = None
    for epoch in range(cfg.epochs):
        net.train()
        order = torch.from_numpy(rng.permutation(len(tr)))
        for i in range(0, len(order), cfg.batch_size):
            idx = order[i : i + cfg.batch_size]
            xb = x_tr[idx]
            flip = torch.from_numpy(rng.random(len(idx)) < 0.5)
            xb = torch.where(flip[:, None, None, None], xb.flip(-1), xb)
            # Thermal footage shows warm objects bright on a dark sky, visible footage dark on
            # a bright one: inverting some patches teaches the shape, not the polarity.
            invert = torch.from_numpy(rng.random(len(idx)) < cfg.invert_probability)
            xb = torch.where(invert[:, None, None, None], -xb, xb)
            xb = _lower_resolution(xb, rng, cfg.lowres_probability)
            xb = xb + 0.05 * torch.randn_like(xb)
            logits = net(xb)
            loss = cat_loss(logits[:, :n_cat], y_tr[idx])
            if n_type and (t_tr[idx] >= 0).any():
                loss = loss + cfg.type_loss_weight * type_loss(logits[:, n_cat:], t_tr[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        sched.step()
        net.eval()
        with torch.no_grad():
            pred = net(x_va)[:, :n_cat].argmax(1).numpy()
        bal, _ = balanced_accuracy(va.category, pred, n_cat)
        log.info("seed %d, epoch %d: validation balanced accuracy %.3f", seed, epoch, bal)
        progress(f"epoch {epoch + 1}: val {bal:.3f}", epoch + 1, cfg.epochs)
        if best is None or bal > best[0]:
            best = (bal, epoch, {k: v.clone() for k, v in net.state_dict().items()})
    assert best is not None
    return best[2], best[1] + 1, best[0]


def _initial_state(cfg: TrainConfig, drone_types: tuple[str, ...]) -> dict[str, Any] | None:
    """The torch state of ``cfg.init_from`` (None without one), checked to fit this
    training: one network with the same categories, drone types and input."""
    if cfg.init_from is None:
        return None
    import torch

    folder = Path(cfg.init_from)
    if not (folder / STATE).exists() or not (folder / META).exists():
        raise SkytraceError(f"--init {folder}: needs {STATE} and {META} (a trained model folder)")
    meta = json.loads((folder / META).read_text())
    mine = {
        "categories": list(CATEGORIES),
        "drone_types": list(drone_types),
        "size": cfg.size,
        "frame_lags_s": list(cfg.frame_lags_s),
        "members": 1,
    }
    theirs = {k: meta.get(k, 1 if k == "members" else None) for k in mine}
    for key, value in mine.items():
        if theirs[key] != value:
            raise SkytraceError(
                f"--init {folder}: its {key} {theirs[key]} are not this training's {value}"
            )
    state: dict[str, Any] = torch.load(folder / STATE)
    return state


def _lower_resolution(xb: Any, rng: np.random.Generator, probability: float) -> Any:
    """Some patches of a (N, C, S, S) batch resampled to 1/1.5-1/3 of S and back: the
    same object seen with fewer pixels (one factor per batch, drawn in that range)."""
    import torch
    import torch.nn.functional as F

    if probability <= 0:
        return xb  # no draw either: training with 0 repeats the run without this step
    chosen = torch.from_numpy(rng.random(len(xb)) < probability)
    side = xb.shape[-1]
    small = max(4, round(side / rng.uniform(1.5, 3.0)))
    low = F.interpolate(F.interpolate(xb, size=small, mode="area"), size=side, mode="bilinear")
    return torch.where(chosen[:, None, None, None], low, xb)


def export(
    net: Any,
    drone_types: tuple[str, ...],
    cfg: TrainConfig,
    out: Path,
    clips: tuple[list[str], list[str]] = ([], []),
) -> None:
    """Write ``patch_classifier.onnx``, its torch state and its metadata into ``out``;
    ``clips``: the names of the training and the validation clips, recorded."""
    import torch

    out.mkdir(parents=True, exist_ok=True)
    dummy = torch.zeros(2, len(cfg.frame_lags_s), cfg.size, cfg.size)
    with warnings.catch_warnings():
        # torch warns that the TorchScript exporter is legacy; it is the one whose graphs
        # OpenCV's dnn module reads, and it needs no onnxscript.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            net,
            (dummy,),
            str(out / WEIGHTS),
            input_names=["crops"],
            output_names=["logits"],
            dynamic_axes={"crops": {0: "n"}, "logits": {0: "n"}},
            opset_version=17,
            dynamo=False,
        )
    torch.save(net.state_dict(), out / STATE)
    meta = {
        "categories": list(CATEGORIES),
        "drone_types": list(drone_types),
        "size": cfg.size,
        "context": cfg.context,
        "frame_lags_s": list(cfg.frame_lags_s),
        "members": cfg.members,  # networks whose logits the model averages
        "input": "grey patches of the same window in the frames frame_lags_s before the"
        " current one, standardised over the stack: (x - mean) / (std + 2)",
        "config": asdict(cfg),
        "training_clips": clips[0],
        "validation_clips": clips[1],
    }
    (out / META).write_text(json.dumps(meta, indent=2))


def clip_votes(
    root: Path, classifier: Any, every: int = 15
) -> list[tuple[str, str, str | None, list[Any]]]:
    """Per clip of ``root``: (clip, true category, true type, crop predictions) from crops
    of the hand-drawn boxes every ``every`` frames (the classifier alone), in time order."""
    from skytrace.eval.halmstad import read_clips, single_type
    from skytrace.io.video import iter_frames
    from skytrace.labelling.classify import CropPrediction, FrameHistory, frame_lags

    out = []
    for meta in read_clips(root):
        labels = _labels(root / "labels" / f"{meta['clip']}_LABELS.csv")
        crops, times = [], []
        history = FrameHistory(frame_lags(classifier))
        for frame in iter_frames(root / "videos" / f"{meta['clip']}.mp4", "gray"):
            history.push(frame)
            if frame.index % every == 0 and frame.index in labels:
                for _, box in labels[frame.index]:
                    crops.append(history.crop(classifier, box))
                    times.append((frame.index, frame.t_s))
        cat_p, type_p = classifier.predict(np.stack(crops) if crops else np.zeros((0, 1, 1)))
        preds = [CropPrediction(i, t, cat_p[k], type_p[k]) for k, (i, t) in enumerate(times)]
        out.append((meta["clip"], meta["class"].lower(), single_type(meta), preds))
    return out


def summarise_counts(values: list[str]) -> str:
    return ", ".join(f"{k} {n}" for k, n in Counter(values).most_common())


def evaluate_clips(root: Path, classifier: Any, cfg: Any) -> dict[str, Any]:
    """Clip-level category and type accuracy of the classifier alone, on hand-drawn boxes.

    The vote is the labeller's (:func:`skytrace.labelling.classify.verdict` with ``cfg``).
    """
    from skytrace.labelling.classify import UNCERTAIN, verdict

    names = (*CATEGORIES, UNCERTAIN)
    confusion = {t: dict.fromkeys(names, 0) for t in CATEGORIES}
    rows = []
    type_hits = type_total = 0
    for clip, truth, kind, preds in clip_votes(root, classifier):
        v = verdict(preds, classifier.drone_types, cfg)
        confusion[truth][v.category.label] += 1
        cats = [p.category for p in preds]  # each crop alone, for the card's table
        drone_votes = [p.drone_type(classifier.drone_types) for p in preds if p.category == "drone"]
        voted_type = Counter(drone_votes).most_common(1)[0][0] if drone_votes else None
        if truth == "drone" and kind is not None and kind in classifier.drone_types:
            type_total += 1
            type_hits += int(voted_type == kind)
        rows.append(
            {
                "clip": clip,
                "truth": truth,
                "type": kind,
                "voted": v.category.label,
                "crops": summarise_counts(cats),
                "voted_type": voted_type,
            }
        )
    total = sum(sum(r.values()) for r in confusion.values())
    correct = sum(confusion[c][c] for c in CATEGORIES)
    negatives = [r for r in rows if r["truth"] != "drone"]
    return {
        "clips": rows,
        "confusion": confusion,
        "category_accuracy": correct / max(total, 1),
        "negatives_called_drone": sum(r["voted"] == "drone" for r in negatives),
        "negatives": len(negatives),
        "type_accuracy": type_hits / type_total if type_total else float("nan"),
        "typed_drone_clips": type_total,
    }


def write_model_card(
    out: Path,
    data_root: Path,
    report: TrainReport,
    dev: dict[str, Any] | None,
    dev_root: Path | None,
) -> Path:
    meta = json.loads((out / META).read_text())
    members, seed = int(meta["config"].get("members", 1)), int(meta["config"]["seed"])
    init = meta["config"].get("init_from")
    lines = [
        "# Model card: skytrace `patch` crop classifier",
        "",
        f"- Files: `{WEIGHTS}` (ONNX, run by OpenCV's dnn module) and `{META}`.",
        "- Task: a grey patch around a box -> category "
        f"({', '.join(meta['categories'])}) and drone type ({', '.join(meta['drone_types'])}).",
        f"- Input: {meta['size']}x{meta['size']} grey, {meta['context']}x the box's longer side"
        " (+4 px), the same window in the frames"
        f" {', '.join(f'{v:g}' for v in meta.get('frame_lags_s', [0.0]))} s before the current"
        " one (oldest first, one channel each), standardised over the stack.",
        "- Network: four 3x3 conv blocks (16/32/64/96 channels, batch norm, ReLU, max-pool),"
        " global average pooling, one linear layer for both heads"
        + (
            f"; {members} of them, trained from seeds {seed} to {seed + members - 1} on the"
            " same clips, their logits averaged."
            if members > 1
            else "."
        ),
        f"- Training data: `{data_root.name}` ({report.train_clips} training and"
        f" {report.val_clips} validation clips, split by clip). Crops:"
        f" {', '.join(f'{k} {v}' for k, v in report.crops.items())}. Clutter is random"
        " object-sized sky patches plus the sky-contrast expert's boxes away from every"
        " labelled object."
        + (
            " Besides the hand-drawn boxes, the labeller's own experts ran over every clip and"
            " their boxes on a labelled object were cropped with its class, the fused boxes"
            " away from every object as clutter."
            if meta["config"].get("mine_expert_boxes")
            else ""
        )
        + (
            f" Renders: {meta['config']['renders_per_type']} per type of"
            f" {', '.join(meta['config']['render_types'])} (the drone, its type), with up to"
            f" {meta['config'].get('render_birds', 0)} flapping birds (bird) and sometimes an"
            " insect near the lens (clutter)."
            if meta["config"].get("renders_per_type")
            else ""
        )
        + (
            f" Rendered aircraft: {meta['config']['render_aircraft']} clips each of an airplane"
            " and a helicopter, each a new airframe at 6-90 px (their classes)."
            if meta["config"].get("render_aircraft")
            else ""
        ),
        f"- Training: seed {seed}, {meta['config']['epochs']} epochs, best"
        f" epoch {', '.join(str(e) for e in report.member_epochs or [report.best_epoch])}"
        " by validation balanced accuracy"
        + (
            f" ({', '.join(f'{a:.3f}' for a in report.member_accuracy)} per crop; averaged"
            f" {report.val_balanced_accuracy:.3f})"
            if members > 1
            else f" ({report.val_balanced_accuracy:.3f} per crop)"
        )
        + f", {report.seconds:.0f} s on CPU."
        " Augmented: mirrored (half the patches), grey levels inverted"
        f" ({meta['config'].get('invert_probability', 0):g}), shrunk 1.5-3x and enlarged back"
        f" ({meta['config'].get('lowres_probability', 0):g}), noise; the clips are all"
        " visible-light, so inversion and shrinking stand in for thermal cameras.",
        "- Rebuild: `skytrace train classifier --data ../shared/data/halmstad-train"
        " --out skytrace/models/weights --report-on ../shared/data/halmstad"
        + (f" --members {members}" if members > 1 else "")
        + (f" --seed {seed}" if seed else "")
        + (
            f" --init {init} --epochs {meta['config']['epochs']}"
            f" --learning-rate {meta['config']['learning_rate']:g}"
            if init
            else ""
        )
        + "`"
        + (
            f", starting from the weights in `{init}` (fine-tuned; those weights' own card"
            " says how they were trained)."
            if init
            else "."
        ),
        "- Licence: the weights are derived from the Halmstad drone-detection dataset"
        " (Svanström, Alonso-Fernandez, Englund; CC0 1.0) and are released under the project's"
        " licence (Apache-2.0).",
        "- Drone types it was never shown are reported as `generic` (drone, type unknown).",
        "",
    ]
    if dev is not None and dev_root is not None:
        lines += [
            f"## Held-out clips: `{dev_root.name}` (never trained on)",
            "",
            "The classifier alone, on crops of the hand-drawn boxes every 15 frames, with the"
            " labeller's temporal vote (N = 5, rho = 0.9, each sample the mean of the crops"
            " within 1.25 s):",
            "",
            f"- Clip-level category accuracy: {dev['category_accuracy']:.3f}"
            f" ({len(dev['clips'])} clips).",
            f"- Negative clips (bird, airplane, helicopter) voted drone:"
            f" {dev['negatives_called_drone']} of {dev['negatives']}.",
            f"- Drone-type accuracy (majority of drone votes, single-type clips):"
            f" {dev['type_accuracy']:.3f} of {dev['typed_drone_clips']} clips.",
            "",
            "| truth \\ voted | " + " | ".join((*CATEGORIES, "uncertain")) + " |",
            "| --- |" + " --- |" * (len(CATEGORIES) + 1),
        ]
        for t, row in dev["confusion"].items():
            if sum(row.values()):
                lines.append(f"| {t} | " + " | ".join(str(v) for v in row.values()) + " |")
        lines += ["", "| clip | truth | voted | crops |", "| --- | --- | --- | --- |"]
        lines += [
            f"| {r['clip']} | {r['truth']} | {r['voted']} | {r['crops']} |" for r in dev["clips"]
        ]
    path = out / "MODEL_CARD.md"
    path.write_text("\n".join(lines) + "\n")
    return path
