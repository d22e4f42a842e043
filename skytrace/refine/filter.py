"""The EKF's pure steps and the RTS smoother, on a constant-velocity state (paper Sec. III-C).

State x = [X, Y, Z, VX, VY, VZ] in the camera frame (metres, m/s; x right, y down,
z forward). Every function takes the state and returns a new one; the sequence,
gating and restarts live in :func:`skytrace.refine.ekf.refine`. Q is stated per
frame at the video's nominal rate; for variable frame rate it is scaled by Δt·fps
(a random walk accumulates linearly in time).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from skytrace.refine.config import RefineConfig
from skytrace.refine.observation import MeasurementModel


@dataclass(frozen=True)
class Gaussian:
    mean: np.ndarray  # (6,)
    cov: np.ndarray  # (6, 6)


def transition(dt_frames: float) -> np.ndarray:
    """Constant-velocity F for a step of ``dt_frames`` frame intervals expressed in seconds."""
    f = np.eye(6)
    f[:3, 3:] = np.eye(3) * dt_frames
    return f


def process_noise(config: RefineConfig, steps: float = 1.0) -> np.ndarray:
    g = config.gamma_q_z
    diag = (
        np.array(
            [
                config.q_pos_m,
                config.q_pos_m,
                g * config.q_z_m,
                config.q_vel_mps,
                config.q_vel_mps,
                g * config.q_vz_mps,
            ]
        )
        ** 2
    )
    return np.diag(diag * steps)


def predict(g: Gaussian, f: np.ndarray, q: np.ndarray) -> Gaussian:
    return Gaussian(f @ g.mean, f @ g.cov @ f.T + q)


#: A measurement model linearised at a state a: (a, h(a), H(a), R(a)).
Linearisation = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class Innovation:
    """What one measurement ``z`` says against the prediction ``g``: the model's Jacobian H
    and noise R at the predicted state, the innovation ν = z − h(x), S⁻¹ and ν·S⁻¹·ν."""

    g: Gaussian
    hm: np.ndarray
    r: np.ndarray
    nu: np.ndarray
    s_inv: np.ndarray
    d2: float


def innovation(
    g: Gaussian,
    z: np.ndarray,
    model: MeasurementModel,
    linearised: Linearisation | None = None,
) -> Innovation:
    """The innovation of ``z``; gate on its ``d2``, then :func:`update` with it (the model
    is evaluated once for both).

    ``linearised``: (a, h(a), H(a), R(a)), the model linearised at a point a other than the
    prediction (an iterated smoother passes its last smoothed state): ν = z − h(a) − H(a)·(x̂ − a).
    """
    if linearised is None:
        zhat, hm, r = model.linearize(g.mean)
        nu = z - zhat
    else:
        at, zhat, hm, r = linearised
        nu = z - zhat - hm @ (g.mean - at)
    s_inv = np.linalg.inv(hm @ g.cov @ hm.T + r)
    return Innovation(g, hm, r, nu, s_inv, float(nu @ s_inv @ nu))


def update(
    g: Gaussian,
    z: np.ndarray,
    model: MeasurementModel,
    given: Innovation | None = None,
    linearised: Linearisation | None = None,
) -> tuple[Gaussian, float]:
    """EKF update; returns the posterior and the innovation's squared Mahalanobis distance.

    ``given``: the innovation of this ``z`` already computed (for the gate); ``linearised``:
    the model linearised elsewhere than at the prediction (see :func:`innovation`).
    Joseph form, (I-KH) P (I-KH)^T + K R K^T, keeps the covariance symmetric
    positive definite under round-off where the short form does not.
    """
    inn = given if given is not None and given.g is g else innovation(g, z, model, linearised)
    k = g.cov @ inn.hm.T @ inn.s_inv
    i_kh = np.eye(len(g.mean)) - k @ inn.hm
    cov = i_kh @ g.cov @ i_kh.T + k @ inn.r @ k.T
    return Gaussian(g.mean + k @ inn.nu, 0.5 * (cov + cov.T)), inn.d2


def rts_smooth(
    means: np.ndarray,
    covs: np.ndarray,
    pred_means: np.ndarray,
    pred_covs: np.ndarray,
    fs: np.ndarray,
    starts: np.ndarray | None = None,
    *,
    in_place: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Rauch–Tung–Striebel smoother over the filter's runs.

    ``pred_*[i]`` is the prediction for frame i made with ``fs[i]`` from frame
    i-1. A run ends where the state is NaN or where ``starts`` marks a
    (re)initialisation; the smoother never links across either.

    ``in_place``: the smoothed states overwrite ``means`` and ``covs`` (the same numbers:
    going backwards, frame i's filtered state is read before it is overwritten), for a
    caller that needs the filtered ones no more; a long clip's pass then holds one copy.
    """
    sm, sc = (means, covs) if in_place else (means.copy(), covs.copy())
    finite = np.all(np.isfinite(means), axis=1)
    starts = np.zeros(len(means), dtype=bool) if starts is None else starts
    for i in range(len(means) - 2, -1, -1):
        if not (finite[i] and finite[i + 1]) or starts[i + 1]:
            continue
        gain = covs[i] @ fs[i + 1].T @ np.linalg.inv(pred_covs[i + 1])
        sm[i] = means[i] + gain @ (sm[i + 1] - pred_means[i + 1])
        c = covs[i] + gain @ (sc[i + 1] - pred_covs[i + 1]) @ gain.T
        sc[i] = 0.5 * (c + c.T)
    return sm, sc
