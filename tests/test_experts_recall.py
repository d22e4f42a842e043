"""The offline experts find what one of them sees clearly: look-ahead background, a track
started by one expert's moving box, and a clean target not crowded out by clutter."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skytrace.config import build
from skytrace.experts.base import NoConsensus, merge_overlapping
from skytrace.experts.motion import OLDER_MAX_SEED_PX, MotionConfig, MotionExpert
from skytrace.experts.sky_contrast import SkyContrastConfig, SkyContrastExpert
from skytrace.experts.tracker import CorrelationTrackerExpert, TrackerConfig
from skytrace.labelling.fusion import FusionConfig
from skytrace.labelling.track2d import detect_and_fuse
from skytrace.types import Detections, Frame, FusedBox

H, W = 120, 200


def _moving_square(n: int, rng: np.random.Generator, textured_rows: int = 0) -> list[Frame]:
    """A dark 8 px square crossing a noisy sky at 3 px a frame; ``textured_rows`` of random
    blotches (trees, ground) at the bottom."""
    ground = rng.integers(40, 200, (textured_rows, W)).astype(np.uint8)
    frames = []
    for t in range(n):
        img = np.clip(rng.normal(170, 2.0, (H, W)), 0, 255).astype(np.uint8)
        if textured_rows:
            img[H - textured_rows :] = ground
        x, y = 20 + 3 * t, 40
        img[y : y + 8, x : x + 8] = 60
        frames.append(Frame(t, t / 30.0, img))
    return frames


def _centre_hits(dets: list[Detections], frames: range) -> list[int]:
    hits = []
    for t in frames:
        cx, cy = 20 + 3 * t + 4, 44
        d = dets[t].xyxy_px
        if np.any((d[:, 0] <= cx) & (cx <= d[:, 2]) & (d[:, 1] <= cy) & (cy <= d[:, 3])):
            hits.append(t)
    return hits


def test_motion_sees_the_first_frames_through_the_clips_head(rng):
    frames = _moving_square(40, rng)
    for look_ahead, expected in ((True, list(range(15))), (False, [])):
        expert = MotionExpert(MotionConfig(look_ahead=look_ahead))
        record: list[Detections] = []
        detect_and_fuse(iter(frames), [expert], FusionConfig(min_support=1), record=record)
        assert _centre_hits(record, range(15)) == expected
        # Past frame 15 the background comes from the past either way.
        assert _centre_hits(record, range(15, 40)) == list(range(15, 40))


def _slow_bar(n: int, rng: np.random.Generator, speed_px: float) -> tuple[list[Frame], list]:
    """A bright 24 x 6 px bar (a thermal drone's hot body) moving along its length."""
    frames, boxes = [], []
    for t in range(n):
        img = np.clip(rng.normal(60, 2.0, (H, 2 * W)), 0, 255).astype(np.uint8)
        x = int(round(20 + speed_px * t))
        img[50:56, x : x + 24] = 200
        frames.append(Frame(t, t / 30.0, img))
        boxes.append((x, x + 24))
    return frames, boxes


def test_motion_sees_a_slow_elongated_target_whole(rng):
    """A target that moves less than its own length between the background's frames is in
    two of them over part of its body: that part shows no change, and the expert sees the
    two ends as separate fragments (a thermal drone's hot motors, each boxed as a bird-sized
    speck). Grown over an older background (30 frames back), on pixels of the box's own
    polarity, its box spans a 24 px bar at 1.5 px a frame, and no ghost."""
    frames, bars = _slow_bar(100, rng, 1.5)

    def covered(cfg: MotionConfig) -> np.ndarray:
        dets = list(MotionExpert(cfg).detect(iter(frames), NoConsensus()))
        share, length = [], []
        for t in range(40, 100):
            x0, x1 = bars[t]
            d = dets[t].xyxy_px
            overlap = np.clip(np.minimum(d[:, 2], x1) - np.maximum(d[:, 0], x0), 0, None)
            k = int(np.argmax(overlap)) if len(d) else -1
            share.append(overlap[k] / (x1 - x0) if len(d) else 0.0)
            length.append((d[k, 2] - d[k, 0]) / (x1 - x0) if len(d) else 0.0)
        return np.array(share), np.array(length)

    share, length = covered(MotionConfig())
    assert share.min() >= 0.9 and length.max() <= 1.05  # the bar, not its ghost too
    share, _ = covered(MotionConfig(extent_lags_frames=()))
    assert share.max() < 0.7  # the short lags alone: about half of it


def test_older_background_leaves_large_boxes_as_the_recent_one_measures_them(rng):
    """A seed over OLDER_MAX_SEED_PX is not grown over the older background, and its box is
    the recent growth's: a faint halo that the seed's threshold takes in but the extent's
    relative test leaves out stays out (it was once put back by a union with the seed, and
    a drone's box grew by its haze)."""
    frames = []
    for t in range(80):  # a frame large enough that the target is under max_area_frac
        img = np.clip(rng.normal(60, 2.0, (360, 640)), 0, 255).astype(np.uint8)
        x = 20 + 5 * t
        img[27:79, x - 3 : x + 23] = 72  # halo: over 5 sigma, under 0.15 of the body's contrast
        img[30:76, x : x + 20] = 200  # 46 px tall
        frames.append(Frame(t, t / 30.0, img))

    def boxes(cfg: MotionConfig) -> list[np.ndarray]:
        return [d.xyxy_px for d in MotionExpert(cfg).detect(iter(frames), NoConsensus())]

    on, off = boxes(MotionConfig()), boxes(MotionConfig(extent_lags_frames=()))
    assert OLDER_MAX_SEED_PX < 46  # this test's premise
    for t in range(40, 70):
        np.testing.assert_array_equal(on[t], off[t])
        x = 20 + 5 * t
        overlap = np.minimum(on[t][:, 2], x + 20) - np.maximum(on[t][:, 0], x)
        body = on[t][np.argmax(overlap)]
        assert body[1] >= 30 and body[3] <= 76  # the halo left out


def _slow_large_target(rng: np.random.Generator, two_tone: bool = False) -> list[Frame]:
    """A 70 x 30 px drone crossing a noisy sky at 4 px a frame (less than its length in the
    5-frame lag, so the median background still holds it where it just was): a shaded
    body and faint rotor discs at its ends; or, ``two_tone``, a bright half and a dark half on a
    mid-grey sky."""
    frames = []
    for t in range(60):
        img = np.clip(rng.normal(160 if not two_tone else 120, 2.0, (720, 1280)), 0, 255)
        x = 500 - 4 * t
        if two_tone:
            img[100:130, x : x + 35] = 220
            img[100:130, x + 35 : x + 70] = 30
        else:
            # The body shades from dark to mid-grey along its length, so where it covers
            # itself moved it still differs: one blob, the drone and its ghost.
            img[100:130, x + 12 : x + 58] = np.linspace(20, 100, 46)
            img[104:112, x : x + 12] = 125  # faint discs, a fifth of the body's contrast
            img[104:112, x + 58 : x + 70] = 125
        frames.append(Frame(t, t / 30.0, img.astype(np.uint8)))
    return frames


def _box_on(dets: Detections, x: int) -> np.ndarray:
    """The detection that overlaps the target at ``x .. x + 70`` most."""
    overlap = np.minimum(dets.xyxy_px[:, 2], x + 70) - np.maximum(dets.xyxy_px[:, 0], x)
    return dets.xyxy_px[np.argmax(overlap)]


def test_a_slow_large_target_is_boxed_without_its_ghost(rng):
    """Without the trim the box runs on behind the drone, over where the background still
    holds it; with it, the box is the drone's own extent, faint rotor discs included."""
    frames = _slow_large_target(rng)

    def boxes(trim: bool) -> list[Detections]:
        # The trim alone: the future's cut would remove the ghost too.
        cfg = MotionConfig(trim_ghosts=trim, extent_lags_frames=(), cut_to_future=False)
        return list(MotionExpert(cfg).detect(iter(frames), NoConsensus()))

    trimmed, untrimmed = boxes(True), boxes(False)
    for t in range(20, 55):
        x = 500 - 4 * t
        np.testing.assert_allclose(_box_on(trimmed[t], x), [x, 100, x + 70, 130], atol=1)
        assert _box_on(untrimmed[t], x)[2] > x + 80  # the ghost, trailing behind
        # The ghost's own fragments go with it.
        assert not any(b[0] >= x + 70 and b[2] <= x + 140 for b in trimmed[t].xyxy_px)


def test_a_two_tone_target_is_not_cut_as_a_ghost(rng):
    """A target whose two parts both stand out from the sky now keeps both."""
    frames = _slow_large_target(rng, two_tone=True)
    dets = list(
        MotionExpert(MotionConfig(extent_lags_frames=())).detect(iter(frames), NoConsensus())
    )
    for t in range(20, 55):
        x = 500 - 4 * t
        box = _box_on(dets[t], x)
        assert box[0] <= x + 1 and box[2] >= x + 69


def _slow_target_over_cloud(rng: np.random.Generator) -> list[Frame]:
    """The 70 x 30 px drone of :func:`_slow_large_target` at 4 px a frame over a sky of
    cloud texture (grey levels 80-220): its ghost lies over cloud and sky alike, so it
    does not look like the sky around the box."""
    noise = cv2.GaussianBlur(rng.normal(0, 1, (720, 1280)).astype(np.float32), (0, 0), 12)
    sky = 150 + 70 * np.clip(noise / noise.std(), -1.5, 1.5) / 1.5
    frames = []
    for t in range(60):
        img = np.clip(sky + rng.normal(0, 2.0, sky.shape), 0, 255)
        x = 500 - 4 * t
        img[100:130, x + 12 : x + 58] = np.linspace(20, 100, 46)
        img[104:112, x : x + 12] = 60
        img[104:112, x + 58 : x + 70] = 60
        frames.append(Frame(t, t / 30.0, img.astype(np.uint8)))
    return frames


def test_a_slow_target_over_cloud_is_cut_to_itself_by_the_future(rng):
    """Over cloud the ghost trim cannot tell the ghost from sky; the future background
    (frames t+5..t+15) can: the box is the drone's, to a pixel, wherever that future is in
    the clip, and as before in the last 15 frames, which have none."""
    frames = _slow_target_over_cloud(rng)

    def boxes(cut: bool) -> list[Detections]:
        cfg = MotionConfig(cut_to_future=cut, extent_lags_frames=())
        return list(MotionExpert(cfg).detect(iter(frames), NoConsensus()))

    plain, cut = boxes(False), boxes(True)
    assert [d.frame_index for d in cut] == list(range(60))
    ghosts = 0
    for t in range(16, 45):
        x = 500 - 4 * t
        ghosts += _box_on(plain[t], x)[2] > x + 80  # the ghost, trailing behind
        np.testing.assert_allclose(_box_on(cut[t], x), [x, 100, x + 70, 130], atol=1)
    assert ghosts > 20  # of 29 frames: where the cloud behind it fooled the trim
    for t in range(45, 60):
        np.testing.assert_array_equal(cut[t].xyxy_px, plain[t].xyxy_px)
        np.testing.assert_array_equal(cut[t].confidence, plain[t].confidence)


def test_the_future_cut_reads_the_longest_lag_ahead_and_is_off_with_camera_alignment():
    assert MotionExpert().delay_frames == 0  # off by default
    assert MotionExpert(MotionConfig(cut_to_future=True)).delay_frames == 15
    assert MotionExpert(MotionConfig(cut_to_future=True, lags_frames=(3, 6, 9))).delay_frames == 9
    assert MotionExpert(MotionConfig(cut_to_future=True, align_camera=True)).delay_frames == 0


def _boxes_at(corners: list[tuple[int, int]]) -> np.ndarray:
    """Boxes (xyxy, pixels) of assorted sizes with these top-left corners, inside 160 x 120."""
    boxes = np.array(
        [[x, y, x + 1 + (13 * x) % 60, y + 1 + (7 * y) % 50] for x, y in corners], np.float32
    )
    boxes[:, 2:] = np.minimum(boxes[:, 2:], [160, 120])
    return boxes


def _assert_shrunk(out: np.ndarray, boxes: np.ndarray) -> None:
    """Each of ``out`` lies inside its row of ``boxes`` and still has an area."""
    assert out.shape == boxes.shape
    assert np.all(out[:, :2] >= boxes[:, :2]) and np.all(out[:, 2:] <= boxes[:, 2:])
    assert np.all(out[:, 2:] > out[:, :2])


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    corners=st.lists(st.tuples(st.integers(0, 150), st.integers(0, 110)), min_size=1, max_size=8),
)
def test_the_future_cut_only_ever_shrinks_a_box(seed, corners):
    from skytrace.experts.motion import _cut_to_future

    rng = np.random.default_rng(seed)
    gray = rng.integers(0, 256, (120, 160), dtype=np.uint8)
    future = tuple(rng.integers(0, 256, (120, 160), dtype=np.uint8) for _ in range(3))
    boxes = _boxes_at(corners)
    which = rng.random(len(boxes)) < 0.7
    out = _cut_to_future(gray, future, boxes, which, 8.0, MotionConfig())
    _assert_shrunk(out, boxes)
    np.testing.assert_array_equal(out[~which], boxes[~which])


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    corners=st.lists(st.tuples(st.integers(0, 150), st.integers(0, 110)), min_size=2, max_size=8),
)
def test_ghost_trimming_only_ever_shrinks_a_box(seed, corners):
    from skytrace.experts.motion import _without_ghosts

    rng = np.random.default_rng(seed)
    gray = rng.integers(0, 256, (120, 160), dtype=np.uint8)
    background = rng.integers(0, 256, (120, 160), dtype=np.uint8)
    boxes = _boxes_at(corners)
    out = _without_ghosts(gray, background, boxes, 8.0, 4.0, 0.15)
    _assert_shrunk(out, boxes)


class _HeadWatch:
    """An expert that finds nothing and notes, frame by frame, how many head frames the
    consensus still holds."""

    name = "watch"
    lookahead_frames = 7

    def __init__(self) -> None:
        self.held: list[int] = []

    def detect(self, stream, consensus):
        for f in stream:
            self.held.append(len(consensus.head()))
            yield Detections.empty(f.index, f.t_s)


def test_the_head_holds_only_what_the_experts_ask_for(rng):
    watch = _HeadWatch()
    fused, _ = detect_and_fuse(
        iter(_moving_square(40, rng)), [watch, MotionExpert()], FusionConfig()
    )
    # motion's 2 × 30 frames: the whole clip, each frame fused once
    assert watch.held[0] == 40 and len(fused) == 40


def test_the_head_is_let_go_once_the_experts_have_started(rng):
    watch = _HeadWatch()
    detect_and_fuse(iter(_moving_square(80, rng)), [watch, MotionExpert()], FusionConfig())
    assert watch.held[0] == 60 and watch.held[-1] == 0  # motion asks for 2 × 30 frames
    assert watch.held.index(0) == 61  # kept through the head, and one frame past it


def test_the_head_frames_are_freed_once_let_go(rng):
    """Not only dropped from the consensus: nothing else may hold them (a chain of the head
    and the rest kept a 720p clip's 55 MB of head to its end)."""
    import gc
    import weakref

    images: list[weakref.ref] = []

    def frames():  # made one at a time: a list of them would hold them all
        for t in range(40):
            f = Frame(t, t / 30.0, rng.integers(0, 256, (H, W), dtype=np.uint8))
            images.append(weakref.ref(f.image))
            yield f

    alive_at: dict[int, int] = {}

    def on_fused(frame: Frame, box: FusedBox) -> None:
        if frame.index == 30:  # the head is 7 frames; let go at frame 8
            gc.collect()
            alive_at[30] = sum(ref() is not None for ref in images[:7])

    detect_and_fuse(frames(), [_HeadWatch(), _HeadWatch()], FusionConfig(), on_fused=on_fused)
    assert alive_at == {30: 0}


class _Feed:
    """A consensus feed with no consensus at all, only one expert's raw boxes."""

    def __init__(self) -> None:
        self.raw: Detections | None = None

    def latest(self) -> FusedBox | None:
        return None

    def previous(self) -> Detections | None:
        return self.raw


def _tracker_boxes(frames: list[Frame], boxes_of_one_expert, config: TrackerConfig) -> list[int]:
    """Frames where the tracker reports a box when only ``boxes_of_one_expert(t)`` is seen."""
    feed = _Feed()
    tracker = CorrelationTrackerExpert(config)
    out = []
    stream = iter(frames)

    def frames_with_feed():
        for f in stream:
            yield f
            feed.raw = Detections.from_boxes(boxes_of_one_expert(f.index), [0.9], "motion", f.index)

    for d in tracker.detect(frames_with_feed(), feed):
        if len(d):
            out.append(d.frame_index)
    return out


def test_one_expert_following_a_moving_object_starts_the_tracker(rng):
    frames = _moving_square(40, rng)
    moving = _tracker_boxes(
        frames, lambda t: [20 + 3 * t, 40, 28 + 3 * t, 48], TrackerConfig(seed_frames=8)
    )
    assert moving and moving[0] == 8 and moving[-1] == 39  # 8 frames of evidence, then on
    never = _tracker_boxes(
        frames, lambda t: [20 + 3 * t, 40, 28 + 3 * t, 48], TrackerConfig(seed_frames=0)
    )
    assert never == []
    # The same expert reporting a box that stays put (a cloud, a mast) starts nothing.
    still = _tracker_boxes(frames, lambda t: [100, 40, 108, 48], TrackerConfig(seed_frames=8))
    assert still == []


def test_a_large_slow_aircraft_seen_by_one_expert_starts_the_tracker(rng):
    """A 60x40 px helicopter crossing at 0.75 px a frame moves 5 px in 8 frames, a twelfth of
    its size: travel in sizes alone calls it a cloud; the pixel floor lets it start."""

    def box(t: int) -> list[float]:
        x = 20 + 0.75 * t
        return [x, 40, x + 60, 80]

    frames = []
    for t in range(40):
        img = np.clip(rng.normal(170, 2.0, (H, W)), 0, 255).astype(np.uint8)
        x0, y0, x1, y1 = (int(round(v)) for v in box(t))
        img[y0:y1, x0:x1] = 60
        img[y0 + 10 : y1 - 10, x0 + 15 : x1 - 15] = 110  # texture for the correlation
        frames.append(Frame(t, t / 30.0, img))
    floor = TrackerConfig(seed_frames=8, seed_travel_px=4.0)
    started = _tracker_boxes(frames, box, floor)
    assert started and started[0] == 8
    sizes_only = _tracker_boxes(frames, box, TrackerConfig(seed_frames=8, seed_travel_px=None))
    assert sizes_only == []
    assert _tracker_boxes(frames, box, TrackerConfig()) == started  # the floor is the default
    # A config file turns it off with `seed_travel_px = inf` (TOML has no null).
    off = build(TrackerConfig, {"seed_travel_px": float("inf")}, "experts.tracker")
    assert _tracker_boxes(frames, box, off) == []
    parked = _tracker_boxes(frames, lambda t: box(0), floor)
    assert parked == []
    # A box on drifting cloud: it changes shape, so its centre wanders 2-3 px a frame
    # while the cloud drifts 0.2 px: more than 4 px between two frames, no straight line.
    wobble = np.random.default_rng(3).uniform(-3, 3, (40, 4))

    def cloud(t: int) -> list[float]:
        return list(np.array([40 + 0.2 * t, 40, 100 + 0.2 * t, 80]) + wobble[t])

    assert _tracker_boxes(frames, cloud, floor) == []
    # Cloud sliding out of the frame: its clipped box shrinks, so its centre moves steadily.
    leaving = _tracker_boxes(frames, lambda t: [0, 40, 60 - 1.5 * t, 80], floor)
    assert leaving == []
    # A box on cloud whose one edge creeps outward: its centre moves 0.75 px a frame along
    # a straight line, 5 px in 8 frames, but its top-left corner stays where it is.
    creeping = _tracker_boxes(frames, lambda t: [40, 40, 100 + 1.5 * t, 80], floor)
    assert creeping == []
    # Both corners moving, but apart (a box growing on both sides, centre drifting).
    growing = _tracker_boxes(frames, lambda t: [40 - 0.6 * t, 40, 100 + 1.8 * t, 80], floor)
    assert growing == []


TRAIN = Path(__file__).resolve().parents[2] / "shared" / "data" / "halmstad-train"


@pytest.mark.skipif(not (TRAIN / "clips.csv").exists(), reason="shared data not present")
def test_a_drone_above_trees_is_not_crowded_out_by_their_texture():
    """V_DRONE_047 (training half): a dark quadcopter just above bare trees and a field,
    which hold hundreds of stronger blobs. Ranked by strength alone they fill the pool and
    the drone is cut; ranked by confidence in its surroundings it is kept."""
    from skytrace.eval.halmstad import read_labels
    from skytrace.io.video import iter_frames

    frames = list(iter_frames(TRAIN / "videos" / "V_DRONE_047.mp4", "gray"))[::5]
    labels = read_labels(TRAIN / "labels" / "V_DRONE_047_LABELS.csv", 5 * len(frames))[::5]
    hits = {}
    for rank_all in (False, True):
        expert = SkyContrastExpert(SkyContrastConfig(rank_all=rank_all))
        n = 0
        for frame, box in zip(frames, labels, strict=True):
            if np.all(np.isfinite(box)):
                found, _ = expert.detect_frame(frame.image)
                cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
                n += bool(
                    np.any(
                        (found[:, 0] <= cx)
                        & (cx <= found[:, 2])
                        & (found[:, 1] <= cy)
                        & (cy <= found[:, 3])
                    )
                )
        hits[rank_all] = n
    # Before boxes that overlap were merged right (merge_overlapping lost such groups), the
    # ranking doubled the hits; now the drone's fragments survive either way: 37 and 44.
    assert hits[True] >= hits[False] + 5, hits


def test_single_frame_callers_still_work_without_a_head(rng):
    frames = _moving_square(20, rng)
    dets = list(MotionExpert().detect(frames, NoConsensus()))
    assert all(len(d) == 0 for d in dets[:15]) and len(dets[16]) == 1


@pytest.mark.parametrize("side", [80, 120, 200])
def test_coarse_to_fine_template_match_finds_the_full_resolution_peak(rng, side):
    """Large templates are matched at half size, then within a pixel at full size: the same
    offset as OpenCV's full-resolution search, on an object with texture at its own scale."""
    import cv2

    from skytrace.experts.tracker import best_match

    sky = cv2.GaussianBlur(rng.normal(128, 40, (600, 700)).astype(np.float32), (0, 0), 4)
    sky = np.clip(sky, 0, 255).astype(np.uint8)
    for x, y in [(37, 51), (250, 100), (301, 219)]:
        template = sky[y : y + side, x : x + side].copy()
        full = cv2.matchTemplate(sky, template, cv2.TM_CCOEFF_NORMED)
        _, want_peak, _, want = cv2.minMaxLoc(full)
        peak, got = best_match(sky, template, coarse_above_px=64)
        assert got == want == (x, y)
        assert abs(peak - want_peak) < 1e-3  # float32 sums in another order


class _Scripted:
    """An expert that reports the moving square's true box from frame ``first`` on."""

    def __init__(self, name: str, first: int) -> None:
        self.name, self.first = name, first

    def detect(self, frames, consensus):
        for f in frames:
            if f.index < self.first:
                yield Detections.empty(f.index, f.t_s)
            else:
                x = 20 + 3 * f.index
                yield Detections.from_boxes([[x, 40, x + 8, 48]], [0.9], self.name, f.index, f.t_s)


def _fused_with_backfill(frames: list[Frame], backfill_frames: int):
    experts = [
        _Scripted("seer", 0),  # motion, seeing the drone from the first frame
        _Scripted("late", 30),  # sky-contrast, finding it only later
        CorrelationTrackerExpert(TrackerConfig(seed_frames=0)),
    ]
    record: list[Detections] = []
    fused, counts = detect_and_fuse(
        iter(frames), experts, FusionConfig(), record=record, backfill_frames=backfill_frames
    )
    return fused, counts, record


def test_the_tracker_follows_a_late_consensus_back_through_the_kept_frames(rng):
    frames = _moving_square(60, rng)
    off, _, record_off = _fused_with_backfill(frames, 0)
    on, counts, record_on = _fused_with_backfill(frames, 40)
    found_off = [b.frame_index for b in off if b.found]
    found_on = [b.frame_index for b in on if b.found]
    assert found_off[0] == 30  # one expert alone never makes a box
    assert found_on == list(range(60))  # followed back to the clip's first frame
    for b in on[:30]:  # ... on the square: the centre within a pixel
        cx = 20 + 3 * b.frame_index + 4
        assert abs((b.xyxy_px[0] + b.xyxy_px[2]) / 2 - cx) <= 1.0
    for a, b in zip(off[30:], on[30:], strict=True):  # nothing after the gap changes
        assert np.array_equal(a.xyxy_px, b.xyxy_px) and a.support == b.support
    # The backward boxes are recorded with the rest, every frame once and in order.
    assert [d.frame_index for d in record_on] == list(range(60))
    backward = [d.frame_index for d in record_on[:30] if "tracker" in set(d.expert)]
    assert backward == list(range(30))
    assert counts["tracker"] == sum(int((d.expert == "tracker").sum()) for d in record_on)
    assert not any("tracker" in set(d.expert) for d in record_off[:30])
    # The window bounds how far back it reaches (and how many frames are held).
    short, _, _ = _fused_with_backfill(frames, 10)
    assert [b.frame_index for b in short if b.found] == list(range(20, 60))


class _TwoWayTracker:
    """A tracker stand-in: forward, a wrong box of its own (no other expert agrees); back
    in time, the moving square's true box."""

    name = "tracker"

    def detect(self, frames, consensus):
        for f in frames:
            yield Detections.from_boxes([[150, 80, 158, 88]], [0.95], self.name, f.index, f.t_s)

    def track_back(self, start, start_image, earlier):
        for f in earlier:
            x = 20 + 3 * f.index
            yield Detections.from_boxes([[x, 40, x + 8, 48]], [0.9], self.name, f.index, f.t_s)


def test_in_a_followed_back_frame_the_backward_box_replaces_the_experts_forward_one(rng):
    frames = _moving_square(40, rng)
    record: list[Detections] = []
    experts = [_Scripted("seer", 0), _Scripted("late", 30), _TwoWayTracker()]
    fused, counts = detect_and_fuse(
        iter(frames), experts, FusionConfig(), record=record, backfill_frames=40
    )
    assert all(b.found for b in fused)
    for d in record[:30]:  # one tracker box per frame there: the backward one
        mine = d.xyxy_px[d.expert == "tracker"]
        assert len(mine) == 1 and mine[0][0] == 20 + 3 * d.frame_index
    for d in record[30:]:  # after the gap, its forward boxes as they were
        assert d.xyxy_px[d.expert == "tracker"].tolist() == [[150, 80, 158, 88]]
    assert counts["tracker"] == sum(int((d.expert == "tracker").sum()) for d in record) == 40


def _large_drone(n: int, rng: np.random.Generator) -> tuple[list[Frame], list[np.ndarray]]:
    """A dark 120x90 px ellipse (a close M300's body) crossing a 640x360 noisy sky at 6 px a
    frame (at 2-4 px the median background still holds most of it, and no pass sees it
    whole), and its true boxes."""
    import cv2

    frames, boxes = [], []
    for t in range(n):
        img = np.clip(rng.normal(170, 2.0, (360, 640)), 0, 255).astype(np.uint8)
        x, y = 20 + 6 * t, 120
        cv2.ellipse(img, (x + 60, y + 45), (60, 45), 0, 0, 360, 60, -1)
        frames.append(Frame(t, t / 30.0, img))
        boxes.append(np.array([x, y, x + 120, y + 90], np.float32))
    return frames, boxes


def _best_iou(found: np.ndarray, box: np.ndarray) -> float:
    if not len(found):
        return 0.0
    ix = np.clip(np.minimum(found[:, 2], box[2]) - np.maximum(found[:, 0], box[0]), 0, None)
    iy = np.clip(np.minimum(found[:, 3], box[3]) - np.maximum(found[:, 1], box[1]), 0, None)
    inter = ix * iy
    area = (found[:, 2] - found[:, 0]) * (found[:, 3] - found[:, 1])
    return float(np.max(inter / (area + (box[2] - box[0]) * (box[3] - box[1]) - inter)))


def test_coarse_passes_see_a_large_drone_whole(rng):
    """At full resolution a 120 px drone is too large for either expert: motion sees only
    its moving edges, as fragments, and sky-contrast's 15 px element at 1/4 covers 60 px.
    The 1/8 passes see it whole; measured again at full resolution, their boxes fit it to
    about a pixel (IoU > 0.95 with the truth)."""
    frames, boxes = _large_drone(30, rng)
    late = range(16, 30)  # past the motion expert's history

    def motion_ious(cfg: MotionConfig) -> list[float]:
        dets = list(MotionExpert(cfg).detect(iter(frames), NoConsensus()))
        return [_best_iou(dets[t].xyxy_px, boxes[t]) for t in late]

    def share(ious: list[float]) -> float:
        return float(np.mean(np.array(ious) >= 0.5))

    assert share(motion_ious(MotionConfig(coarse_factor=0))) == 0.0
    assert min(motion_ious(MotionConfig(coarse_factor=8))) > 0.95

    def sky_ious(cfg: SkyContrastConfig) -> list[float]:
        return [
            _best_iou(SkyContrastExpert(cfg).detect_frame(frames[t].image)[0], boxes[t])
            for t in late
        ]

    assert share(sky_ious(SkyContrastConfig(coarse_factor=0))) == 0.0
    # Measured again at full resolution, not 8 px coarse: the 120x90 ellipse to a pixel.
    assert min(sky_ious(SkyContrastConfig(coarse_factor=8))) > 0.95


def _sky_with(
    rng: np.random.Generator,
    *,
    soft: bool = False,
    gradient: float = 0.0,
    cloud_at: int | None = None,
    cloud_levels: float = 60.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A 640x360 noisy sky with a dark 100x60 px object at (250, 150) (sharp, or blurred
    into a soft blob like a cloud's shadow), and the object's true box; ``gradient`` grey
    levels a pixel across the sky; ``cloud_at``: a cloud bank from that column on,
    ``cloud_levels`` brighter than the sky (negative: darker)."""
    import cv2

    img = rng.normal(170, 2.0, (360, 640)) + gradient * np.arange(640)[None, :]
    shape = np.zeros((360, 640), np.float32)
    cv2.ellipse(shape, (300, 180), (50, 30), 0, 0, 360, 1.0, -1)
    if soft:
        shape = cv2.GaussianBlur(shape, (0, 0), 12)
        shape /= shape.max()
    img -= 110 * shape
    if cloud_at is not None:
        img[:, cloud_at:] += cloud_levels
    return np.clip(img, 0, 255).astype(np.uint8), np.array([250, 150, 351, 211], np.float32)


def test_a_coarse_box_is_measured_again_to_the_pixel_in_clear_sky(rng):
    """A 1/16 pass's box is 16 px coarse; measured again at full resolution it spans the
    object to the pixel, on flat sky and on a sky with a gradient across it alike, and
    from a box that holds only part of the object (motion's leading edge)."""
    from skytrace.experts.base import remeasured

    for gradient in (0.0, 0.08):
        gray, truth = _sky_with(rng, gradient=gradient)
        coarse = np.array([[240, 144, 352, 224], [304, 160, 352, 208]], np.float32)
        for sky_plane in (False, True):
            boxes, found = remeasured(gray, coarse, sky_plane=sky_plane)
            assert found.all()
            np.testing.assert_allclose(boxes, [truth, truth], atol=1.0)


def test_a_remeasured_box_spans_faint_rotor_discs_under_shaded_sky(rng):
    """Sky shaded by 10 grey levels puts the object threshold at about 50 levels, over
    the rotor discs (35 levels darker than the sky) beside a body 110 levels darker; the
    box still spans the discs, which join the body on its side of the sky."""
    import cv2

    from skytrace.experts.base import remeasured

    x = np.arange(640)[None, :]
    img = rng.normal(170, 2.0, (360, 640)) + 10 * np.sin(2 * np.pi * x / 97.0)
    discs = np.zeros((360, 640), np.float32)
    for cx in (250, 390):
        cv2.ellipse(discs, (cx, 180), (20, 8), 0, 0, 360, 1.0, -1)
    img -= 35 * discs
    body = np.zeros((360, 640), np.float32)
    cv2.ellipse(body, (320, 180), (50, 20), 0, 0, 360, 1.0, -1)
    img = np.where(body > 0, 60.0, img)
    gray = np.clip(img, 0, 255).astype(np.uint8)
    for sky_plane in (False, True):
        boxes, found = remeasured(
            gray, np.array([[272, 160, 368, 208]], np.float32), sky_plane=sky_plane
        )
        assert found.tolist() == [True]
        np.testing.assert_allclose(boxes[0], [230, 160, 411, 201], atol=1.0)


def test_a_coarse_box_on_a_soft_blob_or_by_a_bank_of_its_own_shade_is_dropped(rng):
    """What a 1/16 pass boxes besides drones: soft blobs (a cloud's shadow, glare), whose
    edge ramps over tens of pixels, and objects by a bank as dark as they are (a dark
    cloud, a tree line), where the sky around the box is not clear on their side. Neither
    is kept; the same sharp object in clear sky is. With the sky a plane and each side
    judged alone (``sky_plane``, what coarse boxes get), so is a dark object beside bright
    cloud, the sky's other side (a close M300 over scattered cumulus); judged against one
    grey level on both sides at once (a fine pass's small windows), it is not."""
    from skytrace.experts.base import remeasured

    coarse = np.array([[240, 144, 352, 224]], np.float32)
    truth = _sky_with(rng)[1]

    def kept(sky_plane: bool, **scene: Any) -> bool:
        return bool(remeasured(_sky_with(rng, **scene)[0], coarse, sky_plane=sky_plane)[1][0])

    for plane in (False, True):
        assert kept(plane)
        assert not kept(plane, soft=True)
        assert not kept(plane, cloud_at=380, cloud_levels=-60)
        assert kept(plane, cloud_at=450, cloud_levels=-60)
        assert kept(plane, cloud_at=450)
    assert not kept(False, cloud_at=380)
    box, found = remeasured(_sky_with(rng, cloud_at=380)[0], coarse, sky_plane=True)
    assert found.tolist() == [True]
    np.testing.assert_allclose(box[0], truth, atol=1.5)


def _merged_by_pairs(boxes: np.ndarray, scores: np.ndarray) -> list[tuple[float, ...]]:
    """Reference: join any two intersecting boxes into their union (best score) until no two
    intersect; the order of joins does not change the result."""
    items = [(list(map(float, b)), float(c)) for b, c in zip(boxes, scores, strict=True)]
    joined = True
    while joined:
        joined = False
        for i in range(len(items)):
            for j in range(i + 1, len(items)):
                a, b = items[i][0], items[j][0]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    union = [min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])]
                    items[i] = (union, max(items[i][1], items[j][1]))
                    del items[j]
                    joined = True
                    break
            if joined:
                break
    return sorted((*b, c) for b, c in items)


@settings(deadline=None, derandomize=True, database=None, max_examples=300)
@given(
    st.lists(
        st.tuples(st.integers(0, 60), st.integers(0, 60), st.integers(1, 25), st.integers(1, 25)),
        max_size=12,
    ),
    st.randoms(use_true_random=False),
)
def test_merging_overlapping_boxes_keeps_every_group_as_its_union(corners, random):
    """Every box ends up inside one returned box, none of which intersect. (Until this test,
    a box absorbed early in a pass was visited later in it and took its absorber with it:
    two overlapping fragments of one drone came back as nothing.)"""
    boxes = np.array([[x, y, x + w, y + h] for x, y, w, h in corners], np.float32).reshape(-1, 4)
    scores = np.array([random.random() for _ in corners], np.float32)
    merged, best = merge_overlapping(boxes, scores)
    got = sorted((*map(float, b), float(c)) for b, c in zip(merged, best, strict=True))
    assert got == _merged_by_pairs(boxes, scores)


class _Measuring:
    """An expert that measures a target's true box in every frame (a perfect motion expert)."""

    name = "seer"

    def __init__(self, truth: list[np.ndarray]) -> None:
        self.truth = truth

    def detect(self, frames, consensus):
        for f in frames:
            yield Detections.from_boxes([self.truth[f.index]], [0.9], self.name, f.index, f.t_s)


def _closing_target(n: int, rng: np.random.Generator) -> tuple[list[Frame], list[np.ndarray]]:
    """A dark square growing from 10 to 40 px as it crosses a noisy sky (a drone closing in)."""
    frames, truth = [], []
    for t in range(n):
        img = np.clip(rng.normal(170, 2.0, (H, W)), 0, 255).astype(np.uint8)
        side = 10 + 30 * t / (n - 1)
        x0, y0 = 30 + 1.5 * t, 60 - side / 2
        box = np.array([x0, y0, x0 + side, y0 + side])
        img[int(round(y0)) : int(round(y0 + side)), int(round(x0)) : int(round(x0 + side))] = 60
        frames.append(Frame(t, t / 30.0, img))
        truth.append(box)
    return frames, truth


def test_the_fused_box_keeps_up_with_a_closing_drone_whatever_size_the_tracker_carries(rng):
    frames, truth = _closing_target(60, rng)

    def heights(config: FusionConfig) -> tuple[np.ndarray, dict[str, int]]:
        experts = [_Measuring(truth), CorrelationTrackerExpert()]  # seeded by the one chain
        fused, counts = detect_and_fuse(iter(frames), experts, config)
        return np.array([b.xyxy_px[3] - b.xyxy_px[1] for b in fused]), counts

    true_h = np.array([b[3] - b[1] for b in truth])
    measured, counts = heights(FusionConfig())
    assert counts["tracker"] > 45  # the tracker ran and sat in the clusters
    after_seed = slice(10, None)
    np.testing.assert_allclose(measured[after_seed], true_h[after_seed], atol=1e-3)
    # Averaged in, the tracker's size (a copy of an older consensus) drags the fused box
    # below the drone, until the two no longer overlap enough to fuse at all.
    averaged, _ = heights(FusionConfig(average_carried_sizes=True))
    assert np.nanmedian(averaged[after_seed] / true_h[after_seed]) < 0.97


def test_a_track_lost_for_a_frame_resumes_on_the_drone_not_on_a_passing_bird(rng):
    """A large drone drifts slowly and changes its look at frame 35 (the tracker's template
    no longer matches); a small bird crosses nearby. One expert sees both throughout, a
    second the drone for the first 10 frames (the consensus the tracker starts from)."""
    n = 50
    frames, drone, bird = [], [], []
    for t in range(n):
        img = np.clip(rng.normal(170, 2.0, (H, W)), 0, 255).astype(np.uint8)
        d = np.array([60 + 0.2 * t, 40, 90 + 0.2 * t, 70])
        b = np.array([20 + 2.5 * t, 90, 26 + 2.5 * t, 95])
        x0, y0 = int(round(d[0])), int(round(d[1]))
        patch = np.full((30, 30), 60, np.uint8)
        patch[::6] = 120
        if t >= 35:  # lights on: the tracker's template (cut at frame 30) stops matching
            patch = 255 - patch
        img[y0 : y0 + 30, x0 : x0 + 30] = patch
        img[int(b[1]) : int(b[3]), int(round(b[0])) : int(round(b[0])) + 6] = 90
        frames.append(Frame(t, t / 30.0, img))
        drone.append(d)
        bird.append(b)

    class _Both:
        name = "seer"

        def detect(self, stream, consensus):
            for f in stream:
                boxes = [drone[f.index], bird[f.index]]
                yield Detections.from_boxes(boxes, [0.9, 0.9], self.name, f.index, f.t_s)

    class _Early:
        name = "early"

        def detect(self, stream, consensus):
            for f in stream:
                boxes = [drone[f.index]] if f.index < 10 else np.zeros((0, 4))
                yield Detections.from_boxes(boxes, [0.9] * len(boxes), self.name, f.index, f.t_s)

    def on_drone(config: TrackerConfig) -> np.ndarray:
        experts = [_Both(), _Early(), CorrelationTrackerExpert(config)]
        fused, _ = detect_and_fuse(iter(frames), experts, FusionConfig())
        centre_x = np.array([(b.xyxy_px[0] + b.xyxy_px[2]) / 2 for b in fused])
        return np.abs(centre_x - np.array([(d[0] + d[2]) / 2 for d in drone])) < 5

    resumed = on_drone(TrackerConfig())
    assert resumed[:35].all() and resumed[37:].all()
    chains_only = on_drone(TrackerConfig(continue_frames=0))
    assert chains_only[:35].all() and not chains_only[37:].any()  # the bird's chain took it


def test_the_backfill_window_holds_no_more_images_than_its_byte_cap_newest_first():
    """90 frames of 4K grey would be 750 MB: past the cap the oldest held images go, so a
    long gap is followed back only as far as the newest of them."""
    from skytrace.labelling.track2d import _Backfill

    fused: list[FusedBox] = []
    nan = np.full(4, np.nan)
    window = _Backfill([], fused, {}, FusionConfig(), None, None, frames=50, max_bytes=3 * 64)
    for t in range(20):  # no box at all: every frame would be held
        fused.append(FusedBox(t, t / 30.0, nan, 0.0, 0))
        window.add(Frame(t, t / 30.0, np.zeros((8, 8), np.uint8)), Detections.empty(t, t / 30.0))
        held = [e.frame.index for e in window.kept if e.frame is not None]
        assert held == list(range(max(0, t - 2), t + 1))
        assert window.held_bytes == 64 * len(held)
    unbounded = _Backfill([], fused[:0], {}, FusionConfig(), None, None, frames=50)
    for t in range(20):
        unbounded.fused.append(FusedBox(t, t / 30.0, nan, 0.0, 0))
        unbounded.add(Frame(t, t / 30.0, np.zeros((8, 8), np.uint8)), Detections.empty(t, t / 30.0))
    assert sum(e.frame is not None for e in unbounded.kept) == 20


def _thermal_horizon(rng: np.random.Generator, target_row: int) -> tuple[np.ndarray, np.ndarray]:
    """A 320x256 thermal-like view: a sky that darkens towards a warm (bright) tree line at
    row 150, and a hot 12x4 px drone whose top row is ``target_row``; the frame and the
    drone's box."""
    rows = np.arange(256, dtype=np.float64)[:, None]
    sky = 100.0 - 60.0 * np.clip((rows - 60) / 90, 0, 1)  # 100 at the top, 40 above the trees
    img = np.broadcast_to(sky, (256, 320)).copy()
    img[150:] = 200.0  # the tree line and the ground, warm
    img += rng.normal(0, 1.0, img.shape)  # a thermal sky is smooth
    img[target_row : target_row + 4, 160:172] = 250.0
    box = np.array([160, target_row, 172, target_row + 4], np.float32)
    return np.clip(img, 0, 255).astype(np.uint8), box


# Closer to the tree line (row 130 here) the fine scale's own response to the dark band
# joins the drone too, and neither scale boxes it: not covered.
@pytest.mark.parametrize("target_row", [100, 118])
def test_a_small_target_by_a_large_dark_band_keeps_its_own_box(rng, target_row):
    """The quarter scale sees the dark sky above a warm horizon as one region too large to
    be a target, and a drone beside it joins it: that region was dropped with the drone in
    it (a thermal F450 had no sky-contrast box for its first 12 frames). The fine scale
    alone still separates it."""
    from skytrace.geometry.boxes import iou_matrix

    img, box = _thermal_horizon(rng, target_row)
    expert = SkyContrastExpert()
    boxes, conf = expert.detect_frame(img)
    assert len(boxes), "no box at all"
    best = iou_matrix(box[None], boxes)[0]
    assert best.max() > 0.5, (boxes, conf)
    assert conf[int(np.argmax(best))] > 0.3
    # What the fine scale alone adds in such regions is the same detector's own boxes: the
    # fine pass by itself finds the drone there too.
    fine = SkyContrastExpert(SkyContrastConfig(scales=(1,), coarse_factor=0))
    fb, _ = fine.detect_frame(img)
    assert iou_matrix(box[None], fb)[0].max() > 0.5


def _jerky_square(rng: np.random.Generator, offsets: list[tuple[int, int]]) -> list[Frame]:
    """A dark 8 px square crossing a still scene (sky over 40 rows of blotchy ground) at
    3 px a frame, filmed by a camera whose view moves by ``offsets`` (whole pixels)."""
    import cv2

    margin = 30
    ground = cv2.GaussianBlur(rng.normal(0, 1, (40 + 2 * margin, W + 2 * margin)), (0, 0), 1.5)
    ground = np.clip(120 + ground / ground.std() * 40, 0, 255).astype(np.uint8)
    frames = []
    for t, (ox, oy) in enumerate(offsets):
        scene = np.clip(rng.normal(170, 2.0, (H + 2 * margin, W + 2 * margin)), 0, 255)
        scene = scene.astype(np.uint8)
        scene[H - 40 + margin :] = ground[: 40 + margin]
        x, y = margin + 20 + 3 * t, margin + 40
        scene[y : y + 8, x : x + 8] = 60
        image = scene[margin + oy : margin + oy + H, margin + ox : margin + ox + W].copy()
        frames.append(Frame(t, t / 30.0, image))
    return frames


def test_motion_aligned_to_a_jerking_camera_sees_the_target_and_not_the_ground(rng):
    jumps = {20: (5, -3), 27: (-4, 2), 33: (6, 4)}
    offsets, at = [], np.zeros(2, int)
    for t in range(45):
        at = at + np.array(jumps.get(t, (0, 0)))
        offsets.append((int(at[0]), int(at[1])))
    frames = _jerky_square(rng, offsets)

    def run(frames: list[Frame], align: bool) -> list[Detections]:
        record: list[Detections] = []
        expert = MotionExpert(MotionConfig(align_camera=align))
        detect_and_fuse(iter(frames), [expert], FusionConfig(min_support=1), record=record)
        return record

    def off_target(dets: list[Detections]) -> int:
        """Boxes in frames 20-44 whose centre is more than 10 px from the square's."""
        count = 0
        for t in range(20, 45):
            cx, cy = 20 + 3 * t + 4 - offsets[t][0], 44 - offsets[t][1]
            d = dets[t].xyxy_px
            far = np.hypot((d[:, 0] + d[:, 2]) / 2 - cx, (d[:, 1] + d[:, 3]) / 2 - cy) > 10
            count += int(far.sum())
        return count

    plain, aligned = run(frames, False), run(frames, True)
    assert off_target(plain) > 20  # each jump lights up the ground's edges for 15 frames
    assert off_target(aligned) == 0
    hits = []
    for t in range(20, 45):
        cx, cy = 20 + 3 * t + 4 - offsets[t][0], 44 - offsets[t][1]
        d = aligned[t].xyxy_px
        hits.append(
            bool(np.any((d[:, 0] <= cx) & (cx <= d[:, 2]) & (d[:, 1] <= cy) & (cy <= d[:, 3])))
        )
    assert all(hits)
    # A still camera measures no move: aligning changes nothing.
    still = _jerky_square(rng, [(0, 0)] * 30)
    a, b = ([d.xyxy_px for d in run(still, align)] for align in (False, True))
    assert len(a) == len(b) == 30 and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
