"""Projection, Jacobians, and the EKF/RTS against filterpy on the same model and noise."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skytrace.geometry.camera import (
    from_hfov,
    from_metadata,
    intrinsics_to_metadata,
    project,
    project_jacobian,
)
from skytrace.labelling.depth import size_prior_m
from skytrace.refine.config import RefineConfig
from skytrace.refine.ekf import _reach_back, near_measurement, refine
from skytrace.refine.filter import (
    Gaussian,
    predict,
    process_noise,
    rts_smooth,
    transition,
    update,
)
from skytrace.refine.observation import BoxShapeModel, PaperHeightModel
from skytrace.types import Intrinsics, Track2D

K = Intrinsics(1100.0, 1090.0, 640.0, 360.0, 1280, 720, "given")


def test_projection_matches_cv2(rng):
    pts = rng.uniform([-5, -3, 5], [5, 3, 50], (50, 3))
    ours = project(pts, K)
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K.matrix, None)
    np.testing.assert_allclose(ours, ref[:, 0], atol=1e-9)


def test_projection_jacobian_matches_finite_differences(rng):
    for p in rng.uniform([-5, -3, 5], [5, 3, 50], (10, 3)):
        j = project_jacobian(p, K)
        num = np.column_stack(
            [(project(p + e, K) - project(p - e, K)) / 2e-6 for e in np.eye(3) * 1e-6]
        )
        np.testing.assert_allclose(j, num, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("model_cls", ["paper", "box"])
def test_measurement_jacobians_match_finite_differences(model_cls, rng):
    # The box's full derivative, velocity columns included (sizes_inform_velocity).
    cfg = RefineConfig(camera_pitch_deg=10.0, sizes_inform_velocity=True)
    model = (
        PaperHeightModel(K, 0.2, cfg)
        if model_cls == "paper"
        else BoxShapeModel(K, "dji-mavic-3", cfg)
    )
    for _ in range(5):
        x = np.concatenate([rng.uniform([-3, -3, 8], [3, 3, 40]), rng.uniform(-6, 6, 3)])
        num = np.column_stack([(model.h(x + e) - model.h(x - e)) / 2e-5 for e in np.eye(6) * 1e-5])
        np.testing.assert_allclose(model.jacobian(x), num, rtol=2e-2, atol=2e-3)


def test_by_default_a_box_size_does_not_correct_the_velocity(rng):
    """The size rows' velocity columns are zero unless ``sizes_inform_velocity``; the
    position columns and everything else are the full model's."""
    full = BoxShapeModel(K, "dji-mavic-3", RefineConfig(sizes_inform_velocity=True))
    model = BoxShapeModel(K, "dji-mavic-3", RefineConfig())
    x = np.array([1.0, -0.5, 15.0, 4.0, 0.5, -3.0])
    z_full, j_full, r_full = full.linearize(x)
    z, j, r = model.linearize(x)
    assert np.abs(j_full[2:, 3:]).max() > 1e-3  # a moving drone's box does follow its speed
    np.testing.assert_array_equal(j[2:, 3:], 0.0)
    np.testing.assert_array_equal(j[:, :3], j_full[:, :3])
    np.testing.assert_array_equal(z, z_full)
    np.testing.assert_array_equal(r, r_full)


def test_box_model_linearises_many_states_as_it_does_one(rng):
    """The batched linearisation (an iterated smoother's) gives each state's own numbers,
    over more states than one block holds."""
    from skytrace.refine import observation

    model = BoxShapeModel(K, "dji-phantom-4", RefineConfig(camera_pitch_deg=5.0))
    n = observation._BLOCK * 2 + 7
    xs = np.column_stack([rng.uniform([-4, -3, 4], [4, 3, 60], (n, 3)), rng.normal(0, 3, (n, 3))])
    many = model.linearize_many(xs)
    one = [model.linearize(x) for x in xs]
    for k in range(3):
        np.testing.assert_allclose(many[k], np.stack([o[k] for o in one]), rtol=1e-12, atol=1e-12)
    assert [a.shape for a in model.linearize_many(xs[:0])] == [(0, 4), (0, 4, 6), (0, 4, 4)]
    paper = PaperHeightModel(K, 0.2, RefineConfig())
    lin = paper.linearize_many(xs[:3])
    np.testing.assert_allclose(lin[1][2], paper.jacobian(xs[2]))


def test_intrinsics_round_trip_through_metadata():
    k = from_hfov(1280, 720, 60.0)
    back = from_metadata(intrinsics_to_metadata(k), 1280, 720)
    assert back is not None and back.source == "metadata"
    np.testing.assert_allclose(
        [back.fx, back.fy, back.cx, back.cy], [k.fx, k.fy, k.cx, k.cy], rtol=1e-6
    )
    assert abs(k.hfov_deg - 60.0) < 1e-9


def _simulated_track(rng, n=120, fps=30.0):
    t = np.arange(n) / fps
    pos = np.column_stack([-2 + 1 * t, -1 + 0.5 * t, 25 - 4 * t])  # inside the frame throughout
    uv = project(pos, K)
    h = 0.2 * K.fy / pos[:, 2]
    uv_n = uv + rng.normal(0, 0.5, uv.shape)
    h_n = h + rng.normal(0, 1.0, n)
    xyxy = np.column_stack(
        [uv_n[:, 0] - h_n, uv_n[:, 1] - h_n / 2, uv_n[:, 0] + h_n, uv_n[:, 1] + h_n / 2]
    )
    support = np.full(n, 2)
    support[40:46] = 0  # a gap: predicted, not measured
    xyxy[support == 0] = np.nan
    center = np.where(support[:, None] > 0, uv_n, np.nan)
    track = Track2D(np.arange(n), t, xyxy, np.ones(n), support, center, xyxy[:, 2:] - xyxy[:, :2])
    return track, pos, uv_n, h_n, support


def _bare_filter(**changes) -> RefineConfig:
    """The paper's filter without gating or the reported σ's extra terms (tested on their
    own below)."""
    bare = RefineConfig(
        observation="paper",
        gate_probability=1.0,
        size_scale_sigma=0.0,
        center_bias_u_px=0.0,
        center_bias_v_px=0.0,
    )
    return dataclasses.replace(bare, **changes)


def test_ekf_and_rts_match_filterpy(rng):
    from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter

    cfg = _bare_filter(method="ekf")
    track, _, uv, h, support = _simulated_track(rng)
    from skytrace.refine import ekf as ekf_mod

    ours = refine(track, K, "generic", 30.0, cfg)
    model = PaperHeightModel(K, size_prior_m("generic", "height"), cfg)
    z0 = np.array([uv[0, 0], uv[0, 1], h[0]])
    init = ekf_mod._initial_state(z0, K.fy * model.size_m / h[0], K, cfg)
    f = ExtendedKalmanFilter(dim_x=6, dim_z=3)
    f.x, f.P = init.mean.copy(), init.cov.copy()
    f.F, f.Q, f.R = transition(1 / 30.0), process_noise(cfg), model.R
    xs, ps, fs, qs = [f.x.copy()], [f.P.copy()], [np.eye(6)], [np.zeros((6, 6))]
    for i in range(1, len(track)):
        f.predict()
        if support[i]:
            f.update(np.array([uv[i, 0], uv[i, 1], h[i]]), model.jacobian, model.h)
        xs.append(f.x.copy())
        ps.append(f.P.copy())
        fs.append(f.F.copy())
        qs.append(f.Q.copy())
    np.testing.assert_allclose(ours.state, np.array(xs), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ours.covariance, np.array(ps), rtol=1e-5, atol=1e-9)
    assert not ours.measured[40:46].any() and ours.measured[46]
    # filterpy's smoother indexes F and Q of the step *into* k+1 at k+1: shift accordingly.
    kf = KalmanFilter(dim_x=6, dim_z=3)
    sm, sp, _, _ = kf.rts_smoother(
        np.array(xs), np.array(ps), np.array(fs[1:] + [fs[-1]]), np.array(qs[1:] + [qs[-1]])
    )
    ours_rts = refine(
        track,
        K,
        "generic",
        30.0,
        dataclasses.replace(cfg, method="rts", smoother_iterations=0),  # the plain RTS
    )
    np.testing.assert_allclose(ours_rts.state, sm, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ours_rts.covariance, sp, rtol=1e-4, atol=1e-8)


def test_reported_covariance_adds_the_depth_scale_term(rng):
    track, *_ = _simulated_track(rng)
    none = {"center_bias_u_px": 0.0, "center_bias_v_px": 0.0}
    plain = refine(track, K, "generic", 30.0, RefineConfig(size_scale_sigma=0.0, **none))
    scaled = refine(track, K, "generic", 30.0, RefineConfig(size_scale_sigma=0.2, **none))
    np.testing.assert_array_equal(plain.state, scaled.state)
    ok = np.all(np.isfinite(plain.state), axis=1)
    x = plain.state[ok]
    np.testing.assert_allclose(
        scaled.covariance[ok], plain.covariance[ok] + 0.04 * x[:, :, None] * x[:, None, :]
    )
    # A trajectory scaled by 1.2 (a box 1/1.2 of the truth all along) is one σ_s off in Z.
    assert np.all(scaled.sigma_m[ok, 2] >= 0.2 * np.abs(x[:, 2]))
    # A centre 2 px off all along moves X by Z·2/f_x: the reported σ_X covers it.
    biased = refine(
        track, K, "generic", 30.0, RefineConfig(size_scale_sigma=0.0, center_bias_u_px=2.0)
    )
    np.testing.assert_allclose(
        biased.sigma_m[ok, 0] ** 2, plain.sigma_m[ok, 0] ** 2 + (x[:, 2] * 2.0 / K.fx) ** 2
    )


def test_a_given_type_leaves_a_smaller_depth_scale_spread_than_a_voted_one(rng):
    from skytrace.labelling import drones
    from skytrace.refine.observation import BoxShapeModel, PaperHeightModel

    track, *_ = _simulated_track(rng)
    none = {"center_bias_u_px": 0.0, "center_bias_v_px": 0.0}

    def scale_term(config: RefineConfig, **kw: str) -> np.ndarray:
        bare = refine(
            track, K, "generic", 30.0, dataclasses.replace(config, size_scale_sigma=0.0), **kw
        )
        full = refine(track, K, "generic", 30.0, config, **kw)
        np.testing.assert_array_equal(bare.state, full.state)  # only the σ differs
        ok = np.all(np.isfinite(bare.state), axis=1)
        x = bare.state[ok]
        # The scale term is σ_s² x xᵀ: its (Z, Z) entry over Z² is σ_s².
        return np.sqrt((full.covariance[ok, 2, 2] - bare.covariance[ok, 2, 2]) / x[:, 2] ** 2)

    box = RefineConfig(**none)
    np.testing.assert_allclose(scale_term(box), BoxShapeModel.scale_sigma, rtol=1e-6)
    known = scale_term(box, type_source="given")
    np.testing.assert_allclose(known, BoxShapeModel.given_type_scale_sigma, rtol=1e-6)
    assert BoxShapeModel.given_type_scale_sigma < BoxShapeModel.scale_sigma
    # A scale set in the config wins over either.
    set_one = dataclasses.replace(box, size_scale_sigma=0.05)
    np.testing.assert_allclose(scale_term(set_one, type_source="given"), 0.05, rtol=1e-6)
    # An unknown type (the generic prior) adds the catalog's spread of sizes around it.
    unknown = scale_term(box, type_source="generic")
    spread = drones.generic_scale_spread()
    np.testing.assert_allclose(
        unknown, np.hypot(BoxShapeModel.given_type_scale_sigma, spread), rtol=1e-6
    )
    assert 0.3 < spread < 1.0  # the catalog spans a 0.3x to a 3x drone
    paper = RefineConfig(observation="paper", **none)
    np.testing.assert_allclose(
        scale_term(paper, type_source="given"), PaperHeightModel.given_type_scale_sigma, rtol=1e-6
    )


def test_one_stray_box_does_not_start_the_filter(rng):
    track, pos, *_ = _simulated_track(rng)
    xyxy = track.xyxy_px.copy()
    support = track.support.copy()
    xyxy[1:12], support[1:12] = np.nan, 0  # frame 0 alone, then nothing until frame 12
    c = (xyxy[0, :2] + xyxy[0, 2:]) / 2
    xyxy[0] = [c[0] - 1, c[1] - 1, c[0] + 1, c[1] + 1]  # a 2 px speck: ~10x too far
    stray = Track2D(
        track.frame_index,
        track.t_s,
        xyxy,
        track.confidence,
        support,
        np.where(support[:, None] > 0, track.center_px, np.nan),
        xyxy[:, 2:] - xyxy[:, :2],
    )
    for runs, started in ((3, False), (1, True)):
        # The simulated boxes keep one shape whatever the speed: a level model's drone.
        cfg = RefineConfig(init_min_run=runs, tilt_per_mps_deg=0.0)
        est = refine(stray, K, "generic", 30.0, cfg)
        assert bool(est.measured[0]) is started
        # Either way the track from frame 12 on is found and near the truth.
        err = np.abs(est.state[60:, 2] - pos[60:, 2])
        assert np.nanmedian(err) < 0.2 * np.median(pos[60:, 2])


def test_box_model_size_noise_is_relative_with_a_pixel_floor():
    """The size rows are log w and log h: their σ is the relative noise, plus the pixel
    floor over the box, so in pixels the noise grows with the box and a small box is
    trusted less for its size."""
    cfg = RefineConfig()
    model = BoxShapeModel(K, "dji-mavic-3", cfg)
    near, far = np.array([0, 0, 10.0, 0, 0, 0]), np.array([0, 0, 40.0, 0, 0, 0])
    var_near, var_far = np.diag(model.noise(near))[2:], np.diag(model.noise(far))[2:]
    size_near, size_far = model.size(near), model.size(far)
    np.testing.assert_allclose(var_near, (cfg.r_size_floor_px / size_near) ** 2 + cfg.r_size_rel**2)
    assert np.all(size_far < size_near) and np.all(var_far > var_near)
    assert np.all(np.sqrt(var_far) * size_far < np.sqrt(var_near) * size_near)  # in pixels
    np.testing.assert_array_equal(np.diag(model.noise(near))[:2], cfg.r_center_box_px**2)
    zhat = model.h(near)
    np.testing.assert_allclose(np.exp(zhat[2:]), size_near, rtol=1e-12)


def test_box_model_with_unknown_heading_is_the_renderers_box_averaged_over_headings(rng):
    """The default model (heading unknown) predicts the mean over headings of the box the
    renderer draws: its own attitude law (scene.attitude: the rotor plane leant into the
    velocity, the airframe turned to the heading about its thrust axis) through the
    renderer's camera, here averaged over 360 headings against the model's 12, for every
    silhouette point rather than its hull's vertices."""
    from skytrace.eval.synth.scene import attitude, camera_rotation
    from skytrace.geometry.camera import image_offsets
    from skytrace.labelling import drones

    pitch = 20.0
    cfg = RefineConfig(camera_pitch_deg=pitch, box_offset_w_px=0.0, box_offset_h_px=0.0)
    assert cfg.heading == "unknown"
    cam_from_world = camera_rotation(pitch)
    for slug in ("dji-mavic-3", "dji-m300", "dji-f450"):
        model = BoxShapeModel(K, slug, cfg)
        points = drones.silhouette_points(slug)
        states = np.column_stack(
            [rng.uniform([-4, -3, 4], [4, 3, 40], (12, 3)), rng.normal(0, 4, (12, 3))]
        )
        states[:2, 3:] = 0.0  # hovering, level
        for x, wh in zip(states, model.sizes(states), strict=True):
            velocity_world = cam_from_world.T @ x[3:]
            drawn = []
            for yaw in np.linspace(-np.pi, np.pi, 360, endpoint=False):
                body_to_cam = cam_from_world @ attitude(yaw, velocity_world)
                uv = image_offsets(points @ body_to_cam.T + x[:3], K, min_depth_m=1e-3)
                drawn.append(uv.max(axis=0) - uv.min(axis=0))
            np.testing.assert_allclose(wh, np.mean(drawn, axis=0), rtol=0.01)


def test_box_model_flying_nose_first_predicts_the_box_of_every_silhouette_point(rng):
    """With ``heading="travel"`` the model projects its silhouette's hull vertices, many
    states at once; the box must be the one of all the silhouette's points projected state
    by state, turned to the heading of the velocity, pitched nose down with speed as the
    renderer pitches a drone flying nose first, and blended with the heading average as
    the docstring says."""
    from skytrace.geometry.camera import image_offsets
    from skytrace.labelling import drones

    cfg = RefineConfig(
        camera_pitch_deg=20.0, box_offset_w_px=0.0, box_offset_h_px=0.0, heading="travel"
    )
    model = BoxShapeModel(K, "dji-f450", cfg)
    points = drones.silhouette_points("dji-f450")
    assert len(model.points_body) < len(points)
    states = np.column_stack(
        [rng.uniform([-4, -3, 4], [4, 3, 60], (40, 3)), rng.normal(0, 3, (40, 3))]
    )
    states[:5, 3:] = 0.0  # hovering: the heading-averaged box alone

    def box(points_cam):
        uv = image_offsets(points_cam, K, min_depth_m=1e-3)
        return uv.max(axis=0) - uv.min(axis=0)

    for x, wh in zip(states, model.sizes(states), strict=True):
        mean_wh = np.mean(
            [
                box((model.level_to_cam @ drones.yaw_rotation(yaw) @ points.T).T + x[:3])
                for yaw in np.linspace(0.0, np.pi, 12, endpoint=False)
            ],
            axis=0,
        )
        level = model.level_to_cam.T @ x[3:]
        speed2 = level[0] ** 2 + level[1] ** 2
        weight = speed2 / (speed2 + cfg.hover_speed_mps**2)
        rot = drones.yaw_rotation(np.arctan2(level[1], level[0]))
        tilt = min(cfg.tilt_per_mps_deg * np.sqrt(speed2), cfg.max_tilt_deg)
        rot = rot @ drones.pitch_down(np.radians(tilt))  # the renderer's attitude law
        heading_wh = box((model.level_to_cam @ rot @ points.T).T + x[:3])
        expected = weight * heading_wh + (1 - weight) * mean_wh if weight >= 1e-3 else mean_wh
        np.testing.assert_allclose(wh, expected, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(model.size(x), wh, rtol=1e-12)


def test_box_offsets_are_what_keeps_the_depth_of_small_boxes_unbiased(rng):
    """The experts' box is the hull plus what its edges add or lose; a model that expects
    the offsets recovers the depth, one that predicts the bare hull puts a 15 px drone
    closer than it is (a box a pixel taller reads as a nearer drone)."""
    from skytrace.refine.observation import MIN_BOX_PX

    offsets = np.array([4.0, 1.0])  # ~ a tenth of the 48 x 11 px hull: its shape kept
    bare = RefineConfig(box_offset_w_px=0.0, box_offset_h_px=0.0)
    cfg = RefineConfig(box_offset_w_px=offsets[0], box_offset_h_px=offsets[1])
    hull, model = BoxShapeModel(K, "dji-mavic-3", bare), BoxShapeModel(K, "dji-mavic-3", cfg)
    states = np.column_stack(
        [rng.uniform([-4, -3, 4], [4, 3, 60], (30, 3)), rng.normal(0, 3, (30, 3))]
    )
    np.testing.assert_allclose(model.sizes(states), hull.sizes(states) + offsets, rtol=1e-12)
    far = np.array([0.0, 0.0, 5000.0, 0.0, 0.0, 0.0])  # a hull of a few hundredths of a pixel
    shrunk = RefineConfig(box_offset_w_px=-2.0, box_offset_h_px=-2.0)
    np.testing.assert_array_equal(BoxShapeModel(K, "dji-mavic-3", shrunk).size(far), MIN_BOX_PX)

    n, fps = 240, 30.0
    t = np.arange(n) / fps
    pos = np.column_stack([-2 + 1.0 * t, 0.5 + 0 * t, 14 - 0.25 * t])
    vel = np.tile([1.0, 0.0, -0.25], (n, 1))
    wh = hull.sizes(np.column_stack([pos, vel])) + offsets + rng.normal(0, 0.3, (n, 2))
    assert 10 < np.median(wh[:, 1]) < 20
    uv = project(pos, K) + rng.normal(0, 0.3, (n, 2))
    xyxy = np.column_stack([uv - wh / 2, uv + wh / 2])
    track = Track2D(np.arange(n), t, xyxy, np.ones(n), np.full(n, 2), uv, wh)

    def depth_bias(config: RefineConfig) -> float:
        z = refine(track, K, "dji-mavic-3", fps, config).state[30:, 2]
        return float(np.median(np.log(z / pos[30:, 2])))

    assert abs(depth_bias(cfg)) < 0.02
    assert depth_bias(bare) < -0.05


@given(st.floats(0.2, 5.0), st.integers(0, 10_000))
@settings(max_examples=25, deadline=None)
def test_covariances_stay_symmetric_positive_definite(gamma, seed):
    rng = np.random.default_rng(seed)
    g = Gaussian(np.array([1.0, 0.5, 20.0, 0.0, 0.0, 0.0]), np.diag([1, 1, 25, 4, 4, 4.0]))
    cfg = RefineConfig(gamma_q_z=gamma, gamma_r_h=gamma)
    model = PaperHeightModel(K, 0.2, cfg)
    for _ in range(50):
        g = predict(g, transition(1 / 30), process_noise(cfg))
        z = model.h(g.mean) + rng.normal(0, [0.5, 0.5, 5 * gamma])
        g, _ = update(g, z, model)
        np.testing.assert_allclose(g.cov, g.cov.T, atol=1e-12)
        assert np.linalg.eigvalsh(g.cov).min() > 0


def test_refinement_recovers_depth_better_than_the_raw_cue(rng):

    # The paper's R (σ_h = 5 px) suits boxes tens of pixels tall: an M300 at 15-25 m.
    n, fps = 240, 30.0
    size = size_prior_m("dji-m300", "height")
    t = np.arange(n) / fps
    pos = np.column_stack([-2 + 0.5 * t, -1 + 0.2 * t, 25 - 1.2 * t])
    uv = project(pos, K) + rng.normal(0, 0.5, (n, 2))
    h = size * K.fy / pos[:, 2] + rng.normal(0, 3.0, n)
    xyxy = np.column_stack([uv[:, 0] - h, uv[:, 1] - h / 2, uv[:, 0] + h, uv[:, 1] + h / 2])
    track = Track2D(np.arange(n), t, xyxy, np.ones(n), np.full(n, 2), uv, xyxy[:, 2:] - xyxy[:, :2])
    raw = K.fy * size / h
    for method in ("ekf", "rts"):
        est = refine(track, K, "dji-m300", fps, RefineConfig(method=method, observation="paper"))
        assert np.abs(est.state[:, 2] - pos[:, 2]).mean() < 0.6 * np.abs(raw - pos[:, 2]).mean()


def test_rts_never_links_across_a_restart():
    means = np.zeros((3, 6))
    covs = np.stack([np.eye(6)] * 3)
    sm, _ = rts_smooth(
        means + [[0, 0, 0, 0, 0, 0], [0, 0, 5, 0, 0, 0], [0, 0, 9, 0, 0, 0]],
        covs,
        means,
        covs * 2,
        np.stack([np.eye(6)] * 3),
        np.array([True, True, False]),
    )
    assert sm[0, 2] == 0.0  # frame 1 restarted the filter, so frame 0 is not smoothed with it


def test_a_filter_without_measurements_for_a_while_starts_afresh(rng):
    """A drone flies away for 1.3 s, is lost for 2 s, and comes back much closer: the
    constant-velocity guess across the gap would gate its first boxes out."""
    fps, n = 30.0, 140
    t = np.arange(n) / fps
    away = np.column_stack([-2 + 3 * t, -1 + 0.5 * t, 12 + 8 * t])
    back = np.column_stack([1 - 2 * (t - t[100]), 0.5 + 0 * t, 10 - 1 * (t - t[100])])
    pos = np.where((np.arange(n) < 100)[:, None], away, back)
    uv = project(pos, K) + rng.normal(0, 0.5, (n, 2))
    h = 0.2 * K.fy / pos[:, 2] + rng.normal(0, 0.3, n)
    seen = (np.arange(n) < 40) | (np.arange(n) >= 100)
    xyxy = np.column_stack([uv[:, 0] - h, uv[:, 1] - h / 2, uv[:, 0] + h, uv[:, 1] + h / 2])
    xyxy[~seen] = np.nan
    track = Track2D(
        np.arange(n),
        t,
        xyxy,
        np.ones(n),
        np.where(seen, 2, 0),
        np.where(seen[:, None], uv, np.nan),
        xyxy[:, 2:] - xyxy[:, :2],
    )
    cfg = RefineConfig(observation="paper")
    fresh = refine(track, K, "generic", fps, cfg)
    never = dataclasses.replace(cfg, restart_after_s=np.inf)
    stale = refine(
        track, K, "generic", fps, dataclasses.replace(never, restart_at_first_gated=False)
    )
    assert fresh.measured[100:].all()  # every box after the gap is used, from the first
    assert not stale.measured[100:105].any()  # ... which the stale guess gated out
    # Without the time limit, the rejected boxes restart the filter from the first of them.
    assert refine(track, K, "generic", fps, never).measured[100:].all()
    err = np.abs(fresh.state[100:110, 2] - pos[100:110, 2])
    assert np.median(err) < 0.2 * np.median(pos[100:110, 2])


def test_depth_cues_ahead_are_consistent_only_within_the_ratio():
    from skytrace.refine.ekf import consistent_ahead

    cue = np.array([10.0, 11.0, 100.0, 10.5, 10.0, 9.8, np.nan, 10.0, 10.0])
    np.testing.assert_array_equal(
        consistent_ahead(cue, 3, 2.0),
        [False, False, False, True, False, False, False, False, False],
    )
    np.testing.assert_array_equal(consistent_ahead(cue, 1, 2.0), np.isfinite(cue))
    assert consistent_ahead(cue, 3, 20.0)[:3].all()  # a loose enough ratio takes the outlier in
    assert not consistent_ahead(cue[:2], 3, 2.0).any()  # the clip ends before the run does


def test_a_fragment_box_at_the_head_of_a_run_does_not_start_the_filter(rng):
    """After a gap, the first box is a 2 px fragment of something else, the next ones the
    drone's: the filter starts from the first of the drone's, not ten times too far."""
    track, pos, *_ = _simulated_track(rng)
    xyxy, support = track.xyxy_px.copy(), track.support.copy()
    xyxy[:12], support[:12] = np.nan, 0
    c = (track.xyxy_px[12, :2] + track.xyxy_px[12, 2:]) / 2 + 15
    xyxy[12], support[12] = [c[0] - 1, c[1] - 1, c[0] + 1, c[1] + 1], 2
    head = Track2D(
        track.frame_index,
        track.t_s,
        xyxy,
        track.confidence,
        support,
        np.where(support[:, None] > 0, (xyxy[:, :2] + xyxy[:, 2:]) / 2, np.nan),
        xyxy[:, 2:] - xyxy[:, :2],
    )
    base = RefineConfig(tilt_per_mps_deg=0.0)
    worst = {}
    for ratio, fooled in ((2.0, False), (1e6, True)):
        cfg = dataclasses.replace(base, init_max_depth_ratio=ratio)
        est = refine(head, K, "generic", 30.0, cfg)
        assert bool(est.measured[12]) is fooled
        assert est.measured[13:40].all() or fooled  # from frame 13 on, every box is used
        worst[fooled] = np.nanmax(np.abs(est.state[13:30, 2] - pos[13:30, 2]) / pos[13:30, 2])
    # (The simulated box is twice as wide as high, not the generic drone's shape: 0.24.)
    assert worst[False] < 0.3


def test_a_box_cut_by_the_frame_edge_gives_no_depth():
    from skytrace.geometry.boxes import cut_by_frame
    from skytrace.labelling.depth import raw_depth

    xyxy = np.array([[10, 10, 30, 20], [0, 10, 30, 20], [10, 10, 30, 479], [5, 5, 635, 475]], float)
    np.testing.assert_array_equal(cut_by_frame(xyxy, 640, 480, 3.0), [False, True, True, False])
    assert not cut_by_frame(xyxy, 640, 480, 0.5)[2]  # 1 px in: not cut, at that margin
    assert not cut_by_frame(np.full((1, 4), np.nan), 640, 480).any()
    n = len(xyxy)
    track = Track2D(
        np.arange(n),
        np.arange(n) / 30.0,
        xyxy,
        np.ones(n),
        np.full(n, 2),
        (xyxy[:, :2] + xyxy[:, 2:]) / 2,
        xyxy[:, 2:] - xyxy[:, :2],
    )
    k = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480, "given")
    z = raw_depth(track, k, "generic")
    assert np.isfinite(z[[0, 3]]).all() and np.isnan(z[[1, 2]]).all()


def _scipy_map(track, model, cfg, prior, fps):
    """The track's MAP under the filter's own model (prior at frame 0, constant-velocity
    steps with Q, measurements with R), by scipy's least squares: what an iterated smoother
    converges to."""
    from scipy.optimize import least_squares

    zs = model.measure(track)
    n = len(track)
    f, q = transition(1 / fps), process_noise(cfg)
    w0 = np.linalg.inv(np.linalg.cholesky(prior.cov))
    wq = np.linalg.inv(np.linalg.cholesky(q))
    wr = np.linalg.inv(np.linalg.cholesky(model.R))
    measured = np.flatnonzero(np.all(np.isfinite(zs), axis=1))[1:]  # frame 0 is the prior's
    rows = 6 * n + 3 * len(measured)

    def residuals(flat):
        x = flat.reshape(n, 6)
        steps = (x[1:] - x[:-1] @ f.T) @ wq.T
        seen = [wr @ (zs[t] - model.h(x[t])) for t in measured]
        return np.concatenate([w0 @ (x[0] - prior.mean), steps.ravel(), np.ravel(seen)])

    def jacobian(flat):
        x = flat.reshape(n, 6)
        jac = np.zeros((rows, 6 * n))
        jac[:6, :6] = w0
        for t in range(1, n):
            jac[6 * t : 6 * t + 6, 6 * (t - 1) : 6 * t] = -wq @ f
            jac[6 * t : 6 * t + 6, 6 * t : 6 * t + 6] = wq
        for row, t in enumerate(measured):
            jac[6 * n + 3 * row : 6 * n + 3 * row + 3, 6 * t : 6 * t + 6] = -wr @ model.jacobian(
                x[t]
            )
        return jac

    start = refine(track, K, "generic", fps, dataclasses.replace(cfg, smoother_iterations=0))
    fit = least_squares(
        residuals, start.state.ravel(), jac=jacobian, method="lm", xtol=1e-15, ftol=1e-15
    )
    return fit.x.reshape(n, 6)


def test_the_iterated_smoother_converges_to_scipys_map(rng):
    """Relinearising at the smoothed states is a Gauss-Newton step on the whole track's MAP:
    iterated, the smoother lands where scipy's least squares does, which the single-pass
    RTS (linearised at the forward predictions) does not."""
    from skytrace.refine import ekf as ekf_mod

    cfg = _bare_filter(method="rts", report_horizon_s=1e9)
    track, *_ = _simulated_track(rng)
    model = PaperHeightModel(K, size_prior_m("generic", "height"), cfg)
    z0 = model.measure(track)[0]
    prior = ekf_mod._initial_state(z0, K.fy * model.size_m / z0[2], K, cfg)
    best = _scipy_map(track, model, cfg, prior, 30.0)
    plain = refine(track, K, "generic", 30.0, dataclasses.replace(cfg, smoother_iterations=0))
    iterated = refine(track, K, "generic", 30.0, dataclasses.replace(cfg, smoother_iterations=16))
    np.testing.assert_allclose(iterated.state, best, rtol=1e-6, atol=1e-6)
    assert np.abs(plain.state - best).max() > 0.1  # so the iterations are what got there


def test_iterating_the_smoother_removes_the_depth_bias_of_an_accelerating_drone():
    """Boxes exactly as the box model predicts them, of a drone that speeds up away from
    the camera and comes back: the single pass, linearised where it predicted, puts it too
    close for seconds; one relinearised pass recovers the depth."""
    n, fps = 240, 30.0
    t = np.arange(n) / fps
    pos = np.column_stack([-1.5 + 0.4 * t, 0.8 - 0.1 * t, 7.0 + 5.0 * (1 - np.cos(np.pi * t / 4))])
    vel = np.gradient(pos, axis=0) * fps
    cfg = RefineConfig(camera_pitch_deg=10.0)
    model = BoxShapeModel(K, "dji-m300", cfg)
    wh = model.sizes(np.column_stack([pos, vel]))
    uv = project(pos, K)
    xyxy = np.column_stack([uv - wh / 2, uv + wh / 2])
    track = Track2D(np.arange(n), t, xyxy, np.ones(n), np.full(n, 2), uv, wh)

    def depth_error(iterations: int) -> float:
        config = dataclasses.replace(cfg, smoother_iterations=iterations)
        z = refine(track, K, "dji-m300", fps, config).state[:, 2]
        return float(np.nanmean(np.abs(z / pos[:, 2] - 1)))

    plain, once = depth_error(0), depth_error(1)
    assert once < 0.6 * plain
    assert once < 0.03


def test_only_the_smoothers_passes_lean_the_box_model_by_the_velocity(rng):
    """A forward filter's velocity at an update is its own prediction (3 m/s uncertain at
    the start, late through a turn), so the forward pass predicts boxes of a level drone;
    the smoother's relinearised passes lean it by the smoothed velocity."""
    n, fps = 150, 30.0
    t = np.arange(n) / fps
    pos = np.column_stack([-4.0 + 5.0 * t, 0.5 + 0.2 * t, 14.0 - 1.5 * t])  # 5 m/s across
    vel = np.gradient(pos, axis=0) * fps
    cfg = RefineConfig(camera_pitch_deg=5.0)
    wh = BoxShapeModel(K, "dji-mavic-3", cfg).sizes(np.column_stack([pos, vel]))
    uv = project(pos, K) + rng.normal(0, 0.3, (n, 2))
    wh = wh * np.exp(rng.normal(0, 0.03, wh.shape))
    xyxy = np.column_stack([uv - wh / 2, uv + wh / 2])
    track = Track2D(np.arange(n), t, xyxy, np.ones(n), np.full(n, 2), uv, wh)

    def states(**changes) -> np.ndarray:
        return refine(track, K, "dji-mavic-3", fps, dataclasses.replace(cfg, **changes)).state

    level = {"tilt_per_mps_deg": 0.0}
    np.testing.assert_array_equal(states(method="ekf"), states(method="ekf", **level))
    np.testing.assert_array_equal(
        states(smoother_iterations=0), states(smoother_iterations=0, **level)
    )
    leaning_forward = states(method="ekf", lean_forward=True)
    assert np.nanmax(np.abs(leaning_forward - states(method="ekf"))) > 0.05

    # The relinearised pass leans: nearer the truth than a level model throughout.
    def depth_error(z: np.ndarray) -> float:
        return float(np.nanmean(np.abs(z[:, 2] / pos[:, 2] - 1)))

    assert depth_error(states()) < 0.7 * depth_error(states(**level))


def test_the_smoother_in_place_gives_what_it_gives_on_copies(rng):
    n = 40
    means = rng.normal(size=(n, 6))
    means[17] = np.nan  # a gap ends one run ...
    a = rng.normal(size=(n, 6, 6))
    covs = a @ a.transpose(0, 2, 1) + np.eye(6)
    pred_means = means + rng.normal(0, 0.1, means.shape)
    pred_covs = covs * 1.5
    fs = np.stack([transition(1 / 30)] * n)
    starts = np.zeros(n, bool)
    starts[30] = True  # ... and a restart another
    want = rts_smooth(means, covs, pred_means, pred_covs, fs, starts)
    m, c = means.copy(), covs.copy()
    got = rts_smooth(m, c, pred_means, pred_covs, fs, starts, in_place=True)
    assert got[0] is m and got[1] is c
    for w, g in zip(want, got, strict=True):
        np.testing.assert_array_equal(w, g)


def test_the_iterated_pass_linearises_block_by_block_as_all_at_once(rng, monkeypatch):
    """Blocks of 7 states (a pass fetches them as it goes, not the clip's at once) and one
    block of them all give the same track, to the bit."""
    from skytrace.refine import ekf as ekf_mod

    track, *_ = _simulated_track(rng)
    cfg = RefineConfig(method="rts", smoother_iterations=2)
    whole = refine(track, K, "dji-mavic-3", 30.0, cfg)
    monkeypatch.setattr(ekf_mod._Linearisations, "block", 7)
    blocks = refine(track, K, "dji-mavic-3", 30.0, cfg)
    np.testing.assert_array_equal(whole.state, blocks.state)
    np.testing.assert_array_equal(whole.covariance, blocks.covariance)


def test_a_hard_turn_is_followed_rather_than_gated_out():
    """A drone that reverses at 3 m/s within a tenth of a second, boxed as the box model
    predicts (0.5 px centre noise), with a filter that trusts centres to 1 px: the boxes
    of the turn leave the constant-velocity prediction and the gate rejects them, unless
    a rejected box is tried again against a prediction with wider process noise. The
    forward pass leans its box model here as the boxes were made (lean_forward), so that
    the gate, not the model, is what the two runs differ in."""
    n, fps = 240, 30.0
    t = np.arange(n) / fps
    vx = 3.0 * np.tanh((4.0 - t) / 0.05)
    x = np.cumsum(vx) / fps
    pos = np.column_stack([x - x.mean(), np.full(n, 0.5), 15.0 + 2.0 * np.sin(t / 2)])
    vel = np.gradient(pos, axis=0) * fps
    cfg = RefineConfig(camera_pitch_deg=10.0, r_center_box_px=1.0, lean_forward=True)
    wh = BoxShapeModel(K, "dji-mavic-3", cfg).sizes(np.column_stack([pos, vel]))
    uv = project(pos, K) + np.random.default_rng(0).normal(0, 0.5, (n, 2))
    track = Track2D(
        np.arange(n),
        t,
        np.column_stack([uv - wh / 2, uv + wh / 2]),
        np.ones(n),
        np.full(n, 2),
        uv,
        wh,
    )

    around_turn = (t >= 3.5) & (t < 5.0)

    def run(scale: float) -> tuple[float, float]:
        # Without the restart from the first rejected box, which would also recover.
        turn = dataclasses.replace(cfg, manoeuvre_q_scale=scale, restart_at_first_gated=False)
        out = refine(track, K, "dji-mavic-3", fps, turn)
        error = np.linalg.norm(out.state[:, :3] - pos, axis=1)
        return float(out.measured.mean()), float(np.nanmax(error[around_turn]))

    (gated_used, gated_worst), (kept_used, kept_worst) = (
        run(0.0),
        run(RefineConfig().manoeuvre_q_scale),
    )
    assert gated_used < 0.98  # the turn's boxes rejected
    assert kept_used == 1.0
    # The worst error of the turn (1.6 m gated, 0.65 m kept; nose first 3.3 and 0.39).
    assert kept_worst < 0.5 * gated_worst


def test_boxes_rejected_after_a_gap_restart_the_filter_from_the_first_of_them():
    """A drone that crosses at 6 m/s, turns back while no box is seen for half a second,
    and crosses back: after the gap the filter's coasting prediction is metres off, so the
    gate rejects the boxes until it restarts. It restarts from the first of them, and
    those frames are refiltered rather than left to the coasting guess."""
    n, fps = 180, 30.0
    t = np.arange(n) / fps
    vx = 6.0 * np.tanh((2.9 - t) / 0.1)
    x = np.cumsum(vx) / fps
    pos = np.column_stack([x - x.mean(), np.full(n, 0.3), np.full(n, 15.0)])
    vel = np.gradient(pos, axis=0) * fps
    cfg = RefineConfig(camera_pitch_deg=10.0)
    wh = BoxShapeModel(K, "dji-mavic-3", cfg).sizes(np.column_stack([pos, vel]))
    uv = project(pos, K) + np.random.default_rng(1).normal(0, 0.3, (n, 2))
    xyxy = np.column_stack([uv - wh / 2, uv + wh / 2])
    gap = (t >= 2.7) & (t < 3.2)
    xyxy[gap], uv[gap], wh[gap] = np.nan, np.nan, np.nan
    track = Track2D(np.arange(n), t, xyxy, np.ones(n), np.where(gap, 0, 2), uv, wh)
    after = np.flatnonzero((t >= 3.2) & (t < 4.2))  # the second crossing's first second

    def run(flag: bool) -> tuple[np.ndarray, np.ndarray]:
        out = refine(
            track, K, "dji-mavic-3", fps, dataclasses.replace(cfg, restart_at_first_gated=flag)
        )
        # NaN where no state is reported: past the old run's horizon, its guess is not.
        return out.measured[after], np.linalg.norm(out.state[after, :3] - pos[after], axis=1)

    (late_used, late_err), (first_used, first_err) = run(False), run(True)
    gated = RefineConfig().max_gated_run
    assert not late_used[:gated].any()  # rejected until the restart
    assert not (late_err[:gated] < 0.45).any()  # ... and not reported, or reported far off
    assert first_used.all()  # every box after the gap, from the first one
    assert np.all(first_err < 0.45)  # all reported, within 3 % of the range (measured 0.24 m)


def test_a_restart_supports_only_its_own_run():
    """Frames 0-4 and 10-14 have used measurements, a new filter run starting at 10. At
    a 0.1 s horizon (3 frames), frames 8 and 9 of the old run lie within reach of frame
    10's measurement, but that one started the new run and says nothing of the old run's
    guess: only frames 5-7 (3 frames after frame 4) stay supported."""
    t = np.arange(15) / 30.0
    used = np.isin(np.arange(15), [0, 1, 2, 3, 4, 10, 11, 12, 13, 14])
    runs = np.where(np.arange(15) < 10, 0, 1)
    assert near_measurement(t, used, 0.1).all()
    own = near_measurement(t, used, 0.1, runs=runs)
    np.testing.assert_array_equal(own, ~np.isin(np.arange(15), [8, 9]))
    # A forward filter's states lean on earlier measurements only: the same either way.
    np.testing.assert_array_equal(
        near_measurement(t, used, 0.1, after_too=False, runs=runs),
        near_measurement(t, used, 0.1, after_too=False),
    )


def test_a_frame_between_two_runs_takes_the_state_of_the_nearer_measurement():
    """Run A uses frames 0-9 and coasts through 10-13; run B starts at frame 14. Frames 12
    and 13 are nearer frame 14 than frame 9, so they get B's first state predicted back
    (position minus velocity times the time between); 11 keeps A's guess; frame 10, with
    no state reported, keeps none."""
    fps = 30.0
    t = np.arange(20) / fps
    used = np.isin(np.arange(20), [*range(10), *range(14, 20)])
    means = np.tile([0.0, 0.0, 10.0, 1.0, 0.0, 0.0], (20, 1))
    means[14:] = [5.0, 1.0, 20.0, -2.0, 0.5, 3.0]
    covs = np.tile(np.eye(6) * 0.01, (20, 1, 1))
    means[10], covs[10] = np.nan, np.nan
    before = means.copy()
    _reach_back(means, covs, t, used, np.array([0, 14]), RefineConfig(), fps)
    for f in (12, 13):
        dt = t[14] - t[f]
        np.testing.assert_allclose(means[f, :3], before[14, :3] - dt * before[14, 3:])
        np.testing.assert_array_equal(means[f, 3:], before[14, 3:])
        assert np.all(np.diag(covs[f]) > 0.01)  # wider than the start's: the time between
    np.testing.assert_array_equal(means[11], before[11])
    assert np.isnan(means[10]).all()
    np.testing.assert_array_equal(means[:10], before[:10])


def test_label_tells_the_refinement_where_its_type_came_from():
    from skytrace.run.label import type_source
    from skytrace.types import ClipLabel

    assert type_source(ClipLabel("dji-mavic-3", 1.0, "given")) == "given"
    assert type_source(ClipLabel("dji-mavic-3", 0.9, "classifier")) == "voted"
    assert type_source(ClipLabel("generic", 0.0, "classifier")) == "generic"  # vote failed
    assert type_source(ClipLabel("generic", 0.0, "prior")) == "generic"  # no classifier
    sized = ClipLabel("generic", 0.7, "classifier", sized_type=("acme-x8", 1.2))
    assert type_source(sized) == "voted"  # a type the classifier sized (g_size)
