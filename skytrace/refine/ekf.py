"""Physics-informed refinement (paper Sec. III-C): a 2D track and a size prior in, a 3D track out.

The runner owns the sequence: it initialises the filter from the first depth cue,
predicts and updates frame by frame with the pure steps of
:mod:`skytrace.refine.filter`, gates outliers (χ²; a rejected box gets a second try
against a prediction with wider process noise, as a turn needs), restarts after a run
of rejected measurements (from the first of them where they agree with each other) or a
divergence behind the camera, and smooths with RTS. The
observation model (:mod:`skytrace.refine.observation`) says what is measured.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from typing import Literal

import numpy as np

from skytrace.geometry.camera import backproject
from skytrace.labelling import drones
from skytrace.labelling.depth import raw_depth
from skytrace.labelling.drones import DroneSpec
from skytrace.refine.config import RefineConfig
from skytrace.refine.filter import (
    Gaussian,
    innovation,
    predict,
    process_noise,
    rts_smooth,
    transition,
    update,
)
from skytrace.refine.observation import MeasurementModel, make_model, model_class
from skytrace.types import Intrinsics, Track2D, Track3D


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
    drone_slug: DroneSpec,
    fps: float,
    config: RefineConfig = RefineConfig(),
    type_source: TypeSource = "voted",
) -> Track3D:
    """Estimate the 3D trajectory of a 2D track; see the module docstring.

    ``type_source`` says where the drone's type came from, and so how uncertain the clip's
    depth scale is in the reported σ (unless ``config.size_scale_sigma`` sets it): see
    :func:`depth_scale_sigma`."""
    depth_cue = raw_depth(track, k, drone_slug, model_class(config.observation).cue_side)
    if config.method == "none":
        return unfiltered(track, k, depth_cue, fps)
    model = make_model(config.observation, k, drone_slug, config)
    zs = model.measure(track)
    # chi2.ppf(p, dim), from scipy.special: the same number, without the 35 MB that
    # importing scipy.stats adds to a labelling process.
    from scipy.special import chdtri

    gate = float(chdtri(model.dim, 1.0 - config.gate_probability))
    # The forward pass predicts a level drone unless told otherwise (see lean_forward); the
    # smoother's relinearised passes lean it by the smoothed velocity.
    forward = model
    if not config.lean_forward and config.tilt_per_mps_deg > 0:
        forward = make_model(
            config.observation, k, drone_slug, replace(config, tilt_per_mps_deg=0.0)
        )
    means, covs, used, priors, q_scale = _first_pass(
        track, zs, depth_cue, forward, k, fps, config, gate
    )
    if config.method == "rts":
        for _ in range(config.smoother_iterations):
            again = _relinearised(track, zs, model, config, fps, means, used, priors, q_scale)
            if again is None:
                break
            means, covs = again
    # The RTS smoother carries later measurements backwards; the forward filter does not.
    starts = np.array(sorted(priors), dtype=np.int64)
    runs = np.searchsorted(starts, np.arange(len(track)), "right")
    unsupported = ~near_measurement(
        track.t_s, used, config.report_horizon_s, after_too=config.method == "rts", runs=runs
    )
    means[unsupported], covs[unsupported] = np.nan, np.nan
    if config.method == "rts" and config.back_from_next_run:
        _reach_back(means, covs, track.t_s, used, starts, config, fps)
    scale = config.size_scale_sigma
    if scale is None:
        scale = depth_scale_sigma(model, type_source)
    covs = with_scale_uncertainty(means, covs, scale)
    covs = with_center_bias(means, covs, k, config.center_bias_u_px, config.center_bias_v_px)
    return Track3D(track.frame_index.copy(), track.t_s.copy(), means, covs, used, depth_cue)


#: Where a clip's drone type came from: ``given`` (``--drone-class``), ``voted`` from its
#: crops, or ``generic`` (unknown: the generic prior stands for it).
TypeSource = Literal["given", "voted", "generic"]


def type_source_of(drone_class: str, given: bool, sized: bool = False) -> TypeSource:
    """Where a clip's type ``drone_class`` came from: ``given`` by the user, else ``generic``
    where it is the generic prior (not a type the classifier sized, ``sized``), else
    ``voted``."""
    if given:
        return "given"
    return "generic" if drone_class == "generic" and not sized else "voted"


def depth_scale_sigma(model: MeasurementModel, type_source: TypeSource) -> float:
    """The relative spread of a clip's depth scale that ``model`` leaves (the σ_s of
    :func:`with_scale_uncertainty`). A given type leaves what its boxes do
    (``given_type_scale_sigma``); a voted one may be the wrong type too (``scale_sigma``,
    measured over votes right and wrong); an unknown type adds to its boxes' the spread of
    the catalog's sizes around the generic prior (:func:`drones.generic_scale_spread`)."""
    if type_source == "given":
        return model.given_type_scale_sigma
    if type_source == "generic":
        return math.hypot(model.given_type_scale_sigma, drones.generic_scale_spread())
    return model.scale_sigma


def _first_pass(
    track: Track2D,
    zs: np.ndarray,
    depth_cue: np.ndarray,
    model: MeasurementModel,
    k: Intrinsics,
    fps: float,
    config: RefineConfig,
    gate: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[int, Gaussian], np.ndarray]:
    """The EKF linearised at its predictions, gating and (re)starting, then RTS smoothed
    where ``config.method`` asks: (T, 6) means, (T, 6, 6) covariances, which measurements
    were used, and each run's starting prior by frame.

    A function of its own so that the predictions and transitions the smoother needed (600
    bytes a frame) are freed before an iterated pass makes its own."""
    t_len = len(track)
    means, covs, pred_means, pred_covs, fs, starts = _pass_arrays(t_len)
    used = np.zeros(t_len, dtype=bool)
    q_scale = np.ones(t_len)
    valid = np.all(np.isfinite(zs), axis=1) & np.isfinite(depth_cue)
    can_start = (runs_ahead(valid) >= config.init_min_run) & consistent_ahead(
        depth_cue, config.init_min_run, config.init_max_depth_ratio
    )
    g: Gaussian | None = None
    priors: dict[int, Gaussian] = {}  # where each filter run starts, and from what
    gated_run = 0
    gated_from = -1  # the first frame of the run of rejections under way
    last_used_s = -np.inf

    def step(g: Gaussian, i: int) -> tuple[Gaussian, Gaussian, np.ndarray, bool, float]:
        """Frame ``i`` from frame ``i - 1``'s state: the state after it, the prediction
        (widened where a box needed the second try), F, whether its box was used, and the
        process noise's scale."""
        predicted, f = _predicted(g, track.t_s, i, fps, config)
        if not (valid[i] and predicted.mean[2] > 0.05):
            return predicted, predicted, f, False, 1.0
        inn = innovation(predicted, zs[i], model)
        scale = 1.0
        if inn.d2 > gate and config.manoeuvre_q_scale > 1:
            # The same predicted mean (in front of the camera, as checked above), with a
            # wider covariance.
            turned, _ = _predicted(g, track.t_s, i, fps, config, config.manoeuvre_q_scale)
            inn_turned = innovation(turned, zs[i], model)
            if inn_turned.d2 <= gate:
                predicted, inn, scale = turned, inn_turned, config.manoeuvre_q_scale
        if inn.d2 > gate:
            return predicted, predicted, f, False, scale
        return update(predicted, zs[i], model, inn)[0], predicted, f, True, scale

    def keep(i: int, g: Gaussian, predicted: Gaussian, f: np.ndarray, scale: float) -> None:
        pred_means[i], pred_covs[i], fs[i], q_scale[i] = predicted.mean, predicted.cov, f, scale
        means[i], covs[i] = g.mean, g.cov

    def prior(i: int) -> Gaussian:
        return _initial_state(zs[i], float(depth_cue[i]), k, config)

    def begin(i: int, g: Gaussian) -> Gaussian:
        """A filter run starts at frame ``i`` from ``g``: no prediction leads into it."""
        priors[i] = g
        used[i] = starts[i] = True
        pred_means[i], pred_covs[i], fs[i] = np.nan, np.nan, 0.0
        means[i], covs[i] = g.mean, g.cov
        return g

    for i in range(t_len):
        if g is not None and track.t_s[i] - last_used_s > config.restart_after_s:
            g = None  # a long guess gates the target out when it is seen again
        if g is None:
            if not can_start[i]:
                continue
            g = begin(i, prior(i))
            gated_run = 0
        else:
            g, predicted, f, used[i], scale = step(g, i)
            keep(i, g, predicted, f, scale)
            if used[i]:
                gated_run = 0
            elif valid[i] and predicted.mean[2] > 0.05:
                gated_run += 1
                gated_from = i if gated_run == 1 else gated_from
                if gated_run > config.max_gated_run:
                    # Tried once a run: a run it fails for restarts where it can.
                    retried = (
                        _refiltered(gated_from, i, can_start, valid, step, prior)
                        if config.restart_at_first_gated and gated_run == config.max_gated_run + 1
                        else None
                    )
                    if retried is not None:
                        # The rejected run's boxes agree with each other: they are the
                        # target from the first of them, and the old run ends before it.
                        first, g0, frames = retried
                        g = begin(first, g0)
                        for j, (g, predicted, f, used[j], scale) in frames:
                            keep(j, g, predicted, f, scale)
                        gated_run = 0
                    elif can_start[i]:
                        g = begin(i, prior(i))
                        gated_run = 0
            if g.mean[2] <= 0.05:  # the filter diverged behind the camera: start over
                g = None
                means[i], covs[i] = np.nan, np.nan
                continue
        if used[i]:
            last_used_s = float(track.t_s[i])
    if config.method == "rts":
        means, covs = rts_smooth(means, covs, pred_means, pred_covs, fs, starts, in_place=True)
    return means, covs, used, priors, q_scale


def _reach_back(
    means: np.ndarray,
    covs: np.ndarray,
    t_s: np.ndarray,
    used: np.ndarray,
    starts: np.ndarray,
    config: RefineConfig,
    fps: float,
) -> None:
    """In place: a reported frame before a filter run's start whose own run last used a
    measurement longer ago than the start is ahead gets the start's smoothed state
    predicted back to it (RefineConfig.back_from_next_run). A smoother leans on the
    measurements after a frame as well as before, but a restart cuts it off from them:
    such a frame held the old run's coasting guess, and the new run's first state, which
    the boxes after it support, is nearer. Frames with no state reported keep none."""
    last_used = np.maximum.accumulate(np.where(used, t_s, -np.inf))
    for s in starts:
        if s == 0 or not np.all(np.isfinite(means[s])):
            continue
        first = int(np.searchsorted(t_s, t_s[s] - config.report_horizon_s - 1e-9, "left"))
        frames = np.arange(first, s)
        ahead = t_s[s] - t_s[frames]
        behind = t_s[frames] - last_used[frames]  # inf where no measurement came before
        nearer = np.all(np.isfinite(means[frames]), axis=1) & (ahead < behind)
        for f, dt in zip(frames[nearer], ahead[nearer], strict=True):
            back = transition(-float(dt))
            means[f] = back @ means[s]
            covs[f] = back @ covs[s] @ back.T + process_noise(config, steps=float(dt) * fps)


def _refiltered(
    gated_from: int,
    i: int,
    can_start: np.ndarray,
    valid: np.ndarray,
    step: Callable[[Gaussian, int], tuple[Gaussian, Gaussian, np.ndarray, bool, float]],
    prior: Callable[[int], Gaussian],
) -> (
    tuple[int, Gaussian, list[tuple[int, tuple[Gaussian, Gaussian, np.ndarray, bool, float]]]]
    | None
):
    """A filter started (from ``prior``) at the first frame of the rejected run
    ``gated_from..i`` where one can start, run to ``i``: its start, its prior and each later
    frame's ``step``; None if the run's boxes do not agree with each other (that filter
    rejects any of them)."""
    starts = np.flatnonzero(can_start[gated_from:i])
    if not len(starts):
        return None
    first = gated_from + int(starts[0])
    g0 = g = prior(first)
    frames = []
    for j in range(first + 1, i + 1):
        out = step(g, j)
        if valid[j] and not out[3]:
            return None
        g = out[0]
        if g.mean[2] <= 0.05:
            return None
        frames.append((j, out))
    return first, g0, frames


#: X, Y, VX and VY in the state: what a turn widens (see RefineConfig.manoeuvre_q_scale).
_LATERAL = np.array([0, 1, 3, 4])


def _predicted(
    g: Gaussian, t_s: np.ndarray, i: int, fps: float, config: RefineConfig, q_scale: float = 1.0
) -> tuple[Gaussian, np.ndarray]:
    """The state of frame ``i`` predicted from frame ``i - 1``'s, and the transition F used
    (a step of 1 / ``fps`` where the clip's times give none)."""
    dt = float(t_s[i] - t_s[i - 1]) if i > 0 else 1.0 / fps
    dt = dt if dt > 0 else 1.0 / fps
    f = transition(dt)
    q = process_noise(config, steps=dt * fps)
    if q_scale != 1.0:
        q[_LATERAL, _LATERAL] *= q_scale
    return predict(g, f, q), f


def _pass_arrays(t_len: int) -> tuple[np.ndarray, ...]:
    """What one filter pass fills in, per frame: the means and covariances (NaN where no
    filter runs), the predictions and the transitions the smoother needs, and where a
    filter run (re)starts."""
    return (
        np.full((t_len, 6), np.nan),
        np.full((t_len, 6, 6), np.nan),
        np.full((t_len, 6), np.nan),
        np.full((t_len, 6, 6), np.nan),
        np.zeros((t_len, 6, 6)),
        np.zeros(t_len, dtype=bool),
    )


def _relinearised(
    track: Track2D,
    zs: np.ndarray,
    model: MeasurementModel,
    config: RefineConfig,
    fps: float,
    smoothed: np.ndarray,
    used: np.ndarray,
    priors: dict[int, Gaussian],
    q_scale: np.ndarray,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The filter and smoother run again with every used measurement linearised at the
    ``smoothed`` states of the last pass rather than at the prediction: one step of the
    iterated extended RTS smoother (a Gauss-Newton step on the whole track's MAP).

    A forward EKF linearises where it predicts, which early in a run (or after a turn) can
    be far from where the drone is, and the smoother inherits that error: given boxes its
    own model predicts exactly, the rendered easy scenes' depth came out 6.5 % off on
    average, mostly too close. The pass keeps the first one's gating, starts and starting
    priors; None if it loses the target (a state behind the camera), so the last pass
    stands.
    """
    t_len = len(track)
    alive = np.all(np.isfinite(smoothed), axis=1)
    means, covs, pred_means, pred_covs, fs, starts = _pass_arrays(t_len)
    at = np.flatnonzero(used & alive)
    linearised = _Linearisations(model, smoothed, at)
    g: Gaussian | None = None
    try:
        for i in range(t_len):
            if not alive[i]:
                g = None
                continue
            if i in priors:
                g, starts[i] = priors[i], True
            else:
                # The first pass ran here, so it ran on from a start (in priors) through
                # frames that are all alive: the filter is running.
                assert g is not None
                g, fs[i] = _predicted(g, track.t_s, i, fps, config, float(q_scale[i]))
                pred_means[i], pred_covs[i] = g.mean, g.cov
                if used[i]:
                    g, _ = update(g, zs[i], model, linearised=linearised.at(i))
            if g.mean[2] <= 0.05:
                return None
            means[i], covs[i] = g.mean, g.cov
    finally:
        linearised.close()
    return rts_smooth(means, covs, pred_means, pred_covs, fs, starts, in_place=True)


class _Linearisations:
    """The model linearised at the smoothed states of frames ``at`` (sorted), a block of
    ``block`` frames at a time as a pass asks for them in order: batched, as fast as all at
    once, without their 350 bytes a frame for the whole clip at once.

    The next ``ahead`` blocks are computed in a thread while the pass filters through the
    one it holds: the batched model is large array operations that release the interpreter
    lock, the filter small ones that hold it, so the two share the cores a labelling tail
    otherwise leaves idle. Each block is the same computation either way. :meth:`close`
    (or the pass's end) stops the thread."""

    block = 256  # a multiple of the box model's own batch (observation._BLOCK)
    ahead = 2

    def __init__(self, model: MeasurementModel, smoothed: np.ndarray, at: np.ndarray) -> None:
        self.model, self.smoothed, self.frames = model, smoothed, at
        self._first = -1  # the block held starts at this place in ``at``
        self._held: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._pool = ThreadPoolExecutor(1, "skytrace-linearise") if len(at) > self.block else None
        self._coming: dict[int, Future[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}

    def _linearised(self, first: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.model.linearize_many(self.smoothed[self.frames[first : first + self.block]])

    def at(self, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(a, h(a), H(a), R(a)) of ``frame``, one of ``at``, a its smoothed state."""
        j = int(np.searchsorted(self.frames, frame))
        first = j - j % self.block
        if first != self._first or self._held is None:
            coming = self._coming.pop(first, None)
            self._first = first
            self._held = coming.result() if coming is not None else self._linearised(first)
            if self._pool is not None:
                for k in range(1, self.ahead + 1):
                    nxt = first + k * self.block
                    if nxt < len(self.frames) and nxt not in self._coming:
                        self._coming[nxt] = self._pool.submit(self._linearised, nxt)
        zhat, hm, r = self._held
        return self.smoothed[frame], zhat[j - first], hm[j - first], r[j - first]

    def close(self) -> None:
        """Stop computing blocks no pass will ask for (a block under way is finished)."""
        if self._pool is not None:
            for coming in self._coming.values():
                coming.cancel()
            self._pool.shutdown(wait=True)
            self._coming.clear()


def runs_ahead(valid: np.ndarray) -> np.ndarray:
    """(T,) how many frames in a row from each frame on are ``valid`` (0 where it is not)."""
    # Reverse cumulative count that resets at every invalid frame, without a Python loop.
    v = valid[::-1].astype(np.int64)
    csum = np.cumsum(v)
    reset = np.maximum.accumulate(np.where(v == 0, csum, 0))
    return (csum - reset)[::-1]


def consistent_ahead(depth_m: np.ndarray, frames: int, max_ratio: float) -> np.ndarray:
    """(T,) bool: whether the depth cues of each frame and the ``frames - 1`` after it (NaN
    where there is no box) lie within a factor ``max_ratio`` of each other; False where
    the clip ends first or a cue is missing.

    One box in a run of real ones can be a 2 px fragment of something else: a filter
    started from it begins ten times too far, gates the real boxes out and takes the next
    fragment for the drone (a rendered M300 at 48 m was put at 469 m for half a second).
    """
    if frames <= 1:
        return np.isfinite(depth_m)
    t = len(depth_m)
    out = np.zeros(t, dtype=bool)
    if t < frames:
        return out
    with np.errstate(invalid="ignore"):
        window = np.lib.stride_tricks.sliding_window_view(np.log(depth_m), frames)
        spread = window.max(axis=1) - window.min(axis=1)  # NaN where a cue is missing
        out[: t - frames + 1] = spread <= np.log(max_ratio)
    return out


def with_scale_uncertainty(means: np.ndarray, covs: np.ndarray, sigma: float) -> np.ndarray:
    """Covariances widened by a depth scale known to ±``sigma`` (relative): P + σ²·x xᵀ.

    Monocular depth is size prior over box size, so an error in either scales the whole
    state (positions and velocities alike); the filter cannot see it, and without this
    term its σ shrinks with every frame while that error stays."""
    if sigma <= 0:
        return covs
    return covs + sigma**2 * np.einsum("ti,tj->tij", means, means)


def with_center_bias(
    means: np.ndarray, covs: np.ndarray, k: Intrinsics, sigma_u_px: float, sigma_v_px: float
) -> np.ndarray:
    """Covariances widened by a steady box-centre offset of σ_u, σ_v pixels: at depth Z it
    moves X by Z·σ_u/f_x and Y by Z·σ_v/f_y for the whole clip (no velocity)."""
    if sigma_u_px <= 0 and sigma_v_px <= 0:
        return covs
    out = covs.copy()
    z = means[:, 2]
    out[:, 0, 0] += (z * sigma_u_px / k.fx) ** 2
    out[:, 1, 1] += (z * sigma_v_px / k.fy) ** 2
    return out


def near_measurement(
    t_s: np.ndarray,
    used: np.ndarray,
    horizon_s: float,
    *,
    after_too: bool = True,
    runs: np.ndarray | None = None,
) -> np.ndarray:
    """(T,) bool: frames at most ``horizon_s`` seconds after a frame whose measurement was
    used (or before one, with ``after_too``: a smoother's estimate leans on both sides).
    With ``runs`` (T,) (which filter run each frame's state comes from), only a
    measurement of the frame's own run counts: one that restarted the filter says nothing
    of the old run's guess before it.

    Beyond that the filter only extrapolates its constant-velocity model, so its state is
    not reported (a drone that left the view must not appear to dive or drift).
    """
    t = np.asarray(t_s, dtype=np.float64)
    at = np.flatnonzero(used)
    times = t[at]
    if len(times) == 0:
        return np.zeros(len(t), dtype=bool)
    i = np.searchsorted(times, t, side="right")  # times[i - 1] <= t < times[i]
    before, after = at[np.clip(i - 1, 0, None)], at[np.clip(i, None, len(times) - 1)]
    has_before, has_after = i > 0, i < len(times)
    if runs is not None:
        has_before &= runs[before] == runs
        has_after &= runs[after] == runs
    since = np.where(has_before, t - t[before], np.inf)
    until = np.where(has_after, t[after] - t, np.inf)
    gap = np.minimum(since, until) if after_too else since
    return gap <= horizon_s + 1e-9


def unfiltered(track: Track2D, k: Intrinsics, depth_cue: np.ndarray, fps: float) -> Track3D:
    """The raw 3D cue: each box back-projected at ẑ, velocity by finite differences, no covariance."""
    pos = backproject(track.observed_center_px, depth_cue, k)
    dt = np.gradient(track.t_s) if len(track) > 1 else np.full(len(track), 1.0 / fps)
    vel = np.gradient(pos, axis=0) / dt[:, None] if len(track) > 1 else np.zeros_like(pos)
    state = np.column_stack([pos, vel])
    cov = np.full((len(track), 6, 6), np.nan)
    return Track3D(
        track.frame_index.copy(), track.t_s.copy(), state, cov, np.isfinite(depth_cue), depth_cue
    )
