"""The drone catalog: drone types and their physical sizes.

Dimensions are the makers' spec-sheet values (unfolded, propellers excluded
unless noted), in metres. ``diagonal_m`` is the motor-to-motor wheelbase and
``prop_m`` the propeller diameter. Where a maker publishes no number the entry
says ``approximate`` in its source.

Body frame of a drone: metres, x forward (nose), y right, z down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import numpy as np

from skytrace.types import ClipLabel, SkytraceError


@dataclass(frozen=True)
class DroneType:
    slug: str
    name: str
    length_m: float  # along the nose, arms unfolded
    width_m: float
    height_m: float  # including landing gear where the type has it
    diagonal_m: float  # motor-to-motor wheelbase
    prop_m: float  # propeller diameter
    landing_gear: bool
    source: str

    @property
    def motor_xy_m(self) -> np.ndarray:
        """(4, 2) motor positions in the body frame, X configuration matched to L:W."""
        angle = math.atan2(self.width_m, self.length_m)
        r = self.diagonal_m / 2.0
        x, y = r * math.cos(angle), r * math.sin(angle)
        return np.array([[x, y], [x, -y], [-x, -y], [-x, y]])

    @property
    def span_m(self) -> float:
        """Largest horizontal extent with spinning rotors: wheelbase plus one propeller."""
        return self.diagonal_m + self.prop_m


_CATALOG: tuple[DroneType, ...] = (
    DroneType(
        "dji-mavic-2",
        "DJI Mavic 2 Pro/Zoom",
        0.322,
        0.242,
        0.084,
        0.354,
        0.221,
        False,
        "DJI Mavic 2 specs (dji.com/mavic-2/info): 322x242x84 mm unfolded, diagonal 354 mm, 8743F props",
    ),
    DroneType(
        "dji-mavic-3",
        "DJI Mavic 3",
        0.3475,
        0.283,
        0.1077,
        0.3801,
        0.239,
        False,
        "DJI Mavic 3 specs (dji.com/mavic-3/specs): 347.5x283x107.7 mm unfolded, diagonal 380.1 mm, 9453F props",
    ),
    DroneType(
        "dji-phantom-4",
        "DJI Phantom 4 / 4 Pro",
        0.2895,
        0.2895,
        0.196,
        0.350,
        0.239,
        True,
        "DJI Phantom 4 Pro specs (dji.com/phantom-4-pro/info): diagonal 350 mm, 9450S props; 289.5x289.5x196 mm",
    ),
    DroneType(
        "dji-avata",
        "DJI Avata",
        0.180,
        0.180,
        0.080,
        0.120,
        0.074,
        False,
        "DJI Avata specs (dji.com/avata/specs): 180x180x80 mm, diagonal 120 mm, 2.9-inch ducted props",
    ),
    DroneType(
        "dji-m300",
        "DJI Matrice 300 RTK",
        0.810,
        0.670,
        0.430,
        0.895,
        0.533,
        True,
        "DJI Matrice 300 RTK specs (dji.com/matrice-300/specs): 810x670x430 mm unfolded, diagonal 895 mm, 2110 props",
    ),
    DroneType(
        "dji-mini-2",
        "DJI Mini 2 / Mini SE",
        0.159,
        0.203,
        0.056,
        0.213,
        0.120,
        False,
        "DJI Mini 2 specs (dji.com/mini-2/specs): 159x203x56 mm unfolded, diagonal 213 mm",
    ),
    DroneType(
        "dji-mini-4-pro",
        "DJI Mini 4 Pro",
        0.2485,
        0.2935,
        0.0905,
        0.247,
        0.152,
        False,
        "DJI Mini 4 Pro specs (dji.com/mini-4-pro/specs): 298x373x101 mm with props; approximate body and diagonal",
    ),
    DroneType(
        "dji-air-2s",
        "DJI Air 2S",
        0.183,
        0.253,
        0.077,
        0.302,
        0.183,
        False,
        "DJI Air 2S specs (dji.com/air-2s/specs): 183x253x77 mm unfolded, diagonal 302 mm, 7238F props",
    ),
    DroneType(
        "dji-air-3",
        "DJI Air 3",
        0.2589,
        0.3262,
        0.1058,
        0.3445,
        0.221,
        False,
        "DJI Air 3 specs (dji.com/air-3/specs): 258.8x326x105.8 mm unfolded; approximate diagonal",
    ),
    DroneType(
        "dji-inspire-2",
        "DJI Inspire 2",
        0.427,
        0.317,
        0.425,
        0.605,
        0.381,
        True,
        "DJI Inspire 2 specs (dji.com/inspire-2/info): 427x317x425 mm, diagonal 605 mm, 1550T props",
    ),
    DroneType(
        "dji-matrice-30",
        "DJI Matrice 30",
        0.470,
        0.585,
        0.215,
        0.668,
        0.432,
        True,
        "DJI Matrice 30 specs (enterprise.dji.com/matrice-30/specs): 470x585x215 mm unfolded, diagonal 668 mm",
    ),
    DroneType(
        "dji-fpv",
        "DJI FPV",
        0.255,
        0.312,
        0.127,
        0.245,
        0.135,
        False,
        "DJI FPV specs (dji.com/dji-fpv/specs): 255x312x127 mm with props, diagonal 245 mm, 5328S props",
    ),
    DroneType(
        "fpv-5inch",
        "5-inch FPV freestyle quad (generic)",
        0.156,
        0.156,
        0.045,
        0.220,
        0.127,
        False,
        "approximate: typical 220 mm wheelbase freestyle frame with 5-inch props",
    ),
    DroneType(
        "dji-f450",
        "DJI Flame Wheel F450",
        0.318,
        0.318,
        0.090,
        0.450,
        0.254,
        False,
        "DJI Flame Wheel F450 user manual: 450 mm diagonal wheelbase, 10-inch props; approximate height",
    ),
    DroneType(
        "hubsan-h107d",
        "Hubsan X4 H107D+",
        0.095,
        0.095,
        0.045,
        0.110,
        0.055,
        False,
        "approximate: Hubsan X4 H107D+ product page, palm-sized quad",
    ),
    DroneType(
        "generic",
        "Unknown multirotor (generic prior)",
        0.300,
        0.300,
        0.110,
        0.350,
        0.230,
        False,
        "approximate: median of the consumer DJI types in this catalog",
    ),
)

#: The five drone types of the MMAUD benchmark.
MMAUD_TYPES = ("dji-mavic-2", "dji-mavic-3", "dji-phantom-4", "dji-avata", "dji-m300")

#: Viewing elevation assumed when a single apparent height must stand for a type
#: (the paper's H_real), degrees above the horizon.
NOMINAL_ELEVATION_DEG = 20.0


def catalog() -> tuple[DroneType, ...]:
    return _CATALOG


def named_types() -> tuple[str, ...]:
    """Slugs of every type a classifier can name: the catalog without ``generic``."""
    return tuple(d.slug for d in _CATALOG if d.slug != "generic")


@cache
def generic_scale_spread() -> float:
    """The RMS over the catalog's named types of log(their apparent size / the generic
    prior's), sizes the geometric mean of apparent width and height: how far off a clip's
    depth scale is, on the order of, when its drone's type is unknown and the generic prior
    stands for it (0.58 for this catalog, from a Hubsan H107D at 0.3x to an M300 at 3x)."""
    gw, gh = apparent_size_m("generic")
    logs = [
        0.5 * math.log(w * h / (gw * gh))
        for w, h in (apparent_size_m(slug) for slug in named_types())
    ]
    return math.sqrt(sum(v * v for v in logs) / len(logs))


#: What a drone type is given as: a catalog slug, or a type built here (g_size, see
#: :func:`scaled_type`).
DroneSpec = str | DroneType

#: Tip-to-tip widths accepted from a model asked for a type's size (the paper's g_size):
#: from a 5 cm micro-quad to a 3 m agricultural multirotor.
PLAUSIBLE_WIDTH_M = (0.05, 3.0)


def scaled_type(name: str, width_m: float) -> DroneType:
    """A type the catalog lacks, known by its tip-to-tip width only: the generic multirotor
    scaled to that width (every length scales by one factor), for a size prior."""
    lo, hi = PLAUSIBLE_WIDTH_M
    if not lo <= width_m <= hi:
        raise SkytraceError(f"{name}: a width of {width_m:g} m is not a multirotor's ({lo}-{hi} m)")
    g = get("generic")
    s = width_m / g.width_m
    return DroneType(
        slug=f"sized:{name}",
        name=name,
        length_m=g.length_m * s,
        width_m=width_m,
        height_m=g.height_m * s,
        diagonal_m=g.diagonal_m * s,
        prop_m=g.prop_m * s,
        landing_gear=g.landing_gear,
        source=f"generic proportions scaled to a {width_m:g} m width from a model's answer (g_size)",
    )


def prior_type(label: ClipLabel) -> DroneType:
    """The type whose size prior a clip's depth cue uses: the catalog's, or one the
    classifier sized (g_size)."""
    return scaled_type(*label.sized_type) if label.sized_type else get(label.drone_class)


def get(slug: DroneSpec) -> DroneType:
    if isinstance(slug, DroneType):
        return slug
    for d in _CATALOG:
        if d.slug == slug:
            return d
    raise SkytraceError(
        f"unknown drone class {slug!r}; run 'skytrace drones' to list them "
        f"(known: {', '.join(d.slug for d in _CATALOG)})"
    )


#: Points on each rotor disc's rim, in the silhouette and in the renderer's mesh alike.
ROTOR_RIM_POINTS = 16


@cache
def silhouette_points(slug: DroneSpec, n_rim: int = ROTOR_RIM_POINTS) -> np.ndarray:
    """(N, 3) points in the body frame whose projection bounds the drone's image.

    Rotor-disc rims (spinning propellers read as discs), the body box and,
    where present, the landing-gear feet. The renderer draws the same parts,
    so a box predicted from these points is the box a camera would see.
    """
    d = get(slug)
    theta = np.linspace(0.0, 2 * np.pi, n_rim, endpoint=False)
    rim = np.stack([np.cos(theta), np.sin(theta)], axis=1) * d.prop_m / 2
    gear = 0.45 * d.height_m if d.landing_gear else 0.0
    body_h = d.height_m - gear
    rotor_z = -body_h / 2
    pts = [np.column_stack([m + rim, np.full(n_rim, rotor_z)]) for m in d.motor_xy_m]
    bl, bw = body_dims(d)
    corners = np.array(
        [
            [sx * bl / 2, sy * bw / 2, sz * body_h / 2]
            for sx in (-1, 1)
            for sy in (-1, 1)
            for sz in (-1, 1)
        ]
    )
    pts.append(corners)
    if d.landing_gear:
        feet = np.array(
            [
                [sx * bl / 2, sy * d.width_m * 0.35, body_h / 2 + gear]
                for sx in (-1, 1)
                for sy in (-1, 1)
            ]
        )
        pts.append(feet)
    return np.concatenate(pts)


def body_dims(d: DroneType) -> tuple[float, float]:
    """Length and width (m) of the central body box."""
    return 0.55 * d.length_m, 0.38 * d.width_m


def yaw_rotation(yaw_rad: float) -> np.ndarray:
    """Rotation about the body z (down) axis."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pitch_down(tilt_rad: float) -> np.ndarray:
    """Rotation of FRD body points that pitches the nose down by ``tilt_rad`` about the
    body's right axis: forward (1, 0, 0) goes to (cos, 0, sin), towards down (+z)."""
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def apparent_size_m(
    slug: DroneSpec, elevation_deg: float = NOMINAL_ELEVATION_DEG
) -> tuple[float, float]:
    """Mean apparent (width, height) in metres of a type seen at ``elevation_deg``, over all headings.

    This is the single size prior H_real (and W_real) that the paper's
    observation model needs: an orthographic view from a camera looking up
    at the given elevation, averaged over yaw.
    """
    pts = silhouette_points(slug)
    e = math.radians(elevation_deg)
    widths, heights = [], []
    for yaw in np.linspace(0, np.pi, 36, endpoint=False):
        p = pts @ yaw_rotation(yaw).T
        # View ray along body x tilted up by e; image right = body y, image up from x/z.
        horiz = p[:, 1]
        vert = p[:, 2] * math.cos(e) + p[:, 0] * math.sin(e)
        widths.append(np.ptp(horiz))
        heights.append(np.ptp(vert))
    return float(np.mean(widths)), float(np.mean(heights))
