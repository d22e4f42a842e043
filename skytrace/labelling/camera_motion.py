"""Does the camera hold still? The labeller assumes it does.

The paper labels static-view segments only (Sec. III-A): acquisition cuts them out of
each video, and the motion expert's background and the camera-frame trajectory both
assume a camera that does not turn. ``skytrace label`` on a clip of one's own may not
have come through acquisition, so it measures what acquisition measures, the global
image shift between frames 0.5 s apart (phase correlation at 320 px width), and says
when the camera turned: the trajectory is then in a turning camera's frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from skytrace.types import CameraMotion, Frame, FusedBox


@dataclass(frozen=True, kw_only=True)
class StaticViewConfig:
    """Thresholds of the static-view test (the offline scorer's, see its config)."""

    analysis_width_px: int = 320  # the frames are compared at this width
    static_below_deg_s: float = 1.0  # camera rotation at which p(static) = 0.5
    static_scale_deg_s: float = 0.25
    residual_grey: float = 6.0  # mean change left after aligning at which p(static) = 0.5
    min_texture: float = 1.5  # Laplacian RMS (grey levels) below which motion cannot be measured
    min_response: float = 0.3  # phase-correlation peak below which a shift is not trusted


def camera_motion(
    a: np.ndarray, b: np.ndarray, dt_s: float, fx_px: float, cfg: StaticViewConfig
) -> tuple[float, float] | None:
    """(p_static, angular speed in °/s) from two float32 grey frames ``dt_s`` seconds apart,
    ``fx_px`` the focal length at their size; None when there is no texture to measure."""
    import cv2
    from scipy.special import expit

    texture = float(np.sqrt(np.mean(cv2.Laplacian(b, cv2.CV_32F) ** 2)))
    if texture < cfg.min_texture or dt_s <= 0:
        return None
    window = cv2.createHanningWindow((a.shape[1], a.shape[0]), cv2.CV_32F)
    # Copies: OpenCV 4.x (4.12-4.14 measured) multiplies the inputs by the window in place,
    # and the sampler compares each frame twice (with the one before and the one after):
    # windowed twice, a still view's frames no longer matched (p_static 0 on every pair).
    (dx, dy), response = cv2.phaseCorrelate(a.copy(), b.copy(), window)
    if response < cfg.min_response:
        # No coherent shift (a spurious peak): judge by what changed between the unshifted frames.
        dx = dy = 0.0
    speed = math.degrees(math.hypot(dx, dy) / fx_px) / dt_s
    # What a pure shift cannot explain (roll, zoom, parallax) shows up as change left after aligning.
    m = np.array([[1, 0, dx], [0, 1, dy]], np.float32)
    aligned = cv2.warpAffine(a, m, (a.shape[1], a.shape[0]), borderMode=cv2.BORDER_REPLICATE)
    inner = (slice(a.shape[0] // 8, -a.shape[0] // 8), slice(a.shape[1] // 8, -a.shape[1] // 8))
    residual = float(np.mean(np.abs(aligned[inner] - b[inner])))
    p_rotation = (
        expit((cfg.static_below_deg_s - speed) / cfg.static_scale_deg_s)
        if response >= cfg.min_response
        else 1.0
    )
    p_residual = expit((cfg.residual_grey - residual) / (0.25 * cfg.residual_grey))
    return float(min(p_rotation, p_residual)), speed


def small_grey(gray: np.ndarray, width_px: int) -> np.ndarray:
    """(h, ``width_px``) float32 copy of a grey frame, area-averaged: what is compared."""
    import cv2

    h, w = gray.shape[:2]
    size = (width_px, max(int(round(h * width_px / w)), 8))
    return cv2.resize(gray, size, interpolation=cv2.INTER_AREA).astype(np.float32)


class CameraMotionSampler:
    """Compares frames ``1 / sample_hz`` seconds apart while frames stream by (use as an
    ``on_fused`` hook of :func:`skytrace.labelling.track2d.detect_and_fuse`); holds one
    small frame, so memory stays flat however long the clip."""

    def __init__(
        self,
        fx_px: float,
        width_px: int,
        sample_hz: float = 2.0,
        config: StaticViewConfig = StaticViewConfig(),
    ) -> None:
        self.config = config
        self.period_s = 1.0 / sample_hz
        # The focal length at the analysis width, for pixels of shift into degrees.
        self.fx_small = fx_px * config.analysis_width_px / max(width_px, 1)
        self._last: tuple[float, np.ndarray] | None = None
        self._speeds: list[float] = []
        self._static: list[float] = []

    def __call__(self, frame: Frame, box: FusedBox) -> None:
        if self._last is not None and frame.t_s < self._last[0] + self.period_s - 1e-9:
            return
        from skytrace.experts.base import as_gray

        small = small_grey(as_gray(frame.image), self.config.analysis_width_px)
        if self._last is not None:
            measured = camera_motion(
                self._last[1], small, frame.t_s - self._last[0], self.fx_small, self.config
            )
            if measured is not None:
                self._static.append(measured[0])
                self._speeds.append(measured[1])
        self._last = (frame.t_s, small)

    def result(self) -> CameraMotion:
        if not self._speeds:
            return CameraMotion(0, float("nan"), float("nan"))
        static = np.asarray(self._static) > 0.5
        return CameraMotion(len(self._speeds), float(np.median(self._speeds)), float(static.mean()))
