"""The scene a clip is rendered from: its config, the camera's rotation and path, and the drone's
trajectory and attitude (world: metres, x east, y north, z up; camera: x right, y down, z forward).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from skytrace.geometry.camera import pixel_rays
from skytrace.io.frame_size import check_frame_size
from skytrace.types import Intrinsics, SkytraceError

#: What may fly in the drone's place (``SceneConfig.aircraft``): the sky's other flying
#: objects a crop classifier must tell from a drone (crops of class "airplane" and
#: "helicopter").
AIRCRAFT: tuple[str, ...] = ("airplane", "helicopter")


@dataclass(frozen=True, kw_only=True)
class SceneConfig:
    drone: str = "dji-mavic-3"
    width_px: int = 1280
    height_px: int = 720
    fps: float = 30.0
    duration_s: float = 10.0
    hfov_deg: float = 60.0
    pitch_deg: float = 10.0  # camera tilt above the horizon
    min_range_m: float = 8.0
    max_range_m: float = 40.0
    max_speed_mps: float = 8.0
    n_waypoints: int = 5
    hover_probability: float = 0.25  # chance that a waypoint is a hover of 1-2 s
    clouds: float = 0.5  # cloud cover, 0 (clear) to 1
    cloud_drift_px_s: float = 6.0
    noise_sigma: float = 2.0  # sensor noise, grey levels
    crf: int = 23
    seed: int = 0
    # Camera motion, for clips the acquisition filter must reject: "static" (a tripod),
    # "pan" (a slow sweep of ±pan_deg), "shake" (hand-held jitter of about shake_deg),
    # "fpv" (an onboard camera: large yaw/pitch/roll swings and forward flight).
    camera_motion: str = "static"
    pan_deg: float = 20.0
    pan_period_s: float = 8.0
    shake_deg: float = 1.5
    horizon: bool = False  # ground, buildings and trees below elevation 0
    draw_drone: bool = True  # False renders the same scene with no drone (truth: never visible)
    # "airplane" or "helicopter": that aircraft flies in the drone's place (its truth box, a
    # negative for the crop classifier): an airplane on a straight line, nose first, at
    # max_speed_mps; a helicopter on the drone's waypoint path. Its size: aircraft_span_m,
    # the wingspan or main rotor's diameter.
    aircraft: str | None = None
    aircraft_span_m: float = 12.0
    # Distractors and optics (all off by default).
    birds: int = 0  # birds crossing the view: small dark flapping shapes
    bird_size_px: tuple[float, float] = (2.5, 7.0)  # a bird's half-span range at 1280 px width
    insects: int = 0  # insects close to the lens: large, defocused, fast
    haze: float = 0.0  # 0-1, whitening towards the bottom of the view
    sun_glare: float = 0.0  # 0-1, a bright glow from a sun just outside the view
    motion_blur: bool = False  # blur the drone along its image motion over a 1/60 s exposure
    exposure_flicker: float = 0.0  # relative amplitude of slow auto-exposure changes
    bitrate_kbps: int | None = (
        None  # encode at a fixed bitrate (phones: ~8000 at 1080p) instead of CRF
    )

    def __post_init__(self) -> None:
        check_frame_size(self.width_px, self.height_px)
        problems = [
            f"{name} must be > 0, got {value:g}"
            for name, value in (
                ("--duration", self.duration_s),
                ("fps", self.fps),
                ("--min-range", self.min_range_m),
            )
            if not value > 0
        ]
        if not self.max_range_m > self.min_range_m:
            problems.append(
                f"--max-range ({self.max_range_m:g} m) must exceed --min-range "
                f"({self.min_range_m:g} m)"
            )
        if self.aircraft is not None and self.aircraft not in AIRCRAFT:
            problems.append(f"aircraft must be {' or '.join(AIRCRAFT)}, got {self.aircraft!r}")
        if not self.aircraft_span_m > 0:
            problems.append(f"aircraft_span_m must be > 0, got {self.aircraft_span_m:g}")
        if not 1.0 < self.hfov_deg < 179.0:
            problems.append(f"hfov_deg must be between 1 and 179, got {self.hfov_deg:g}")
        if problems:
            raise SkytraceError("; ".join(problems))


def camera_rotation(pitch_deg: float, yaw_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """R such that p_cam = R @ p_world.

    The camera sits at the origin looking north (yaw 0, positive turns east),
    tilted up by ``pitch_deg`` and rolled clockwise by ``roll_deg`` about its
    optical axis.
    """
    p, y, r = (math.radians(a) for a in (pitch_deg, yaw_deg, roll_deg))
    forward = np.array([math.sin(y) * math.cos(p), math.cos(y) * math.cos(p), math.sin(p)])
    right = np.array([math.cos(y), -math.sin(y), 0.0])
    down = np.cross(forward, right)
    if r:
        right, down = (
            math.cos(r) * right + math.sin(r) * down,
            -math.sin(r) * right + math.cos(r) * down,
        )
    return np.stack([right, down, forward])


def camera_path(cfg: SceneConfig, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Camera (yaw, pitch offset, roll) in degrees per frame, (T, 3), for ``cfg.camera_motion``."""
    n = len(t)
    out = np.zeros((n, 3))
    if cfg.camera_motion == "static":
        return out

    def smooth_noise(amplitude_deg: float, corner_hz: float) -> np.ndarray:
        # White noise low-passed to ``corner_hz``, scaled to the wanted RMS.
        raw = rng.normal(0, 1, n + 64)
        sigma = cfg.fps / (2 * math.pi * corner_hz)
        x = np.arange(-64, 65)
        kernel = np.exp(-0.5 * (x / max(sigma, 1e-3)) ** 2)
        sm = np.convolve(raw, kernel / kernel.sum(), mode="same")[32 : 32 + n]
        return amplitude_deg * sm / (sm.std() + 1e-12)

    if cfg.camera_motion == "pan":
        phase = rng.uniform(0, 2 * math.pi)
        out[:, 0] = cfg.pan_deg * np.sin(2 * math.pi * t / cfg.pan_period_s + phase)
        out[:, 1] = 0.15 * cfg.pan_deg * np.sin(2 * math.pi * t / (1.7 * cfg.pan_period_s))
    elif cfg.camera_motion == "shake":
        out[:, 0] = smooth_noise(cfg.shake_deg, 2.0)
        out[:, 1] = smooth_noise(cfg.shake_deg, 2.0)
        out[:, 2] = smooth_noise(0.5 * cfg.shake_deg, 1.0)
    elif cfg.camera_motion == "fpv":
        out[:, 0] = smooth_noise(15.0, 0.4) + 8.0 * t
        out[:, 1] = smooth_noise(8.0, 0.5)
        out[:, 2] = smooth_noise(20.0, 0.5)
    else:
        raise ValueError(
            f"camera_motion must be static, pan, shake or fpv, got {cfg.camera_motion!r}"
        )
    return out


def trajectory(
    cfg: SceneConfig, k: Intrinsics, r_cw: np.ndarray, rng: np.random.Generator, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World positions and velocities (T, 3) along a smooth path through in-view waypoints
    (an airplane's: a straight line at constant speed through one, at mid-clip)."""
    from scipy.interpolate import CubicSpline

    def in_view_point() -> np.ndarray:
        margin = 0.15
        u = rng.uniform(margin, 1 - margin) * k.width_px
        v = rng.uniform(margin, 1 - margin) * k.height_px
        z = math.exp(rng.uniform(math.log(cfg.min_range_m), math.log(cfg.max_range_m)))
        cam = pixel_rays(np.array([u, v]), k) * z
        return r_cw.T @ cam

    if cfg.aircraft == "airplane":
        middle = in_view_point()
        heading = rng.uniform(-np.pi, np.pi)
        climb = rng.uniform(-0.15, 0.15)  # radians
        direction = np.array(
            [
                math.cos(heading) * math.cos(climb),
                math.sin(heading) * math.cos(climb),
                math.sin(climb),
            ]
        )
        velocity = rng.uniform(0.6, 1.0) * cfg.max_speed_mps * direction
        return middle + np.outer(t - cfg.duration_s / 2, velocity), np.tile(velocity, (len(t), 1))
    pts = [in_view_point()]
    times = [0.0]
    while times[-1] < cfg.duration_s:
        nxt = in_view_point()
        speed = rng.uniform(0.35, 1.0) * cfg.max_speed_mps
        dt = max(float(np.linalg.norm(nxt - pts[-1])) / speed, 1.0)
        if rng.random() < cfg.hover_probability:
            pts.append(pts[-1] + rng.normal(0, 0.05, 3))
            times.append(times[-1] + rng.uniform(1.0, 2.0))
        pts.append(nxt)
        times.append(times[-1] + dt)
    spline = CubicSpline(np.array(times), np.array(pts), bc_type="clamped")
    return spline(t), spline(t, 1)


def attitude(yaw: float, velocity_world: np.ndarray, tilt_per_mps_deg: float = 2.0) -> np.ndarray:
    """Body-to-world rotation: heading ``yaw`` about up, then the rotor plane tilted into the
    direction of travel by ``tilt_per_mps_deg`` per m/s of horizontal speed (max 25°).

    A multirotor moves where its thrust leans, whatever its heading: the tilt follows the
    velocity, and the heading (which lags the velocity, see the renderer) only turns the
    airframe about the thrust axis. Flying nose first this is the nose pitched down; the
    first law pitched the nose down whatever the direction of travel, so a drone still
    turning to its new course leant one way while it flew another.
    """
    speed = float(np.linalg.norm(velocity_world[:2]))
    tilt = math.radians(min(25.0, tilt_per_mps_deg * speed))
    # Body frame is FRD; world is ENU. Heading yaw measured from east, counter-clockwise.
    frd_to_enu = np.array(
        [
            [math.cos(yaw), math.sin(yaw), 0.0],
            [math.sin(yaw), -math.cos(yaw), 0.0],
            [0.0, 0.0, -1.0],
        ]
    )
    if tilt == 0.0:
        return frd_to_enu
    dx, dy = float(velocity_world[0]) / speed, float(velocity_world[1]) / speed
    # Rodrigues about up × travel = (-dy, dx, 0), the horizontal axis that turns up towards
    # the travel; ``cross`` is that axis's cross-product matrix.
    cross = np.array([[0.0, 0.0, dx], [0.0, 0.0, dy], [-dx, -dy, 0.0]])
    lean = np.eye(3) + math.sin(tilt) * cross + (1.0 - math.cos(tilt)) * (cross @ cross)
    return lean @ frd_to_enu


def nose_first(velocity_world: np.ndarray, yaw: float) -> np.ndarray:
    """Body-to-world rotation of a fixed-wing aircraft flying nose first along
    ``velocity_world``, wings level (heading ``yaw`` from east while it stands still)."""
    speed = float(np.linalg.norm(velocity_world))
    if speed < 1e-6 or float(np.linalg.norm(velocity_world[:2])) < 1e-3 * speed:
        return attitude(yaw, np.zeros(3))
    forward = velocity_world / speed
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    return np.column_stack([forward, right, np.cross(forward, right)])
