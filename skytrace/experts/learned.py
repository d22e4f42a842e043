"""Learned detection experts: open-vocabulary detectors prompted with text ("a drone").

``owlv2`` (OWLv2, Google, Apache-2.0 weights) and ``grounding-dino`` (Grounding DINO,
IDEA, Apache-2.0 weights) through Hugging Face transformers. Each holds its model (real
state), imports torch and transformers on first use, never downloads (weights come from
a local folder or the Hugging Face cache: ``local_files_only``), and detects frames in
batches of ``batch_size`` (:func:`skytrace.labelling.track2d.detect_and_fuse` hands it
whole chunks) on ``device`` (``auto``: cuda, then mps, then cpu), in half precision on a
GPU when ``half``.

Boxes are decoded here from the models' raw outputs, so the pixel frame is explicit:
OWLv2 predicts (cx, cy, w, h) normalised to the image padded to a square at the bottom
and right, Grounding DINO normalised to the image itself; both become (x0, y0, x1, y1)
pixels of the frame, clipped to it. A box's confidence is its best prompt's probability.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.special import expit

from skytrace.experts.base import ConsensusFeed
from skytrace.types import AT_LEAST_ONE, Detections, Frame, Rule, SkytraceError, check_fields

DEFAULT_PROMPTS = ("a drone", "a quadcopter")
_PROBABILITY: Rule = ("in [0, 1]", lambda v: 0.0 <= v <= 1.0)


@dataclass(frozen=True, kw_only=True)
class DetectorConfig:
    model: str = ""  # a folder or a hub id already in the cache; the adapter sets the default
    prompts: tuple[str, ...] = DEFAULT_PROMPTS
    threshold: float = 0.1  # probability a box needs (OWLv2: per prompt; DINO: box threshold)
    text_threshold: float = 0.25  # Grounding DINO: the prompt tokens' probability
    max_boxes: int = 6  # per frame, best first
    batch_size: int = 8
    device: str = "auto"  # auto | cuda | cuda:1 | mps | cpu
    half: bool = True  # float16 on cuda

    def __post_init__(self) -> None:
        check_fields(
            self,
            threshold=_PROBABILITY,
            text_threshold=_PROBABILITY,
            max_boxes=AT_LEAST_ONE,
            batch_size=AT_LEAST_ONE,
        )
        if not self.prompts or not all(isinstance(p, str) and p.strip() for p in self.prompts):
            raise SkytraceError('prompts: give at least one text prompt, e.g. ["a drone"]')


def _missing() -> SkytraceError:
    return SkytraceError(
        "learned experts need torch and transformers: pip install 'skytrace[detectors]'"
    )


def weights_error(name: str, model_id: str, exc: Exception, table: str) -> SkytraceError:
    """The one-line error for a transformers model that would not load: a folder that holds
    no loadable model, or a hub id whose weights are not on this machine (never fetched)."""
    first = (str(exc).splitlines() or [type(exc).__name__])[0]
    if Path(model_id).exists():
        return SkytraceError(f"{name}: cannot load the model in {model_id} ({first[:200]})")
    return SkytraceError(
        f"{name}: no weights for {model_id!r} on this machine ({first[:160]}); skytrace never "
        f"downloads at run time: fetch them once with 'huggingface-cli download {model_id}' "
        f'or give {table} model = "/path/to/folder"'
    )


def pick_device(torch: Any, wanted: str) -> str:
    if wanted != "auto":
        return wanted
    if torch.cuda.is_available():
        return "cuda"
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        return "mps"
    return "cpu"


@dataclass
class _TextPromptedDetector:
    """What OWLv2 and Grounding DINO share: loading, batching, device, decoding to pixels."""

    config: DetectorConfig = field(default_factory=DetectorConfig)
    name: str = ""
    wants_rgb = True  # the models were trained on colour images
    default_model = ""
    _loaded: Any = field(default=None, init=False, repr=False)

    @property
    def batch_size(self) -> int:
        return self.config.batch_size

    def _model_id(self) -> str:
        return self.config.model or self.default_model

    def _load(self) -> Any:
        if self._loaded is not None:
            return self._loaded
        try:
            import torch
            import transformers
        except ImportError:
            raise _missing() from None
        device = pick_device(torch, self.config.device)
        model_id = self._model_id()
        transformers.utils.logging.disable_progress_bar()  # one bar per clip is noise
        from skytrace.models import PRETRAINED_LOCK

        dtype = torch.float16 if self.config.half and device.startswith("cuda") else torch.float32
        with PRETRAINED_LOCK:
            try:
                processor = transformers.AutoProcessor.from_pretrained(
                    model_id, local_files_only=True
                )
                net = self._model_class(transformers).from_pretrained(
                    model_id, local_files_only=True
                )
            except (OSError, ValueError) as exc:
                raise weights_error(self.name, model_id, exc, f"[experts.{self.name}]") from None
            net = net.to(device=device, dtype=dtype).eval()
        self._loaded = (torch, net, processor, device, dtype)
        return self._loaded

    def _model_class(self, transformers: Any) -> Any:
        raise NotImplementedError

    def detect(self, frames: Iterable[Frame], consensus: ConsensusFeed) -> Iterator[Detections]:
        """The streaming form of the protocol, one frame at a time (``detect_batch`` is faster)."""
        for frame in frames:
            yield self.detect_batch([frame])[0]

    def detect_batch(self, frames: Sequence[Frame]) -> list[Detections]:
        """Detections of each frame of ``frames`` (RGB or grey images, pixels)."""
        if not frames:
            return []
        torch, net, processor, device, dtype = self._load()
        images = [rgb(f.image) for f in frames]
        inputs = self._inputs(processor, images)
        inputs = {
            k: (v.to(device=device, dtype=dtype) if v.is_floating_point() else v.to(device))
            for k, v in inputs.items()
            if hasattr(v, "to")
        }
        with torch.inference_mode():
            outputs = net(**inputs)
        scores, boxes = self._decode(outputs, inputs, images)
        return [self._detections(f, s, b) for f, s, b in zip(frames, scores, boxes, strict=True)]

    def _inputs(self, processor: Any, images: list[np.ndarray]) -> dict[str, Any]:
        raise NotImplementedError

    def _decode(
        self, outputs: Any, inputs: dict[str, Any], images: list[np.ndarray]
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        raise NotImplementedError

    def _detections(self, frame: Frame, scores: np.ndarray, xyxy: np.ndarray) -> Detections:
        keep = scores >= self.config.threshold
        return best_boxes(frame, scores[keep], xyxy[keep], self.name, self.config.max_boxes)


def best_boxes(
    frame: Frame, scores: np.ndarray, xyxy: np.ndarray, expert: str, max_boxes: int
) -> Detections:
    """The ``max_boxes`` best-scored boxes (x0, y0, x1, y1 frame pixels), clipped to the
    frame; boxes under a pixel wide or tall after clipping are dropped."""
    h, w = frame.image.shape[:2]
    order = np.argsort(-scores, kind="stable")[:max_boxes]
    xyxy = np.clip(xyxy[order], 0.0, [w, h, w, h])
    ok = (xyxy[:, 2] - xyxy[:, 0] >= 1.0) & (xyxy[:, 3] - xyxy[:, 1] >= 1.0)
    return Detections.from_boxes(
        xyxy[ok], scores[order][ok], expert, frame_index=frame.index, t_s=frame.t_s
    )


def rgb(image: np.ndarray) -> np.ndarray:
    """A colour view of a grey or RGB frame (grey repeated in three channels)."""
    return np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image


def _cxcywh_to_xyxy(b: np.ndarray) -> np.ndarray:
    return np.concatenate([b[..., :2] - b[..., 2:] / 2, b[..., :2] + b[..., 2:] / 2], axis=-1)


@dataclass
class Owlv2Expert(_TextPromptedDetector):
    """OWLv2 (``google/owlv2-base-patch16-ensemble``): a box per image patch, scored
    against every prompt."""

    name: str = "owlv2"
    default_model = "google/owlv2-base-patch16-ensemble"

    def _model_class(self, transformers: Any) -> Any:
        return transformers.Owlv2ForObjectDetection

    def _inputs(self, processor: Any, images: list[np.ndarray]) -> dict[str, Any]:
        prompts = [list(self.config.prompts)] * len(images)
        images = [self._square(processor, img) for img in images]
        # OWL pads every prompt to its text context (16 tokens), as it was trained.
        length = int(self._loaded[1].config.text_config.max_position_embeddings)
        out: dict[str, Any] = processor(
            text=prompts,
            images=images,
            return_tensors="pt",
            padding="max_length",
            truncation=True,
            max_length=length,
        )
        return out

    @staticmethod
    def _square(processor: Any, image: np.ndarray) -> np.ndarray:
        """The frame padded bottom/right to a square with OWLv2's grey (0.5) and shrunk to
        the model's input side with area averaging, as the processor would, but in OpenCV:
        the processor does it in float at full size (360 ms a 720p frame on a CPU core)."""
        import cv2

        size = processor.image_processor.size
        side_in = int(size.get("height", size.get("shortest_edge", 960)))
        h, w = image.shape[:2]
        side = max(h, w)
        square = np.full((side, side, 3), 128, np.uint8)
        square[:h, :w] = image
        return cv2.resize(square, (side_in, side_in), interpolation=cv2.INTER_AREA)

    def _decode(
        self, outputs: Any, inputs: dict[str, Any], images: list[np.ndarray]
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        logits = outputs.logits.float().cpu().numpy()  # (B, patches, prompts)
        boxes = outputs.pred_boxes.float().cpu().numpy()  # (B, patches, 4), padded square
        scores = expit(logits.max(axis=-1))
        out_boxes = []
        for img, b in zip(images, boxes, strict=True):
            side = float(max(img.shape[:2]))  # the processor pads bottom/right to a square
            out_boxes.append(_cxcywh_to_xyxy(b) * side)
        return list(scores), out_boxes


@dataclass
class GroundingDinoExpert(_TextPromptedDetector):
    """Grounding DINO (``IDEA-Research/grounding-dino-tiny``): 900 queries matched to the
    prompt's tokens; a box counts when its best token passes ``text_threshold`` too."""

    name: str = "grounding-dino"
    default_model = "IDEA-Research/grounding-dino-tiny"

    def _model_class(self, transformers: Any) -> Any:
        return transformers.GroundingDinoForObjectDetection

    def _inputs(self, processor: Any, images: list[np.ndarray]) -> dict[str, Any]:
        # One caption, prompts separated by " . " as the model was trained.
        text = " . ".join(p.strip().rstrip(".") for p in self.config.prompts) + " ."
        out: dict[str, Any] = processor(
            images=images, text=[text] * len(images), return_tensors="pt"
        )
        return out

    def _decode(
        self, outputs: Any, inputs: dict[str, Any], images: list[np.ndarray]
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        probs = expit(outputs.logits.float().cpu().numpy())  # (B, Q, tokens)
        mask = inputs.get("attention_mask")
        if mask is not None:  # padding tokens (and the logits' padding to max_text_len) cannot vote
            given = mask.cpu().numpy().astype(bool)
            m = np.zeros(probs.shape[::2], bool)  # (B, max_text_len)
            n = min(given.shape[1], m.shape[1])
            m[:, :n] = given[:, :n]
            probs = np.where(m[:, None, :], probs, 0.0)
        best = probs.max(axis=-1)  # (B, Q)
        best = np.where(best >= self.config.text_threshold, best, 0.0)
        boxes = outputs.pred_boxes.float().cpu().numpy()  # (B, Q, 4), normalised to the image
        out_boxes = [
            _cxcywh_to_xyxy(b) * np.array([w, h, w, h], float)
            for b, (h, w) in zip(boxes, (img.shape[:2] for img in images), strict=True)
        ]
        return list(best), out_boxes
