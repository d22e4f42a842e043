"""Does the camera hold still? The labeller assumes it does.

The paper labels static-view segments only (Sec. III-A): acquisition cuts them out of
each video, and the motion expert's background and the camera-frame trajectory both
assume a camera that does not turn. ``skytrace label`` on a clip of one's own may not
have come through acquisition, so it measures what acquisition measures, the global
image shift between frames 0.5 s apart (phase correlation at 320 px width), and says
when the camera turned: the trajectory is then in a turning camera's frame.

:func:`image_shift` measures the view's move between two nearby frames precisely enough
to undo it, which the motion expert's background and the crop classifier's earlier frames
do, so that boxes and categories hold up when the camera jerks.
"""

from __future__ import annotations

import functools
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


@dataclass(frozen=True, kw_only=True)
class ImageShiftConfig:
    """How :func:`image_shift` measures the camera's turn between two nearby frames."""

    analysis_width_px: int = 160  # the frames are compared at this width
    min_texture: float = StaticViewConfig.min_texture
    min_response: float = StaticViewConfig.min_response
    # A shift below this (pixels at the analysis width) is taken as none: a still camera's
    # frames measure 0.00-0.03 px apart at 320 px (halmstad-train), a jerk several pixels.
    min_shift_px: float = 0.25
    # The shift must explain at least this share of what changed between the frames (mean
    # absolute change before and after aligning): a still view whose only change is a moving
    # object, or noise on a blank sky, gains nothing from a shift and keeps none.
    min_explained: float = 0.2
    # ... over the frame and in at least ``min_tiles`` cells of a ``tiles`` x ``tiles``
    # grid: a turn of the camera moves all its texture, while an object alone on an empty
    # sky, not masked (the clip's first frames, before any box), explains the change only
    # where it is. On an empty sky the two look the same, and not aligning is then safe:
    # there is no texture for a jerk to light up. (A 120 x 90 px drone at 640 x 360 spans
    # at most 6 of the 64 cells.)
    tiles: int = 8
    min_tiles: int = 12
    mask_margin: float = 1.0  # masked objects' boxes grown by this times their size, each side


def image_shift(
    a: np.ndarray,
    b: np.ndarray,
    cfg: ImageShiftConfig,
    masks_xyxy: np.ndarray | None = None,
) -> tuple[float, float]:
    """How far the view moved from float32 grey frame ``a`` to ``b`` (same size), in their
    pixels: content at (x, y) in ``a`` is at (x + dx, y + dy) in ``b``. (0, 0) where the
    camera held still or nothing says otherwise (no texture, no coherent shift, a shift
    that does not explain the change).

    ``masks_xyxy`` (N, 4), in the same pixels: objects that move on their own (the fused
    and candidate boxes), filled with the frame's median in both frames, so that a drone on
    a blank sky is not taken for the sky moving.
    """
    import cv2

    # Frames that differ less than a move of min_shift_px would make their texture differ
    # have not moved: a still camera's frames (0.03-0.3 of it, median, on halmstad-train and
    # the renders) end here, at a tenth of the cost; moves that are kept make 2.4 or more.
    gx = cv2.Sobel(a, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(a, cv2.CV_32F, 0, 1, ksize=3)
    moved_by_min = cfg.min_shift_px * float(np.mean(np.abs(gx) + np.abs(gy))) / 16
    if float(np.mean(np.abs(b - a))) < moved_by_min:
        return 0.0, 0.0
    a, b = _filled(a, masks_xyxy, cfg.mask_margin), _filled(b, masks_xyxy, cfg.mask_margin)
    texture = float(np.sqrt(np.mean(cv2.Laplacian(b, cv2.CV_32F) ** 2)))
    if texture < cfg.min_texture:
        return 0.0, 0.0
    window = _hanning(a.shape[0], a.shape[1])
    # Less the mean: the window times a bright sky is the same blob in both frames, and on
    # smooth texture its peak at no shift outweighs the real one (a 5 px jump read as 0).
    (dx, dy), response = cv2.phaseCorrelate(a - a.mean(), b - b.mean(), window)
    if response < cfg.min_response or math.hypot(dx, dy) < cfg.min_shift_px / 2:
        return 0.0, 0.0  # a still camera's frames end here, before the costlier steps
    # Phase correlation finds the jump; its sub-pixel peak is off by up to half a pixel on
    # smooth texture. Least squares on the gradients (Lucas-Kanade) from there is exact.
    refined = _refined_shift(a, b, (dx, dy))
    if refined is None or math.hypot(*refined) < cfg.min_shift_px:
        return 0.0, 0.0
    dx, dy = refined
    inner = _inside_shift(a.shape, dx, dy)
    if inner is None:
        return 0.0, 0.0
    before = _tile_means(np.abs(a[inner] - b[inner]), cfg.tiles)
    after = _tile_means(np.abs(_moved(a, dx, dy)[inner] - b[inner]), cfg.tiles)
    explains = after <= (1.0 - cfg.min_explained) * before
    if after.sum() > (1.0 - cfg.min_explained) * before.sum() or explains.sum() < cfg.min_tiles:
        return 0.0, 0.0
    return float(dx), float(dy)


def view_move(
    then: np.ndarray,
    now: np.ndarray,
    frame_width_px: int,
    cfg: ImageShiftConfig,
    masks_xyxy: np.ndarray | None = None,
) -> np.ndarray:
    """(2,) :func:`image_shift` between two :func:`analysis_grey` frames, in pixels of the
    frames they were made from (``frame_width_px`` wide); ``masks_xyxy`` in those pixels."""
    scale = now.shape[1] / frame_width_px
    masks = None if masks_xyxy is None else np.asarray(masks_xyxy) * scale
    return np.array(image_shift(then, now, cfg, masks)) / scale


def _tile_means(image: np.ndarray, tiles: int) -> np.ndarray:
    """(tiles * tiles,) mean of ``image`` over each cell of a tiles x tiles grid."""
    h, w = image.shape
    ys = np.linspace(0, h, tiles + 1).astype(int)
    xs = np.linspace(0, w, tiles + 1).astype(int)
    sums = np.add.reduceat(np.add.reduceat(image, ys[:-1], axis=0), xs[:-1], axis=1)
    return (sums / np.outer(np.diff(ys), np.diff(xs))).ravel()


@functools.lru_cache(maxsize=8)
def _hanning(h: int, w: int) -> np.ndarray:
    import cv2

    window: np.ndarray = cv2.createHanningWindow((w, h), cv2.CV_32F)
    window.flags.writeable = False  # shared between calls
    return window


def _moved(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """``image`` with its content moved by (dx, dy) pixels (edges replicated)."""
    import cv2

    m = np.array([[1, 0, dx], [0, 1, dy]], np.float32)
    size = (image.shape[1], image.shape[0])
    return cv2.warpAffine(image, m, size, borderMode=cv2.BORDER_REPLICATE)


def _inside_shift(shape: tuple[int, ...], dx: float, dy: float) -> tuple[slice, slice] | None:
    """The part of a frame that a move by (dx, dy) does not fill from its replicated edge."""
    my, mx = int(math.ceil(abs(dy))) + 2, int(math.ceil(abs(dx))) + 2
    if 4 * my >= shape[0] or 4 * mx >= shape[1]:
        return None  # a move over a quarter of the frame: not a jerk of the view
    return slice(my, -my), slice(mx, -mx)


def _refined_shift(
    a: np.ndarray, b: np.ndarray, start: tuple[float, float], steps: int = 4
) -> tuple[float, float] | None:
    """The (dx, dy) near ``start`` that best moves ``a`` onto ``b`` (Gauss-Newton on the
    image gradients); None where it runs off more than 1.5 px or the texture has no
    gradient in some direction (a blank sky, parallel stripes)."""
    import cv2

    d = np.array(start, np.float64)
    for _ in range(steps):
        inner = _inside_shift(a.shape, *d)
        if inner is None:
            return None
        moved = _moved(a, *d)
        gx = cv2.Sobel(moved, cv2.CV_32F, 1, 0, ksize=3)[inner] / 8
        gy = cv2.Sobel(moved, cv2.CV_32F, 0, 1, ksize=3)[inner] / 8
        err = (b - moved)[inner]
        h = np.array([[np.sum(gx * gx), np.sum(gx * gy)], [np.sum(gx * gy), np.sum(gy * gy)]])
        if np.linalg.eigvalsh(h)[0] <= 1e-3 * gx.size:
            return None
        # b - a(x - d) ~ -grad . delta, so the step is -H^-1 (sum grad * err).
        step = -np.linalg.solve(h, [np.sum(gx * err), np.sum(gy * err)])
        d += step
        if np.hypot(*(d - start)) > 1.5:
            return None
        if np.hypot(*step) < 0.01:
            break
    return float(d[0]), float(d[1])


def _filled(image: np.ndarray, masks_xyxy: np.ndarray | None, margin: float) -> np.ndarray:
    """A copy of ``image`` with each box (grown by ``margin`` times its size) set to the
    image's median; ``image`` itself where there are none."""
    if masks_xyxy is None or len(masks_xyxy) == 0:
        return image
    out = image.copy()
    fill = float(np.median(image[::8, ::8]))
    h, w = image.shape[:2]
    boxes = np.asarray(masks_xyxy, np.float64).reshape(-1, 4)
    grow = np.stack([boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]], axis=1) * margin + 1
    lo = np.floor(boxes[:, :2] - grow).astype(int).clip(0, [w, h])
    hi = np.ceil(boxes[:, 2:] + grow).astype(int).clip(0, [w, h])
    for (x0, y0), (x1, y1) in zip(lo, hi, strict=True):  # a few boxes a frame
        out[y0:y1, x0:x1] = fill
    return out


def analysis_grey(gray: np.ndarray, width_px: int) -> np.ndarray:
    """(h, ``width_px``) float32 copy of a grey frame for :func:`image_shift`: every other
    pixel taken while the frame is at least 4 times too wide, then area-averaged. A
    sixteenth of :func:`small_grey`'s time on a 720p frame (0.035 against 0.48 ms), which
    matters at every frame; the averaging left is still 4 x 4 pixels at 720p."""
    import cv2

    while gray.shape[1] >= 4 * width_px:
        gray = gray[::2, ::2]
    h, w = gray.shape[:2]
    size = (width_px, max(int(round(h * width_px / w)), 8))
    return cv2.resize(gray, size, interpolation=cv2.INTER_AREA).astype(np.float32)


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
