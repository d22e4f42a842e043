"""Plain value types passed between pipeline stages.

Conventions used everywhere in skytrace:

* Image coordinates are pixels, origin at the top-left pixel corner, u to the
  right and v down. Boxes are ``xyxy`` (x_min, y_min, x_max, y_max).
* The camera frame is metres, x right, y down, z forward (OpenCV convention).
* Times are seconds from the start of the video (``t_s``).

This module imports numpy and nothing heavier.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from skytrace.geometry import boxes

IntrinsicsSource = Literal["given", "file", "metadata", "fov-prior"]


class SkytraceError(Exception):
    """An error the user can fix; the CLI prints it as one line and exits with code 2."""


def error_line(exc: BaseException, *, with_type: bool = True) -> str:
    """``exc`` in one line: the first line of its message, after its type name unless
    ``with_type`` is off (messages written for users); the type name for an empty message."""
    lines = str(exc).strip().splitlines()
    if not lines:
        return type(exc).__name__
    return f"{type(exc).__name__}: {lines[0]}" if with_type else lines[0]


def _check_shape(name: str, array: np.ndarray, shape: tuple[int | None, ...]) -> None:
    if array.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(array.shape, shape, strict=True)
    ):
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")


Rule = tuple[str, Callable[[Any], bool]]
POSITIVE: Rule = ("> 0", lambda v: v > 0)
NON_NEGATIVE: Rule = (">= 0", lambda v: v >= 0)
AT_LEAST_ONE: Rule = (">= 1", lambda v: v >= 1)
SHARE: Rule = ("in (0, 1]", lambda v: 0 < v <= 1)


def check_fields(config: object, **rules: Rule) -> None:
    """Raise one :class:`SkytraceError` naming every field of ``config`` that breaks its
    rule (``None`` passes: an unset option; NaN fails every rule)."""
    problems = [
        f"{name} must be {text}, got {getattr(config, name)!r}"
        for name, (text, ok) in rules.items()
        if getattr(config, name) is not None and not ok(getattr(config, name))
    ]
    if problems:
        raise SkytraceError(f"{type(config).__name__}: " + "; ".join(problems))


@dataclass(frozen=True)
class Frame:
    """One decoded frame: ``image`` is (H, W) uint8 gray or (H, W, 3) uint8 RGB.

    ``index`` counts frames from the start of the video, ``t_s`` is its presentation time
    in seconds from the first frame.
    """

    index: int
    t_s: float
    image: np.ndarray


@dataclass(frozen=True)
class Burst:
    """``frames``: consecutive frames ending at the sample time ``t_s`` (the last one)."""

    t_s: float
    frames: tuple[Frame, ...]


@dataclass(frozen=True)
class VideoInfo:
    """What :func:`skytrace.io.video.probe` reads off a video file before decoding it."""

    path: str
    width: int  # pixels, after rotation
    height: int
    fps: float  # nominal (average) frame rate
    duration_s: float
    frame_count: int  # from the container when it knows, else estimated from duration
    rotation_deg: int  # display rotation applied to frames, counter-clockwise
    codec: str
    metadata: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of ``width_px`` x ``height_px``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width_px: int
    height_px: int
    source: IntrinsicsSource = "given"

    def __post_init__(self) -> None:
        if not all(np.isfinite((self.fx, self.fy, self.cx, self.cy))):
            raise SkytraceError(
                f"intrinsics must be finite numbers, got fx={self.fx}, fy={self.fy}, "
                f"cx={self.cx}, cy={self.cy}"
            )
        if not (self.fx > 0 and self.fy > 0):
            raise SkytraceError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width_px <= 0 or self.height_px <= 0:
            raise SkytraceError("image size must be positive")
        # A principal point off the sensor is a typo or intrinsics of another camera.
        if not (0 <= self.cx <= self.width_px and 0 <= self.cy <= self.height_px):
            raise SkytraceError(
                f"principal point ({self.cx:g}, {self.cy:g}) lies outside the "
                f"{self.width_px}x{self.height_px} image; cx, cy are pixels of this video"
            )

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov_deg(self) -> float:
        return float(np.degrees(2.0 * np.arctan(self.width_px / (2.0 * self.fx))))

    def to_dict(self) -> dict[str, float | int | str]:
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width_px": self.width_px,
            "height_px": self.height_px,
            "hfov_deg": round(self.hfov_deg, 3),
            "source": self.source,
        }


@dataclass(frozen=True)
class Detections:
    """Boxes found in one frame by one or more experts, one row per box.

    ``xyxy_px`` is (N, 4) float32 in pixels, ``confidence`` (N,) float32 in
    [0, 1] and ``expert`` (N,) the name of the expert that produced each row,
    so fusion can count how many distinct experts support a cluster.
    """

    xyxy_px: np.ndarray
    confidence: np.ndarray
    expert: np.ndarray
    frame_index: int = -1
    t_s: float = float("nan")

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "xyxy_px", np.asarray(self.xyxy_px, dtype=np.float32).reshape(-1, 4)
        )
        object.__setattr__(
            self, "confidence", np.asarray(self.confidence, dtype=np.float32).reshape(-1)
        )
        object.__setattr__(self, "expert", np.asarray(self.expert, dtype=object).reshape(-1))
        n = len(self.xyxy_px)
        if len(self.confidence) != n or len(self.expert) != n:
            raise ValueError(
                f"Detections fields disagree in length: xyxy {n}, confidence "
                f"{len(self.confidence)}, expert {len(self.expert)}"
            )

    @classmethod
    def empty(cls, frame_index: int = -1, t_s: float = float("nan")) -> Detections:
        return cls(
            np.zeros((0, 4), np.float32),
            np.zeros(0, np.float32),
            np.zeros(0, object),
            frame_index,
            t_s,
        )

    @classmethod
    def from_boxes(
        cls,
        xyxy_px: ArrayLike,
        confidence: ArrayLike,
        expert: str,
        frame_index: int = -1,
        t_s: float = float("nan"),
    ) -> Detections:
        """Boxes of a single expert; ``expert`` is stamped on every row."""
        xyxy = np.asarray(xyxy_px, dtype=np.float32).reshape(-1, 4)
        conf = np.asarray(confidence, dtype=np.float32)
        names = np.empty(len(xyxy), dtype=object)
        # fill() stores the one name in every row; np.full would make a str per row (through
        # a unicode array), and the clip's record of raw boxes kept them all: 60 B a box.
        names.fill(sys.intern(str(expert)))
        return cls(xyxy, conf, names, frame_index, t_s)

    @classmethod
    def concat(cls, parts: Sequence[Detections]) -> Detections:
        if not parts:
            return cls.empty()
        return cls(
            np.concatenate([p.xyxy_px for p in parts]),
            np.concatenate([p.confidence for p in parts]),
            np.concatenate([p.expert for p in parts]),
            parts[0].frame_index,
            parts[0].t_s,
        )

    def __len__(self) -> int:
        return len(self.xyxy_px)

    def __getitem__(self, index: np.ndarray | slice | int) -> Detections:
        if isinstance(index, int | np.integer):
            index = slice(int(index), int(index) + 1)
        return Detections(
            self.xyxy_px[index],
            self.confidence[index],
            self.expert[index],
            self.frame_index,
            self.t_s,
        )

    @property
    def centers_px(self) -> np.ndarray:
        return np.stack(
            [
                (self.xyxy_px[:, 0] + self.xyxy_px[:, 2]) / 2,
                (self.xyxy_px[:, 1] + self.xyxy_px[:, 3]) / 2,
            ],
            axis=1,
        )


@dataclass(frozen=True, slots=True)  # one a frame, kept for the whole clip: no __dict__ each
class FusedBox:
    """The consensus box of one frame, or none (``xyxy_px`` all NaN, ``support`` 0)."""

    frame_index: int
    t_s: float
    xyxy_px: np.ndarray  # (4,) float64, pixels
    confidence: float
    support: int  # distinct experts in the winning cluster

    @property
    def found(self) -> bool:
        return self.support > 0


@dataclass(frozen=True)
class Track2D:
    """A per-frame 2D track of one drone.

    All arrays have length T (frames of the clip). Frames without an accepted
    box hold NaN in the box columns and ``support`` 0. ``center_px`` (T, 2) is
    the B-spline-smoothed box centre where a spline segment covers the frame.
    """

    frame_index: np.ndarray  # (T,) int
    t_s: np.ndarray  # (T,) float, seconds
    xyxy_px: np.ndarray  # (T, 4) fused box, pixels
    confidence: np.ndarray  # (T,)
    support: np.ndarray  # (T,) int
    center_px: np.ndarray  # (T, 2) smoothed centre, pixels
    size_px: np.ndarray  # (T, 2) smoothed (w, h), pixels

    def __post_init__(self) -> None:
        t = len(self.frame_index)
        _check_shape("xyxy_px", self.xyxy_px, (t, 4))
        _check_shape("center_px", self.center_px, (t, 2))
        _check_shape("size_px", self.size_px, (t, 2))

    def __len__(self) -> int:
        return len(self.frame_index)

    @property
    def measured(self) -> np.ndarray:
        return self.support > 0

    @property
    def observed_center_px(self) -> np.ndarray:
        """(T, 2) the centre a measurement reports: smoothed where the spline covers the
        frame, else the fused box's own centre; NaN in frames without a box."""
        center = np.where(np.isfinite(self.center_px), self.center_px, boxes.centers(self.xyxy_px))
        return np.where(self.measured[:, None], center, np.nan)


@dataclass(frozen=True)
class Track3D:
    """A 3D trajectory in the camera frame (metres, x right, y down, z forward).

    ``state`` is (T, 6) [X, Y, Z, VX, VY, VZ] (m, m/s), ``covariance`` (T, 6, 6).
    ``measured`` marks frames whose measurement was used by the filter (not
    missing and not gated out); other frames are predictions.
    """

    frame_index: np.ndarray
    t_s: np.ndarray
    state: np.ndarray
    covariance: np.ndarray
    measured: np.ndarray
    raw_depth_m: np.ndarray  # (T,) the unfiltered cue z = f_y H / h, NaN where no box

    def __post_init__(self) -> None:
        t = len(self.frame_index)
        _check_shape("state", self.state, (t, 6))
        _check_shape("covariance", self.covariance, (t, 6, 6))

    def __len__(self) -> int:
        return len(self.frame_index)

    @property
    def position_m(self) -> np.ndarray:
        return self.state[:, :3]

    @property
    def sigma_m(self) -> np.ndarray:
        """(T, 3) one-sigma position uncertainty per axis, metres."""
        return np.sqrt(np.maximum(np.diagonal(self.covariance, axis1=1, axis2=2)[:, :3], 0.0))


@dataclass(frozen=True)
class ClipLabel:
    """What a clip shows, and where each part of that came from.

    ``category`` is drone, bird, airplane, helicopter, clutter or uncertain (the crop
    vote); ``drone_class`` the catalog slug that sets the size prior (``generic`` for a
    drone of unknown type); ``votes`` the tally of categories over the sampled crops and
    ``samples`` every vote as (frame, t_s, category, confidence, drone type).
    ``dropped`` says why the track was removed (it voted non-drone, or uncertain with mostly
    non-drone crops), else None.
    """

    drone_class: str
    confidence: float
    source: Literal["given", "classifier", "prior"]
    votes: dict[str, int] = field(default_factory=dict)
    category: str = "uncertain"
    category_confidence: float = 0.0
    classifier: str | None = None
    samples: tuple[tuple[int, float, str, float, str], ...] = ()
    dropped: str | None = None
    voted_class: str | None = None  # the classifier's type vote, even where one was given
    # A type the catalog lacks, sized by the classifier (the paper's g_size): its name and
    # tip-to-tip width in metres; the size prior is the generic one scaled to that width.
    sized_type: tuple[str, float] | None = None
    size_note: str | None = None  # why a g_size answer was not used, when one was refused
    # Fused boxes emptied because their crop was no drone (ClassifyConfig.box_min_drone_p).
    boxes_not_drone: int = 0


@dataclass(frozen=True)
class ExpertBoxes:
    """Every expert's raw boxes over a clip, one row per box, sorted by frame.

    ``frame_index`` (N,) int64, ``xyxy_px`` (N, 4) float32 in pixels, ``confidence`` (N,)
    float32 in [0, 1], ``expert`` (N,) the name of the expert that gave the box.
    """

    frame_index: np.ndarray
    xyxy_px: np.ndarray
    confidence: np.ndarray
    expert: np.ndarray

    @classmethod
    def from_frames(cls, per_frame: Sequence[Detections]) -> ExpertBoxes:
        """Stack per-frame detections (each with its ``frame_index`` set)."""
        counts = [len(d) for d in per_frame]
        frames = np.repeat(np.array([d.frame_index for d in per_frame], np.int64), counts)
        boxes_ = Detections.concat(list(per_frame))
        return cls(frames, boxes_.xyxy_px, boxes_.confidence, boxes_.expert)

    @classmethod
    def concat(cls, parts: Sequence[ExpertBoxes]) -> ExpertBoxes:
        if not parts:
            return cls.from_frames([])
        return cls(
            np.concatenate([p.frame_index for p in parts]),
            np.concatenate([p.xyxy_px for p in parts]),
            np.concatenate([p.confidence for p in parts]),
            np.concatenate([p.expert for p in parts]),
        )

    def __len__(self) -> int:
        return len(self.frame_index)


class ExpertBoxesRecorder:
    """Collects every frame's raw detections while frames stream (``append``, as a list's),
    packed into :class:`ExpertBoxes` columns every ``chunk_frames`` frames.

    A :class:`Detections` object per frame costs about 1.5 kB however few its boxes; kept
    so, a 300 s clip's resident memory grew 21 MB from 25 s to 200 s in, packed 12 MB.
    Packed, a box costs 36 bytes.
    """

    def __init__(self, chunk_frames: int = 256) -> None:
        self.chunk_frames = chunk_frames
        self._packed: list[ExpertBoxes] = []
        self._pending: list[Detections] = []

    def append(self, detections: Detections) -> None:
        self._pending.append(detections)
        if len(self._pending) >= self.chunk_frames:
            self._pack()

    def _pack(self) -> None:
        if self._pending:
            self._packed.append(ExpertBoxes.from_frames(self._pending))
            self._pending = []

    def boxes(self) -> ExpertBoxes:
        """Every box appended so far, in order."""
        self._pack()
        self._packed = [ExpertBoxes.concat(self._packed)]
        return self._packed[0]


@dataclass(frozen=True)
class CameraMotion:
    """What the static-view test saw over a clip: how many frame pairs it measured, their
    median rotation (°/s), the share it judged static, and whether the clip is static
    (at least half its measured pairs; a clip with nothing to measure counts as static)."""

    pairs: int
    median_deg_s: float
    static_share: float

    @property
    def static(self) -> bool:
        return self.pairs == 0 or self.static_share >= 0.5

    def to_dict(self) -> dict[str, Any]:
        return {
            "static": self.static,
            "pairs": self.pairs,
            "median_deg_s": None if self.pairs == 0 else round(self.median_deg_s, 3),
            "static_share": None if self.pairs == 0 else round(self.static_share, 3),
        }

    def warning(self) -> str | None:
        """One line for the user when the camera turned, else None."""
        if self.static:
            return None
        return (
            f"the camera turns ({self.median_deg_s:.1f}°/s median; {1 - self.static_share:.0%} "
            f"of {self.pairs} frame pairs 0.5 s apart not static): skytrace assumes a static "
            "camera, so this trajectory is in a turning camera's frame (acquisition keeps "
            "static-view segments only)"
        )


@dataclass(frozen=True)
class LabelResult:
    """Everything ``skytrace label`` found in one video, before it is written anywhere."""

    video: VideoInfo
    intrinsics: Intrinsics
    label: ClipLabel
    track2d: Track2D
    track3d: Track3D
    detections_per_expert: dict[str, int]
    seconds: dict[str, float]  # wall time per stage
    parameters: dict[str, Any] = field(default_factory=dict)  # every setting used (label.json)
    expert_boxes: ExpertBoxes | None = None  # each expert's raw boxes (the dataset's frames table)
    camera_motion: CameraMotion | None = None  # whether the camera held still

    @property
    def frames(self) -> int:
        return len(self.track2d)

    def to_arrow(self) -> Any:
        """The per-frame trajectory as a ``pyarrow.Table`` (the columns, units and metadata
        of ``trajectory.parquet``)."""
        from skytrace.io.dataset import trajectory_table

        return trajectory_table(self)

    def to_pandas(self) -> Any:
        """The per-frame trajectory as a ``pandas.DataFrame`` (NaN where a value is empty)."""
        try:
            import pandas  # noqa: F401 - pyarrow's own message names no way out
        except ImportError:
            raise SkytraceError("to_pandas needs pandas: pip install 'skytrace[pandas]'") from None
        return self.to_arrow().to_pandas()

    def write(self, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
        """Write ``trajectory.csv``, ``trajectory.parquet`` and ``label.json`` into ``out_dir``."""
        from skytrace.io.dataset import write_outputs

        return write_outputs(self, self.parameters, Path(out_dir))


@dataclass(frozen=True)
class FrameScore:
    """What a frame scorer says about one sampled frame (all scores in [0, 1] unless noted).

    ``relevance`` is the winning visibility prompt's share (softmax over the
    visibility prompts, or the offline scorer's equivalent), ``drone_visible``
    whether that prompt describes a visible drone, ``visibility_margin`` the
    max − min share over the prompts (the paper's confidence; a frame with a
    margin below τ is dropped). ``static_confidence`` in [-1, 1] is the
    static-view share minus the dynamic-view share.
    """

    t_s: float
    relevance: float
    drone_visible: bool
    visibility_margin: float
    static_confidence: float
    extra: dict[str, float] = field(default_factory=dict)
