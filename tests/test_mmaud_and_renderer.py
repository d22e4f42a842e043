"""The MMAUD loader on fixtures in both published layouts, and the renderer's truth against itself."""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest
from conftest import render_small
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from skytrace.eval import mmaud
from skytrace.eval.synth import load_truth, save_mmaud
from skytrace.io.video import iter_frames
from skytrace.types import SkytraceError


def _track(n: int = 50, seed: int = 0) -> mmaud.TruthTrack:
    rng = np.random.default_rng(seed)
    t = 1692845357.0 + np.cumsum(rng.uniform(0.08, 0.12, n))
    return mmaud.TruthTrack(t, rng.normal(0, 10, (n, 3)), "leica", rng.integers(0, 4, n))


def test_challenge_layout_round_trips(tmp_path):
    track = _track()
    mmaud.write_challenge(tmp_path / "Mavic2", track)
    back = mmaud.read_challenge(tmp_path / "Mavic2")
    np.testing.assert_allclose(back.t_s, track.t_s, atol=1e-6)
    np.testing.assert_array_equal(back.xyz_m, track.xyz_m)
    np.testing.assert_array_equal(back.class_id, track.class_id)


def test_leica_csv_round_trips_and_reads_rostopic_exports(tmp_path):
    track = _track()
    mmaud.write_leica_csv(tmp_path / "leica.csv", track)
    back = mmaud.read_leica_csv(tmp_path / "leica.csv")
    np.testing.assert_allclose(back.t_s, track.t_s, atol=1e-6)
    np.testing.assert_allclose(back.xyz_m, track.xyz_m, atol=1e-12)
    # `rostopic echo -p /leica/position` output, nanosecond stamps and extra columns.
    (tmp_path / "echo.csv").write_text(
        "%time,field.header.seq,field.header.stamp,field.header.frame_id,field.point.x,field.point.y,field.point.z\n"
        "1692845357500000000,1,1692845357500000000,leica,1.0,2.0,3.0\n"
        "1692845357400000000,0,1692845357400000000,leica,0.0,0.0,0.0\n"
    )
    echo = mmaud.read_leica_csv(tmp_path / "echo.csv")
    np.testing.assert_allclose(echo.t_s, [1692845357.4, 1692845357.5])
    np.testing.assert_allclose(echo.xyz_m[1], [1.0, 2.0, 3.0])
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    with pytest.raises(mmaud.MmaudError, match="need a time column"):
        mmaud.read_leica_csv(tmp_path / "bad.csv")


def test_association_interpolates_and_respects_gaps():
    t = np.array([0.0, 0.1, 0.2, 1.0, 1.1])
    xyz = np.column_stack([t * 10, t * 0, t * 0 + 5])
    track = mmaud.TruthTrack(t, xyz)
    got = mmaud.associate(
        np.array([-0.1, 0.0, 0.05, 0.15, 0.5, 1.05, 1.1, 1.2]), track, max_gap_s=0.25
    )
    np.testing.assert_allclose(got[[1, 2, 3, 5, 6], 0], [0.0, 0.5, 1.5, 10.5, 11.0])
    assert np.all(np.isnan(got[[0, 4, 7]]))  # before, across the 0.8 s gap, after


@settings(max_examples=30, deadline=None)
@given(st.floats(0.2, 5.0), st.integers(0, 10_000))
def test_umeyama_recovers_a_similarity_transform(scale, seed):
    rng = np.random.default_rng(seed)
    src = rng.normal(0, 5, (40, 3))
    rot = Rotation.random(random_state=seed).as_matrix()
    shift = rng.normal(0, 20, 3)
    dst = scale * src @ rot.T + shift
    s, r, t = mmaud.umeyama(src, dst)
    assert s == pytest.approx(scale, rel=1e-9)
    np.testing.assert_allclose(r, rot, atol=1e-9)
    np.testing.assert_allclose(mmaud.align(src, dst), dst, atol=1e-8)
    # Rigid case against an independent reference (scipy's Kabsch on centred points).
    _, r_rigid, _ = mmaud.umeyama(src, src @ rot.T + shift, with_scale=False)
    ref, _ = Rotation.align_vectors(src @ rot.T - (src @ rot.T).mean(0), src - src.mean(0))
    np.testing.assert_allclose(r_rigid, ref.as_matrix(), atol=1e-8)


def test_extrinsics_are_validated(tmp_path):
    good = np.eye(4)
    good[:3, 3] = [1, 2, 3]
    np.save(tmp_path / "T.npy", good)
    np.testing.assert_array_equal(mmaud.read_extrinsics(tmp_path / "T.npy"), good)
    (tmp_path / "T.txt").write_text(" ".join(map(str, (2 * np.eye(4)).ravel())))
    with pytest.raises(mmaud.MmaudError, match="not a rigid transform"):
        mmaud.read_extrinsics(tmp_path / "T.txt")


# -- the renderer's truth ------------------------------------------------------------------


@pytest.fixture(scope="module")
def tilted_clip(tmp_path_factory):
    path = tmp_path_factory.mktemp("truth") / "m300.mp4"
    render_small(
        path,
        drone="dji-m300",
        seed=5,
        pitch_deg=25.0,
        hfov_deg=75.0,
        min_range_m=5.0,
        max_range_m=50.0,
        birds=2,
        haze=0.3,
        sun_glare=0.5,
        motion_blur=True,
        exposure_flicker=0.1,
    )
    return path


def test_truth_projects_inside_its_box_and_shrinks_as_one_over_z(tilted_clip):
    truth = load_truth(tilted_clip)
    k = truth.intrinsics
    vis = truth.visible
    assert vis.mean() > 0.8
    p = truth.position_cam_m[vis]
    u, v = k.fx * p[:, 0] / p[:, 2] + k.cx, k.fy * p[:, 1] / p[:, 2] + k.cy
    b = truth.box_xyxy_px[vis]
    inside = (u >= b[:, 0] - 1) & (u <= b[:, 2] + 1) & (v >= b[:, 1] - 1) & (v <= b[:, 3] + 1)
    assert inside.mean() > 0.98
    # Box size ∝ 1/Z: the metric size a box implies, diagonal·Z/f, stays within the drone's own
    # extent over a 5-50 m flight (it varies with attitude and elevation, not with range).
    from skytrace.labelling import drones

    d = drones.get("dji-m300")
    diag = np.hypot(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1])
    # Near the image centre: off-axis, a pinhole stretches objects (by 1/cos² of the angle).
    far = (np.abs(u - k.cx) < 0.3 * k.width_px) & (np.abs(v - k.cy) < 0.3 * k.height_px)
    implied = diag[far] * p[far, 2] / k.fx
    extent = np.sqrt((d.diagonal_m + d.prop_m) ** 2 + d.height_m**2)
    assert far.sum() > 20 and p[far, 2].max() / p[far, 2].min() > 1.5  # a real range of distances
    # A box around a shape of extent E has a diagonal of at most √2·E.
    assert implied.min() > d.height_m and implied.max() < np.sqrt(2) * extent, (
        implied.min(),
        implied.max(),
    )
    zr = p[far, 2].max() / p[far, 2].min()
    assert (
        implied.max() / implied.min() < 0.8 * zr
    )  # a box that did not shrink as 1/Z would spread by zr
    assert np.corrcoef(np.log(p[far, 2]), np.log(diag[far]))[0, 1] < -0.9
    # World and camera frames agree through the stored extrinsics (static camera).
    np.testing.assert_allclose(
        mmaud.camera_to_world(truth.position_cam_m, truth.world_from_camera),
        truth.position_world_m,
        atol=1e-9,
    )


def test_rendered_truth_reads_back_through_the_mmaud_loader(tilted_clip, tmp_path):
    truth = load_truth(tilted_clip)
    save_mmaud(truth, tmp_path / "seq")
    track = mmaud.read_challenge(tmp_path / "seq")
    assert set(track.class_id.tolist()) == {4}  # dji-m300 in MMAUD_TYPES order
    t_frames = 1.7e9 + truth.t_s
    world = mmaud.associate(t_frames, track, max_gap_s=0.2)
    est_world = mmaud.camera_to_world(
        truth.position_cam_m, mmaud.read_extrinsics(tmp_path / "seq" / "extrinsics.json")
    )
    err = np.linalg.norm(world - est_world, axis=1)
    assert np.nanmax(err) < 0.1 and np.isfinite(err).mean() > 0.9  # 10 Hz interpolation only
    csv_track = mmaud.read_leica_csv(tmp_path / "seq" / "leica.csv")
    np.testing.assert_allclose(csv_track.xyz_m, track.xyz_m, atol=1e-9)


def test_a_seed_reproduces_a_clip_bit_for_bit(tmp_path):
    a = render_small(tmp_path / "a.mp4", seed=9, duration_s=1.0, birds=1, motion_blur=True)
    b = render_small(tmp_path / "b.mp4", seed=9, duration_s=1.0, birds=1, motion_blur=True)
    digest = [hashlib.sha256(p.read_bytes()).hexdigest() for p in (a, b)]
    frames = [[f.image for f in iter_frames(p, "rgb24")] for p in (a, b)]
    assert all(np.array_equal(x, y) for x, y in zip(*frames, strict=True))
    assert digest[0] == digest[1]
    ta, tb = (p.with_name(p.stem + ".truth.csv").read_bytes() for p in (a, b))
    assert ta == tb
    c = render_small(tmp_path / "c.mp4", seed=10, duration_s=1.0)
    assert hashlib.sha256(c.read_bytes()).hexdigest() != digest[0]


def test_distractor_boxes_hold_the_birds_the_renderer_draws(tmp_path):
    from skytrace.eval.synth import SceneConfig, render
    from skytrace.eval.synth.sky import Distractors

    scene = SceneConfig(
        seed=4,
        duration_s=1.0,
        width_px=320,
        height_px=180,
        clouds=0.0,
        noise_sigma=0.0,
        draw_drone=False,
        birds=3,
        bird_size_px=(20.0, 30.0),
    )
    truth = render(tmp_path / "birds.mp4", scene)
    render(tmp_path / "sky.mp4", dataclasses.replace(scene, birds=0))  # the same sky alone
    effects = Distractors(scene, np.random.default_rng([scene.seed, 2]))
    seen = 0
    skies = iter_frames(tmp_path / "sky.mp4", "gray")
    for frame, sky in zip(iter_frames(tmp_path / "birds.mp4", "gray"), skies, strict=True):
        boxes = effects.boxes(float(truth.t_s[frame.index]))["bird"]
        dark = sky.image.astype(int) - frame.image > 40  # birds are drawn at grey ~43
        inside = np.zeros_like(dark)
        for x0, y0, x1, y1 in boxes:
            # two pixels of margin: anti-aliased lines, then the video codec, spread a bird
            inside[max(int(y0) - 2, 0) : int(y1) + 3, max(int(x0) - 2, 0) : int(x1) + 3] = True
        # Every dark pixel belongs to a bird in the frame, or to one crossing its edge
        # (those boxes are left out).
        edge = np.zeros_like(dark)
        edge[:, :12] = edge[:, -12:] = edge[:12] = edge[-12:] = True  # > a half-span
        assert not np.any(dark & ~inside & ~edge)
        seen += len(boxes)
        for x0, y0, x1, y1 in boxes:  # and each box holds a bird
            assert dark[int(y0) : int(y1) + 1, int(x0) : int(x1) + 1].any()
    assert seen >= 10


@pytest.mark.parametrize(
    "slug", ["dji-mavic-3", "dji-phantom-4", "dji-m300", "dji-avata", "dji-f450", "hubsan-h107d"]
)
def test_the_rendered_drone_has_the_outline_the_box_model_predicts(slug):
    """From any view, the mesh the renderer draws spans exactly what the box model's
    silhouette points span (the model predicts boxes from them), and its height is the
    catalog's: nothing of the mesh stands above the rotor discs or below the feet."""
    from skytrace.eval.synth import drone_mesh
    from skytrace.labelling import drones

    mesh = np.concatenate([p for p, _, _ in drone_mesh(slug)])
    outline = drones.silhouette_points(slug)
    assert np.ptp(mesh[:, 2]) == pytest.approx(drones.get(slug).height_m, rel=1e-9)
    for rot in Rotation.random(50, random_state=7).as_matrix():
        seen, predicted = mesh @ rot.T, outline @ rot.T
        np.testing.assert_allclose(seen.min(axis=0), predicted.min(axis=0), atol=1e-9)
        np.testing.assert_allclose(seen.max(axis=0), predicted.max(axis=0), atol=1e-9)


def test_a_rendered_drone_pitches_its_nose_down_with_speed():
    """Flying forward tilts the nose down (world z is up) by 2° per m/s up to 25°; hovering
    is level. (The first renderer pitched the nose up.)"""
    from skytrace.eval.synth.scene import attitude

    nose = np.array([1.0, 0.0, 0.0])  # FRD body forward
    for speed, tilt in ((0.0, 0.0), (5.0, 10.0), (20.0, 25.0)):
        for yaw in (0.0, 1.0, -2.5):
            heading = np.array([np.cos(yaw), np.sin(yaw), 0.0])
            world = attitude(yaw, speed * heading) @ nose
            assert np.degrees(np.arcsin(-world[2])) == pytest.approx(tilt, abs=1e-9)
            assert world[:2] @ heading[:2] > 0  # still pointing where it flies


def test_a_rendered_drone_leans_into_its_travel_whatever_its_heading():
    """Thrust tilts the way a multirotor moves, so the rotor plane leans into the velocity
    by the same 2° per m/s while the nose points elsewhere (the heading lags a turn); the
    heading only turns the airframe about the thrust axis. (The first law pitched the nose
    down whatever the direction of travel.)"""
    from scipy.spatial.transform import Rotation

    from skytrace.eval.synth.scene import attitude

    up = np.array([0.0, 0.0, -1.0])  # FRD body up: the thrust axis
    for travel, yaw in ((0.0, 1.2), (2.0, -0.4), (-2.5, 2.9)):
        direction = np.array([np.cos(travel), np.sin(travel), 0.0])
        body_to_world = attitude(yaw, 5.0 * direction)
        thrust = body_to_world @ up
        assert np.degrees(np.arccos(thrust[2])) == pytest.approx(10.0, abs=1e-9)
        np.testing.assert_allclose(
            thrust[:2] / np.linalg.norm(thrust[:2]), direction[:2], atol=1e-12
        )
        # What the flight adds to the hovering attitude is a turn about the horizontal axis
        # across the travel: the heading is the hovering one.
        lean = Rotation.from_matrix(body_to_world @ attitude(yaw, np.zeros(3)).T).as_rotvec()
        across = np.cross([0.0, 0.0, 1.0], direction)
        np.testing.assert_allclose(lean, np.radians(10.0) * across, atol=1e-12)
        np.testing.assert_allclose(body_to_world.T @ body_to_world, np.eye(3), atol=1e-12)


def test_a_rendered_airplane_flies_a_straight_line_nose_first_with_level_wings():
    from skytrace.eval.synth import SceneConfig
    from skytrace.eval.synth.scene import camera_rotation, nose_first, trajectory
    from skytrace.geometry.camera import from_hfov

    cfg = SceneConfig(aircraft="airplane", min_range_m=200, max_range_m=900, max_speed_mps=60)
    k = from_hfov(cfg.width_px, cfg.height_px, cfg.hfov_deg)
    t = np.arange(90) / 30.0
    pos, vel = trajectory(cfg, k, camera_rotation(cfg.pitch_deg), np.random.default_rng(4), t)
    np.testing.assert_allclose(vel, np.tile(vel[0], (len(t), 1)))
    np.testing.assert_allclose(pos, pos[0] + np.outer(t, vel[0]), atol=1e-9)
    assert 0.6 * 60 <= np.linalg.norm(vel[0]) <= 60
    rng = np.random.default_rng(5)
    for v in rng.normal(0, 30, (20, 3)):
        r = nose_first(v, 0.3)
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
        np.testing.assert_allclose(r[:, 0], v / np.linalg.norm(v), atol=1e-12)  # nose
        assert abs(r[2, 1]) < 1e-12  # the right wing is level
        assert r[2, 2] < 0  # and body down points down (FRD in ENU)


@pytest.mark.parametrize("kind", ["airplane", "helicopter"])
def test_aircraft_renders_with_a_tight_truth_box_and_a_new_airframe_per_seed(tmp_path, kind):
    from skytrace.eval.synth import SceneConfig, render
    from skytrace.eval.synth.mesh import aircraft_mesh

    scene = SceneConfig(
        aircraft=kind,
        aircraft_span_m=12.0,
        min_range_m=120.0,
        max_range_m=300.0,
        max_speed_mps=10.0,
        duration_s=1.0,
        width_px=320,
        height_px=192,
        clouds=0.0,
        seed=2,
    )
    truth = render(tmp_path / "a.mp4", scene)
    assert truth.drone == kind and truth.visible.any()
    frames = {f.index: f.image.astype(float) for f in iter_frames(tmp_path / "a.mp4", "gray")}
    empty = dataclasses.replace(scene, draw_drone=False)
    render(tmp_path / "empty.mp4", empty)
    sky = {f.index: f.image.astype(float) for f in iter_frames(tmp_path / "empty.mp4", "gray")}
    for i in np.flatnonzero(truth.visible)[:5]:
        x0, y0, x1, y1 = truth.box_xyxy_px[i].astype(int)
        diff = np.abs(frames[i] - sky[i])
        assert diff[y0:y1, x0:x1].max() > 25  # the aircraft is drawn inside its box
        outside = diff.copy()
        outside[max(y0 - 2, 0) : y1 + 2, max(x0 - 2, 0) : x1 + 2] = 0
        assert outside.max() < 20  # ... and nowhere else (codec noise only)
    a, b = (aircraft_mesh(kind, 12.0, np.random.default_rng(s)) for s in (0, 1))
    assert not all(np.allclose(p, q) for (p, *_), (q, *_) in zip(a, b, strict=False))
    with pytest.raises(ValueError, match="aircraft must be"):
        aircraft_mesh("glider", 12.0, np.random.default_rng(0))
    with pytest.raises(SkytraceError, match="aircraft must be"):
        SceneConfig(aircraft="glider")
