"""Segment Anything as a box segmenter (``[experts.NAME.segment] method = "sam"``).

SAM (Meta, Apache-2.0 weights: ``facebook/sam-vit-base``, ``-large``, ``-huge``, or
``facebook/slimsam-77-uniform`` for a CPU) or SAM 2 (``facebook/sam2.1-hiera-tiny`` and
larger: the model folder's config says which) through Hugging Face transformers. Each box of a
frame is a prompt; the frame is encoded once for all its boxes, frames in batches of
``batch_size``. The mask SAM returns for a box, at the frame's resolution, replaces the box
by its extent (:func:`skytrace.experts.segment.tighten_to_mask`), so rotor blur and the
sky around a 12 px drone stop counting as drone. Like the learned experts it never
downloads (``local_files_only``) and picks ``device`` as they do.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from skytrace.experts.learned import pick_device, rgb, weights_error
from skytrace.experts.segment import tighten_to_mask
from skytrace.types import AT_LEAST_ONE, Detections, Frame, Rule, SkytraceError, check_fields

_MARGIN: Rule = ("in [0, 2]", lambda v: 0.0 <= v <= 2.0)


# Loaded models by (model, device, dtype): held for the process, like an expert's own.
_SHARED: dict[tuple[str, str, str], Any] = {}


@dataclass(frozen=True, kw_only=True)
class SamSegmentConfig:
    model: str = "facebook/sam-vit-base"  # a folder or a hub id already in the cache
    # How far (a fraction of the box's side) a mask may reach beyond the box it came from.
    margin: float = 0.25
    min_mask_px: int = 4  # fewer mask pixels than this inside the window: the box is kept
    batch_size: int = 4  # frames per image-encoder call
    device: str = "auto"  # auto | cuda | cuda:1 | mps | cpu
    half: bool = True  # float16 on cuda

    def __post_init__(self) -> None:
        check_fields(self, margin=_MARGIN, min_mask_px=AT_LEAST_ONE, batch_size=AT_LEAST_ONE)


@dataclass
class SamSegmenter:
    config: SamSegmentConfig = field(default_factory=SamSegmentConfig)
    _loaded: Any = field(default=None, init=False, repr=False)

    @property
    def batch_size(self) -> int:
        return self.config.batch_size

    def _load(self) -> Any:
        if self._loaded is not None:
            return self._loaded
        try:
            import torch
            import transformers
        except ImportError:
            raise SkytraceError(
                "sam segmentation needs torch and transformers: pip install 'skytrace[detectors]'"
            ) from None
        model_id = self.config.model
        device = pick_device(torch, self.config.device)
        dtype = torch.float16 if self.config.half and device.startswith("cuda") else torch.float32
        key = (model_id, device, str(dtype))
        if key in _SHARED:  # several experts' boxes segmented by one model in memory
            self._loaded = _SHARED[key]
            return self._loaded
        transformers.utils.logging.disable_progress_bar()  # one bar per clip is noise
        from skytrace.models import PRETRAINED_LOCK

        with PRETRAINED_LOCK:
            try:
                kind = transformers.AutoConfig.from_pretrained(model_id, local_files_only=True)
                processor_class: Any
                model_class: Any
                if kind.model_type == "sam2":
                    processor_class = transformers.Sam2Processor
                    model_class = transformers.Sam2Model
                else:
                    processor_class = transformers.SamProcessor
                    model_class = transformers.SamModel
                processor = processor_class.from_pretrained(model_id, local_files_only=True)
                net: Any = model_class.from_pretrained(model_id, local_files_only=True)
            except (OSError, ValueError) as exc:
                raise weights_error("sam", model_id, exc, "[experts.NAME.segment]") from None
            net = net.to(device=device, dtype=dtype).eval()
        self._loaded = _SHARED[key] = (torch, net, processor, device, dtype)
        return self._loaded

    def tighten(
        self, frames: Sequence[Frame], detections: Sequence[Detections]
    ) -> list[Detections]:
        """Every box of ``detections[i]`` tightened to its mask in ``frames[i]``."""
        out = list(detections)
        todo = [i for i, d in enumerate(detections) if len(d)]
        if not todo:
            return out
        torch, net, processor, device, dtype = self._load()
        images = [rgb(frames[i].image) for i in todo]
        # One prompt tensor for the batch: frames with fewer boxes repeat their first.
        n = max(len(detections[i]) for i in todo)
        prompts = []
        for i in todo:
            boxes = detections[i].xyxy_px.astype(float).tolist()
            prompts.append(boxes + [boxes[0]] * (n - len(boxes)))
        inputs = processor(images=images, input_boxes=prompts, return_tensors="pt")
        with torch.inference_mode():
            result = net(
                pixel_values=inputs["pixel_values"].to(device=device, dtype=dtype),
                input_boxes=inputs["input_boxes"].to(device=device, dtype=dtype),
                multimask_output=False,
            )
        low_res = result.pred_masks.float().cpu()
        if "reshaped_input_sizes" in inputs:  # SAM: resized to the longest side, then padded
            masks = processor.image_processor.post_process_masks(
                low_res, inputs["original_sizes"], inputs["reshaped_input_sizes"]
            )
        else:  # SAM 2: resized to the model's square input
            masks = processor.post_process_masks(low_res, inputs["original_sizes"])
        for k, i in enumerate(todo):
            d = detections[i]
            frame_masks = masks[k][:, 0].numpy()  # (boxes, H, W) bool, frame pixels
            boxes = np.stack(
                [
                    tighten_to_mask(
                        box,
                        frame_masks[j],
                        margin=self.config.margin,
                        min_mask_px=self.config.min_mask_px,
                    )
                    for j, box in enumerate(d.xyxy_px)
                ]
            )
            out[i] = replace(d, xyxy_px=boxes)
        return out
