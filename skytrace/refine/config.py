"""The refinement stage's one config: EKF noise (paper Sec. III-C, IV-F), gating and method.

Noise follows the paper's equations (scaledQ) and (scaledR):
Q = diag(0.01², 0.01², γ_Q,z²·0.05², 0.10², 0.10², γ_Q,z²·0.50²) per frame,
R = diag(0.5², 0.5², γ_R,h²·5.0²) in pixels (the size row(s) share γ_R,h).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from skytrace.types import NON_NEGATIVE, SHARE, Rule, check_fields

ObservationName = Literal["paper", "width", "box"]
RefineName = Literal["none", "ekf", "rts"]


@dataclass(frozen=True, kw_only=True)
class RefineConfig:
    method: RefineName = "rts"
    observation: ObservationName = "box"
    gamma_q_z: float = 1.0  # γ_Q,z, scales depth process noise (Z, VZ)
    gamma_r_h: float = 1.0  # γ_R,h, scales box-size measurement noise
    q_pos_m: float = 0.01  # paper Q, X and Y position, per frame
    q_z_m: float = 0.05  # paper Q, Z position
    q_vel_mps: float = 0.10  # paper Q, VX and VY
    q_vz_mps: float = 0.50  # paper Q, VZ
    r_center_px: float = 0.5  # paper R, u and v
    r_size_px: float = 5.0  # paper R, h (and w)
    gate_probability: float = 0.999  # innovations beyond this χ² quantile are rejected
    max_gated_run: int = 8  # after this many rejections in a row the track re-initialises
    init_depth_rel_sigma: float = 0.3  # prior σ_Z as a fraction of the first depth cue
    init_velocity_sigma_mps: float = 3.0
    camera_pitch_deg: float = 0.0  # camera tilt above the horizon, for the box model
    hover_speed_mps: float = 1.0  # below this, the box model averages over headings
    # A 3D state is reported only within this many seconds of a measurement (ARCHITECTURE:
    # skytrace never reports a position that no measurement supports).
    report_horizon_s: float = 0.5

    def __post_init__(self) -> None:
        check_fields(
            self,
            camera_pitch_deg=_PITCH,
            gate_probability=SHARE,  # 1: no gating
            **dict.fromkeys(_SCALES, NON_NEGATIVE),
        )


_PITCH: Rule = ("between -90 and 90 degrees", lambda v: -90.0 <= v <= 90.0)
#: The noise scales, sigmas, speeds and times of the config: none can be negative.
_SCALES = (
    "gamma_q_z",
    "gamma_r_h",
    "q_pos_m",
    "q_z_m",
    "q_vel_mps",
    "q_vz_mps",
    "r_center_px",
    "r_size_px",
    "init_depth_rel_sigma",
    "init_velocity_sigma_mps",
    "hover_speed_mps",
    "report_horizon_s",
)
