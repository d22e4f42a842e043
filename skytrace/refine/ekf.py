"""Physics-informed refinement (paper Sec. III-C): EKF and RTS smoother.

State x = [X, Y, Z, VX, VY, VZ] in the camera frame (metres, m/s; x right,
y down, z forward), near-constant velocity. Observations are box centre and
size in pixels through the perspective model. The filter steps are pure
functions; ``refine`` owns the sequence.

Noise follows the paper's equations (scaledQ) and (scaledR):
Q = diag(0.01², 0.01², γ_Q,z²·0.05², 0.10², 0.10², γ_Q,z²·0.50²) per frame,
R = diag(0.5², 0.5², γ_R,h²·5.0²) in pixels (the size row(s) share γ_R,h).
Q is stated per frame at the video's nominal rate; for variable frame
rate it is scaled by Δt·fps (a random walk accumulates linearly in time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from skytrace.geometry.camera import backproject
from skytrace.label import drones
from skytrace.types import Intrinsics, Track2D, Track3D

ObservationName = Literal["paper", "width", "box"]
RefineName = Literal["none", "ekf", "rts"]


@dataclass(frozen=True, kw_only=True)
class RefineConfig:
    method: RefineName = "rts"
    observation: ObservationName = "box"
    gamma_q_z: float = 1.0  # γ_Q,z, scales depth process noise (Z, VZ)
    gamma_r_h: float = 1.0  # γ_R,h, scales box-size measurement noise
    q_pos_m: float = 0.01  # paper Q, X and Y position, per frame
    q_z_m: float = 0.05  # paper Q, Z position
    q_vel_mps: float = 0.10  # paper Q, VX and VY
    q_vz_mps: float = 0.50  # paper Q, VZ
    r_center_px: float = 0.5  # paper R, u and v
    r_size_px: float = 5.0  # paper R, h (and w)
    gate_probability: float = 0.999  # innovations beyond this χ² quantile are rejected
    max_gated_run: int = 8  # after this many rejections in a row the track re-initialises
    init_depth_rel_sigma: float = 0.3  # prior σ_Z as a fraction of the first depth cue
    init_velocity_sigma_mps: float = 3.0
    camera_pitch_deg: float = 0.0  # camera tilt above the horizon, for the box model
    hover_speed_mps: float = 1.0  # below this, the box model averages over headings


@dataclass(frozen=True)
class Gaussian:
    mean: np.ndarray  # (6,)
    cov: np.ndarray  # (6, 6)


class MeasurementModel(Protocol):
    """``h(x)`` predicts the observation, ``jacobian(x)`` is dh/dx, ``R`` its noise."""

    dim: int

    def h(self, x: np.ndarray) -> np.ndarray: ...

    def jacobian(self, x: np.ndarray) -> np.ndarray: ...

    @property
    def R(self) -> np.ndarray: ...  # noqa: N802 (the symbol of the paper)


def transition(dt_frames: float) -> np.ndarray:
    """Constant-velocity F for a step of ``dt_frames`` frame intervals expressed in seconds."""
    f = np.eye(6)
    f[:3, 3:] = np.eye(3) * dt_frames
    return f


def process_noise(config: RefineConfig, steps: float = 1.0) -> np.ndarray:
    g = config.gamma_q_z
    diag = (
        np.array(
            [
                config.q_pos_m,
                config.q_pos_m,
                g * config.q_z_m,
                config.q_vel_mps,
                config.q_vel_mps,
                g * config.q_vz_mps,
            ]
        )
        ** 2
    )
    return np.diag(diag * steps)


def predict(g: Gaussian, f: np.ndarray, q: np.ndarray) -> Gaussian:
    return Gaussian(f @ g.mean, f @ g.cov @ f.T + q)


def update(g: Gaussian, z: np.ndarray, model: MeasurementModel) -> tuple[Gaussian, float]:
    """EKF update; returns the posterior and the innovation's squared Mahalanobis distance.

    Joseph form, (I-KH) P (I-KH)^T + K R K^T, keeps the covariance symmetric
    positive definite under round-off where the short form does not.
    """
    hm = model.jacobian(g.mean)
    r = model.R
    innovation = z - model.h(g.mean)
    s = hm @ g.cov @ hm.T + r
    s_inv = np.linalg.inv(s)
    k = g.cov @ hm.T @ s_inv
    i_kh = np.eye(len(g.mean)) - k @ hm
    cov = i_kh @ g.cov @ i_kh.T + k @ r @ k.T
    d2 = float(innovation @ s_inv @ innovation)
    return Gaussian(g.mean + k @ innovation, 0.5 * (cov + cov.T)), d2


def mahalanobis2(g: Gaussian, z: np.ndarray, model: MeasurementModel) -> float:
    hm = model.jacobian(g.mean)
    s = hm @ g.cov @ hm.T + model.R
    nu = z - model.h(g.mean)
    return float(nu @ np.linalg.solve(s, nu))


class _Pinhole:
    def __init__(self, k: Intrinsics, config: RefineConfig) -> None:
        self.k = k
        self.config = config

    def _center(self, x: np.ndarray) -> np.ndarray:
        k = self.k
        return np.array([k.cx + k.fx * x[0] / x[2], k.cy + k.fy * x[1] / x[2]])

    def _center_jac(self, x: np.ndarray) -> np.ndarray:
        k, (px, py, pz) = self.k, x[:3]
        j = np.zeros((2, 6))
        j[0, 0], j[0, 2] = k.fx / pz, -k.fx * px / pz**2
        j[1, 1], j[1, 2] = k.fy / pz, -k.fy * py / pz**2
        return j


class PaperHeightModel(_Pinhole):
    """The paper's z = [u, v, h], h = H_real f_y / Z."""

    dim = 3

    def __init__(self, k: Intrinsics, size_m: float, config: RefineConfig) -> None:
        super().__init__(k, config)
        self.size_m = size_m

    def h(self, x: np.ndarray) -> np.ndarray:
        return np.append(self._center(x), self.size_m * self.k.fy / x[2])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        j = np.zeros((3, 6))
        j[:2] = self._center_jac(x)
        j[2, 2] = -self.size_m * self.k.fy / x[2] ** 2
        return j

    @property
    def R(self) -> np.ndarray:  # noqa: N802
        c = self.config
        return np.diag([c.r_center_px**2, c.r_center_px**2, (c.gamma_r_h * c.r_size_px) ** 2])


class PaperWidthModel(PaperHeightModel):
    """Like the paper's model but observing box width: z = [u, v, w], w = W_real f_x / Z."""

    def h(self, x: np.ndarray) -> np.ndarray:
        return np.append(self._center(x), self.size_m * self.k.fx / x[2])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        j = super().jacobian(x)
        j[2, 2] = -self.size_m * self.k.fx / x[2] ** 2
        return j


class BoxShapeModel(_Pinhole):
    """z = [u, v, w, h] with w and h predicted from the drone's 3D shape.

    The catalog type's silhouette points are placed at the state's position,
    turned to the heading implied by the horizontal velocity and projected
    through the full perspective model; the box of the projected points is
    the prediction. The world vertical in the camera frame comes from
    ``camera_pitch_deg`` (0: level camera). When the drone is slower than
    ``hover_speed_mps`` the heading is unknown and the box is averaged over
    headings, blended smoothly with the heading-aligned one.
    """

    dim = 4
    _yaws = np.linspace(0.0, np.pi, 12, endpoint=False)

    def __init__(self, k: Intrinsics, drone_slug: str, config: RefineConfig) -> None:
        super().__init__(k, config)
        self.points_body = drones.silhouette_points(drone_slug)
        pitch = math.radians(config.camera_pitch_deg)
        # Columns: world-level forward, right, down expressed in the camera frame.
        down = np.array([0.0, math.cos(pitch), -math.sin(pitch)])
        right = np.array([1.0, 0.0, 0.0])
        forward = np.cross(right, down)  # FRD is right-handed: forward × right = down
        self.level_to_cam = np.column_stack([forward, right, down])
        rot = np.stack([drones.yaw_rotation(y) for y in self._yaws])
        self._avg_points = np.einsum("ij,yjk,nk->yni", self.level_to_cam, rot, self.points_body)

    def _box_size(self, pts_cam: np.ndarray) -> np.ndarray:
        k = self.k
        z = np.maximum(pts_cam[..., 2], 1e-3)
        u = k.fx * pts_cam[..., 0] / z
        v = k.fy * pts_cam[..., 1] / z
        return np.stack([np.ptp(u, axis=-1), np.ptp(v, axis=-1)], axis=-1)

    def size(self, x: np.ndarray) -> np.ndarray:
        """Predicted (w, h) in pixels."""
        pos = x[:3]
        mean_wh = self._box_size(self._avg_points + pos).mean(axis=0)
        vel_level = self.level_to_cam.T @ x[3:]
        speed2 = vel_level[0] ** 2 + vel_level[1] ** 2
        weight = speed2 / (speed2 + self.config.hover_speed_mps**2)
        if weight < 1e-3:
            return mean_wh
        yaw = math.atan2(vel_level[1], vel_level[0])
        pts = (self.level_to_cam @ drones.yaw_rotation(yaw) @ self.points_body.T).T + pos
        return weight * self._box_size(pts) + (1.0 - weight) * mean_wh

    def h(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([self._center(x), self.size(x)])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        j = np.zeros((4, 6))
        j[:2] = self._center_jac(x)
        # The box of projected points has no closed-form derivative (the
        # extreme points switch); central differences are exact enough.
        for i in range(6):
            step = 1e-4 * max(1.0, abs(x[i])) if i < 3 else 1e-3
            dx = np.zeros(6)
            dx[i] = step
            j[2:, i] = (self.size(x + dx) - self.size(x - dx)) / (2 * step)
        return j

    @property
    def R(self) -> np.ndarray:  # noqa: N802
        c = self.config
        s = (c.gamma_r_h * c.r_size_px) ** 2
        return np.diag([c.r_center_px**2, c.r_center_px**2, s, s])


def size_prior_m(drone_slug: str, observation: ObservationName) -> float:
    """The single physical size H_real (or W_real) the paper-style models divide by."""
    w, h = drones.apparent_size_m(drone_slug)
    return w if observation == "width" else h


def make_model(
    observation: ObservationName, k: Intrinsics, drone_slug: str, config: RefineConfig
) -> MeasurementModel:
    if observation == "paper":
        return PaperHeightModel(k, size_prior_m(drone_slug, "paper"), config)
    if observation == "width":
        return PaperWidthModel(k, size_prior_m(drone_slug, "width"), config)
    if observation == "box":
        return BoxShapeModel(k, drone_slug, config)
    raise ValueError(f"unknown observation model {observation!r}")


def observations(track: Track2D, observation: ObservationName) -> np.ndarray:
    """(T, dim) observation vectors from a 2D track; rows of frames without a box are NaN."""
    wh = track.xyxy_px[:, 2:] - track.xyxy_px[:, :2]
    uv = np.where(
        np.isfinite(track.center_px),
        track.center_px,
        (track.xyxy_px[:, :2] + track.xyxy_px[:, 2:]) / 2,
    )
    uv = np.where(track.measured[:, None], uv, np.nan)
    if observation == "paper":
        return np.column_stack([uv, wh[:, 1]])
    if observation == "width":
        return np.column_stack([uv, wh[:, 0]])
    return np.column_stack([uv, wh])


def raw_depth(
    track: Track2D, k: Intrinsics, drone_slug: str, observation: ObservationName
) -> np.ndarray:
    """The unfiltered per-frame depth cue ẑ = f·H_real/h (width for the width model)."""
    wh = track.xyxy_px[:, 2:] - track.xyxy_px[:, :2]
    if observation == "width":
        size_px, f = wh[:, 0], k.fx
    else:
        size_px, f = wh[:, 1], k.fy
    with np.errstate(divide="ignore", invalid="ignore"):
        z = f * size_prior_m(drone_slug, "width" if observation == "width" else "paper") / size_px
    return np.where(track.measured & (size_px > 0), z, np.nan)


def _initial_state(z0: np.ndarray, depth0: float, k: Intrinsics, config: RefineConfig) -> Gaussian:
    pos = backproject(z0[:2][None], np.array([depth0]), k)[0]
    sz = config.init_depth_rel_sigma * depth0
    sxy = sz * np.abs(pos[:2]) / depth0 + 0.05
    sv = config.init_velocity_sigma_mps
    return Gaussian(
        np.concatenate([pos, np.zeros(3)]), np.diag([*(sxy**2), sz**2, sv**2, sv**2, sv**2])
    )


def refine(
    track: Track2D,
    k: Intrinsics,
    drone_slug: str,
    fps: float,
    config: RefineConfig = RefineConfig(),
) -> Track3D:
    """Estimate the 3D trajectory of a 2D track; see the module docstring."""
    t_len = len(track)
    zs = observations(track, config.observation)
    depth_cue = raw_depth(track, k, drone_slug, config.observation)
    if config.method == "none":
        return unfiltered(track, k, depth_cue, fps)
    model = make_model(config.observation, k, drone_slug, config)
    from scipy.stats import chi2

    gate = chi2.ppf(config.gate_probability, model.dim)
    means = np.full((t_len, 6), np.nan)
    covs = np.full((t_len, 6, 6), np.nan)
    pred_means = np.full((t_len, 6), np.nan)
    pred_covs = np.full((t_len, 6, 6), np.nan)
    fs = np.zeros((t_len, 6, 6))
    used = np.zeros(t_len, dtype=bool)
    starts = np.zeros(t_len, dtype=bool)  # frames where a filter run (re)starts
    valid = np.all(np.isfinite(zs), axis=1) & np.isfinite(depth_cue)
    g: Gaussian | None = None
    gated_run = 0
    for i in range(t_len):
        if g is None:
            if not valid[i]:
                continue
            g = _initial_state(zs[i], float(depth_cue[i]), k, config)
            used[i] = starts[i] = True
        else:
            dt = float(track.t_s[i] - track.t_s[i - 1]) if i > 0 else 1.0 / fps
            dt = dt if dt > 0 else 1.0 / fps
            f = transition(dt)
            g = predict(g, f, process_noise(config, steps=dt * fps))
            fs[i] = f
            pred_means[i], pred_covs[i] = g.mean, g.cov
            if valid[i] and g.mean[2] > 0.05:
                if mahalanobis2(g, zs[i], model) <= gate:
                    g, _ = update(g, zs[i], model)
                    used[i] = True
                    gated_run = 0
                else:
                    gated_run += 1
                    if gated_run > config.max_gated_run:
                        g = _initial_state(zs[i], float(depth_cue[i]), k, config)
                        used[i] = starts[i] = True
                        gated_run = 0
            if g.mean[2] <= 0.05:  # the filter diverged behind the camera: start over
                g = None
                continue
        means[i], covs[i] = g.mean, g.cov
    if config.method == "rts":
        means, covs = rts_smooth(means, covs, pred_means, pred_covs, fs, starts)
    return Track3D(track.frame_index.copy(), track.t_s.copy(), means, covs, used, depth_cue)


def unfiltered(track: Track2D, k: Intrinsics, depth_cue: np.ndarray, fps: float) -> Track3D:
    """The raw 3D cue: each box back-projected at ẑ, velocity by finite differences, no covariance."""
    uv = np.where(
        np.isfinite(track.center_px),
        track.center_px,
        (track.xyxy_px[:, :2] + track.xyxy_px[:, 2:]) / 2,
    )
    pos = backproject(uv, depth_cue, k)
    dt = np.gradient(track.t_s) if len(track) > 1 else np.full(len(track), 1.0 / fps)
    vel = np.gradient(pos, axis=0) / dt[:, None] if len(track) > 1 else np.zeros_like(pos)
    state = np.column_stack([pos, vel])
    cov = np.full((len(track), 6, 6), np.nan)
    return Track3D(
        track.frame_index.copy(), track.t_s.copy(), state, cov, np.isfinite(depth_cue), depth_cue
    )


def rts_smooth(
    means: np.ndarray,
    covs: np.ndarray,
    pred_means: np.ndarray,
    pred_covs: np.ndarray,
    fs: np.ndarray,
    starts: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Rauch–Tung–Striebel smoother over the filter's runs.

    ``pred_*[i]`` is the prediction for frame i made with ``fs[i]`` from frame
    i-1. A run ends where the state is NaN or where ``starts`` marks a
    (re)initialisation; the smoother never links across either.
    """
    sm, sc = means.copy(), covs.copy()
    finite = np.all(np.isfinite(means), axis=1)
    starts = np.zeros(len(means), dtype=bool) if starts is None else starts
    for i in range(len(means) - 2, -1, -1):
        if not (finite[i] and finite[i + 1]) or starts[i + 1]:
            continue
        gain = covs[i] @ fs[i + 1].T @ np.linalg.inv(pred_covs[i + 1])
        sm[i] = means[i] + gain @ (sm[i + 1] - pred_means[i + 1])
        c = covs[i] + gain @ (sc[i + 1] - pred_covs[i + 1]) @ gain.T
        sc[i] = 0.5 * (c + c.T)
    return sm, sc
