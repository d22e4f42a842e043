"""The sky and what flies in it: gradient, clouds, optional skyline panorama, the drone drawn with
supersampling and motion blur, and distractors (birds, insects, glare, haze, flicker).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from skytrace.eval.synth.scene import SceneConfig
from skytrace.geometry.camera import (
    from_hfov,
    project,
)
from skytrace.types import Intrinsics

SUPERSAMPLE = 4
#: A pixel belongs to the drone's true box where the drone covers at least this share of it
#: (the box a labeller would draw around what shows).
TRUTH_BOX_MIN_COVER = 0.10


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
        self._cloud_minus_base = np.array([235, 238, 242], np.float32) - self.base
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
        m = np.array([[1, 0, -shift - 32], [0, 1, -32]], np.float32)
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
        uv = project(all_pts, k)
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
            puv = (project(pts, k) - np.array([x0, y0])) * ss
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
        ys, xs = np.nonzero(sharp_cover[sub] >= TRUTH_BOX_MIN_COVER)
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


class Distractors:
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
                    rng.uniform(*cfg.bird_size_px) * w / 1280,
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

    def _bird_poses(self, t_s: float) -> list[tuple[float, float, float, float, int]]:
        """Each bird at ``t_s``: body centre x, y (pixels), wing span and tip rise (pixels),
        line thickness."""
        w = self.cfg.width_px
        poses = []
        for x0, y0, vx, vy, size, flap_hz, phase in self.birds:
            x = (x0 + vx * t_s) % (1.4 * w) - 0.2 * w
            y = y0 + vy * t_s
            lift = math.sin(2 * math.pi * flap_hz * t_s + phase)  # wing beat
            span = size * (0.6 + 0.4 * abs(lift))
            poses.append((x, y, span, lift * 0.6 * size, max(1, int(round(size / 3)))))
        return poses

    def _insect_positions(self, t_s: float) -> list[tuple[float, float, float]]:
        w, h = self.cfg.width_px, self.cfg.height_px
        return [
            (
                (ix + vel[0] * t_s + 0.05 * w * math.sin(5 * t_s + phase)) % w,
                (iy + vel[1] * t_s + 0.05 * h * math.cos(7 * t_s + phase)) % h,
                radius,
            )
            for ix, iy, vel, radius, phase in self.insects
        ]

    def boxes(self, t_s: float) -> dict[str, np.ndarray]:
        """(N, 4) xyxy pixel boxes of the birds and of the insects at ``t_s`` that lie in the
        frame (the insects' out to 1.5 blur radii): truth for classifier training crops."""
        w, h = self.cfg.width_px, self.cfg.height_px
        birds = [
            (x - span, min(y, y - rise) - t / 2, x + span, max(y, y - rise) + t / 2)
            for x, y, span, rise, t in self._bird_poses(t_s)
        ]
        insects = [
            (x - 1.5 * r, y - 1.5 * r, x + 1.5 * r, y + 1.5 * r)
            for x, y, r in self._insect_positions(t_s)
        ]
        out = {}
        for name, found in (("bird", birds), ("insect", insects)):
            b = np.array(found, np.float64).reshape(-1, 4)
            inside = (b[:, 0] >= 0) & (b[:, 1] >= 0) & (b[:, 2] <= w) & (b[:, 3] <= h)
            out[name] = b[inside]
        return out

    def apply(self, image: np.ndarray, t_s: float) -> np.ndarray:
        cfg = self.cfg
        w, h = cfg.width_px, cfg.height_px
        for x, y, span, rise, thickness in self._bird_poses(t_s):
            for side in (-1, 1):
                tip = (int(round((x + side * span) * 16)), int(round((y - rise) * 16)))
                cv2.line(
                    image,
                    (int(round(x * 16)), int(round(y * 16))),
                    tip,
                    (45.0, 42.0, 40.0),
                    thickness,
                    cv2.LINE_AA,
                    shift=4,
                )
        for x, y, radius in self._insect_positions(t_s):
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
                g[max(r0 - bh, 0) : r0 + 1, x : x + bw, :3] = np.array(
                    [shade, shade * 0.97, shade * 0.93], np.float32
                )
                g[max(r0 - bh, 0) : r0 + 1, x : x + bw, 3] = 1.0
            x += bw + int(rng.uniform(0.0, 0.04) * self.fx)
        for _ in range(int(w / self.fx * 25)):  # trees: dark ellipses on the horizon
            cx = int(rng.uniform(0, w))
            rx = int(math.radians(rng.uniform(0.4, 1.5)) * self.fx)
            ry = int(rx * rng.uniform(1.0, 1.8))
            colour = tuple(
                float(c) for c in np.array([40, 70, 35], np.float32) * rng.uniform(0.7, 1.2)
            ) + (1.0,)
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
        m = np.array(
            [[c, -s, col - c * self.cx + s * self.cy], [s, c, row - s * self.cx - c * self.cy]],
            np.float32,
        )
        size = (cfg.width_px, cfg.height_px)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        sky = cv2.warpAffine(self.sky, m, size, flags=flags, borderMode=cv2.BORDER_REPLICATE)
        mc = m.copy()
        mc[0, 2] += cfg.cloud_drift_px_s * t_s  # clouds drift against the sky
        alpha = cv2.warpAffine(
            self.cloud_alpha, mc, size, flags=flags, borderMode=cv2.BORDER_REFLECT
        )
        cloud = np.array([235, 238, 242], np.float32)
        image = sky + (cloud - sky) * alpha[..., None]
        if cfg.horizon:
            fg = cv2.warpAffine(
                self.ground_rgba, m, size, flags=flags, borderMode=cv2.BORDER_REPLICATE
            )
            a = fg[..., 3:4]
            image = image * (1 - a) + fg[..., :3] * a
        return image
