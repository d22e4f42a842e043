"""The ``patch`` crop classifier: a small CNN that skytrace trains itself and ships.

The network sees a grey patch around the box, with context (``context`` times the box's
longer side, so a bird's wings or a helicopter's rotor fit), resized to ``size`` pixels
and standardised per patch (zero mean, unit variance), which makes visible and thermal
footage look alike to it. It sees the same window in the frames ``frame_lags_s`` seconds
before the current one too (a stack of channels, oldest first): a bird's wings beat and
an airplane crosses the window in a quarter of a second, a drone's shape holds still,
and one frame alone could not tell them apart. It runs through OpenCV's dnn module from
an ONNX file, so labelling needs no torch. The file and its metadata (classes, drone
types, patch geometry) live in ``skytrace/models/weights/``; ``skytrace train
classifier`` rebuilds them (:mod:`skytrace.models.train_patch`), and ``MODEL_CARD.md``
beside them says on what data and how well.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from skytrace.types import SkytraceError

WEIGHTS = "patch_classifier.onnx"
META = "patch_classifier.json"
STATE = "patch_classifier.pt"  # the same weights for torch, so tests can compare the two


def weights_dir() -> Path:
    return Path(str(resources.files("skytrace.models") / "weights"))


def crop_patch(gray: np.ndarray, xyxy_px: np.ndarray, size: int, context: float) -> np.ndarray:
    """(size, size) uint8: a square ``context`` times the box's longer side (+4 px) around its
    centre, edge pixels replicated where it leaves the frame, resized with area averaging."""
    import cv2

    x0, y0, x1, y1 = (float(v) for v in xyxy_px)
    side = max(x1 - x0, y1 - y0) * context + 4.0
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    # An affine map from the square onto the output grid samples and pads in one call.
    scale = size / side
    m = np.array(
        [[scale, 0.0, size / 2 - scale * cx], [0.0, scale, size / 2 - scale * cy]], np.float64
    )
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    return cv2.warpAffine(gray, m, (size, size), flags=interp, borderMode=cv2.BORDER_REPLICATE)


def crop_stack(
    frames: Sequence[np.ndarray],
    xyxy_px: np.ndarray,
    size: int,
    context: float,
    shifts_px: np.ndarray | None = None,
) -> np.ndarray:
    """(K, size, size) uint8: :func:`crop_patch` of the same window in each of ``frames``,
    or, with ``shifts_px`` (K, 2), of the window moved back by frame k's shift (pixels)."""
    if shifts_px is None:
        return np.stack([crop_patch(g, xyxy_px, size, context) for g in frames])
    box = np.asarray(xyxy_px, np.float64)
    back = np.tile(np.asarray(shifts_px, np.float64), 2)  # (K, 4): dx, dy, dx, dy
    return np.stack(
        [crop_patch(g, box - d, size, context) for g, d in zip(frames, back, strict=True)]
    )


def standardise(crops: np.ndarray) -> np.ndarray:
    """(N, K, S, S) float32 network input from (N, S, S) or (N, K, S, S) uint8 crops: each
    stack minus its mean, over its std (+2 grey), one mean and std over all K frames so the
    change between them is kept."""
    x = np.asarray(crops, np.float32)
    if x.ndim == 3:
        x = x[:, None]
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    std = x.std(axis=(1, 2, 3), keepdims=True)
    return (x - mean) / (std + 2.0)


def as_stack(frames: np.ndarray | Sequence[np.ndarray], k: int) -> Sequence[np.ndarray]:
    """``k`` grey frames: a list of them as given, or a single (H, W) frame repeated."""
    if isinstance(frames, np.ndarray):
        return [frames] * k
    if len(frames) != k:
        raise ValueError(f"{len(frames)} frames given for a stack of {k}")
    return frames


@dataclass
class PatchClassifier:
    """The shipped network (or another ``folder`` holding the same two files)."""

    folder: str | None = None
    name: str = "patch"
    # 0.2 ms a crop on one core: cheap enough to check every fused box (ClassifyConfig).
    checks_every_box: ClassVar[bool] = True
    _net: Any = field(default=None, init=False, repr=False)
    _meta: dict[str, Any] = field(default_factory=dict, init=False, repr=False)

    def _load(self) -> None:
        if self._net is not None:
            return
        import cv2

        folder = Path(self.folder) if self.folder else weights_dir()
        onnx, meta = folder / WEIGHTS, folder / META
        if not onnx.exists() or not meta.exists():
            raise SkytraceError(
                f"no patch classifier in {folder} (needs {WEIGHTS} and {META}); "
                "build one with 'skytrace train classifier'"
            )
        self._meta = json.loads(meta.read_text())
        from skytrace.labelling.classify import CATEGORIES

        if tuple(self._meta.get("categories", ())) != CATEGORIES:
            raise SkytraceError(
                f"{meta}: categories {self._meta.get('categories')} are not skytrace's "
                f"{list(CATEGORIES)}; retrain with 'skytrace train classifier'"
            )
        self._net = cv2.dnn.readNetFromONNX(str(onnx))

    @property
    def drone_types(self) -> tuple[str, ...]:
        self._load()
        return tuple(self._meta["drone_types"])

    @property
    def categories(self) -> tuple[str, ...]:
        self._load()
        return tuple(self._meta["categories"])

    @property
    def crop_spec(self) -> tuple[int, float]:
        """(side in pixels, context factor) of :func:`crop_patch`: a served copy cuts the same."""
        self._load()
        return int(self._meta["size"]), float(self._meta["context"])

    @property
    def frame_lags_s(self) -> tuple[float, ...]:
        """Seconds before the current frame of each frame the crop stacks, oldest first
        (``(0.0,)``: the current frame only, as weights trained before stacks)."""
        self._load()
        return tuple(float(v) for v in self._meta.get("frame_lags_s", (0.0,)))

    def crop(
        self,
        frames: np.ndarray | Sequence[np.ndarray],
        xyxy_px: np.ndarray,
        shifts_px: np.ndarray | None = None,
    ) -> np.ndarray:
        """(K, S, S) uint8, K = len(frame_lags_s): ``frames`` is one grey frame per lag, or
        one grey (H, W) frame alone, then taken for every lag (an object that holds still);
        ``shifts_px``: see :func:`crop_stack`."""
        stack = as_stack(frames, len(self.frame_lags_s))
        return crop_stack(stack, xyxy_px, *self.crop_spec, shifts_px=shifts_px)

    def logits(self, crops: np.ndarray) -> np.ndarray:
        """(N, C + T) raw network outputs: category logits, then drone-type logits."""
        self._load()
        if len(crops) == 0:
            return np.zeros((0, len(self.categories) + len(self.drone_types)), np.float32)
        self._net.setInput(standardise(crops))
        return np.asarray(self._net.forward(), np.float32)

    def predict(self, crops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from scipy.special import softmax

        out = self.logits(crops)
        c = len(self.categories)
        return softmax(out[:, :c], axis=1), softmax(out[:, c:], axis=1)
