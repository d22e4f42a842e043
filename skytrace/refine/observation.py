"""Observation models of the EKF: what a box measures, and its prediction from the 3D state.

Every model predicts the box centre (u, v) through the pinhole projection of
:mod:`skytrace.geometry.camera`; they differ in which box size they observe:

- ``paper``: the paper's z = [u, v, h] with h = H_real·f_y/Z (eq. cross3);
- ``width``: the same with the box width, w = W_real·f_x/Z;
- ``box`` (the default): z = [u, v, log w, log h], both sizes predicted from the drone
  type's 3D silhouette at the state's position and attitude. Sizes are observed as their
  logarithms because their errors are relative and skewed (a box merged with a neighbour
  is far too large, one that misses a part only somewhat too small): averaged in pixels,
  that tail makes the drone look larger on average, so closer than it is.

A model owns its prediction ``h(x)``, its Jacobian, its noise ``R``, what it reads off a
2D track (:meth:`measure`) and which box side its raw depth cue comes from
(``cue_side``), so nothing else branches on the model's name.
"""

from __future__ import annotations

import math
from typing import ClassVar, Protocol

import numpy as np

from skytrace.geometry import boxes
from skytrace.geometry.camera import project, project_jacobian
from skytrace.labelling import drones
from skytrace.labelling.depth import SizeSide, size_prior_m
from skytrace.refine.config import ObservationName, RefineConfig
from skytrace.types import Intrinsics, SkytraceError, Track2D


class MeasurementModel(Protocol):
    """``h(x)`` predicts the observation, ``jacobian(x)`` is dh/dx, ``noise(x)`` its noise
    covariance at state x (pixels²); ``R`` is the paper's fixed one."""

    dim: int
    cue_side: ClassVar[SizeSide]
    scale_sigma: ClassVar[float]  # relative spread of a clip's depth scale it leaves
    given_type_scale_sigma: ClassVar[float]  # ... where the drone's type was given

    def h(self, x: np.ndarray) -> np.ndarray: ...

    def jacobian(self, x: np.ndarray) -> np.ndarray: ...

    @property
    def R(self) -> np.ndarray: ...  # noqa: N802 (the symbol of the paper)

    def noise(self, x: np.ndarray) -> np.ndarray: ...

    def linearize(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``h(x)``, ``jacobian(x)`` and ``noise(x)`` at once (what an EKF update needs)."""
        ...

    def linearize_many(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`linearize` at each of the states ``xs`` (M, 6): (M, dim), (M, dim, 6) and
        (M, dim, dim)."""
        ...

    def measure(self, track: Track2D) -> np.ndarray: ...


class _Pinhole:
    """The shared centre prediction: (u, v) of the state's position, and its Jacobian."""

    cue_side: ClassVar[SizeSide] = "height"

    def __init__(self, k: Intrinsics, config: RefineConfig) -> None:
        self.k = k
        self.config = config

    def _center(self, x: np.ndarray) -> np.ndarray:
        return project(x[:3], self.k)

    def linearize(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``h(x)``, ``jacobian(x)`` and ``noise(x)``; a model that can share work between
        them overrides this."""
        return self.h(x), self.jacobian(x), self.noise(x)  # type: ignore[attr-defined]

    def linearize_many(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`linearize` state by state; a model that can batch them overrides this."""
        parts = [self.linearize(x) for x in np.asarray(xs, dtype=np.float64)]
        dim = int(self.dim)  # type: ignore[attr-defined]
        if not parts:
            return np.zeros((0, dim)), np.zeros((0, dim, 6)), np.zeros((0, dim, dim))
        return tuple(np.stack([p[k] for p in parts]) for k in range(3))  # type: ignore[return-value]

    def _center_jac(self, x: np.ndarray) -> np.ndarray:
        j = np.zeros((2, 6))
        j[:, :3] = project_jacobian(x[:3], self.k)
        return j

    @staticmethod
    def _centers(track: Track2D) -> np.ndarray:
        return track.observed_center_px


class PaperHeightModel(_Pinhole):
    """The paper's z = [u, v, h], h = H_real f_y / Z."""

    dim = 3
    # Spread of a clip's depth scale with a fixed H_real, whatever the heading and view
    # (measured: benchmarks/refine_noise.py); see RefineConfig.size_scale_sigma.
    scale_sigma: ClassVar[float] = 0.30
    # Not measured apart: with the true type the paper's rows cover 0.70 of the errors on
    # the drone at 0.30 (standard suite seed 1), what the voted type's rows need too.
    given_type_scale_sigma: ClassVar[float] = scale_sigma

    def __init__(self, k: Intrinsics, size_m: float, config: RefineConfig) -> None:
        super().__init__(k, config)
        self.size_m = size_m

    @classmethod
    def for_drone(
        cls, k: Intrinsics, drone_slug: drones.DroneSpec, config: RefineConfig
    ) -> PaperHeightModel:
        return cls(k, size_prior_m(drone_slug, cls.cue_side), config)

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

    def noise(self, x: np.ndarray) -> np.ndarray:
        """The paper's fixed R, whatever the state."""
        return self.R

    def measure(self, track: Track2D) -> np.ndarray:
        """(T, 3) [u, v, h] in pixels; NaN rows where the track has no box."""
        return np.column_stack([self._centers(track), boxes.sizes(track.xyxy_px)[:, 1]])


class PaperWidthModel(PaperHeightModel):
    """Like the paper's model but observing box width: z = [u, v, w], w = W_real f_x / Z."""

    cue_side: ClassVar[SizeSide] = "width"

    def h(self, x: np.ndarray) -> np.ndarray:
        return np.append(self._center(x), self.size_m * self.k.fx / x[2])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        j = super().jacobian(x)
        j[2, 2] = -self.size_m * self.k.fx / x[2] ** 2
        return j

    def measure(self, track: Track2D) -> np.ndarray:
        """(T, 3) [u, v, w] in pixels; NaN rows where the track has no box."""
        return np.column_stack([self._centers(track), boxes.sizes(track.xyxy_px)[:, 0]])


#: The smallest box side (pixels) the box model predicts, offsets included: a drone an
#: expert boxes covers at least about a pixel.
MIN_BOX_PX = 0.5


#: States linearised together: the heading averages of a block take 7 (13 where sizes
#: inform the velocity) x 12 x 24 points a state, 4-7 MB at this size.
_BLOCK = 128

#: Which of linearize's 7 positions (x + step 0..2, x - step 0..2, x) each of its 13 states
#: (x + step 0..5, x - step 0..5, x) sits at: a velocity step keeps x's position.
_POSITION_OF_STEP = np.array([0, 1, 2, 6, 6, 6, 3, 4, 5, 6, 6, 6, 6])


class BoxShapeModel(_Pinhole):
    """z = [u, v, log w, log h] (pixels) with w and h predicted from the drone's 3D shape.

    The catalog type's silhouette points are placed at the state's position, its rotor
    plane leant into the horizontal velocity by ``tilt_per_mps_deg`` per m/s of that speed
    (up to ``max_tilt_deg``), and projected through the full perspective model; the box of
    the projected points is the prediction. The world vertical in the camera frame comes
    from ``camera_pitch_deg`` (0: level camera). With ``heading="unknown"`` (the default)
    the box is the mean over 12 headings of the leant airframe about its thrust axis (a
    half turn suffices: every catalog silhouette is symmetric under a half turn about its
    vertical axis). With ``"travel"`` the nose points along the velocity, and below
    ``hover_speed_mps`` the box is blended smoothly into the mean over headings of the
    level airframe. What the experts add or miss at the hull's edges
    (``box_offset_w_px``, ``box_offset_h_px``) is added to its sides. Its raw depth cue is
    the paper's (box height).
    """

    dim = 4
    # The silhouette follows heading and view, so a clip's scale is known better than with a
    # fixed H. Where the type is voted (or the generic prior), 0.17: the classifier-typed
    # row's 1σ covers 0.68 of the errors on the drone (standard suite seed 1; 0.62 on seed
    # 0). Where the type is given, the clip's scale is off by what its boxes are: the RMS
    # over sequences of a clip's median log(Ẑ/Z) with the true type is 0.100 (RTS) and
    # 0.062 (classifier fusion) on seed 1 (benchmarks/refine_noise.py), and at 0.17 that
    # row's 1σ covered 0.86 (seed 0: 0.84); at 0.10 it covers 0.73 and 0.67.
    scale_sigma: ClassVar[float] = 0.17
    given_type_scale_sigma: ClassVar[float] = 0.10
    _yaws = np.linspace(0.0, np.pi, 12, endpoint=False)

    def __init__(self, k: Intrinsics, drone_slug: drones.DroneSpec, config: RefineConfig) -> None:
        super().__init__(k, config)
        self.points_body = _hull_vertices(drones.silhouette_points(drone_slug))
        pitch = math.radians(config.camera_pitch_deg)
        # Columns: world-level forward, right, down expressed in the camera frame.
        down = np.array([0.0, math.cos(pitch), -math.sin(pitch)])
        right = np.array([1.0, 0.0, 0.0])
        forward = np.cross(right, down)  # FRD is right-handed: forward × right = down
        self.level_to_cam = np.column_stack([forward, right, down])
        rot = np.stack([drones.yaw_rotation(y) for y in self._yaws])
        # Points as (3, N) columns, here and in _sizes: see _box_size.
        self._points_t = np.ascontiguousarray(self.points_body.T)
        self._turned_points = rot @ self._points_t  # (yaws, 3, N), body frame
        self._avg_points = self.level_to_cam @ self._turned_points  # ... level frame
        self._heading_known = config.heading == "travel"
        self._offset = np.array([config.box_offset_w_px, config.box_offset_h_px])

    @classmethod
    def for_drone(
        cls, k: Intrinsics, drone_slug: drones.DroneSpec, config: RefineConfig
    ) -> BoxShapeModel:
        return cls(k, drone_slug, config)

    def _box_size(self, pts_cam: np.ndarray) -> np.ndarray:
        """(..., 2) pixel extents (w, h) of camera-frame points (..., 3, N), metres: the
        coordinates on the middle axis and the points last, so each extent is one reduction
        over a contiguous axis (geometry.camera.image_offsets's projection, which puts the
        coordinates last and left the refinement a third slower)."""
        # The principal point cancels in a box's extent, so offsets suffice; a point
        # behind the camera is clamped to 1 mm depth rather than flipped.
        z = np.maximum(pts_cam[..., 2, :], 1e-3)
        u = self.k.fx * pts_cam[..., 0, :] / z
        v = self.k.fy * pts_cam[..., 1, :] / z
        return np.stack([u.max(axis=-1) - u.min(axis=-1), v.max(axis=-1) - v.min(axis=-1)], -1)

    def size(self, x: np.ndarray) -> np.ndarray:
        """Predicted (w, h) in pixels."""
        return self.sizes(np.asarray(x, dtype=np.float64)[None])[0]

    def sizes(self, xs: np.ndarray) -> np.ndarray:
        """(M, 2) predicted (w, h) in pixels of M states (M, 6), in one pass: the filter
        needs 13 per update (the state and its central differences)."""
        mean_wh = self._mean_sizes(xs[:, :3]) if self._heading_known else None
        return self._sizes(xs, mean_wh)

    def _mean_sizes(self, positions: np.ndarray) -> np.ndarray:
        """(M, 2) the box (w, h), pixels, averaged over headings, at M positions (M, 3), m."""
        return self._box_size(self._avg_points[None] + positions[:, None, :, None]).mean(axis=1)

    def _sizes(self, xs: np.ndarray, mean_wh: np.ndarray | None) -> np.ndarray:
        """:meth:`sizes` given, for heading "travel", the level airframe's heading-averaged
        boxes at the states' positions, which do not depend on velocity (:meth:`linearize`
        shares them); None for heading "unknown"."""
        vel_level = xs[:, 3:] @ self.level_to_cam
        speed2 = vel_level[:, 0] ** 2 + vel_level[:, 1] ** 2
        yaw = np.arctan2(vel_level[:, 1], vel_level[:, 0])
        c, s = np.cos(yaw), np.sin(yaw)
        # A multirotor leans into its velocity, more the faster it goes: the yaw rotation to
        # the travel times the pitch towards it, multiplied out.
        cfg = self.config
        tilt = np.radians(np.minimum(cfg.tilt_per_mps_deg * np.sqrt(speed2), cfg.max_tilt_deg))
        ct, st = np.cos(tilt), np.sin(tilt)
        zero = np.zeros_like(yaw)
        attitude = np.stack(
            [c * ct, -s, -c * st, s * ct, c, -s * st, st, zero, ct], axis=-1
        ).reshape(-1, 3, 3)
        lean_to_cam = self.level_to_cam @ attitude  # (M, 3, 3)
        if mean_wh is None:
            # Heading unknown: the leant airframe turned about its thrust axis to each
            # heading relative to the travel (the same as any heading about the vertical
            # while the drone hovers level).
            pts = lean_to_cam[:, None] @ self._turned_points + xs[:, None, :3, None]
            hull_wh = self._box_size(pts).mean(axis=1)
            return np.maximum(hull_wh + self._offset, MIN_BOX_PX)
        pts = lean_to_cam @ self._points_t + xs[:, :3, None]
        heading_wh = self._box_size(pts)
        weight = speed2 / (speed2 + cfg.hover_speed_mps**2)
        blended = weight[:, None] * heading_wh + (1.0 - weight[:, None]) * mean_wh
        # Below a thousandth the heading is noise: the heading-averaged box alone.
        hull_wh = np.where(weight[:, None] < 1e-3, mean_wh, blended)
        # What the experts measure of that hull (RefineConfig.box_offset_*); a box is never
        # predicted under MIN_BOX_PX, however far the drone.
        return np.maximum(hull_wh + self._offset, MIN_BOX_PX)

    def h(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([self._center(x), np.log(self.size(x))])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        return self.linearize(x)[1]

    def linearize(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``h(x)``, ``jacobian(x)`` and ``noise(x)`` from one :meth:`sizes` pass over x and
        its 12 central differences (the filter needs all three at every update; three
        passes were half the refinement's time)."""
        zhat, j, r = self.linearize_many(np.asarray(x, dtype=np.float64)[None])
        return zhat[0], j[0], r[0]

    def linearize_many(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`linearize` at M states (M, 6) in one pass per block of states: (M, 4),
        (M, 4, 6) and (M, 4, 4). An iterated smoother linearises at every smoothed state
        of a track at once."""
        xs = np.asarray(xs, dtype=np.float64).reshape(-1, 6)
        out = [self._linearized(xs[i : i + _BLOCK]) for i in range(0, len(xs), _BLOCK)]
        if not out:
            return np.zeros((0, 4)), np.zeros((0, 4, 6)), np.zeros((0, 4, 4))
        return tuple(np.concatenate([o[k] for o in out]) for k in range(3))  # type: ignore[return-value]

    def _linearized(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = len(xs)
        # The box of projected points has no closed-form derivative (the
        # extreme points switch); central differences are exact enough.
        steps = np.where(np.arange(6) < 3, 1e-4 * np.maximum(1.0, np.abs(xs)), 1e-3)
        dx = steps[:, :, None] * np.eye(6)  # (M, 6, 6): row k steps coordinate k
        j = np.zeros((m, 4, 6))
        j[:, :2, :3] = project_jacobian(xs[:, :3], self.k)
        # With sizes_inform_velocity off the size rows' velocity columns stay 0, so only the
        # position steps are sized: 7 states a linearisation instead of 13, the same numbers.
        stepped = 6 if self.config.sizes_inform_velocity else 3
        states = np.concatenate(
            [xs[:, None] + dx[:, :stepped], xs[:, None] - dx[:, :stepped], xs[:, None]], axis=1
        )
        mean_wh: np.ndarray | None = None
        if self._heading_known:
            # The level heading average depends on position alone: 7 distinct ones among
            # the 13 states (the velocity steps keep x's), so 7 averages of 12 headings.
            positions = np.concatenate(
                [xs[:, None, :3] + dx[:, :3, :3], xs[:, None, :3] - dx[:, :3, :3], xs[:, None, :3]],
                axis=1,
            )  # (M, 7, 3)
            level_wh = self._mean_sizes(positions.reshape(-1, 3)).reshape(m, 7, 2)
            at = _POSITION_OF_STEP if stepped == 6 else slice(None)
            mean_wh = level_wh[:, at].reshape(-1, 2)
        wh = self._sizes(states.reshape(-1, 6), mean_wh).reshape(m, -1, 2)
        log_wh = np.log(wh)
        slope = (log_wh[:, :stepped] - log_wh[:, stepped : 2 * stepped]) / (
            2 * steps[:, :stepped, None]
        )
        j[:, 2:, :stepped] = slope.transpose(0, 2, 1)
        zhat = np.concatenate([project(xs[:, :3], self.k), log_wh[:, -1]], axis=1)
        return zhat, j, self._noise_of(wh[:, -1])

    @property
    def R(self) -> np.ndarray:  # noqa: N802
        """The paper's σ_u, σ_v (pixels) and its σ_h = 5 px as a share of a 50 px box (the
        size rows are logarithms); the filter uses :meth:`noise`, which follows the box."""
        c = self.config
        s = (c.gamma_r_h * c.r_size_px / 50.0) ** 2
        return np.diag([c.r_center_px**2, c.r_center_px**2, s, s])

    def noise(self, x: np.ndarray) -> np.ndarray:
        """R at state x: σ of log w and log h, the relative size noise (see RefineConfig)
        plus its pixel floor over the predicted box, so a small box is trusted less."""
        return self._noise_of(self.size(x))

    def _noise_of(self, wh: np.ndarray) -> np.ndarray:
        """R (4, 4) for a predicted box (w, h), pixels; (..., 4, 4) for (..., 2) boxes."""
        c = self.config
        size_var = c.gamma_r_h**2 * (c.r_size_floor_px**2 / wh**2 + c.r_size_rel**2)
        r = np.zeros((*np.shape(wh)[:-1], 4, 4))
        r[..., 0, 0] = r[..., 1, 1] = c.r_center_box_px**2
        r[..., 2, 2], r[..., 3, 3] = size_var[..., 0], size_var[..., 1]
        return r

    def measure(self, track: Track2D) -> np.ndarray:
        """(T, 4) [u, v, log w, log h], pixels; NaN rows where the track has no box."""
        wh = np.maximum(boxes.sizes(track.xyxy_px), MIN_BOX_PX)  # NaN stays NaN
        return np.column_stack([self._centers(track), np.log(wh)])


def _hull_vertices(points: np.ndarray) -> np.ndarray:
    """The points (N, 3) on their convex hull. The box of projected points is the box of
    their projected hull (points in front of the camera map convex sets to convex sets), so
    these suffice: 24 of a silhouette's 72, a third of the work per predicted box. A flat
    set (no hull in 3D) is returned whole."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        return points[np.sort(ConvexHull(points).vertices)]
    except QhullError:
        return points


OBSERVATION_MODELS: dict[str, type[PaperHeightModel] | type[BoxShapeModel]] = {
    "paper": PaperHeightModel,
    "width": PaperWidthModel,
    "box": BoxShapeModel,
}


def model_class(observation: ObservationName) -> type[PaperHeightModel] | type[BoxShapeModel]:
    try:
        return OBSERVATION_MODELS[observation]
    except KeyError:
        raise SkytraceError(
            f"unknown observation model {observation!r}; available: {', '.join(OBSERVATION_MODELS)}"
        ) from None


def make_model(
    observation: ObservationName, k: Intrinsics, drone_slug: drones.DroneSpec, config: RefineConfig
) -> MeasurementModel:
    """The observation model named ``observation`` for a drone of type ``drone_slug``."""
    return model_class(observation).for_drone(k, drone_slug, config)
