"""The crop classifier: the paper's vote, the training command, and the shipped network."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import HALMSTAD

from skytrace.labelling.classify import (
    CATEGORIES,
    UNCERTAIN,
    ClassifyConfig,
    CropPrediction,
    smoothed,
    temporal_vote,
    verdict,
)
from skytrace.models.patch import PatchClassifier, crop_patch, standardise, weights_dir
from skytrace.models.train_patch import CropSet

# -- the vote ------------------------------------------------------------------------------


def test_vote_needs_n_consecutive_agreeing_samples():
    five = ["drone"] * 5
    assert temporal_vote(five, [0.8] * 5).label == "drone"
    assert temporal_vote(five, [0.8] * 5).confidence == pytest.approx(0.8)
    # 4 of every 5 agree: 0.8 < rho = 0.9, so uncertain; with rho = 0.8 it passes (edge).
    mixed = ["drone", "drone", "bird", "drone", "drone", "drone", "bird", "drone"]
    assert temporal_vote(mixed, [0.9] * len(mixed), 5, 0.9).label == UNCERTAIN
    assert temporal_vote(mixed, [0.9] * len(mixed), 5, 0.8).label == "drone"
    # One clean run of five anywhere is enough, whatever surrounds it.
    run = ["bird", "drone", "drone", "drone", "drone", "drone", "bird"]
    assert temporal_vote(run, [0.9] * 7).label == "drone"


def test_vote_ties_and_empty_and_short_sequences():
    assert temporal_vote([], []).label == UNCERTAIN
    # Equal counts: the larger summed confidence wins; an exact tie is uncertain.
    assert temporal_vote(["bird", "drone"], [0.6, 0.9], window=1, agreement=0.9).label == "drone"
    assert temporal_vote(["bird", "drone"], [0.7, 0.7], window=1).label == UNCERTAIN
    # Shorter than N: judged as one window.
    assert temporal_vote(["airplane"] * 3, [0.7] * 3).label == "airplane"
    assert temporal_vote(["airplane", "airplane", "bird"], [0.7] * 3).label == UNCERTAIN
    counts = temporal_vote(["bird", "bird", "clutter"], [0.5] * 3).counts
    assert counts == {"bird": 2, "clutter": 1}


def _pred(category: str, kind: int, n_types: int = 3) -> CropPrediction:
    return CropPrediction(
        0, 0.0, np.eye(len(CATEGORIES))[CATEGORIES.index(category)], np.eye(n_types)[kind]
    )


PAPER = ClassifyConfig(smooth_s=0.0)  # the paper's vote: every crop answers alone


def test_verdict_votes_the_type_over_drone_crops_only():
    types = ("dji-f450", "hubsan-h107d", "dji-phantom-4")
    preds = [_pred("drone", 2)] * 6 + [_pred("bird", 0)]
    v = verdict(preds, types, PAPER)
    assert v.category.label == "drone" and v.drone_type.label == "dji-phantom-4"
    # Types that never agree leave the size prior generic.
    preds = [_pred("drone", k % 3) for k in range(6)]
    assert verdict(preds, types, PAPER).drone_type.label == "generic"
    # A clip voted bird gets no drone type at all.
    assert verdict([_pred("bird", 1)] * 6, types, PAPER).drone_type.label == "generic"


def test_clutter_crops_do_not_break_the_vote_on_the_object_until_they_are_most():
    """Crops voted clutter are the fused box on the background: the category is voted over
    the other crops while clutter is at most half of them; every crop is still counted."""
    types = ("dji-f450",)
    seq = ["airplane"] * 3 + ["clutter"] * 2 + ["airplane"] * 3 + ["clutter"]
    preds = [_pred(c, 0, 1) for c in seq]
    v = verdict(preds, types, PAPER)
    assert v.category.label == "airplane"
    assert v.category.counts == {"airplane": 6, "clutter": 3}
    # The paper's vote over all crops: no five consecutive agree.
    assert verdict(preds, types, replace(PAPER, vote_over_objects=False)).category.label == (
        UNCERTAIN
    )
    # Mostly clutter: voted over every crop, so a track on the background stays clutter.
    mostly = [_pred(c, 0, 1) for c in ["clutter"] * 6 + ["bird"] * 5]
    assert verdict(mostly, types, PAPER).category.label == "clutter"
    # Exactly half clutter: the objects vote.
    half = [_pred(c, 0, 1) for c in ["clutter", "bird"] * 5]
    assert verdict(half, types, PAPER).category.label == "bird"


def _timed(
    category_p: list[float], t_s: float, type_p: tuple[float, ...] = (1.0,)
) -> CropPrediction:
    return CropPrediction(int(t_s * 30), t_s, np.array(category_p), np.array(type_p))


def test_smoothing_averages_the_crops_within_the_span_as_a_direct_sum_does():
    rng = np.random.default_rng(3)
    for n, span in [(1, 2.5), (7, 0.9), (40, 2.5), (40, 7.0)]:
        t = np.sort(rng.uniform(0, 20, n))  # irregular: frames without a box are skipped
        cat = rng.dirichlet(np.ones(len(CATEGORIES)), n)
        kinds = rng.dirichlet(np.ones(3), n)
        preds = [CropPrediction(k, t[k], cat[k], kinds[k]) for k in range(n)]
        out = smoothed(preds, span)
        for k in range(n):
            near = np.abs(t - t[k]) <= span / 2
            w = cat[near, 0]  # p(drone) weighs the type answers
            np.testing.assert_allclose(out[k].category_p, cat[near].mean(axis=0), atol=1e-12)
            np.testing.assert_allclose(out[k].type_p, w @ kinds[near] / w.sum(), atol=1e-12)
            assert (out[k].frame_index, out[k].t_s) == (preds[k].frame_index, preds[k].t_s)
    assert smoothed(preds, 0.0) == preds
    # A crop without an answer (all zeros) takes its answered neighbours' mean and does not
    # dilute theirs; alone, it stays unanswered.
    none = np.zeros(len(CATEGORIES))
    gap = [_timed(list(cat[0]), 0.0), _timed(list(none), 0.5), _timed(list(cat[1]), 1.0)]
    gap.append(_timed(list(none), 9.0))
    out = smoothed(gap, 2.5)
    for k in range(3):
        np.testing.assert_allclose(out[k].category_p, (cat[0] + cat[1]) / 2, atol=1e-12)
    assert out[3].category == UNCERTAIN
    # Given out of time order, each still averages its own neighbours in time.
    backwards = smoothed(preds[::-1], 2.5)
    for a, b in zip(backwards[::-1], smoothed(preds, 2.5), strict=True):
        np.testing.assert_allclose(a.category_p, b.category_p, atol=1e-12)
        assert a.t_s == b.t_s


def test_smoothed_vote_holds_through_a_flickering_crop_the_paper_vote_does_not():
    """A bird whose every third crop looks a little more like a drone: no five crops in a
    row agree, so the paper's vote is uncertain; 2.5 s of crops averaged say bird."""
    bird, drone = [0.3, 0.6, 0.05, 0.0, 0.05], [0.55, 0.35, 0.05, 0.0, 0.05]
    preds = [_timed(drone if k % 3 == 2 else bird, 0.5 * k) for k in range(20)]
    assert verdict(preds, ("dji-f450",), PAPER).category.label == UNCERTAIN
    v = verdict(preds, ("dji-f450",), ClassifyConfig(smooth_s=2.5))
    assert v.category.label == "bird" and v.category.counts == {"bird": 20}
    # A real change of mind is kept: ten drone crops, then ten clearly bird.
    two = [_timed(drone if k < 10 else [0.02, 0.9, 0.03, 0.0, 0.05], 0.5 * k) for k in range(20)]
    labels = [p.category for p in smoothed(two, 2.5)]
    assert labels[:8] == ["drone"] * 8 and labels[11:] == ["bird"] * 9


def test_smoothed_type_follows_the_drone_crops_not_the_others():
    types = ("dji-f450", "hubsan-h107d")
    drone, bird = [0.9, 0.05, 0.0, 0.0, 0.05], [0.05, 0.9, 0.0, 0.0, 0.05]
    # The type head answers hubsan on the bird crops, f450 on the drone ones.
    preds = [
        _timed(drone, 0.5 * k, (0.8, 0.2)) if k % 4 else _timed(bird, 0.5 * k, (0.0, 1.0))
        for k in range(20)
    ]
    v = verdict(preds, types, ClassifyConfig(smooth_s=2.5))
    assert v.category.label == "drone" and v.drone_type.label == "dji-f450"


def test_drone_preference_ranks_a_flying_object_above_clutter_and_a_drone_above_both():
    from skytrace.labelling.classify import drone_preference
    from skytrace.types import Frame

    rows = {
        "drone": [0.7, 0.2, 0.0, 0.0, 0.1],
        "bird": [0.05, 0.9, 0.0, 0.0, 0.05],
        "helicopter": [0.05, 0.0, 0.0, 0.6, 0.35],
        "clutter": [0.1, 0.0, 0.0, 0.0, 0.9],
    }

    class Fixed:
        name = "fixed"
        drone_types = ()

        def crop(self, gray, xyxy_px):
            return np.full((1, 1), int(xyxy_px[0]), np.uint8)

        def predict(self, crops):
            p = np.array([list(rows.values())[int(c[0, 0])] for c in crops])
            return p, np.zeros((len(crops), 0))

    boxes = np.array([[k, 0.0, k + 1.0, 1.0] for k in range(4)])
    frame = Frame(0, 0.0, np.zeros((4, 4), np.uint8))
    plain = drone_preference(Fixed())(frame, boxes)
    np.testing.assert_allclose(plain, [0.7, 0.05, 0.05, 0.1])  # p(drone) alone
    w = ClassifyConfig().other_flying_weight
    ranked = drone_preference(Fixed(), other_flying=w)(frame, boxes)
    np.testing.assert_allclose(ranked, [0.7 + 0.2 * w, 0.05 + 0.9 * w, 0.05 + 0.6 * w, 0.1])
    assert ranked.argmax() == 0 and ranked[2] > ranked[3] and ranked[1] > ranked[3]
    assert np.all((ranked >= 0) & (ranked <= 1))


# -- the patch geometry --------------------------------------------------------------------


def test_crop_is_centred_on_the_box_with_context():
    gray = np.zeros((100, 200), np.uint8)
    gray[40:50, 90:110] = 255  # a 20 x 10 box
    patch = crop_patch(gray, np.array([90.0, 40.0, 110.0, 50.0]), size=44, context=2.0)
    assert patch.shape == (44, 44)
    ys, xs = np.nonzero(patch > 128)
    # Side = 2 x 20 + 4 = 44 px: scale 1, so the box spans the middle 20 x 10 pixels.
    assert xs.min() == 12 and xs.max() == 31 and ys.min() == 17 and ys.max() == 26
    x = standardise(patch[None])
    assert x.shape == (1, 1, 44, 44) and abs(float(x.mean())) < 1e-5


def test_frame_history_gives_the_frame_nearest_each_lag_and_holds_few():
    from skytrace.labelling.classify import FrameHistory
    from skytrace.types import Frame

    history = FrameHistory((0.24, 0.12, 0.0))
    for i in range(100):  # 25 frames/s: lags of 6 and 3 frames
        history.push(Frame(i, i / 25, np.full((4, 4), i, np.uint8)))
        history.push(Frame(i, i / 25, np.full((4, 4), 255, np.uint8)))  # the same frame again
        held = [int(f[0, 0]) for f in history.frames()]
        assert held == [max(i - 6, 0), max(i - 3, 0), i]
        assert len(history) <= 8  # one frame older than 0.24 s, no more
        assert history.complete == (i >= 6)  # the first 6 frames lack their 0.24 s lag
    frame = history.latest
    assert int(frame[0, 0]) == 99


def _jerky_view(rng, offsets_px, h=180, w=320, margin=60):
    """Frames of a still textured scene with a still dark object in it, filmed by a camera
    whose view is moved by ``offsets_px`` (one (x, y) per frame, whole pixels), and the
    object's box in each frame."""
    import cv2

    from skytrace.types import Frame

    scene = cv2.GaussianBlur(rng.normal(0, 1, (h + 2 * margin, w + 2 * margin)), (0, 0), 3)
    scene = np.clip(128 + scene / scene.std() * 30, 0, 255).astype(np.uint8)
    scene[margin + 80 : margin + 90, margin + 150 : margin + 166] = 30  # the object
    for i, (ox, oy) in enumerate(offsets_px):
        image = scene[margin + oy : margin + oy + h, margin + ox : margin + ox + w].copy()
        box = np.array([150.0 - ox, 80.0 - oy, 166.0 - ox, 90.0 - oy])
        yield Frame(i, i / 25, image), box


def test_frame_history_cuts_each_lag_where_the_background_was(rng):
    """A camera that jerks: aligned, each lag frame's window shows the same still scene as
    now; as cut before, the scene jumps across it. A still camera aligns to nothing."""
    from skytrace.labelling.camera_motion import ImageShiftConfig
    from skytrace.labelling.classify import FrameHistory

    clf = PatchClassifier()
    lags = clf.frame_lags_s
    assert len(lags) > 1 and max(lags) > 0  # the shipped network looks back
    jumps = {8: (6, -3), 13: (-5, 4), 20: (9, 2)}
    offsets, at = [], np.zeros(2, int)
    for i in range(30):
        at = at + np.array(jumps.get(i, (0, 0)))
        offsets.append(tuple(int(v) for v in at))
    aligned = FrameHistory(lags, align=ImageShiftConfig())
    plain = FrameHistory(lags)
    steps = np.rint(np.array(lags) * 25).astype(int)  # lags in frames at 25 frames/s
    worst_aligned = worst_plain = 0.0
    for frame, box in _jerky_view(rng, offsets):
        aligned.push(frame)
        plain.push(frame)
        i = frame.index
        if i < steps.max():
            continue
        # The view moved by o_now - o_then, so its content by the opposite.
        truth = -(np.array(offsets[i]) - np.array([offsets[i - n] for n in steps]))
        np.testing.assert_allclose(aligned.lag_shifts(box[None]), truth, atol=0.3)
        a, b = aligned.crop(clf, box).astype(float), plain.crop(clf, box).astype(float)
        worst_aligned = max(worst_aligned, float(np.abs(a - a[-1]).mean()))
        worst_plain = max(worst_plain, float(np.abs(b - b[-1]).mean()))
    assert worst_aligned < 3.0 < 10.0 < worst_plain
    still = FrameHistory(lags, align=ImageShiftConfig())
    for frame, box in _jerky_view(rng, [(0, 0)] * 12):
        still.push(frame)
        assert not np.any(still.lag_shifts(box[None]))
        np.testing.assert_array_equal(still.crop(clf, box), clf.crop(still.frames(), box))


def test_a_stack_classifier_crops_one_window_in_every_frame():
    from skytrace.models.patch import crop_stack

    clf = PatchClassifier()
    k = len(clf.frame_lags_s)
    frames = [np.full((60, 80), 40 * i, np.uint8) for i in range(k)]
    box = np.array([30.0, 20.0, 40.0, 30.0])
    stack = clf.crop(frames, box)
    size, context = clf.crop_spec
    assert stack.shape == (k, size, size)
    np.testing.assert_array_equal(stack, crop_stack(frames, box, size, context))
    assert [int(c[0, 0]) for c in stack] == [40 * i for i in range(k)]  # oldest first
    np.testing.assert_array_equal(
        clf.crop(frames[-1], box), crop_stack([frames[-1]] * k, box, size, context)
    )
    if k > 1:
        with pytest.raises(ValueError, match="frames given"):
            clf.crop(frames[:-1], box)


# -- the shipped network -------------------------------------------------------------------


def test_shipped_network_equals_torch_on_the_same_crops():
    torch = pytest.importorskip("torch")
    import itertools

    from skytrace.io.video import iter_frames
    from skytrace.labelling.classify import FrameHistory
    from skytrace.models.train_patch import build_network

    clf = PatchClassifier()
    meta = json.loads((weights_dir() / "patch_classifier.json").read_text())
    net = build_network(
        len(CATEGORIES), len(meta["drone_types"]), len(clf.frame_lags_s), meta.get("members", 1)
    )
    net.load_state_dict(torch.load(weights_dir() / "patch_classifier.pt"))
    net.eval()
    labels = {
        int(r["frame"]): r
        for r in csv.DictReader((HALMSTAD / "labels" / "V_DRONE_001_LABELS.csv").open())
        if r.get("x")
    }
    history = FrameHistory(clf.frame_lags_s)
    crops = []
    for frame in itertools.islice(iter_frames(HALMSTAD / "videos" / "V_DRONE_001.mp4"), 60):
        history.push(frame)
        if frame.index in labels:
            x, y, w, h = (float(labels[frame.index][k]) for k in ("x", "y", "width", "height"))
            crops.append(history.crop(clf, np.array([x, y, x + w, y + h])))
    crops = np.stack(crops)
    assert crops.shape[:2] == (len(crops), len(clf.frame_lags_s)) and len(crops) >= 40
    with torch.no_grad():
        ref = net(torch.from_numpy(standardise(crops))).numpy()
    np.testing.assert_allclose(clf.logits(crops), ref, atol=1e-4)
    cat_p, type_p = clf.predict(crops)
    np.testing.assert_allclose(cat_p.sum(1), 1.0, atol=1e-5)
    assert type_p.shape == (len(crops), len(meta["drone_types"]))


# -- training ------------------------------------------------------------------------------


def _tiny_dataset(root: Path) -> None:
    """Four clips in the Halmstad layout: dark crosses ("drones") and V shapes ("birds")."""
    import cv2

    from skytrace.io.files import VideoWriter

    (root / "videos").mkdir(parents=True)
    (root / "labels").mkdir()
    rows = []
    rng = np.random.default_rng(0)
    for n, cls in enumerate(["DRONE", "DRONE", "BIRD", "BIRD"]):
        name = f"V_{cls}_{n:03d}"
        rows.append(
            {
                "clip": name,
                "sensor": "V",
                "class": cls,
                "number": n,
                "distance_bin": "CLOSE",
                "inter_bin_number": 1,
                "drone_type_or_source": "F450" if cls == "DRONE" else "",
            }
        )
        with (root / "labels" / f"{name}_LABELS.csv").open("w") as fh:
            fh.write("frame,label,x,y,width,height\n")
            with VideoWriter(root / "videos" / f"{name}.mp4", 160, 128, 30.0) as video:
                for f in range(24):
                    img = np.full((128, 160, 3), 200, np.uint8)
                    x, y = int(30 + 3 * f + rng.integers(0, 3)), 50
                    if cls == "DRONE":
                        cv2.line(img, (x, y), (x + 16, y + 16), (40, 40, 40), 2)
                        cv2.line(img, (x + 16, y), (x, y + 16), (40, 40, 40), 2)
                    else:
                        cv2.line(img, (x, y), (x + 8, y + 10), (40, 40, 40), 2)
                        cv2.line(img, (x + 8, y + 10), (x + 16, y), (40, 40, 40), 2)
                    video.write(img)
                    fh.write(f"{f},{cls},{x},{y},17,17\n")
    with (root / "clips.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_mined_expert_boxes_take_the_label_of_the_object_they_cover():
    from skytrace.models.train_patch import _expert_boxes
    from skytrace.types import Detections, FusedBox

    objects = [("bird", np.array([100.0, 100.0, 120.0, 120.0]))]
    raw = Detections(
        np.array(
            [
                [102.0, 101.0, 121.0, 119.0],  # on the bird
                [102.5, 101.0, 121.0, 119.5],  # a near-copy of it (another expert)
                [104.0, 104.0, 130.0, 130.0],  # a loose box still on the bird (IoU 0.3)
                [125.0, 100.0, 135.0, 110.0],  # touching the bird's context: not taught
                [300.0, 40.0, 310.0, 50.0],  # far from it, but not what fusion kept
            ],
            np.float32,
        ),
        np.ones(5, np.float32),
        np.array(["motion"] * 5),
    )
    far = FusedBox(0, 0.0, np.array([300.0, 40.0, 310.0, 50.0]), 0.8, 2)
    taught = _expert_boxes(raw, far, objects)
    assert [label for _, label in taught] == ["bird", "bird", "clutter"]
    np.testing.assert_array_equal(taught[-1][0], far.xyxy_px)
    near = FusedBox(0, 0.0, np.array([102.0, 101.0, 121.0, 119.0]), 0.8, 2)
    assert [label for _, label in _expert_boxes(raw, near, objects)] == ["bird", "bird"]


def test_lower_resolution_augmentation_blurs_chosen_patches_only():
    torch = pytest.importorskip("torch")
    from skytrace.models.train_patch import _lower_resolution

    rng = np.random.default_rng(0)
    # Half the batch a checkerboard (all high frequency), half a constant patch.
    board = torch.from_numpy(((np.indices((40, 40)).sum(0) % 2) * 2.0 - 1.0).astype(np.float32))
    xb = torch.cat([board.expand(8, 3, 40, 40), torch.full((8, 3, 40, 40), 0.7)])
    state = rng.bit_generator.state
    assert _lower_resolution(xb, rng, 0.0) is xb
    assert rng.bit_generator.state == state  # p = 0 draws nothing: same run as before
    out = _lower_resolution(xb, rng, 1.0)
    assert out.shape == xb.shape
    # A checkerboard shrunk by 1.5x or more and enlarged back has lost its contrast...
    assert float(out[:8].abs().max()) < 0.8
    # ... and a constant patch stays what it was: the resampling keeps the mean level.
    torch.testing.assert_close(out[8:], xb[8:])
    some = _lower_resolution(xb, np.random.default_rng(1), 0.5)
    changed = (some != xb).flatten(1).any(1)[:8]
    assert 0 < int(changed.sum()) < 8


def test_train_command_on_a_tiny_dataset(tmp_path):
    pytest.importorskip("torch")
    from typer.testing import CliRunner

    from skytrace.cli import app

    _tiny_dataset(tmp_path / "data")
    out = tmp_path / "model"
    args = [
        "train",
        "classifier",
        "--data",
        str(tmp_path / "data"),
        "--out",
        str(out),
        "--epochs",
        "2",
        "--render-types",
        "dji-mavic-3",
        "--renders-per-type",
        "1",
        "--report-on",
        str(tmp_path / "data"),
        "--quiet",
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    meta = json.loads((out / "patch_classifier.json").read_text())
    assert meta["categories"] == list(CATEGORIES) and meta["training"]["best_epoch"] >= 1
    card = (out / "MODEL_CARD.md").read_text()
    assert "Clip-level category accuracy" in card and "Licence" in card
    # The exported model runs through OpenCV and answers for every crop.
    clf = PatchClassifier(str(out))
    k = len(meta["frame_lags_s"])
    cat_p, _ = clf.predict(np.zeros((3, k, meta["size"], meta["size"]), np.uint8))
    assert cat_p.shape == (3, len(CATEGORIES))
    # Seeded: the same command gives the same weights.
    again = tmp_path / "again"
    assert CliRunner().invoke(app, [*args[:5], str(again), *args[6:]]).exit_code == 0
    assert (out / "patch_classifier.onnx").read_bytes() == (
        again / "patch_classifier.onnx"
    ).read_bytes()


def _random_crops(n_per_clip: int = 12) -> CropSet:
    """Six clips of three categories: dark discs (drone), bright bars (bird), noise (clutter)."""
    rng = np.random.default_rng(0)
    crops, cats, clips = [], [], []
    for c, (cat, kind) in enumerate([(0, "disc"), (0, "disc"), (1, "bar"), (1, "bar")]):
        for _ in range(n_per_clip):
            img = rng.normal(128, 8, (3, 40, 40))
            r = int(rng.integers(4, 9))
            if kind == "disc":
                yy, xx = np.mgrid[:40, :40]
                img[:, (yy - 20) ** 2 + (xx - 20) ** 2 < r * r] -= 80
            else:
                img[:, 20 - r // 2 : 20 + r // 2, 8:32] += 80
            crops.append(img)
            cats.append(cat)
            clips.append(f"clip{c}")
    for c in range(2):
        crops += [rng.normal(128, 20, (3, 40, 40)) for _ in range(n_per_clip)]
        cats += [CATEGORIES.index("clutter")] * n_per_clip
        clips += [f"clutter{c}"] * n_per_clip
    return CropSet(
        np.clip(np.stack(crops), 0, 255).astype(np.uint8),
        np.array(cats),
        np.array([0 if k == 0 else -1 for k in cats]),
        np.array(clips, dtype=object),
    )


def test_an_ensemble_averages_the_logits_of_networks_each_seeded_as_alone(tmp_path):
    torch = pytest.importorskip("torch")
    from skytrace.models.train_patch import TrainConfig, build_network, train

    data = _random_crops()
    cfg = TrainConfig(epochs=2, batch_size=16, val_fraction=0.5)
    train(data, ("dji-f450",), cfg, tmp_path / "one")
    report = train(data, ("dji-f450",), replace(cfg, members=2), tmp_path / "two")
    assert len(report.member_epochs) == 2 and len(report.member_accuracy) == 2
    meta = json.loads((tmp_path / "two" / "patch_classifier.json").read_text())
    assert meta["members"] == 2
    single = build_network(len(CATEGORIES), 1, 3)
    single.load_state_dict(torch.load(tmp_path / "one" / "patch_classifier.pt"))
    pair = build_network(len(CATEGORIES), 1, 3, members=2)
    pair.load_state_dict(torch.load(tmp_path / "two" / "patch_classifier.pt"))
    # The first member is the network the same seed trains alone (same split, same draws);
    # the second, from the next seed, is a different one.
    for name, value in single.state_dict().items():
        torch.testing.assert_close(pair.members[0].state_dict()[name], value)
    assert any(
        not torch.equal(pair.members[1].state_dict()[k], v) for k, v in single.state_dict().items()
    )
    x = torch.from_numpy(standardise(data.crops[:20]))
    single.eval(), pair.eval()
    with torch.no_grad():
        mean = (pair.members[0](x) + pair.members[1](x)) / 2
        torch.testing.assert_close(pair(x), mean)
    # The exported ensemble (OpenCV's dnn) answers what torch does.
    clf = PatchClassifier(str(tmp_path / "two"))
    np.testing.assert_allclose(clf.logits(data.crops[:20]), mean.numpy(), atol=1e-4)


def test_fine_tuning_starts_from_the_given_weights_and_refuses_a_mismatch(tmp_path):
    torch = pytest.importorskip("torch")
    from skytrace.models.train_patch import TrainConfig, build_network, train
    from skytrace.types import SkytraceError

    data = _random_crops()
    cfg = TrainConfig(epochs=1, batch_size=16, val_fraction=0.5)
    train(data, ("dji-f450",), cfg, tmp_path / "base")
    # At learning rate 0 the optimiser moves nothing: every parameter is the start's (only
    # batch norm's running statistics follow the data).
    still = replace(cfg, init_from=str(tmp_path / "base"), learning_rate=0.0, seed=3)
    train(data, ("dji-f450",), still, tmp_path / "still")
    nets = {}
    for name in ("base", "still"):
        nets[name] = build_network(len(CATEGORIES), 1, 3)
        nets[name].load_state_dict(torch.load(tmp_path / name / "patch_classifier.pt"))
    for a, b in zip(nets["base"].parameters(), nets["still"].parameters(), strict=True):
        torch.testing.assert_close(a, b)
    meta = json.loads((tmp_path / "still" / "patch_classifier.json").read_text())
    assert meta["config"]["init_from"] == str(tmp_path / "base")
    with pytest.raises(SkytraceError, match="drone_types"):
        train(data, ("dji-f450", "dji-m300"), still, tmp_path / "other")
    with pytest.raises(SkytraceError, match="members must be >= 1"):
        TrainConfig(members=0)
    with pytest.raises(SkytraceError, match="needs patch_classifier.pt"):
        train(data, ("dji-f450",), replace(still, init_from=str(tmp_path)), tmp_path / "x")


# -- the CLIP backend ----------------------------------------------------------------------


def test_clip_crop_classifier_matches_an_independent_pass(tiny_clip, monkeypatch):
    torch = pytest.importorskip("torch")
    from transformers import CLIPModel, CLIPTokenizer
    from transformers.models.clip.image_processing_pil_clip import CLIPImageProcessorPil

    from skytrace.labelling import drones
    from skytrace.models.clip import CATEGORY_PROMPTS, ClipCropClassifier

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # nothing may be fetched
    clf = ClipCropClassifier(model=str(tiny_clip), local_files_only=True)
    rng = np.random.default_rng(0)
    gray = rng.integers(0, 255, (120, 160), dtype=np.uint8)
    crops = np.stack(
        [
            clf.crop(gray, np.array([40.0, 30.0, 60.0, 44.0])),
            clf.crop(gray, np.array([100.0, 70.0, 130.0, 90.0])),
        ]
    )
    cat_p, type_p = clf.predict(crops)
    assert cat_p.shape == (2, len(CATEGORIES)) and type_p.shape == (2, len(clf.drone_types))

    net = CLIPModel.from_pretrained(tiny_clip).eval()
    tok = CLIPTokenizer.from_pretrained(tiny_clip)
    proc = CLIPImageProcessorPil(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32})
    names = [drones.get(s).name for s in clf.drone_types]
    texts = [*CATEGORY_PROMPTS, *(f"a photo of a {n} drone" for n in names)]
    with torch.no_grad():
        t = net.get_text_features(**tok(texts, padding=True, return_tensors="pt"))
        t = getattr(t, "pooler_output", t)
        rgb = [np.repeat(c[..., None], 3, axis=2) for c in crops]
        px = torch.from_numpy(proc(images=rgb, return_tensors="np")["pixel_values"])
        i = net.get_image_features(pixel_values=px)
        i = getattr(i, "pooler_output", i)
    t = t / t.norm(dim=-1, keepdim=True)
    i = i / i.norm(dim=-1, keepdim=True)
    logits = (net.logit_scale.exp() * i @ t.T).detach().numpy()
    n = len(CATEGORY_PROMPTS)
    ref_cat = np.exp(logits[:, :n]) / np.exp(logits[:, :n]).sum(1, keepdims=True)
    ref_type = np.exp(logits[:, n:]) / np.exp(logits[:, n:]).sum(1, keepdims=True)
    np.testing.assert_allclose(cat_p, ref_cat, atol=1e-4)
    np.testing.assert_allclose(type_p, ref_type, atol=1e-4)


# -- the VLM backend, against a chat server on 127.0.0.1 -----------------------------------


def _vlm(base: str, **chat: object):
    from skytrace.models.chat import ChatConfig
    from skytrace.models.vlm import VlmCropClassifier

    cfg = ChatConfig(
        model="vision-test", base_url=f"{base}/v1", api_key_env="NO_SUCH_KEY_VAR", **chat
    )  # type: ignore[arg-type]
    return VlmCropClassifier(chat=cfg)


_CROP = np.full((1, 32, 32), 200, np.uint8)


@pytest.mark.parametrize(
    ("replies", "category", "kind", "requests"),
    [
        (
            ['{"category": "drone", "drone_type": "dji-mavic-3", "confidence": 0.8}'],
            "drone",
            "dji-mavic-3",
            1,
        ),
        # Prose, then a fenced answer: asked again once.
        (
            [
                "It looks like a bird to me.",
                '```json\n{"category": "bird", "drone_type": "unknown", "confidence": 0.7}\n```',
            ],
            "bird",
            "generic",
            2,
        ),
        # A type the catalog lacks is a drone of unknown type.
        (
            ['{"category": "drone", "drone_type": "Autel EVO II", "confidence": 0.9}'],
            "drone",
            "generic",
            1,
        ),
        # A category outside the five, then a valid one.
        (
            [
                '{"category": "kite", "confidence": 0.9}',
                '{"category": "clutter", "confidence": 0.6}',
            ],
            "clutter",
            "generic",
            2,
        ),
        # Never valid: the crop is uncertain, not guessed.
        (["no"], "uncertain", "generic", 3),
    ],
)
def test_vlm_answers_are_validated_and_retried(replies, category, kind, requests):
    from servers import ChatScript, Reply, chat_server, serve

    from skytrace.labelling.classify import CropPrediction

    script = ChatScript([Reply(content=r) for r in replies])
    with serve(chat_server(script)) as base:
        clf = _vlm(base)
        cat_p, type_p = clf.predict(_CROP)
    p = CropPrediction(0, 0.0, cat_p[0], type_p[0])
    assert (p.category, p.drone_type(clf.drone_types)) == (category, kind)
    assert len(script.requests) == requests
    user = script.requests[0]["messages"][1]["content"]
    assert user[1]["image_url"]["url"].startswith("data:image/png;base64,")
    assert "dji-mavic-3" in user[0]["text"]  # the catalog's types are offered


def test_vlm_rate_limit_is_retried_and_errors_make_the_crop_uncertain():
    from servers import ChatScript, Reply, chat_server, serve

    good = '{"category": "helicopter", "confidence": 0.9}'
    script = ChatScript([Reply(status=429), Reply(content=good)])
    with serve(chat_server(script)) as base:
        cat_p, _ = _vlm(base).predict(_CROP)
    assert CATEGORIES[int(np.argmax(cat_p[0]))] == "helicopter" and len(script.requests) == 2
    for reply, chat in (
        (Reply(status=500), {}),
        (Reply(content=good, delay_s=2.0), {"timeout_s": 0.3, "max_retries": 0}),
    ):
        with serve(chat_server(ChatScript([reply]))) as base:
            cat_p, type_p = _vlm(base, **chat).predict(_CROP)
        assert not cat_p.any() and not type_p.any()  # uncertain


# -- the stage inside `label` -------------------------------------------------------------


class _Always:
    """A stand-in classifier that answers one category (and type) for every crop."""

    drone_types = ("dji-f450", "dji-m300")

    def __init__(self, category: str, kind: int = 0) -> None:
        self.name, self.category, self.kind = f"always-{category}", category, kind

    def crop(self, gray, xyxy_px):
        return crop_patch(gray, xyxy_px, 16, 2.0)

    def predict(self, crops):
        n = len(crops)
        cat = np.zeros((n, len(CATEGORIES)))
        cat[:, CATEGORIES.index(self.category)] = 0.9
        kind = np.zeros((n, len(self.drone_types)))
        kind[:, self.kind] = 1.0
        return cat, kind


def _register_classifiers(monkeypatch, **factories: str) -> None:
    """Built-in classifier names for this test: name -> a factory of this module."""
    from skytrace import registry

    builtin = dict(registry._BUILTIN["classifiers"])
    builtin.update({name: f"test_classifier:{f}" for name, f in factories.items()})
    monkeypatch.setitem(registry._BUILTIN, "classifiers", builtin)


def always_bird() -> _Always:
    return _Always("bird")


def always_m300() -> _Always:
    return _Always("drone", 1)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("category", "votes", "dropped"),
    [
        ("bird", {"bird": 9, "drone": 1}, "crops voted bird"),
        ("drone", {"drone": 9, "bird": 3}, None),
        ("uncertain", {"clutter": 13, "drone": 7, "airplane": 1}, "mostly clutter (13 of 21)"),
        ("uncertain", {"drone": 10, "clutter": 6, "bird": 5}, None),  # a drone's failed vote
        ("uncertain", {"drone": 4, "helicopter": 4}, None),  # drone ties: kept
        ("uncertain", {"clutter": 2, "bird": 2, "drone": 1}, "mostly bird/clutter (2 of 5)"),
        ("uncertain", {}, None),  # no crop at all: nothing says it is not a drone
    ],
)
def test_drop_rule_for_voted_and_uncertain_tracks(category, votes, dropped):
    from skytrace.labelling.classify import drop_reason
    from skytrace.types import ClipLabel

    label = ClipLabel("generic", 0.0, "prior", votes, category, 0.8)
    reason = drop_reason(label, ClassifyConfig())
    assert reason == dropped if dropped is None else dropped in (reason or "")
    assert drop_reason(label, ClassifyConfig(drop_non_drone=False)) is None
    if category == "uncertain":
        assert drop_reason(label, ClassifyConfig(drop_uncertain=False)) is None


def test_label_drops_a_track_voted_bird_and_takes_the_voted_type(tmp_path, monkeypatch):
    from conftest import render_small

    from skytrace.io.dataset import write_outputs
    from skytrace.run.label import LabelConfig, label_video

    clip = render_small(tmp_path / "clip.mp4", duration_s=4.0)
    _register_classifiers(monkeypatch, bird="always_bird", m300="always_m300")

    bird = label_video(clip, LabelConfig(classify=ClassifyConfig(classifier="bird")))
    assert bird.label.category == "bird" and "voted bird" in (bird.label.dropped or "")
    assert not bird.track2d.measured.any() and not np.isfinite(bird.track3d.state).any()
    doc = json.loads(
        write_outputs(bird, {"refine": {"observation": "box"}}, tmp_path / "b")["label"].read_text()
    )
    assert doc["category"] == "bird" and doc["dropped"] and doc["class_source"] == "prior"
    times = [v["time_s"] for v in doc["vote_samples"]]
    assert len(times) >= 3 and doc["votes"] == {"bird": len(times)}
    assert min(np.diff(times)) >= 0.5 - 1e-6  # 2 Hz: one crop per half second at most

    m300 = label_video(clip, LabelConfig(classify=ClassifyConfig(classifier="m300")))
    assert m300.label.category == "drone" and m300.label.dropped is None
    assert (m300.label.drone_class, m300.label.source) == ("dji-m300", "classifier")
    # Kept whole: a constant p(drone) changes no cluster ranking, so the boxes are those of
    # a run without classifier.
    generic = label_video(clip, LabelConfig(classify=ClassifyConfig(classifier=None)))
    assert m300.track2d.measured.any()
    np.testing.assert_array_equal(m300.track2d.xyxy_px, generic.track2d.xyxy_px)
    # The size prior follows the type: an M300 is larger than the generic prior, so farther.
    assert np.nanmedian(m300.track3d.raw_depth_m) > np.nanmedian(generic.track3d.raw_depth_m)
    # --drone-class still sets the type; the vote is kept for the record.
    given = label_video(
        clip, LabelConfig(drone_class="dji-f450", classify=ClassifyConfig(classifier="m300"))
    )
    assert (given.label.drone_class, given.label.voted_class) == ("dji-f450", "dji-m300")


class _BirdForAWhile(_Always):
    """Says drone for every crop but the 11th to the 20th it is given, which it calls bird
    (crops come in frame order); cheap enough to check every box."""

    checks_every_box = True

    def __init__(self) -> None:
        super().__init__("drone")
        self.seen = 0

    def predict(self, crops):
        cat, kind = super().predict(crops)
        index = self.seen + np.arange(len(crops))
        bird = (index >= 10) & (index < 20)
        cat[bird] = 0.0
        cat[bird, CATEGORIES.index("bird")] = 0.98
        cat[bird, CATEGORIES.index("drone")] = 0.02
        self.seen += len(crops)
        return cat, kind


def bird_for_a_while() -> _BirdForAWhile:
    return _BirdForAWhile()


def test_the_vote_sees_the_crops_a_sampler_at_its_rate_takes_when_every_box_is_classified():
    from skytrace.labelling.classify import CropSampler, at_rate
    from skytrace.types import Frame, FusedBox

    rng = np.random.default_rng(3)
    image = rng.integers(0, 255, (60, 80), dtype=np.uint8)
    every, sampled = (
        CropSampler(_Always("drone"), 2.0, every_box=True),
        CropSampler(_Always("drone"), 2.0),
    )
    # 30 frames/s with irregular gaps (no box) and a dropped frame time
    times = np.cumsum(rng.choice([1 / 30, 2 / 30], size=200))
    with_box = rng.random(200) > 0.3
    for i, (t, found) in enumerate(zip(times, with_box, strict=True)):
        frame = Frame(i, float(t), image)
        box = np.array([30.0, 20.0, 40.0, 30.0]) if found else np.full(4, np.nan)
        fused = FusedBox(i, float(t), box, 0.9 if found else 0.0, 2 if found else 0)
        every(frame, fused)
        sampled(frame, fused)
    assert len(every.predictions()) == int(with_box.sum())
    assert [p.frame_index for p in every.vote_samples()] == [
        p.frame_index for p in sampled.predictions()
    ]
    taken = sampled.predictions()
    assert [p.frame_index for p in at_rate(taken, 2.0)] == [p.frame_index for p in taken]


def test_a_box_is_no_drone_where_its_object_s_crops_say_so_not_one_crop_alone():
    from skytrace.labelling.classify import CropPrediction, without_non_drone_boxes
    from skytrace.types import FusedBox

    here, there = np.array([10.0, 10.0, 20.0, 20.0]), np.array([50.0, 50.0, 60.0, 60.0])
    # 30 frames/s: a drone (here) with one crop that says bird at frame 3, a bird (there)
    # for frames 10-15, the drone again, one unanswered crop, one frame never cropped.
    where = [here] * 10 + [there] * 6 + [here] * 6
    fused = [FusedBox(i, i / 30, b, 0.8, 2) for i, b in enumerate(where)]
    fused.append(FusedBox(22, 22 / 30, np.full(4, np.nan), 0.0, 0))

    def p(frame: int, drone: float) -> CropPrediction:
        cat = np.zeros(len(CATEGORIES))
        cat[0], cat[1] = drone, 1.0 - drone
        return CropPrediction(frame, frame / 30, cat, np.zeros(0))

    drone_p = {i: 0.9 for i in range(22)} | {3: 0.01} | {i: 0.02 for i in range(10, 16)}
    preds = [p(i, v) for i, v in drone_p.items() if i not in (18, 21)]
    preds.append(CropPrediction(18, 18 / 30, np.zeros(len(CATEGORIES)), np.zeros(0)))

    out, emptied = without_non_drone_boxes(fused, preds, 0.1, span_s=0.2)
    gone = [b.frame_index for b, o in zip(fused, out, strict=True) if b.found and not o.found]
    # The bird's boxes go (its neighbours there agree; the drone's boxes beside it do not
    # overlap it); the drone's lone bird crop is outvoted by its neighbours.
    assert gone == list(range(10, 16)) and emptied == 6
    assert out[0] is fused[0] and np.isnan(out[12].xyxy_px).all() and out[12].frame_index == 12
    # Judged alone (no span), the lone crop goes too; frames in ``keep`` never do.
    alone, n_alone = without_non_drone_boxes(fused, preds, 0.1, span_s=0.0)
    assert n_alone == 7 and not alone[3].found
    kept, n_kept = without_non_drone_boxes(fused, preds, 0.1, span_s=0.0, keep={3, 10})
    assert n_kept == 5 and kept[3].found and kept[10].found
    # Boxes without an answer (18) or a crop (21), and empty frames, stay as they were.
    assert all(out[i] is fused[i] for i in (18, 21, 22))


def test_fused_boxes_are_grouped_into_objects_by_time_and_place():
    from skytrace.labelling.classify import OBJECT_GAP_S, object_runs
    from skytrace.types import FusedBox

    def box(u: float, v: float, side: float = 10.0) -> np.ndarray:
        return np.array([u - side / 2, v - side / 2, u + side / 2, v + side / 2])

    # A drone flying right 2 px a frame at v = 100 and a bird at v = 300, fusion jumping
    # between them; the drone unseen for a while, then seen again where it went.
    fused = []
    for i in range(30):
        where = box(100 + 2 * i, 100) if i % 3 else box(400, 300 + i)
        fused.append(FusedBox(i, i / 30, where, 0.8, 2))
    fused.append(FusedBox(30, 1.0, np.full(4, np.nan), 0.0, 0))
    late = 29 / 30 + OBJECT_GAP_S + 0.1
    fused.append(FusedBox(31, late, box(160, 100), 0.8, 2))
    runs = object_runs(fused)
    drone = [i for i in range(30) if i % 3]
    bird = [i for i in range(30) if not i % 3]
    assert runs == [bird, drone, [31]]


def test_an_object_far_less_drone_like_than_the_clips_drone_is_no_drone():
    from skytrace.labelling.classify import CropPrediction, without_non_drone_boxes
    from skytrace.types import FusedBox, SkytraceError

    # A drone (here) whose crops say drone only 0.4 sure, and a bird (there) at 0.06: above
    # any fixed p(drone) check at 0.05, but seven times less drone-like than the drone.
    here, there = np.array([10.0, 10.0, 20.0, 20.0]), np.array([200.0, 50.0, 210.0, 60.0])
    where = [here] * 10 + [there] * 8 + [here] * 6
    fused = [FusedBox(i, i / 30, b, 0.8, 2) for i, b in enumerate(where)]

    def preds(drone_p: float, bird_p: float) -> list[CropPrediction]:
        out = []
        for i, b in enumerate(where):
            cat = np.zeros(len(CATEGORIES))
            cat[0] = drone_p if b is here else bird_p
            cat[1] = 1.0 - cat[0]
            out.append(CropPrediction(i, i / 30, cat, np.zeros(0)))
        return out

    out, emptied = without_non_drone_boxes(fused, preds(0.4, 0.06), 0.05, object_min_ratio=0.25)
    assert emptied == 8 and [i for i, b in enumerate(out) if not b.found] == list(range(10, 18))
    # Off, or a bird nearly as drone-like as the drone (0.06 against 0.2): all kept.
    assert ClassifyConfig(object_min_drone_ratio=0.0).object_min_drone_ratio == 0.0
    with pytest.raises(SkytraceError, match="object_min_drone_ratio"):
        ClassifyConfig(object_min_drone_ratio=1.5)
    assert without_non_drone_boxes(fused, preds(0.4, 0.06), 0.05)[1] == 0
    assert without_non_drone_boxes(fused, preds(0.2, 0.06), 0.05, object_min_ratio=0.25)[1] == 0
    # No object is sure to be a drone (0.15 at best): there is no drone to compare with.
    assert without_non_drone_boxes(fused, preds(0.15, 0.06), 0.05, object_min_ratio=0.25)[1] == 0
    # Frames in ``keep`` keep their box.
    kept, n = without_non_drone_boxes(
        fused, preds(0.4, 0.06), 0.05, keep={10, 11}, object_min_ratio=0.25
    )
    assert n == 6 and kept[10].found and kept[11].found


def test_the_fragment_of_a_bird_that_the_box_check_leaves_goes_with_the_bird():
    from skytrace.labelling.classify import CropPrediction, without_non_drone_boxes
    from skytrace.types import FusedBox

    # A drone at p(drone) 0.6 for 12 frames, then a bird for 30 whose crops say 0.01 but for
    # five in a row at 0.4 (it turned): the box check (0.05, over ±3 frames) leaves those
    # five and three either side, at 0.19 together, a third as drone-like as the drone; the
    # bird as a whole is 0.075, an eighth.
    here, there = np.array([10.0, 10.0, 20.0, 20.0]), np.array([200.0, 50.0, 210.0, 60.0])
    where = [here] * 12 + [there] * 30
    bird_p = np.full(30, 0.01)
    bird_p[12:17] = 0.4
    drone_p = np.concatenate([np.full(12, 0.6), bird_p])
    fused = [FusedBox(i, i / 30, b, 0.8, 2) for i, b in enumerate(where)]
    preds = []
    for i, p in enumerate(drone_p):
        cat = np.zeros(len(CATEGORIES))
        cat[0], cat[1] = p, 1.0 - p
        preds.append(CropPrediction(i, i / 30, cat, np.zeros(0)))
    checked, _ = without_non_drone_boxes(fused, preds, 0.05)
    fragment = [i for i, b in enumerate(checked) if b.found and i >= 12]
    assert fragment == list(range(21, 32))  # the check alone leaves them
    out, emptied = without_non_drone_boxes(fused, preds, 0.05, object_min_ratio=0.25)
    assert [i for i, b in enumerate(out) if b.found] == list(range(12))
    assert emptied == 30


@pytest.mark.slow
def test_label_leaves_the_frames_whose_box_is_no_drone_without_a_box(tmp_path, monkeypatch):
    from conftest import render_small

    from skytrace.io.dataset import write_outputs
    from skytrace.run.label import LabelConfig, label_video

    clip = render_small(tmp_path / "clip.mp4", duration_s=4.0)
    _register_classifiers(monkeypatch, flicker="bird_for_a_while", drone="always_m300")
    # Each crop judged alone (span 0), so exactly the crops that say bird count.
    on = label_video(
        clip, LabelConfig(classify=ClassifyConfig(classifier="flicker", box_check_span_s=0.0))
    )
    off = label_video(
        clip, LabelConfig(classify=ClassifyConfig(classifier="flicker", box_min_drone_p=0.0))
    )
    # Without the check the same boxes are fused (the classifier ranks nothing: one cluster
    # a frame, or the same p(drone) for all); with it, the 11th to the 20th fused boxes go.
    boxed_off = np.flatnonzero(np.isfinite(off.track2d.xyxy_px[:, 0]))
    boxed_on = np.flatnonzero(np.isfinite(on.track2d.xyxy_px[:, 0]))
    assert len(boxed_off) > 40
    assert on.label.boxes_not_drone == 10 and off.label.boxes_not_drone == 0
    assert set(boxed_on) == set(boxed_off) - set(boxed_off[10:20])
    doc = json.loads(
        write_outputs(on, {"refine": {"observation": "box"}}, tmp_path / "o")["label"].read_text()
    )
    assert doc["boxes_not_drone"] == 10
    # The vote still sees crops at 2 Hz only, and the bird crops did not make a bird clip.
    times = [v["time_s"] for v in doc["vote_samples"]]
    assert min(np.diff(times)) >= 0.5 - 1e-6 and on.label.category == "drone"
    # A classifier that does not say it is cheap is asked about 2 crops a second only.
    m300 = label_video(clip, LabelConfig(classify=ClassifyConfig(classifier="drone")))
    assert m300.label.boxes_not_drone == 0
    np.testing.assert_array_equal(m300.track2d.xyxy_px, off.track2d.xyxy_px)


# -- g_size: a type the catalog lacks, sized by the VLM -------------------------------------


def test_vlm_sizes_a_type_the_catalog_lacks_and_refuses_an_implausible_size():
    from servers import ChatScript, Reply, chat_server, serve

    from skytrace.labelling.classify import sized_type

    answers = [
        '{"category": "drone", "drone_type": "Skydio X10", "confidence": 0.9, "width_m": 0.79}',
        '{"category": "drone", "drone_type": "Skydio X10", "confidence": 0.8, "width_m": 0.81}',
        '{"category": "drone", "drone_type": "Mega Lifter", "confidence": 0.8, "width_m": 40}',
        '{"category": "drone", "drone_type": "dji-mavic-3", "confidence": 0.9, "width_m": 0.4}',
    ]
    script = ChatScript([Reply(content=a) for a in answers])
    with serve(chat_server(script)) as base:
        clf = _vlm(base)
        _, type_p = clf.predict(np.repeat(_CROP, 4, axis=0))
    # A catalog type is a type vote, not a size; unknown types are sizes, not type votes.
    assert type_p[3, clf.drone_types.index("dji-mavic-3")] == 1.0 and not type_p[:3].any()
    assert clf.type_sizes == [
        ("skydio x10", 0.79, True),
        ("skydio x10", 0.81, True),
        ("mega lifter", 40.0, False),
    ]
    assert sized_type(clf.type_sizes) == ("skydio x10", 0.80)
    assert sized_type([("mega lifter", 40.0, False)]) is None
    assert "tip-to-tip width" in script.requests[0]["messages"][0]["content"]


class _Sizing(_Always):
    """Always a drone of no catalog type, with a size answer per crop (as the VLM gives)."""

    def __init__(self, width_m: float) -> None:
        super().__init__("drone")
        self.name, self.width_m = "sizing", width_m
        self.type_sizes: list[tuple[str, float, bool]] = []

    def predict(self, crops):
        cat, kind = super().predict(crops)
        self.type_sizes += [("skydio x10", self.width_m, 0.05 <= self.width_m <= 3.0)] * len(crops)
        return cat, np.zeros_like(kind)


def sizing_ok() -> _Sizing:
    return _Sizing(1.6)


def sizing_implausible() -> _Sizing:
    return _Sizing(40.0)


@pytest.mark.slow
def test_label_takes_the_models_size_for_an_unknown_type(tmp_path, monkeypatch):
    from conftest import render_small

    from skytrace.labelling import drones
    from skytrace.run.label import LabelConfig, label_video

    clip = render_small(tmp_path / "clip.mp4", duration_s=3.0)
    _register_classifiers(monkeypatch, ok="sizing_ok", bad="sizing_implausible")

    sized = label_video(clip, LabelConfig(classify=ClassifyConfig(classifier="ok")))
    plain = label_video(clip, LabelConfig(classify=ClassifyConfig(classifier="bad")))
    assert sized.label.sized_type == ("skydio x10", 1.6) and sized.label.drone_class == "generic"
    assert plain.label.sized_type is None and "outside 0.05-3.0 m" in (plain.label.size_note or "")
    # A 1.6 m drone is wider than the generic prior (about 0.35 m), so the same boxes are farther.
    assert drones.get("generic").width_m < 1.6
    ratio = np.nanmedian(sized.track3d.raw_depth_m) / np.nanmedian(plain.track3d.raw_depth_m)
    assert ratio == pytest.approx(1.6 / drones.get("generic").width_m, rel=1e-6)
    doc = sized.write(tmp_path / "o")["label"].read_text()
    prior = json.loads(doc)["size_prior"]
    assert prior["from"] == "classifier (g_size)" and prior["width_m"] == 1.6
    assert json.loads(doc)["class"] == "generic" and json.loads(doc)["voted_class"] == "skydio x10"
    assert json.loads(plain.write(tmp_path / "p")["label"].read_text())["size_prior"]["note"]


def test_rendered_aircraft_are_crops_of_their_class_split_apart_from_the_other_clips(tmp_path):
    from skytrace.models.train_patch import TrainConfig, concat, render_crops, split_by_clip

    cfg = TrainConfig(render_types=(), render_aircraft=1)  # birds only in drone renders
    rendered = render_crops(cfg, ("dji-mavic-3",), tmp_path)
    for kind in ("airplane", "helicopter"):
        own = rendered.category[rendered.clip == f"render_{kind}_0"]
        assert (own == CATEGORIES.index(kind)).sum() >= 10  # every 3rd frame it is in view
        assert set(own) <= {CATEGORIES.index(kind), CATEGORIES.index("clutter")}
    assert np.all(rendered.drone_type == -1)
    # Adding them moves no other clip across the split.
    clips = _random_crops()
    before = split_by_clip(clips, 0.5, seed=3)
    many = concat([clips, *[_renamed(rendered, k) for k in range(4)]])
    after = split_by_clip(many, 0.5, seed=3)
    np.testing.assert_array_equal(after[: len(clips)], before)
    held = {str(c) for c in many.clip[after] if str(c).startswith("render_")}
    assert held and held != {str(c) for c in many.clip if str(c).startswith("render_")}


def _renamed(crops: CropSet, k: int) -> CropSet:
    names = np.array([f"{c}{k}" for c in crops.clip], dtype=object)
    return CropSet(crops.crops, crops.category, crops.drone_type, names)


def test_fine_tuning_validates_on_the_clips_its_start_held_out(tmp_path):
    pytest.importorskip("torch")
    from skytrace.models.train_patch import (
        TrainConfig,
        concat,
        held_out_clips,
        split_by_clip,
        train,
        validation_mask,
        weights_split,
    )

    data = _random_crops()
    cfg = TrainConfig(epochs=1, batch_size=16, val_fraction=0.5, render_types=())
    train(data, ("dji-f450",), cfg, tmp_path / "base")
    meta = json.loads((tmp_path / "base" / "patch_classifier.json").read_text())
    expected = {str(c) for c in data.clip[split_by_clip(data, 0.5, 0)]}
    assert set(meta["validation_clips"]) == expected
    assert set(meta["training_clips"]) == {str(c) for c in data.clip} - expected
    # Weights from before the record: the split is rebuilt from their config, the same.
    for key in ("validation_clips", "training_clips"):
        del meta[key]
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "patch_classifier.json").write_text(json.dumps(meta))
    real = [f"clip{k}" for k in range(4)]
    assert (
        weights_split(tmp_path / "old", data)[0] - {"clutter0", "clutter1"}
        == (held_out_clips(cfg, real, [0, 0, 1, 1])[0])
    )
    # A fine-tune with another seed (one that alone splits these clips otherwise) and new
    # clips keeps the start's validation clips and splits only the new ones.
    first = split_by_clip(data, 0.5, 0).tolist()
    seed = next(k for k in range(1, 99) if split_by_clip(data, 0.5, k).tolist() != first)
    more = concat([data, _renamed(data, 7)])
    tuned = replace(cfg, init_from=str(tmp_path / "base"), seed=seed)
    mask = validation_mask(more, tuned)
    np.testing.assert_array_equal(mask[: len(data)], np.isin(data.clip.astype(str), list(expected)))
    np.testing.assert_array_equal(mask[len(data) :], split_by_clip(_renamed(data, 7), 0.5, seed))


def _typed_crops(n_per_clip: int = 16) -> CropSet:
    """Drones of two types (dark discs: type 0, dark crosses: type 1) in real and rendered
    clips, and a bird clip (bright bars) and a clutter clip (noise) for the categories."""
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[:40, :40]
    crops, cats, kinds, clips = [], [], [], []
    plan = [("real", 0), ("real", 1), ("real", 0), ("real", 1)]
    plan += [("render_refit_a", 0), ("render_refit_b", 1)] * 2
    for c, (where, kind) in enumerate(plan):
        for _ in range(n_per_clip):
            img = rng.normal(128, 8, (3, 40, 40))
            r = int(rng.integers(4, 9))
            if kind == 0:
                img[:, (yy - 20) ** 2 + (xx - 20) ** 2 < r * r] -= 80
            else:
                img[:, 18:22, 20 - r : 20 + r] -= 80
                img[:, 20 - r : 20 + r, 18:22] -= 80
            crops.append(img)
            cats.append(0)
            kinds.append(kind)
            clips.append(f"{where}{c}")
    for name, cat in (("bird0", 1), ("bird1", 1), ("clutter0", 4)):
        for _ in range(n_per_clip):
            img = rng.normal(128, 20, (3, 40, 40))
            if cat == 1:
                img[:, 18:22, 8:32] += 80
            crops.append(img)
            cats.append(cat)
            kinds.append(-1)
            clips.append(name)
    return CropSet(
        np.clip(np.stack(crops), 0, 255).astype(np.uint8),
        np.array(cats),
        np.array(kinds),
        np.array(clips, dtype=object),
    )


def test_type_refit_changes_the_type_rows_only_and_fits_them(tmp_path):
    torch = pytest.importorskip("torch")
    from skytrace.models.train_patch import TrainConfig, build_network, train
    from skytrace.models.type_head import balanced_type_accuracy, refit_types
    from skytrace.types import SkytraceError

    types = ("dji-f450", "dji-m300")
    data = _typed_crops()
    cfg = TrainConfig(epochs=1, batch_size=16, val_fraction=0.5, type_loss_weight=0.0)
    train(data, types, cfg, tmp_path / "start")
    refit = replace(cfg, init_from=str(tmp_path / "start"), seed=2)
    report = refit_types(data, types, refit, tmp_path / "refit", weight_decays=(1e-3, 1e-2))
    nets = {}
    for name in ("start", "refit"):
        nets[name] = build_network(len(CATEGORIES), len(types), 3)
        nets[name].load_state_dict(torch.load(tmp_path / name / "patch_classifier.pt"))
        nets[name].eval()
    n_cat = len(CATEGORIES)
    start, again = nets["start"].state_dict(), nets["refit"].state_dict()
    last = [k for k in start if k.endswith("weight")][-1].rsplit(".", 1)[0]
    for key, value in start.items():
        if key.startswith(last + "."):
            torch.testing.assert_close(again[key][:n_cat], value[:n_cat], rtol=0, atol=0)
            assert not torch.equal(again[key][n_cat:], value[n_cat:])
        else:
            torch.testing.assert_close(again[key], value, rtol=0, atol=0)
    x = torch.from_numpy(standardise(data.crops))
    with torch.no_grad():
        before, after = nets["start"](x).numpy(), nets["refit"](x).numpy()
    # The categories answer exactly as before, in torch and in the exported model.
    np.testing.assert_array_equal(after[:, :n_cat], before[:, :n_cat])
    clf = PatchClassifier(str(tmp_path / "refit"))
    np.testing.assert_allclose(clf.logits(data.crops), after, atol=1e-4)
    np.testing.assert_allclose(
        clf.logits(data.crops)[:, :n_cat],
        PatchClassifier(str(tmp_path / "start")).logits(data.crops)[:, :n_cat],
        atol=1e-5,
    )
    # The refit rows tell discs from crosses (a start trained without the type loss has
    # only its random rows), on the held-out rendered clips and the start's validation
    # clips alike, and at least as well as the start's rows.
    typed = data.drone_type >= 0
    assert balanced_type_accuracy(after[typed, n_cat:], data.drone_type[typed]) >= 0.9
    assert report.renders_after >= max(report.renders_before, 0.9)
    assert report.start_validation_after >= max(report.start_validation_before, 0.9)
    assert report.held_out_clips >= 1 and report.start_validation_clips >= 1
    meta = json.loads((tmp_path / "refit" / "patch_classifier.json").read_text())
    start_meta = json.loads((tmp_path / "start" / "patch_classifier.json").read_text())
    assert meta["training"] == start_meta["training"] and meta["type_refit"]["weight_decay"] in (
        1e-3,
        1e-2,
    )
    # The start's validation clips stay validation clips; the fitted ones are recorded.
    assert set(start_meta["validation_clips"]) <= set(meta["validation_clips"])
    assert not set(meta["validation_clips"]) & set(meta["training_clips"])
    # Convex and solved from zero: the same data give the same rows.
    refit_types(data, types, refit, tmp_path / "twice", weight_decays=(1e-3, 1e-2))
    twice = torch.load(tmp_path / "twice" / "patch_classifier.pt")
    for key, value in again.items():
        torch.testing.assert_close(twice[key], value, rtol=0, atol=0)
    with pytest.raises(SkytraceError, match="--init"):
        refit_types(data, types, cfg, tmp_path / "none")


def test_train_types_command_refits_the_type_head_and_writes_its_card(tmp_path):
    pytest.importorskip("torch")
    from typer.testing import CliRunner

    from skytrace.cli import app

    _tiny_dataset(tmp_path / "data")
    data, base, out = str(tmp_path / "data"), tmp_path / "base", tmp_path / "refit"
    common = ["--render-types", "dji-mavic-3", "--renders-per-type", "1", "--quiet"]
    start = ["train", "classifier", "--data", data, "--out", str(base), "--epochs", "1"]
    assert CliRunner().invoke(app, [*start, *common]).exit_code == 0
    args = ["train", "types", "--init", str(base), "--data", data, "--out", str(out)]
    result = CliRunner().invoke(app, [*args, *common, "--report-on", data])
    assert result.exit_code == 0, result.output
    assert "type head refitted on" in result.output
    meta = json.loads((out / "patch_classifier.json").read_text())
    assert (
        meta["type_refit"]["fit_clips"] >= 1
        and meta["drone_types"]
        == json.loads((base / "patch_classifier.json").read_text())["drone_types"]
    )
    card = (out / "MODEL_CARD.md").read_text()
    # The start's card, then one section on the refit with the command that rebuilds it.
    assert card.startswith((base / "MODEL_CARD.md").read_text().rstrip())
    assert card.count("skytrace train types") == 2 and "Licence" in card
    # Refitting the refit replaces that section rather than adding a second.
    again = CliRunner().invoke(app, [*args[:-1], str(tmp_path / "again"), *common])
    assert again.exit_code == 0, again.output
    args[3] = str(out)
    twice = CliRunner().invoke(app, [*args[:-1], str(tmp_path / "twice"), *common])
    assert twice.exit_code == 0, twice.output
    assert (tmp_path / "twice" / "MODEL_CARD.md").read_text().count("## Drone-type head") == 1
    bad = CliRunner().invoke(app, ["train", "types", "--init", data, "--data", data, "--out", data])
    assert "no patch_classifier.json" in str(bad.exception)  # one line from `skytrace`
