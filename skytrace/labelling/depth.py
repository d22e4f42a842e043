"""The monocular depth cue of the paper (Sec. III-B): ẑ = f · H_real / h, in metres.

``H_real`` is the drone type's apparent size from the catalog (:mod:`skytrace.labelling.drones`),
``h`` the box side in pixels and ``f`` the focal length along that side (f_y for heights,
f_x for widths). The EKF uses the cue to initialise and to gate; the unfiltered baseline
is the cue itself.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from skytrace.geometry import boxes
from skytrace.labelling import drones
from skytrace.types import Intrinsics, Track2D

SizeSide = Literal["width", "height"]

#: A box this close to the frame's edge (pixels) may be cut by it. The experts' boxes of
#: one object end a pixel or two apart there, and fusion averages them: a rendered drone
#: cut by the bottom edge of a 720 px frame was boxed to 716-719.
EDGE_MARGIN_PX = 3.0


def size_prior_m(drone_slug: drones.DroneSpec, side: SizeSide = "height") -> float:
    """The physical size H_real (``height``) or W_real (``width``) of a type as boxes see it."""
    w, h = drones.apparent_size_m(drone_slug)
    return w if side == "width" else h


def depth_from_size(size_px: np.ndarray, focal_px: float, size_m: float) -> np.ndarray:
    """Depth (camera z, metres) of an object ``size_m`` across imaged ``size_px`` across; NaN at 0."""
    s = np.asarray(size_px, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(s > 0, focal_px * size_m / s, np.nan)


def raw_depth(
    track: Track2D, k: Intrinsics, drone_slug: drones.DroneSpec, side: SizeSide = "height"
) -> np.ndarray:
    """(T,) the unfiltered per-frame cue ẑ = f·H_real/h (or f_x·W_real/w); NaN where no box
    and where the box reaches the frame's edge.

    A drone leaving the view keeps its centre in the box while the box shrinks to the part
    still inside: a rendered M300 at 6 m, boxed 16 of its 120 px, read as 57 m. The
    refinement starts and updates only where this cue exists, so those boxes are not
    measurements of size or position there either."""
    wh = boxes.sizes(track.xyxy_px)
    size_px, focal = (wh[:, 0], k.fx) if side == "width" else (wh[:, 1], k.fy)
    z = depth_from_size(size_px, focal, size_prior_m(drone_slug, side))
    whole = ~boxes.cut_by_frame(track.xyxy_px, k.width_px, k.height_px, EDGE_MARGIN_PX)
    return np.where(track.measured & whole, z, np.nan)
