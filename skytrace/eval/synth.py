"""Synthetic ground-to-sky drone clips with exact ground truth.

A drone mesh built from the catalog's dimensions (body, arms, motors,
semi-transparent rotor discs, landing gear where the type has one) flies a
smooth path through random waypoints in front of a sky with a gradient and
drifting clouds, seen by a static pinhole camera tilted up by ``pitch_deg``.
Frames are rendered with 4x supersampling around the drone, get sensor noise
and are encoded to H.264.

Frames: world is metres, x east, y north, z up; the camera sits at the
origin looking north, tilted up. Camera frame: x right, y down, z forward.
Ground truth per frame: position and velocity in both frames, the tight
pixel box of the rendered drone (coverage ≥ 10 %), and visibility.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from skytrace.geometry.camera import from_hfov, intrinsics_to_metadata
from skytrace.io.files import VideoWriter, atomic_path, write_table
from skytrace.label import drones
from skytrace.types import Intrinsics

SUPERSAMPLE = 4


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
    # Distractors and optics (all off by default).
    birds: int = 0  # birds crossing the view: small dark flapping shapes
    insects: int = 0  # insects close to the lens: large, defocused, fast
    haze: float = 0.0  # 0-1, whitening towards the bottom of the view
    sun_glare: float = 0.0  # 0-1, a bright glow from a sun just outside the view
    motion_blur: bool = False  # blur the drone along its image motion over a 1/60 s exposure
    exposure_flicker: float = 0.0  # relative amplitude of slow auto-exposure changes
    bitrate_kbps: int | None = (
        None  # encode at a fixed bitrate (phones: ~8000 at 1080p) instead of CRF
    )


@dataclass
class GroundTruth:
    frame: np.ndarray
    t_s: np.ndarray
    position_cam_m: np.ndarray  # (T, 3)
    velocity_cam_mps: np.ndarray
    position_world_m: np.ndarray
    box_xyxy_px: np.ndarray  # (T, 4), NaN where not visible
    visible: np.ndarray
    yaw_rad: np.ndarray
    drone: str
    intrinsics: Intrinsics
    camera_pitch_deg: float
    world_from_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    camera_deg: np.ndarray | None = None  # (T, 3) yaw, pitch offset, roll of a moving camera

    @property
    def camera_static(self) -> bool:
        return self.camera_deg is None or not np.any(self.camera_deg)

    def save(self, path: Path) -> None:
        """CSV of per-frame truth plus a JSON sidecar with camera and type."""
        cols = {
            "frame": self.frame,
            "time_s": self.t_s,
            "X": self.position_cam_m[:, 0],
            "Y": self.position_cam_m[:, 1],
            "Z": self.position_cam_m[:, 2],
            "VX": self.velocity_cam_mps[:, 0],
            "VY": self.velocity_cam_mps[:, 1],
            "VZ": self.velocity_cam_mps[:, 2],
            "world_x": self.position_world_m[:, 0],
            "world_y": self.position_world_m[:, 1],
            "world_z": self.position_world_m[:, 2],
            "x_min": self.box_xyxy_px[:, 0],
            "y_min": self.box_xyxy_px[:, 1],
            "x_max": self.box_xyxy_px[:, 2],
            "y_max": self.box_xyxy_px[:, 3],
            "visible": self.visible.astype(np.int8),
            "yaw_rad": self.yaw_rad,
        }
        if self.camera_deg is not None:
            for j, name in enumerate(
                ("camera_yaw_deg", "camera_pitch_offset_deg", "camera_roll_deg")
            ):
                cols[name] = self.camera_deg[:, j]
        write_table(cols, sidecar(path, ".csv"), None)
        meta = {
            "drone": self.drone,
            "intrinsics": self.intrinsics.to_dict(),
            "camera_pitch_deg": self.camera_pitch_deg,
            "world_from_camera": self.world_from_camera.tolist(),
        }
        with atomic_path(sidecar(path, ".json")) as tmp:
            tmp.write_text(json.dumps(meta, indent=2))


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


def _trajectory(
    cfg: SceneConfig, k: Intrinsics, r_cw: np.ndarray, rng: np.random.Generator, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World positions and velocities (T, 3) along a smooth path through in-view waypoints."""
    from scipy.interpolate import CubicSpline

    def in_view_point() -> np.ndarray:
        margin = 0.15
        u = rng.uniform(margin, 1 - margin) * k.width_px
        v = rng.uniform(margin, 1 - margin) * k.height_px
        z = math.exp(rng.uniform(math.log(cfg.min_range_m), math.log(cfg.max_range_m)))
        cam = np.array([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z])
        return r_cw.T @ cam

    pts = [in_view_point()]
    times = [0.0]
    while times[-1] < cfg.duration_s:
        nxt = in_view_point()
        speed = rng.uniform(0.35, 1.0) * cfg.max_speed_mps
        dt = max(np.linalg.norm(nxt - pts[-1]) / speed, 1.0)
        if rng.random() < cfg.hover_probability:
            pts.append(pts[-1] + rng.normal(0, 0.05, 3))
            times.append(times[-1] + rng.uniform(1.0, 2.0))
        pts.append(nxt)
        times.append(times[-1] + dt)
    spline = CubicSpline(np.array(times), np.array(pts), bc_type="clamped")
    return spline(t), spline(t, 1)


def _box_parts(center: np.ndarray, size: np.ndarray) -> list[np.ndarray]:
    """The 6 quads (each (4, 3)) of an axis-aligned box in the body frame."""
    c = (
        np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * size / 2
        + center
    )
    faces = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    return [c[list(f)] for f in faces]


def drone_mesh(slug: str) -> list[tuple[np.ndarray, float, float]]:
    """Polygons of a drone in the body frame: (vertices (N, 3), reflectance, opacity)."""
    d = drones.get(slug)
    body_l, body_w = drones.body_dims(d)
    gear = 0.45 * d.height_m if d.landing_gear else 0.0
    body_h = d.height_m - gear
    white = slug.startswith("dji-phantom") or slug.startswith("dji-inspire")
    albedo = 0.85 if white else 0.22
    polys: list[tuple[np.ndarray, float, float]] = []
    for q in _box_parts(np.zeros(3), np.array([body_l, body_w, body_h])):
        polys.append((q, albedo, 1.0))
    arm_t = max(0.012, 0.06 * d.diagonal_m)
    motor = max(0.015, 0.12 * d.prop_m)
    rotor_z = -body_h / 2
    for mx, my in d.motor_xy_m:
        n = math.hypot(mx, my)
        mid = np.array([mx / 2, my / 2, rotor_z + arm_t])
        # An arm is a thin box rotated to point at its motor.
        ang = math.atan2(my, mx)
        rot = drones.yaw_rotation(ang)
        for q in _box_parts(np.zeros(3), np.array([n, arm_t, arm_t])):
            polys.append(((rot @ q.T).T + mid, albedo * 0.8, 1.0))
        for q in _box_parts(np.array([mx, my, rotor_z]), np.array([motor, motor, motor])):
            polys.append((q, 0.15, 1.0))
        theta = np.linspace(0, 2 * np.pi, 20, endpoint=False)
        disc = np.column_stack(
            [
                mx + d.prop_m / 2 * np.cos(theta),
                my + d.prop_m / 2 * np.sin(theta),
                np.full(20, rotor_z - 0.005),
            ]
        )
        polys.append((disc, 0.3, 0.45))
    if d.landing_gear:
        for sy in (-1, 1):
            leg = np.array(
                [
                    [-body_l / 2, sy * d.width_m * 0.35, body_h / 2 + gear],
                    [body_l / 2, sy * d.width_m * 0.35, body_h / 2 + gear],
                    [body_l / 2, sy * body_w / 2, body_h / 2],
                    [-body_l / 2, sy * body_w / 2, body_h / 2],
                ]
            )
            polys.append((leg, albedo * 0.9, 1.0))
    return polys


def _attitude(yaw: float, velocity_world: np.ndarray, tilt_per_mps_deg: float = 2.0) -> np.ndarray:
    """Body-to-world rotation: yaw about up, nose pitched down with speed (max 25°)."""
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
    c, s = math.cos(tilt), math.sin(tilt)
    pitch_down = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # nose down about body y
    return frd_to_enu @ pitch_down


class SkyRenderer:
    """Sky gradient and drifting clouds, and the drone drawn into it."""

    def __init__(self, cfg: SceneConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        h, w = cfg.height_px, cfg.width_px
        rows = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None]
        top = np.array([70, 120, 200], np.float32)
        bottom = np.array([175, 200, 230], np.float32)
        self.base = (top + (bottom - top) * rows[..., None] ** 1.5) * np.ones((1, w, 1), np.float32)
        big = (h + 64, w + 64 + int(cfg.cloud_drift_px_s * cfg.duration_s) + 8)
        noise = np.zeros(big, np.float32)
        for octave, amp in ((64, 1.0), (24, 0.5), (8, 0.25)):
            small = rng.normal(0, 1, (big[0] // octave + 2, big[1] // octave + 2)).astype(
                np.float32
            )
            noise += amp * cv2.resize(small, (big[1], big[0]), interpolation=cv2.INTER_CUBIC)
        noise = (noise - noise.mean()) / (noise.std() + 1e-6)
        cover = (
            np.clip((noise - (1.2 - 2.0 * cfg.clouds)) / 0.8, 0.0, 1.0)
            if cfg.clouds > 0
            else noise * 0
        )
        self.cloud_alpha = cv2.GaussianBlur(cover, (0, 0), 3.0)
        self._cloud_minus_base = np.float32([235, 238, 242]) - self.base
        self.sun = np.array([0.3, -0.4, 0.87])  # light from above, in world coordinates
        self.panorama: _Panorama | None = None
        if cfg.camera_motion != "static" or cfg.horizon:
            self.panorama = _Panorama(cfg, rng)

    def view(self, t_s: float, camera_deg: np.ndarray) -> np.ndarray:
        """The background seen at ``t_s`` by a camera turned by (yaw, pitch, roll) degrees."""
        if self.panorama is None:
            return self.sky(t_s)
        return self.panorama.view(t_s, camera_deg)

    def sky(self, t_s: float) -> np.ndarray:
        cfg = self.cfg
        shift = cfg.cloud_drift_px_s * t_s
        m = np.float32([[1, 0, -shift - 32], [0, 1, -32]])
        alpha = cv2.warpAffine(
            self.cloud_alpha, m, (cfg.width_px, cfg.height_px), flags=cv2.INTER_LINEAR
        )
        alpha = cv2.merge([alpha * 0.85] * 3)
        # base·(1-a) + cloud·a, with cv2's vectorised arithmetic (numpy's
        # broadcasting makes several full-frame temporaries).
        return cv2.add(self.base, cv2.multiply(self._cloud_minus_base, alpha))

    def draw_drone(
        self,
        image: np.ndarray,
        polys_cam: list[tuple[np.ndarray, float, float]],
        normals_world: list[np.ndarray],
        k: Intrinsics,
        blur_px: np.ndarray | None = None,
    ) -> np.ndarray | None:
        """Composite the drone into ``image`` (float32 RGB, in place); return its tight box or None.

        ``blur_px`` (2,) smears the drone along that image displacement (motion blur);
        the returned box is the unblurred projection's, as a labeller would draw it.
        """
        all_pts = np.concatenate([p for p, _, _ in polys_cam])
        if np.any(all_pts[:, 2] <= 0.1):
            return None
        uv = np.column_stack(
            [
                k.fx * all_pts[:, 0] / all_pts[:, 2] + k.cx,
                k.fy * all_pts[:, 1] / all_pts[:, 2] + k.cy,
            ]
        )
        pad = 2 + (int(math.ceil(float(np.abs(blur_px).max()))) if blur_px is not None else 0)
        x0 = int(math.floor(uv[:, 0].min())) - pad
        y0 = int(math.floor(uv[:, 1].min())) - pad
        x1 = int(math.ceil(uv[:, 0].max())) + pad
        y1 = int(math.ceil(uv[:, 1].max())) + pad
        h, w = image.shape[:2]
        if x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h:
            return None
        ss = SUPERSAMPLE
        pw, ph = (x1 - x0) * ss, (y1 - y0) * ss
        color = np.zeros((ph, pw), np.float32)
        cover = np.zeros((ph, pw), np.float32)
        depth = [float(p[:, 2].mean()) for p, _, _ in polys_cam]
        for i in np.argsort(depth)[::-1]:  # painter's algorithm, far to near
            pts, albedo, opacity = polys_cam[i]
            puv = (
                np.column_stack(
                    [
                        k.fx * pts[:, 0] / pts[:, 2] + k.cx - x0,
                        k.fy * pts[:, 1] / pts[:, 2] + k.cy - y0,
                    ]
                )
                * ss
            )
            mask = np.zeros((ph, pw), np.uint8)
            hull = cv2.convexHull(np.round(puv * 16).astype(np.int32))
            cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
            shade = albedo * (0.35 + 0.65 * abs(float(normals_world[i] @ self.sun)))
            a = mask.astype(np.float32) * opacity
            color = color * (1 - a) + shade * 255.0 * a
            cover = cover * (1 - a) + a
        cover_px = cv2.resize(cover, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        color_px = cv2.resize(color, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        sharp_cover = cover_px
        if blur_px is not None and float(np.hypot(*blur_px)) > 0.5:
            kernel = _line_kernel(blur_px)
            cover_px = cv2.filter2D(cover_px, -1, kernel, borderType=cv2.BORDER_CONSTANT)
            color_px = cv2.filter2D(color_px, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        # Clip the patch to the image.
        ix0, iy0, ix1, iy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        sub = (slice(iy0 - y0, iy1 - y0), slice(ix0 - x0, ix1 - x0))
        a = cover_px[sub][..., None]
        with np.errstate(invalid="ignore", divide="ignore"):
            c = np.where(a > 1e-6, color_px[sub][..., None] / np.maximum(a, 1e-6), 0.0)
        region = image[iy0:iy1, ix0:ix1]
        region[:] = region * (1 - a) + c * a
        ys, xs = np.nonzero(sharp_cover[sub] >= 0.10)
        if len(xs) == 0:
            return None
        return np.array(
            [xs.min() + ix0, ys.min() + iy0, xs.max() + ix0 + 1, ys.max() + iy0 + 1], float
        )


def _line_kernel(d_px: np.ndarray) -> np.ndarray:
    """A normalised line of length |d| along d, centred: a box-shutter motion blur."""
    n = int(math.ceil(float(np.hypot(*d_px)))) | 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    for s in np.linspace(-0.5, 0.5, 4 * n):
        k[int(round(c + s * d_px[1])), int(round(c + s * d_px[0]))] += 1.0
    return k / k.sum()


class _Distractors:
    """Birds, insects near the lens, sun glare, haze and auto-exposure changes: image effects
    with no truth of their own (they are what a drone detector must not report)."""

    def __init__(self, cfg: SceneConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        w, h = cfg.width_px, cfg.height_px
        self.birds = []
        for _ in range(cfg.birds):
            y = rng.uniform(0.05, 0.7) * h
            speed = rng.uniform(0.05, 0.25) * w * rng.choice([-1, 1])  # px/s
            x0 = rng.uniform(-0.2, 1.2) * w
            self.birds.append(
                (
                    x0,
                    y,
                    speed,
                    rng.uniform(-0.05, 0.05) * h,
                    rng.uniform(2.5, 7.0) * w / 1280,
                    rng.uniform(3.0, 6.0),
                    rng.uniform(0, 2 * math.pi),
                )
            )
        self.insects = [
            (
                rng.uniform(0, w),
                rng.uniform(0, h),
                rng.normal(0, 0.6 * w, 2),
                rng.uniform(15, 45) * w / 1280,
                rng.uniform(0, 2 * math.pi),
            )
            for _ in range(cfg.insects)
        ]
        self.glare = None
        if cfg.sun_glare > 0:
            gx, gy = rng.uniform(-0.2, 1.2) * w, rng.uniform(-0.3, 0.1) * h
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            r = np.hypot(xx - gx, yy - gy) / (0.6 * w)
            self.glare = (cfg.sun_glare * 120.0 * np.exp(-(r**2)))[..., None].astype(np.float32)
        self.haze = None
        if cfg.haze > 0:
            rows = np.linspace(0.0, 1.0, h, dtype=np.float32)
            self.haze = (cfg.haze * rows**2)[:, None, None].astype(np.float32)
        self.flicker_phase = rng.uniform(0, 2 * math.pi)

    def apply(self, image: np.ndarray, t_s: float) -> np.ndarray:
        cfg = self.cfg
        w, h = cfg.width_px, cfg.height_px
        for x0, y0, vx, vy, size, flap_hz, phase in self.birds:
            x = (x0 + vx * t_s) % (1.4 * w) - 0.2 * w
            y = y0 + vy * t_s
            lift = math.sin(2 * math.pi * flap_hz * t_s + phase)  # wing beat
            span = size * (0.6 + 0.4 * abs(lift))
            for side in (-1, 1):
                tip = (int(round((x + side * span) * 16)), int(round((y - lift * 0.6 * size) * 16)))
                cv2.line(
                    image,
                    (int(round(x * 16)), int(round(y * 16))),
                    tip,
                    (45.0, 42.0, 40.0),
                    max(1, int(round(size / 3))),
                    cv2.LINE_AA,
                    shift=4,
                )
        for ix, iy, vel, radius, phase in self.insects:
            x = (ix + vel[0] * t_s + 0.05 * w * math.sin(5 * t_s + phase)) % w
            y = (iy + vel[1] * t_s + 0.05 * h * math.cos(7 * t_s + phase)) % h
            r = int(radius * 2.5)
            x0, y0, x1, y1 = (
                max(int(x) - r, 0),
                max(int(y) - r, 0),
                min(int(x) + r, w),
                min(int(y) + r, h),
            )
            if x1 <= x0 or y1 <= y0:
                continue
            yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
            a = 0.55 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * radius**2))[..., None]
            image[y0:y1, x0:x1] = image[y0:y1, x0:x1] * (1 - a) + 30.0 * a
        if self.glare is not None:
            image = image + self.glare
        if self.haze is not None:
            image = image * (1 - self.haze) + 225.0 * self.haze
        if cfg.exposure_flicker:
            gain = 1.0 + cfg.exposure_flicker * (
                0.7 * math.sin(2 * math.pi * t_s / 2.7 + self.flicker_phase)
                + 0.3 * math.sin(2 * math.pi * t_s / 0.9)
            )
            image = image * gain
        return image


class _Panorama:
    """Sky, clouds and an optional skyline in angular coordinates, for moving cameras.

    Columns are azimuth and rows elevation, at the camera's focal length in
    pixels per radian; a camera pose becomes an affine warp (the small-angle
    approximation, good to a few pixels within ±30° of the centre). Ground,
    buildings and trees sit below and on the horizon (elevation 0).
    """

    def __init__(self, cfg: SceneConfig, rng: np.random.Generator) -> None:
        k = from_hfov(cfg.width_px, cfg.height_px, cfg.hfov_deg)
        self.cfg, self.fx, self.fy = cfg, k.fx, k.fy
        self.cx, self.cy = k.cx, k.cy
        reach = {
            "static": 0.0,
            "pan": 1.3 * cfg.pan_deg,
            "shake": 5 * cfg.shake_deg,
            "fpv": 60.0 + 8.0 * cfg.duration_s,
        }[cfg.camera_motion]
        half_az = math.radians(min(cfg.hfov_deg * 0.75 + reach, 179.0))
        vfov = 2 * math.atan(cfg.height_px / 2 / k.fy)
        el_lo = math.radians(cfg.pitch_deg) - vfov * 0.75 - math.radians(reach * 0.6)
        el_hi = math.radians(cfg.pitch_deg) + vfov * 0.75 + math.radians(reach * 0.6)
        w = int(2 * half_az * self.fx) + 2
        h = int((el_hi - el_lo) * self.fy) + 2
        self.col0 = half_az * self.fx  # column of azimuth 0
        self.row0 = el_hi * self.fy  # row of elevation 0
        el = (self.row0 - np.arange(h, dtype=np.float32)) / self.fy  # radians, per row
        top = np.array([70, 120, 200], np.float32)
        bottom = np.array([175, 200, 230], np.float32)
        frac = np.clip(1.0 - (el - math.radians(-2.0)) / math.radians(50.0), 0.0, 1.0) ** 1.5
        self.sky = (top + (bottom - top) * frac[:, None, None]) * np.ones((1, w, 1), np.float32)
        drift = int(cfg.cloud_drift_px_s * cfg.duration_s) + 8
        noise = np.zeros((h, w + drift), np.float32)
        for octave, amp in ((64, 1.0), (24, 0.5), (8, 0.25)):
            small = rng.normal(0, 1, (h // octave + 2, (w + drift) // octave + 2)).astype(
                np.float32
            )
            noise += amp * cv2.resize(small, (w + drift, h), interpolation=cv2.INTER_CUBIC)
        noise = (noise - noise.mean()) / (noise.std() + 1e-6)
        cover = (
            np.clip((noise - (1.2 - 2.0 * cfg.clouds)) / 0.8, 0.0, 1.0)
            if cfg.clouds > 0
            else noise * 0
        )
        self.cloud_alpha = cv2.GaussianBlur(cover, (0, 0), 3.0) * 0.85
        self.ground_rgba = np.zeros((h, w, 4), np.float32)
        if cfg.horizon:
            self._skyline(rng, h, w)

    def _skyline(self, rng: np.random.Generator, h: int, w: int) -> None:
        g = self.ground_rgba
        r0 = int(self.row0)
        tex = cv2.resize(rng.normal(0, 1, (h // 6 + 2, w // 6 + 2)).astype(np.float32), (w, h))
        ground = np.array([95, 105, 70], np.float32) + 18.0 * tex[..., None]
        g[r0:, :, :3] = ground[r0:]
        g[r0:, :, 3] = 1.0
        x = 0
        while x < w:  # buildings: grey boxes up to ~5° above the horizon
            bw = int(rng.uniform(0.01, 0.05) * self.fx)
            bh = int(math.radians(rng.uniform(0.5, 5.0)) * self.fy)
            if rng.random() < 0.6:
                shade = rng.uniform(90, 170)
                g[max(r0 - bh, 0) : r0 + 1, x : x + bw, :3] = np.float32(
                    [shade, shade * 0.97, shade * 0.93]
                )
                g[max(r0 - bh, 0) : r0 + 1, x : x + bw, 3] = 1.0
            x += bw + int(rng.uniform(0.0, 0.04) * self.fx)
        for _ in range(int(w / self.fx * 25)):  # trees: dark ellipses on the horizon
            cx = int(rng.uniform(0, w))
            rx = int(math.radians(rng.uniform(0.4, 1.5)) * self.fx)
            ry = int(rx * rng.uniform(1.0, 1.8))
            colour = tuple(float(c) for c in np.float32([40, 70, 35]) * rng.uniform(0.7, 1.2)) + (
                1.0,
            )
            cv2.ellipse(g, (cx, r0 - ry // 2), (rx, ry), 0, 0, 360, colour, -1)

    def view(self, t_s: float, camera_deg: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        yaw, pitch_off, roll = (math.radians(float(a)) for a in camera_deg)
        pitch = math.radians(cfg.pitch_deg) + pitch_off
        zoom = 1.0 + (0.04 * t_s if cfg.camera_motion == "fpv" else 0.0)  # flying forward
        c, s = math.cos(roll) / zoom, math.sin(roll) / zoom
        col = self.col0 + self.fx * yaw
        row = self.row0 - self.fy * pitch
        # Image pixel (u, v) -> panorama (col, row): rotate the offset from the centre by the roll.
        m = np.float32(
            [[c, -s, col - c * self.cx + s * self.cy], [s, c, row - s * self.cx - c * self.cy]]
        )
        size = (cfg.width_px, cfg.height_px)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        sky = cv2.warpAffine(self.sky, m, size, flags=flags, borderMode=cv2.BORDER_REPLICATE)
        mc = m.copy()
        mc[0, 2] += cfg.cloud_drift_px_s * t_s  # clouds drift against the sky
        alpha = cv2.warpAffine(
            self.cloud_alpha, mc, size, flags=flags, borderMode=cv2.BORDER_REFLECT
        )
        cloud = np.float32([235, 238, 242])
        image = sky + (cloud - sky) * alpha[..., None]
        if cfg.horizon:
            fg = cv2.warpAffine(
                self.ground_rgba, m, size, flags=flags, borderMode=cv2.BORDER_REPLICATE
            )
            a = fg[..., 3:4]
            image = image * (1 - a) + fg[..., :3] * a
        return image


def render(path: str | Path, cfg: SceneConfig = SceneConfig()) -> GroundTruth:
    """Render ``cfg`` to an mp4 at ``path``; write ``<path>.truth.csv/json``; return the truth."""
    rng = np.random.default_rng(cfg.seed)
    k = from_hfov(cfg.width_px, cfg.height_px, cfg.hfov_deg)
    k = Intrinsics(k.fx, k.fy, k.cx, k.cy, k.width_px, k.height_px, "given")
    r_cw = camera_rotation(cfg.pitch_deg)
    n = int(round(cfg.duration_s * cfg.fps))
    t = np.arange(n) / cfg.fps
    pos_w, vel_w = _trajectory(cfg, k, r_cw, rng, t)
    cam_deg = camera_path(cfg, t, np.random.default_rng([cfg.seed, 1]))
    # Yaw follows the direction of travel with a 1 s lag; while hovering it keeps its last value.
    yaw = np.zeros(n)
    yaw[0] = rng.uniform(-np.pi, np.pi)
    alpha = 1.0 - math.exp(-1.0 / cfg.fps)
    for i in range(1, n):
        if np.linalg.norm(vel_w[i, :2]) > 0.5:
            target = math.atan2(vel_w[i, 1], vel_w[i, 0])
            err = (target - yaw[i - 1] + np.pi) % (2 * np.pi) - np.pi
            yaw[i] = yaw[i - 1] + alpha * err
        else:
            yaw[i] = yaw[i - 1]
    mesh = drone_mesh(cfg.drone)
    normals_body = []
    for pts, _, _ in mesh:
        nrm = np.cross(pts[1] - pts[0], pts[2] - pts[0])
        normals_body.append(nrm / (np.linalg.norm(nrm) + 1e-12))
    sky = SkyRenderer(cfg, rng)
    cv2.setRNGSeed(cfg.seed)  # sensor noise comes from cv2.randn, seeded for reproducibility
    noise = np.zeros((cfg.height_px, cfg.width_px), np.float32)
    boxes = np.full((n, 4), np.nan)
    visible = np.zeros(n, bool)
    moving = None
    if cfg.camera_motion != "static":
        moving = np.stack([camera_rotation(cfg.pitch_deg + p, y, r) for y, p, r in cam_deg])
    out = Path(path)
    effects = _Distractors(cfg, np.random.default_rng([cfg.seed, 2]))
    writer = VideoWriter(
        out,
        cfg.width_px,
        cfg.height_px,
        cfg.fps,
        crf=cfg.crf,
        metadata=intrinsics_to_metadata(k),
        bitrate=cfg.bitrate_kbps * 1000 if cfg.bitrate_kbps else None,
    )
    with writer:
        for i in range(n):
            image = sky.view(t[i], cam_deg[i])
            r_i = r_cw if moving is None else moving[i]
            body_to_world = _attitude(yaw[i], vel_w[i])
            polys = [(((r_i @ (body_to_world @ p.T)).T + r_i @ pos_w[i]), a, o) for p, a, o in mesh]
            normals = [body_to_world @ nb for nb in normals_body]
            blur = None
            if (
                cfg.motion_blur
            ):  # image motion of the drone's centre over half a frame (1/60 s at 30 fps)
                c0 = r_i @ pos_w[i]
                c1 = r_i @ (pos_w[i] + vel_w[i] / cfg.fps * 0.5)
                blur = (
                    np.array(
                        [
                            k.fx * (c1[0] / c1[2] - c0[0] / c0[2]),
                            k.fy * (c1[1] / c1[2] - c0[1] / c0[2]),
                        ]
                    )
                    if c0[2] > 0.1 and c1[2] > 0.1
                    else None
                )
            box = sky.draw_drone(image, polys, normals, k, blur) if cfg.draw_drone else None
            if box is not None:
                boxes[i], visible[i] = box, True
            image = effects.apply(image, t[i])
            cv2.randn(noise, 0.0, cfg.noise_sigma)
            image = cv2.add(image, cv2.merge([noise] * 3))
            writer.write(cv2.convertScaleAbs(image))  # rounds and saturates to uint8
    if moving is None:
        pos_c = pos_w @ r_cw.T
        vel_c = vel_w @ r_cw.T
    else:  # the camera frame turns with the camera; velocity is the drone's own, in that frame
        pos_c = np.einsum("tij,tj->ti", moving, pos_w)
        vel_c = np.einsum("tij,tj->ti", moving, vel_w)
    world_from_camera = np.eye(4)
    world_from_camera[:3, :3] = r_cw.T
    truth = GroundTruth(
        np.arange(n),
        t,
        pos_c,
        vel_c,
        pos_w,
        boxes,
        visible,
        yaw,
        cfg.drone,
        k,
        cfg.pitch_deg,
        world_from_camera,
        cam_deg,
    )
    truth.save(truth_path(out))
    with atomic_path(sidecar(truth_path(out), ".scene.json")) as tmp:
        tmp.write_text(json.dumps(asdict(cfg), indent=2))
    return truth


def save_mmaud(
    truth: GroundTruth, folder: Path, *, t0_s: float = 1.7e9, rate_hz: float = 10.0
) -> None:
    """The truth in MMAUD's challenge layout, as a Leica total station would have recorded it.

    ``ground_truth/<t>.npy`` (world XYZ, metres) and ``class/<t>.npy`` at ``rate_hz``,
    ``extrinsics.json`` (``T_leica_camera``, the camera at the first frame), ``leica.csv``
    (the same positions as a V1 rosbag export) and ``frames.csv`` (each video frame's
    absolute timestamp), so the MMAUD loader reads rendered sequences like real ones.
    """
    from skytrace.eval.mmaud import TruthTrack, write_challenge, write_leica_csv

    step = (
        max(int(round(1.0 / (rate_hz * (truth.t_s[1] - truth.t_s[0])))), 1)
        if len(truth.t_s) > 1
        else 1
    )
    idx = np.arange(0, len(truth.t_s), step)
    class_id = drones.MMAUD_TYPES.index(truth.drone) if truth.drone in drones.MMAUD_TYPES else -1
    track = TruthTrack(
        t0_s + truth.t_s[idx], truth.position_world_m[idx], "leica", np.full(len(idx), class_id)
    )
    write_challenge(folder, track)
    write_leica_csv(folder / "leica.csv", track)
    (folder / "extrinsics.json").write_text(
        json.dumps({"T_leica_camera": truth.world_from_camera.tolist()})
    )
    write_table({"frame": truth.frame, "t_s": t0_s + truth.t_s}, folder / "frames.csv", None)


def sidecar(base: Path, ext: str) -> Path:
    """``clip.truth`` + ``.csv`` → ``clip.truth.csv`` (``with_suffix`` would drop ``.truth``)."""
    return base.with_name(base.name + ext)


def truth_path(video: Path) -> Path:
    return video.with_name(video.stem + ".truth")


def load_truth(video: str | Path) -> GroundTruth:
    import pyarrow.csv as pacsv

    base = truth_path(Path(video))
    table = pacsv.read_csv(sidecar(base, ".csv"))
    col = {name: table[name].to_numpy(zero_copy_only=False) for name in table.column_names}
    meta = json.loads(sidecar(base, ".json").read_text())
    ki = meta["intrinsics"]
    k = Intrinsics(ki["fx"], ki["fy"], ki["cx"], ki["cy"], ki["width_px"], ki["height_px"], "given")
    f = lambda *names: np.column_stack([np.asarray(col[n], float) for n in names])  # noqa: E731
    return GroundTruth(
        col["frame"].astype(int),
        col["time_s"].astype(float),
        f("X", "Y", "Z"),
        f("VX", "VY", "VZ"),
        f("world_x", "world_y", "world_z"),
        f("x_min", "y_min", "x_max", "y_max"),
        col["visible"].astype(bool),
        col["yaw_rad"].astype(float),
        meta["drone"],
        k,
        meta["camera_pitch_deg"],
        np.asarray(meta["world_from_camera"]),
        f("camera_yaw_deg", "camera_pitch_offset_deg", "camera_roll_deg")
        if "camera_yaw_deg" in col
        else None,
    )
