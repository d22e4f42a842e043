"""The refinement stage's one config: EKF noise (paper Sec. III-C, IV-F), gating and method.

Noise follows the paper's equations (scaledQ) and (scaledR):
Q = diag(0.01², 0.01², γ_Q,z²·0.05², 0.10², 0.10², γ_Q,z²·0.50²) per frame,
R = diag(0.5², 0.5², γ_R,h²·5.0²) in pixels (the size row(s) share γ_R,h).

That fixed R is kept for ``observation="paper"`` (and ``"width"``). The default box model
observes log w and log h, with σ = γ_R,h·√((r_size_floor_px/s)² + r_size_rel²) for a
predicted side s in pixels (the same as a pixel noise √(floor² + (rel·s)²)), and
``r_center_box_px`` for the centre: a box's extent is off by a share of its size (blur,
compression halos, rotors seen or not), not by a fixed number of pixels.

``size_scale_sigma`` is the uncertainty no filter can remove: a monocular depth is the size
prior over the box size, so a box that is too large throughout a clip (or a drone a little
smaller than its type) scales the whole trajectory. The reported covariance adds
σ_s²·x xᵀ (x the state), the first-order spread of a trajectory scaled by 1 ± σ_s.
``benchmarks/refine_noise.py`` measures all of these on rendered truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from skytrace.types import AT_LEAST_ONE, NON_NEGATIVE, SHARE, Rule, check_fields

ObservationName = Literal["paper", "width", "box"]
RefineName = Literal["none", "ekf", "rts"]
HeadingName = Literal["unknown", "travel"]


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
    # The box model's noise, measured on rendered truth (benchmarks/refine_noise.py, standard
    # suite seed 1; the bench reports seed 0): white-noise equivalents of errors that are
    # correlated from frame to frame.
    r_center_box_px: float = 3.0  # box model: u and v, pixels
    r_size_rel: float = 0.18  # box model: size noise as a share of the predicted side
    r_size_floor_px: float = 0.7  # box model: ... and this floor (edge quantisation), pixels
    # What the experts add to (or miss of) a silhouette's projected hull, in pixels: the box
    # model predicts hull + offset. On renders (benchmarks/refine_noise.py prints the median
    # box minus hull at the true state) the height gains 1.2 px (edge pixels partly
    # covered) and the width loses 1.6 px (the faint rotor tips), the same for 5-40 px
    # boxes. Off by default: with them the standard suite's e_3D (mean over sequences) moved
    # 7.77 -> 7.71 m on seed 1 and 10.09 -> 10.18 m on seed 0, and the width term is how the
    # renderer draws rotor discs, which real footage need not share.
    box_offset_w_px: float = 0.0
    box_offset_h_px: float = 0.0
    # Relative spread of a whole clip's depth scale, added to the reported σ; None: the
    # observation model's own, measured as the RMS over sequences of a clip's median
    # log(Ẑ/Z) and checked against the σ's coverage: box 0.10 where the type is given
    # (--drone-class), 0.17 where it is voted; paper and width 0.30; with the generic prior
    # (type unknown) the catalog's spread of sizes is added (ekf.depth_scale_sigma).
    size_scale_sigma: float | None = None
    # A clip's box centre sits off the projected 3D centre by a steady few pixels (landing
    # gear, the silhouette's own asymmetry): added to the reported σ of X and Y.
    center_bias_u_px: float = 1.0
    center_bias_v_px: float = 2.5
    gate_probability: float = 0.999  # innovations beyond this χ² quantile are rejected
    max_gated_run: int = 8  # after this many rejections in a row the track re-initialises
    # ... from the first box of that run of rejections, the run filtered again, where a
    # filter started there accepts every later box of it (else where the run ends): boxes
    # that agree with each other and not with the filter say the filter is wrong, and they
    # are the drone from the first of them (a drone that turned back while out of view was
    # put 1.8 times too far for those 9 frames).
    restart_at_first_gated: bool = True
    # A box the gate rejects is tried once more against the prediction with the process
    # noise of X, Y, VX and VY times this (0 or 1: never), and kept if it passes: a drone
    # that turns hard leaves a constant-velocity prediction within a few frames, and
    # rejecting the boxes that show the turn leaves the filter coasting on the old velocity
    # (a rendered Mavic 3 that reversed within a second was put 1.8 times too far before
    # the filter restarted). The depth's noise stays as it is: a turn shows first in the
    # box's centre, and a box of another size (a bird's) still fails. The frame keeps the
    # widened prediction in the smoother's passes too. 64 (σ eight times) was chosen on
    # the standard suite's seed 1 (the label row's e_3D 2.97 -> 2.90 m) and checked on
    # seed 0 and the hard suite (benchmarks/refine_noise.py's seed advice; README).
    manoeuvre_q_scale: float = 64.0
    # A filter that has used no measurement for this long stops; the next frames with a box
    # start it afresh. A constant-velocity guess over seconds is no prior for a drone that
    # turns, and a confident wrong one gates the drone out when it is seen again.
    restart_after_s: float = 1.0
    # A filter starts only where this many frames in a row have a box: one stray box (a
    # bird's wing, a speck) would otherwise start it far off and gate the real ones out.
    init_min_run: int = 3
    # ... and where their depth cues agree within this factor: a fragment's 2 px box among
    # a drone's 28 px ones starts nothing (a box's height moves a few percent a frame).
    init_max_depth_ratio: float = 2.0
    init_depth_rel_sigma: float = 0.3  # prior σ_Z as a fraction of the first depth cue
    init_velocity_sigma_mps: float = 3.0
    camera_pitch_deg: float = 0.0  # camera tilt above the horizon, for the box model
    # Where the box model's drone points its nose. "unknown" (default): anywhere, so the
    # predicted box is the mean over headings of the airframe leaning into its velocity. A
    # multirotor flies in any direction whatever its heading, and a heading follows the
    # travel only where the pilot turns it so, late if at all; at the renderer's true
    # states (heading 1 s behind the travel) the RMS of log(predicted / true width) was
    # 0.086 nose first and 0.069 with it unknown. "travel": nose first along the
    # horizontal velocity, averaged over headings below hover_speed_mps (FPV, racing).
    heading: HeadingName = "unknown"
    hover_speed_mps: float = 1.0  # heading "travel": below this, averaged over headings
    # The box model's drone leans its rotor plane into its velocity by this much per m/s of
    # horizontal speed, up to max_tilt_deg (0: level). A tilted rotor plane spans more of
    # the image's height; a level model reads that as a closer drone. 2°/(m/s) is the
    # renderer's law; small DJI drones reach 25-35° at full speed.
    tilt_per_mps_deg: float = 2.0
    max_tilt_deg: float = 25.0
    # Whether the forward pass leans the drone by its own velocity. It does not by default:
    # a forward filter's velocity at an update is its prediction (3 m/s uncertain where a
    # run starts, late through every turn), and a lean from it predicted the wrong box; so
    # the forward pass predicts a level drone, and only the smoother's relinearised passes
    # (method "rts", smoother_iterations >= 1) lean it, by the smoothed velocity. The
    # forward-only EKF then leans nowhere. On the `standard` suite (seeds 1 / 0 / 2), label
    # row e_3D (mean over sequences) 2.37 -> 2.36 / 2.96 -> 2.74 / 4.95 -> 4.89 m, easy
    # |ΔZ|/Z 0.064 -> 0.061 / 0.060 -> 0.060 / 0.089 -> 0.085, EKF row 6.08 -> 5.41 /
    # 7.88 -> 7.59 / 10.09 -> 9.24 m, RTS row 4.48 -> 4.43 / 6.62 -> 6.81 / 8.73 -> 8.58 m.
    lean_forward: bool = False
    # Whether a box's measured size may correct the velocity, through the tilt and heading
    # the box model derives from it. It may not by default: the silhouette depends on the
    # velocity only through an assumed attitude law, and letting sizes move the velocity
    # makes depth and speed trade off (a drone read as slower is predicted less tilted, so
    # with a smaller box, so nearer). On boxes the model itself predicts of rendered easy
    # scenes this alone took the depth error from 0.065 to 0.042 of range.
    sizes_inform_velocity: bool = False
    # The smoother ("rts") runs this many more passes, each linearising the box model at the
    # last pass's smoothed states instead of at the forward filter's predictions (iterated
    # extended RTS). One pass took the standard suite's RTS e_3D from 6.15 to 5.97 m (seed
    # 1), 5.61 m with sizes_inform_velocity off as well; 0: the plain EKF + RTS.
    smoother_iterations: int = 1
    # A 3D state is reported only within this many seconds of a measurement (ARCHITECTURE:
    # skytrace never reports a position that no measurement supports).
    report_horizon_s: float = 0.5
    # A reported frame between two filter runs takes the state of the one whose measurement
    # is nearer in time: before a restart, the new run's first smoothed state predicted
    # back to it (RTS only) rather than the old run's coasting guess.
    back_from_next_run: bool = True

    def __post_init__(self) -> None:
        check_fields(
            self,
            camera_pitch_deg=_PITCH,
            gate_probability=SHARE,  # 1: no gating
            init_min_run=AT_LEAST_ONE,
            init_max_depth_ratio=_RATIO,
            smoother_iterations=NON_NEGATIVE,
            **dict.fromkeys(_SCALES, NON_NEGATIVE),
        )
        if self.size_scale_sigma is not None:
            check_fields(self, size_scale_sigma=NON_NEGATIVE)


_RATIO: Rule = ("at least 1 (a factor between two depths)", lambda v: v >= 1.0)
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
    "r_center_box_px",
    "r_size_rel",
    "r_size_floor_px",
    "init_depth_rel_sigma",
    "init_velocity_sigma_mps",
    "hover_speed_mps",
    "tilt_per_mps_deg",
    "max_tilt_deg",
    "report_horizon_s",
    "restart_after_s",
    "manoeuvre_q_scale",
)
