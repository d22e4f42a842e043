"""Pinhole camera model, its Jacobian, and where intrinsics come from.

Camera frame: metres, x right, y down, z forward. Pixels: u right, v down.
"""

from __future__ import annotations

import json
import logging
import math
import re
from pathlib import Path

import numpy as np

from skytrace.types import Intrinsics, SkytraceError

log = logging.getLogger(__name__)

#: Default horizontal field of view when nothing better is known, degrees.
#: A phone's main camera in 16:9 video mode is about 26 mm equivalent, i.e.
#: 2·atan(18/26) ≈ 69°; consumer camcorders and drone-spotting rigs zoom in
#: further. 65° sits between and keeps the depth bias of a wrong guess within
#: about ±20 % over the 50–80° range seen in practice.
DEFAULT_HFOV_DEG = 65.0

#: Container tag under which skytrace (and users) can store intrinsics.
METADATA_KEY = "skytrace_intrinsics"


def normalized(points_cam_m: np.ndarray) -> np.ndarray:
    """(..., 2) normalised image coordinates (X/Z, Y/Z) of camera-frame points (metres)."""
    p = np.asarray(points_cam_m, dtype=np.float64)
    return np.stack([p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]], axis=-1)


def image_offsets(
    points_cam_m: np.ndarray, k: Intrinsics, min_depth_m: float | None = None
) -> np.ndarray:
    """(..., 2) pixel offsets (f_x·X/Z, f_y·Y/Z) of camera-frame points from the principal point.

    With ``min_depth_m``, depths are clamped to it first (a point behind the camera
    then projects far out instead of flipping sign).
    """
    p = np.asarray(points_cam_m, dtype=np.float64)
    z = p[..., 2] if min_depth_m is None else np.maximum(p[..., 2], min_depth_m)
    return np.stack([k.fx * p[..., 0] / z, k.fy * p[..., 1] / z], axis=-1)


def project(points_cam_m: np.ndarray, k: Intrinsics) -> np.ndarray:
    """Project (..., 3) camera-frame points (metres) to (..., 2) pixels."""
    return image_offsets(points_cam_m, k) + np.array([k.cx, k.cy])


def pixel_rays(uv_px: np.ndarray, k: Intrinsics) -> np.ndarray:
    """(..., 3) rays ((u - c_x)/f_x, (v - c_y)/f_y, 1) through pixels: points at depth z are ray·z."""
    uv = np.asarray(uv_px, dtype=np.float64)
    ones = np.ones(uv.shape[:-1])
    return np.stack([(uv[..., 0] - k.cx) / k.fx, (uv[..., 1] - k.cy) / k.fy, ones], axis=-1)


def backproject(uv_px: np.ndarray, depth_m: np.ndarray, k: Intrinsics) -> np.ndarray:
    """Camera-frame points (N, 3) at ``depth_m`` (z, metres) behind pixels ``uv_px`` (N, 2)."""
    uv = np.asarray(uv_px, dtype=np.float64)
    z = np.asarray(depth_m, dtype=np.float64)
    return np.stack([(uv[..., 0] - k.cx) * z / k.fx, (uv[..., 1] - k.cy) * z / k.fy, z], axis=-1)


def project_jacobian(point_cam_m: np.ndarray, k: Intrinsics) -> np.ndarray:
    """d(u, v)/d(X, Y, Z) at a camera-frame point (3,), (2, 3); at (..., 3) points, (..., 2, 3)."""
    p = np.asarray(point_cam_m, dtype=np.float64)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    j = np.zeros((*p.shape[:-1], 2, 3))
    j[..., 0, 0] = k.fx / z
    j[..., 0, 2] = -k.fx * x / z**2
    j[..., 1, 1] = k.fy / z
    j[..., 1, 2] = -k.fy * y / z**2
    return j


def from_hfov(width_px: int, height_px: int, hfov_deg: float = DEFAULT_HFOV_DEG) -> Intrinsics:
    """Square-pixel intrinsics with the principal point at the image centre."""
    if not 1.0 < hfov_deg < 179.0:
        raise SkytraceError(f"--hfov must be between 1 and 179 degrees, got {hfov_deg}")
    f = width_px / (2.0 * math.tan(math.radians(hfov_deg) / 2.0))
    return Intrinsics(f, f, width_px / 2.0, height_px / 2.0, width_px, height_px, "fov-prior")


#: Pinhole parameters without an image size: (f_x, f_y, c_x, c_y) in pixels.
PinholeSpec = tuple[float, float, float, float]


def parse_pinhole(text: str) -> PinholeSpec:
    """Parse ``fx,fy,cx,cy`` (pixels) as given on the command line."""
    try:
        fx, fy, cx, cy = (float(x) for x in text.split(","))
    except ValueError:
        raise SkytraceError(
            f"--intrinsics must be four numbers 'fx,fy,cx,cy' in pixels, got {text!r}"
        ) from None
    return fx, fy, cx, cy


def parse_intrinsics(text: str, width_px: int, height_px: int) -> Intrinsics:
    """Parse ``fx,fy,cx,cy`` (pixels) for an image of ``width_px`` x ``height_px``."""
    return Intrinsics(*parse_pinhole(text), width_px, height_px, "given")


def rescaled(k: Intrinsics, width_px: int, height_px: int) -> Intrinsics:
    """``k`` for the same camera recording at another resolution (pixels scale with the image)."""
    sx, sy = width_px / k.width_px, height_px / k.height_px
    return Intrinsics(k.fx * sx, k.fy * sy, k.cx * sx, k.cy * sy, width_px, height_px, k.source)


def load_intrinsics_file(path: str | Path, width_px: int, height_px: int) -> Intrinsics:
    """Read intrinsics from JSON: ``{"fx":..,"fy":..,"cx":..,"cy":..}`` or ``{"K": 3x3}``.

    An optional ``width``/``height`` is the image size the values were
    calibrated at; they are rescaled to the video's size.
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SkytraceError(f"intrinsics file {p} does not exist") from None
    except IsADirectoryError:
        raise SkytraceError(f"intrinsics file {p} is a folder") from None
    except UnicodeDecodeError:
        raise SkytraceError(f"intrinsics file {p} is not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise SkytraceError(f"intrinsics file {p} is not valid JSON: {exc}") from None
    except RecursionError:
        raise SkytraceError(f"intrinsics file {p} nests too deeply to be intrinsics") from None
    needs = f"intrinsics file {p} needs an object with fx, fy, cx, cy (pixels) or a 3x3 K"
    if not isinstance(data, dict):
        raise SkytraceError(needs)
    try:
        if "K" in data:
            kmat = np.asarray(data["K"], dtype=float).reshape(3, 3)
            fx, fy, cx, cy = (float(v) for v in (kmat[0, 0], kmat[1, 1], kmat[0, 2], kmat[1, 2]))
        else:
            fx, fy, cx, cy = (float(data[key]) for key in ("fx", "fy", "cx", "cy"))
        calibrated = [
            float(data.get(key, size)) for key, size in (("width", width_px), ("height", height_px))
        ]
    except (KeyError, ValueError, TypeError, OverflowError):
        raise SkytraceError(needs) from None
    if not all(math.isfinite(v) and v > 0 for v in calibrated):
        raise SkytraceError(f"intrinsics file {p}: width and height must be positive pixels")
    sx, sy = width_px / calibrated[0], height_px / calibrated[1]
    return Intrinsics(fx * sx, fy * sy, cx * sx, cy * sy, width_px, height_px, "file")


_FOCAL_35MM_KEYS = (
    "com.apple.quicktime.camera.focal_length.35mm_equivalent",
    "focal_length_35mm",
    "FocalLengthIn35mmFormat",
)


def from_metadata(metadata: dict[str, str], width_px: int, height_px: int) -> Intrinsics | None:
    """Intrinsics from container tags, when a video carries them.

    Understood: ``skytrace_intrinsics=fx,fy,cx,cy`` (possibly inside
    ``comment``), and a 35 mm-equivalent focal length as phones write it
    (converted through the 43.27 mm full-frame diagonal).
    """
    for key in (METADATA_KEY, "comment", "description"):
        value = metadata.get(key, "")
        m = re.search(METADATA_KEY + r"\s*=\s*([-0-9.e+]+(?:\s*,\s*[-0-9.e+]+){3})", value)
        if m:
            k = parse_intrinsics(m.group(1), width_px, height_px)
            return Intrinsics(k.fx, k.fy, k.cx, k.cy, width_px, height_px, "metadata")
        if key == METADATA_KEY and value:
            k = parse_intrinsics(value, width_px, height_px)
            return Intrinsics(k.fx, k.fy, k.cx, k.cy, width_px, height_px, "metadata")
    for key in _FOCAL_35MM_KEYS:
        if key in metadata:
            try:
                f35 = float(str(metadata[key]).split()[0])
            except ValueError:
                continue
            f = f35 * math.hypot(width_px, height_px) / 43.27
            return Intrinsics(f, f, width_px / 2, height_px / 2, width_px, height_px, "metadata")
    return None


def intrinsics_to_metadata(k: Intrinsics) -> dict[str, str]:
    return {"comment": f"{METADATA_KEY}={k.fx:.4f},{k.fy:.4f},{k.cx:.4f},{k.cy:.4f}"}


def resolve_intrinsics(
    *,
    width_px: int,
    height_px: int,
    metadata: dict[str, str],
    given: Intrinsics | PinholeSpec | None = None,
    file: str | Path | None = None,
    hfov_deg: float | None = None,
) -> Intrinsics:
    """Pick intrinsics in order: given, file, video metadata, FOV prior.

    ``given`` is an :class:`Intrinsics` (rescaled when calibrated at another image size)
    or ``(fx, fy, cx, cy)`` in pixels of this video.
    """
    if isinstance(given, Intrinsics):
        k = rescaled(given, width_px, height_px)
        return Intrinsics(k.fx, k.fy, k.cx, k.cy, width_px, height_px, "given")
    if given is not None:
        return Intrinsics(*given, width_px, height_px, "given")
    if file:
        return load_intrinsics_file(file, width_px, height_px)
    if hfov_deg is None:
        from_meta = from_metadata(metadata, width_px, height_px)
        if from_meta is not None:
            return from_meta
    hfov = DEFAULT_HFOV_DEG if hfov_deg is None else hfov_deg
    log.info("no intrinsics given; using a %.1f° horizontal field-of-view prior", hfov)
    return from_hfov(width_px, height_px, hfov)
