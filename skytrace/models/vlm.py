"""The ``vlm`` crop classifier: any OpenAI-compatible vision chat model (paper IV-A: GPT-4o).

Each crop is sent as a PNG (data URL) with the catalog's type names; the model must
answer one JSON object ``{"category": ..., "drone_type": ..., "confidence": 0-1}``,
validated with pydantic. A malformed answer is asked again (``attempts`` in all); an
HTTP error the client's own retries did not clear, a timeout, or answers that never
validate make that crop *uncertain* (all probabilities zero) rather than a guess. A
``drone_type`` outside the catalog counts as a drone of unknown type (``generic``); its
``width_m`` (the paper's g_size) is kept in :attr:`VlmCropClassifier.type_sizes`, marked
accepted only inside :data:`~skytrace.labelling.drones.PLAUSIBLE_WIDTH_M`.
Works with OpenAI, or Qwen2.5-VL / LLaVA served by vLLM, Ollama or llama.cpp.
"""

from __future__ import annotations

import base64
import json
import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from skytrace.labelling.drones import PLAUSIBLE_WIDTH_M
from skytrace.models.chat import (
    ChatConfig,
    ChatError,
    OpenAIChat,
    first_line,
    parse_json_object,
    validate_answer,
)

log = logging.getLogger(__name__)

SYSTEM = (
    "You classify small image crops cut around objects that a ground camera saw in the sky. "
    "Answer with one JSON object only: "
    '{"category": one of "drone", "bird", "airplane", "helicopter", "clutter"; '
    '"drone_type": one of the listed drone types; for a drone of another type, its make and '
    'model if you can tell, else "unknown"; '
    '"confidence": your confidence in the category, 0 to 1; '
    '"width_m": only for a drone whose type is not listed, its tip-to-tip width in metres, '
    "propellers included}. "
    '"clutter" is anything that is not a flying object (clouds, glare, branches, insects).'
)


@dataclass
class VlmCropClassifier:
    """Ask a vision chat model about each crop; see the module docstring."""

    chat: ChatConfig = field(default_factory=lambda: ChatConfig(model="gpt-4o"))
    attempts: int = 3
    crop_px: int = 128
    context: float = 2.5
    name: str = "vlm"
    _client: Any = field(default=None, init=False, repr=False)
    #: (type name, width in metres, accepted) for every answer naming a type the catalog
    #: lacks with a size: what :func:`skytrace.labelling.classify.sized_type` votes on.
    type_sizes: list[tuple[str, float, bool]] = field(default_factory=list, init=False)

    @property
    def drone_types(self) -> tuple[str, ...]:
        from skytrace.labelling import drones

        return drones.named_types()

    @property
    def crop_spec(self) -> tuple[int, float]:
        """(side in pixels, context factor) of the crops (see :func:`~skytrace.models.patch.crop_patch`)."""
        return self.crop_px, self.context

    def crop(self, gray: np.ndarray, xyxy_px: np.ndarray) -> np.ndarray:
        from skytrace.models.patch import crop_patch

        return crop_patch(gray, xyxy_px, self.crop_px, self.context)

    def predict(self, crops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from skytrace.labelling.classify import CATEGORIES

        if self._client is None:
            self._client = OpenAIChat(self.chat)
        cat_p = np.zeros((len(crops), len(CATEGORIES)))
        type_p = np.zeros((len(crops), len(self.drone_types)))
        for i, crop in enumerate(crops):
            answer = self.ask(crop)
            if answer is None:
                continue  # uncertain: no probability anywhere
            category, kind, confidence, width_m = answer
            k = CATEGORIES.index(category)
            cat_p[i] = (1.0 - confidence) / (len(CATEGORIES) - 1)
            cat_p[i, k] = confidence
            if category == "drone" and kind in self.drone_types:
                type_p[i, self.drone_types.index(kind)] = 1.0
            elif category == "drone" and kind not in ("", "unknown") and width_m is not None:
                lo, hi = PLAUSIBLE_WIDTH_M
                self.type_sizes.append((kind, width_m, lo <= width_m <= hi))
        return cat_p, type_p

    def messages(self, crop: np.ndarray) -> list[dict[str, Any]]:
        import cv2

        ok, png = cv2.imencode(".png", crop)
        if not ok:
            raise ValueError("cannot encode the crop as PNG")
        url = "data:image/png;base64," + base64.b64encode(png.tobytes()).decode("ascii")
        from skytrace.labelling import drones

        types = ", ".join(f"{s} ({drones.get(s).name})" for s in self.drone_types)
        return [
            {"role": "system", "content": SYSTEM},
            {
                "role": "user",
                "content": [
                    {"type": "text", "text": f"Drone types: {types}."},
                    {"type": "image_url", "image_url": {"url": url}},
                ],
            },
        ]

    def ask(self, crop: np.ndarray) -> tuple[str, str, float, float | None] | None:
        """(category, drone type slug, another type's name or "unknown", confidence, width in
        metres or None), or None when no valid answer came."""
        messages = self.messages(crop)
        for _ in range(self.attempts):
            try:
                text = self._client.complete(messages)
            except ChatError as exc:
                log.info("%s: %s", self.chat.model, exc)
                return None  # the client has already retried what can be retried
            try:
                return _validate(parse_json_object(text))
            except ValueError as exc:
                log.info("%s: malformed answer: %s", self.chat.model, first_line(str(exc)))
                messages = [
                    *self.messages(crop),
                    {"role": "assistant", "content": text[:2000]},
                    {"role": "user", "content": "That was not valid. Reply with the JSON only."},
                ]
        return None


def _validate(obj: dict[str, Any]) -> tuple[str, str, float, float | None]:
    from pydantic import BaseModel, ConfigDict, Field

    from skytrace.labelling.classify import CATEGORIES

    class Answer(BaseModel):
        model_config = ConfigDict(extra="ignore")
        category: str
        drone_type: str = "unknown"
        confidence: float = Field(ge=0.0, le=1.0)
        width_m: float | None = Field(default=None, allow_inf_nan=False)

    a = validate_answer(Answer, obj)
    category = a.category.strip().lower()
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {json.dumps(a.category)}")
    return category, a.drone_type.strip().lower(), float(a.confidence), a.width_m
