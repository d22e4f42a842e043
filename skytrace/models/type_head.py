"""Refit the patch network's drone-type head alone (``skytrace train types``).

The network's last layer maps 96 pooled features to the category logits and then the
drone-type logits. Trained end to end, on halmstad-train's drones (three types) and three
renders of each catalog type, its type rows named the right type of 0.42-0.45 of the
on-target crops of rendered drones (``standard`` suite), and the no-type bench row paid for
it in metres: an M300 taken for a Phantom 4 is put 2.6 times too close. The features know
more than those rows use: a logistic regression on them, fitted on one bench seed's crops,
named 0.71-0.74 of the other seed's.

This refits the type rows alone, by class-balanced multinomial logistic regression on the
frozen features of drone crops: real ones from the clips the weights were trained on, and
new renders. Every other weight, and so every category output, is the start's: what the
labeller calls a drone, a bird or clutter does not change, only which drone. The weight
decay is chosen on rendered clips held out of the fit; the start's own validation clips are
scored before and after, never fitted.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from skytrace.labelling.classify import CATEGORIES
from skytrace.models.patch import META, standardise
from skytrace.models.train_patch import (
    CropSet,
    Progress,
    TrainConfig,
    _initial_state,
    balanced_accuracy,
    build_network,
    export,
    real_clips,
    recorded_split,
    split_by_clip,
)
from skytrace.types import SkytraceError

#: Weight decays tried (on the squared type weights); the one with the best balanced type
#: accuracy on the held-out rendered clips is kept.
WEIGHT_DECAYS = (1e-4, 1e-3, 1e-2)

RENDERED = "render_"


@dataclass(frozen=True)
class TypeRefitReport:
    """What a refit used and how it scored (balanced accuracy over types, per crop)."""

    crops: dict[str, int]  # drone crops per type in the fit
    fit_clips: int
    held_out_clips: int  # rendered clips held out to choose the weight decay
    start_validation_clips: int  # the start's validation clips with typed drone crops
    weight_decay: float
    decay_accuracy: dict[str, float]  # each weight decay's accuracy on the held-out renders
    renders_before: float  # the start's type rows on the held-out renders
    renders_after: float
    start_validation_before: float  # ... on the start's validation clips (never fitted)
    start_validation_after: float
    seconds: float


def pooled_features(net: Any, crops: np.ndarray, batch: int = 512) -> np.ndarray:
    """(N, F) float32: what the network's last layer sees (pooled, before dropout) for
    (N, K, S, S) uint8 crop stacks, in eval mode."""
    import torch

    body = torch.nn.Sequential(*list(net.children())[:-2])  # up to Flatten: no dropout, no head
    body.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(crops), batch):
            out.append(body(torch.from_numpy(standardise(crops[i : i + batch]))).numpy())
    return np.concatenate(out) if out else np.zeros((0, net[-1].in_features), np.float32)


def fit_type_rows(
    features: np.ndarray, types: np.ndarray, n_types: int, weight_decay: float
) -> tuple[np.ndarray, np.ndarray]:
    """(n_types, F) weights and (n_types,) biases of a multinomial logistic regression of
    ``types`` (N,) on ``features`` (N, F): cross-entropy with each type weighed by the inverse
    of its count, plus ``weight_decay`` times the squared weights. Convex, solved by L-BFGS
    from zero, so the same data give the same rows."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(features, np.float32))
    y = torch.from_numpy(np.asarray(types, np.int64))
    counts = np.bincount(types, minlength=n_types).astype(np.float64)
    present = counts > 0
    inverse = np.where(present, 1.0 / np.maximum(counts, 1), 0.0)
    weight = torch.tensor(inverse / inverse[present].sum() * present.sum(), dtype=torch.float32)
    w = torch.zeros(n_types, x.shape[1], dtype=torch.float32, requires_grad=True)
    b = torch.zeros(n_types, dtype=torch.float32, requires_grad=True)
    opt = torch.optim.LBFGS(
        [w, b], max_iter=500, tolerance_grad=1e-7, tolerance_change=1e-10, history_size=20
    )

    def loss() -> Any:
        opt.zero_grad()
        value = torch.nn.functional.cross_entropy(x @ w.T + b, y, weight=weight)
        value = value + weight_decay * (w**2).sum()
        value.backward()
        return value

    opt.step(loss)
    return w.detach().numpy(), b.detach().numpy()


def balanced_type_accuracy(logits: np.ndarray, types: np.ndarray) -> float:
    """Mean over the types present of the share of their crops whose largest logit is theirs
    (NaN without crops)."""
    if not len(types):
        return float("nan")
    return balanced_accuracy(types, np.argmax(logits, axis=1), logits.shape[1])[0]


def refit_types(
    data: CropSet,
    drone_types: tuple[str, ...],
    cfg: TrainConfig,
    out: Path,
    progress: Progress | None = None,
    weight_decays: Sequence[float] = WEIGHT_DECAYS,
    clips: Mapping[str, int] | None = None,
) -> TypeRefitReport:
    """The network of ``cfg.init_from`` with its drone-type rows refitted on ``data``'s typed
    drone crops (see the module docstring), exported into ``out`` with the start's
    metadata and a record of the refit.

    ``clips``: every real clip of the folder the start was trained on, with its
    category index, from which the start's split is rebuilt where its metadata does not
    list it (default: ``data``'s real clips, enough when they are all of that folder's).
    Rendered clips (names starting ``render_``) must be named apart from the start's own
    renders, as ``skytrace train types`` names them: a clip of the start's validation split
    is never fitted, whatever it holds."""
    if cfg.init_from is None:
        raise SkytraceError("refitting the type head needs the weights to start from (--init)")
    try:
        import torch
    except ImportError:
        raise SkytraceError("training needs torch: pip install 'skytrace[train]'") from None
    t0 = time.perf_counter()
    start = _initial_state(cfg, drone_types)
    assert start is not None
    n_cat, n_type = len(CATEGORIES), len(drone_types)
    net = build_network(n_cat, n_type, len(cfg.frame_lags_s))
    net.load_state_dict(start)
    net.eval()
    typed = (data.category == CATEGORIES.index("drone")) & (data.drone_type >= 0)
    if not typed.any():
        raise SkytraceError("no drone crops of a known type to refit the type head on")
    drones = data.subset(typed)
    clip = drones.clip.astype(str)
    rendered = np.char.startswith(clip, RENDERED)
    # The start's validation clips stay unseen; the other renders (made anew) are split by
    # clip, and those held out choose the weight decay.
    start_meta = json.loads((Path(cfg.init_from) / META).read_text())
    real = real_clips(data) if clips is None else clips
    start_held, start_seen = recorded_split(start_meta, list(real), list(real.values()))
    start_val = np.isin(clip, sorted(start_held))
    render_val = np.zeros(len(drones), bool)
    new_renders = rendered & ~start_val
    if new_renders.any():
        render_val[new_renders] = split_by_clip(
            drones.subset(new_renders), cfg.val_fraction, cfg.seed
        )
    fit = ~start_val & ~render_val
    if not fit.any():
        raise SkytraceError("every typed drone crop is held out: nothing to refit on")
    if progress:
        progress("features", 0, 1)
    feats = pooled_features(net, drones.crops)
    head = net[-1]
    before = feats @ head.weight.detach().numpy()[n_cat:].T + head.bias.detach().numpy()[n_cat:]
    kinds = drones.drone_type.astype(np.int64)
    choose = render_val if render_val.any() else fit
    decay_accuracy, rows = {}, {}
    for k, decay in enumerate(weight_decays):
        if progress:
            progress(f"weight decay {decay:g}", k, len(weight_decays))
        w, b = fit_type_rows(feats[fit], kinds[fit], n_type, decay)
        rows[decay] = (w, b)
        decay_accuracy[f"{decay:g}"] = balanced_type_accuracy(
            feats[choose] @ w.T + b, kinds[choose]
        )
    best = max(weight_decays, key=lambda d: decay_accuracy[f"{d:g}"])
    w, b = rows[best]
    after = feats @ w.T + b
    with torch.no_grad():
        head.weight[n_cat:] = torch.from_numpy(w)
        head.bias[n_cat:] = torch.from_numpy(b)
    fitted = sorted(set(clip[fit]))
    # Every clip any weight learnt from, and every clip none did: the start's, and the renders.
    start_trained = start_seen - start_held
    trained = sorted(start_trained | set(fitted))
    held = sorted(start_held | (set(clip[render_val]) - start_trained))
    export(net, drone_types, cfg, out, (trained, held))
    report = TypeRefitReport(
        crops={drone_types[t]: int((kinds[fit] == t).sum()) for t in range(n_type)},
        fit_clips=len(fitted),
        held_out_clips=len(set(clip[render_val])),
        start_validation_clips=len(set(clip[start_val])),
        weight_decay=float(best),
        decay_accuracy=decay_accuracy,
        renders_before=balanced_type_accuracy(before[render_val], kinds[render_val]),
        renders_after=balanced_type_accuracy(after[render_val], kinds[render_val]),
        start_validation_before=balanced_type_accuracy(before[start_val], kinds[start_val]),
        start_validation_after=balanced_type_accuracy(after[start_val], kinds[start_val]),
        seconds=time.perf_counter() - t0,
    )
    meta = json.loads((out / META).read_text())
    # What trained every other weight is the start's record; the refit is recorded beside it.
    if "training" in start_meta:
        meta["training"] = start_meta["training"]
    meta["start_config"] = start_meta.get("config")
    meta["type_refit"] = asdict(report)
    (out / META).write_text(json.dumps(meta, indent=2))
    return report


CARD_SECTION = "## Drone-type head refitted (`skytrace train types`)"


def write_card(
    out: Path,
    start_card: str,
    report: TypeRefitReport,
    command: str,
    dev: dict[str, Any] | None = None,
    dev_root: Path | None = None,
) -> Path:
    """``out/MODEL_CARD.md``: the start's card (what trained every weight but the type rows),
    with a section on the refit in place of any earlier one."""
    kept = start_card.split(CARD_SECTION)[0].rstrip()
    lines = [
        CARD_SECTION,
        "",
        "Only the drone-type rows of the last linear layer were refitted, on the frozen "
        "features of typed drone crops; every other weight is the one above, so every "
        "category output is unchanged.",
        "",
        f"- Rebuild: `{command}`.",
        "- Fit: class-balanced multinomial logistic regression (L-BFGS from zero), weight "
        f"decay {report.weight_decay:g}, chosen from "
        + ", ".join(f"{k} ({v:.3f})" for k, v in report.decay_accuracy.items())
        + f" by balanced type accuracy on {report.held_out_clips} rendered clips held out.",
        f"- Drone crops fitted, from {report.fit_clips} clips: "
        + ", ".join(f"{k} {v}" for k, v in report.crops.items())
        + ".",
        "- Balanced type accuracy per crop, start -> refitted: held-out renders "
        f"{report.renders_before:.3f} -> {report.renders_after:.3f}; the start's "
        f"{report.start_validation_clips} validation clips (real, never fitted) "
        f"{report.start_validation_before:.3f} -> {report.start_validation_after:.3f}.",
    ]
    if dev is not None:
        lines.append(
            f"- `{dev_root}` (never trained on), hand-drawn boxes with the labeller's vote: "
            f"clip category accuracy {dev['category_accuracy']:.3f}, negatives voted drone "
            f"{dev['negatives_called_drone']} of {dev['negatives']}, drone-type accuracy "
            f"{dev['type_accuracy']:.3f} of {dev['typed_drone_clips']} clips."
        )
    path = out / "MODEL_CARD.md"
    path.write_text((kept + "\n\n" if kept else "") + "\n".join(lines) + "\n")
    return path
