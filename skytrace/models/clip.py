"""CLIP-family frame scorers (``--scorer clip`` and ``open-clip``), paper IV-A.

``clip`` runs a CLIP-family model through Hugging Face transformers (CLIP,
SigLIP, MetaCLIP …; any model id or local folder). ``open-clip`` does the
same through open_clip. Both import their backend on first use.

CLIP's raw cosine similarities sit near 0.2–0.35 whatever the image, so the
paper's thresholds (margin τ = 0.3, relevance ≥ 0.7, static ≥ 0.3) are applied
to scores normalised over each prompt set: the softmax of the model's own
scaled logits (``logit_scale · cos`` for CLIP, plus the bias for SigLIP).
Per frame, the winning visibility prompt's share is the relevance, max − min
share the margin; a frame whose winner is an absence prompt, or whose margin
is below τ, is dropped. Static confidence is p(static) − p(dynamic), in [-1, 1].
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.special import softmax

from skytrace.types import Burst, FrameScore, SkytraceError


@dataclass(frozen=True, kw_only=True)
class Prompts:
    """P_vis (presence and absence) and P_view (static and dynamic), as in the paper's IV-A."""

    present: tuple[str, ...] = (
        "a small drone hovering in the sky",
        "a photo of a quadcopter drone flying",
        "a distant drone in the sky",
    )
    absent: tuple[str, ...] = ("clear sky without a visible drone", "a photo with no drone in view")
    static: tuple[str, ...] = ("a video frame from a camera fixed on a tripod, stable background",)
    dynamic: tuple[str, ...] = (
        "a blurry video frame from a moving, shaking or drone-mounted camera",
    )


def scores_from_logits(
    t_s: Sequence[float], logits: np.ndarray, prompts: Prompts
) -> list[FrameScore]:
    """FrameScores from (N, P) logits over ``present + absent + static + dynamic`` prompts, in that order."""
    n_p, n_a, n_s = len(prompts.present), len(prompts.absent), len(prompts.static)
    vis = softmax(logits[:, : n_p + n_a], axis=1)
    view = softmax(logits[:, n_p + n_a :], axis=1)
    out = []
    for i, t in enumerate(t_s):
        best = int(np.argmax(vis[i]))
        p_static = float(view[i, :n_s].sum())
        out.append(
            FrameScore(
                float(t),
                relevance=float(vis[i, best]),
                drone_visible=best < n_p,
                visibility_margin=float(vis[i].max() - vis[i].min()),
                static_confidence=2.0 * p_static - 1.0,
            )
        )
    return out


def _missing(extra: str, package: str) -> SkytraceError:
    return SkytraceError(f"this scorer needs {package}: pip install 'skytrace[{extra}]'")


@dataclass
class HFClipScorer:
    """A CLIP-family model through transformers (``AutoModel``): CLIP, SigLIP, MetaCLIP, …

    ``model`` is a hub id (``openai/clip-vit-base-patch32``, the paper's
    ViT-B/32) or a local folder; with ``local_files_only`` nothing is
    downloaded. Weights load on the first ``score`` call.
    """

    model: str = "openai/clip-vit-base-patch32"
    prompts: Prompts = field(default_factory=Prompts)
    device: str = "cpu"
    batch_size: int = 16
    local_files_only: bool = False
    name: str = "clip"
    burst_frames: int = 1
    _loaded: Any = field(default=None, init=False, repr=False)

    def _load(self) -> Any:
        if self._loaded is None:
            loaded = load_clip(self.model, self.device, self.local_files_only)
            texts = [
                *self.prompts.present,
                *self.prompts.absent,
                *self.prompts.static,
                *self.prompts.dynamic,
            ]
            self._loaded = (loaded.torch, loaded.net, loaded.tokens(texts), loaded.processor)
        return self._loaded

    def score(self, bursts: Iterable[Burst]) -> Iterator[FrameScore]:
        torch, net, tokens, prep = self._load()
        batch: list[Burst] = []
        for burst in bursts:
            batch.append(burst)
            if len(batch) == self.batch_size:
                yield from self._score_batch(torch, net, tokens, prep, batch)
                batch = []
        if batch:
            yield from self._score_batch(torch, net, tokens, prep, batch)

    def _score_batch(
        self, torch: Any, net: Any, tokens: dict[str, Any], processor: Any, batch: list[Burst]
    ) -> list[FrameScore]:
        images = [b.frames[-1].image for b in batch]
        pixels = processor(images=images, return_tensors="pt")["pixel_values"].to(self.device)
        with torch.inference_mode():
            out = net(pixel_values=pixels, **tokens)
        logits = out.logits_per_image.float().cpu().numpy()
        return scores_from_logits([b.t_s for b in batch], logits, self.prompts)


@dataclass(frozen=True)
class LoadedClip:
    """A CLIP-family model, its tokenizer and its own image processor, ready on ``device``."""

    torch: Any
    net: Any
    tokenizer: Any
    processor: Any
    device: str

    def tokens(self, texts: Sequence[str]) -> dict[str, Any]:
        """Tokenised prompts on the device; SigLIP was trained on max-length padding."""
        pad: str | bool = "max_length" if "siglip" in self.net.config.model_type else True
        out = self.tokenizer(list(texts), padding=pad, return_tensors="pt")
        return {k: v.to(self.device) for k, v in out.items()}


def load_clip(model: str, device: str = "cpu", local_files_only: bool = False) -> LoadedClip:
    """Load ``model`` (hub id or folder) through transformers' Auto classes.

    The image processor is the model's own (``preprocessor_config.json``), with the PIL
    backend: CLIP was trained on PIL's antialiased bicubic resize, and transformers' other
    backend needs torchvision.
    """
    try:
        import torch
        from transformers import AutoImageProcessor, AutoModel, AutoTokenizer
    except ImportError:
        raise _missing("clip", "torch and transformers") from None
    from skytrace.models import PRETRAINED_LOCK

    with PRETRAINED_LOCK:
        try:
            net = AutoModel.from_pretrained(model, local_files_only=local_files_only)
            tokenizer = AutoTokenizer.from_pretrained(model, local_files_only=local_files_only)
            processor = AutoImageProcessor.from_pretrained(
                model, local_files_only=local_files_only, backend="pil"
            )
        except (OSError, ValueError) as exc:
            raise SkytraceError(
                f"cannot load CLIP model {model!r}: {str(exc).splitlines()[0]}"
            ) from None
        net.eval().to(device)
    return LoadedClip(torch, net, tokenizer, processor, device)


@dataclass
class OpenClipScorer:
    """A model through open_clip (``ViT-B-32`` with ``pretrained='openai'``, EVA-CLIP, …)."""

    model: str = "ViT-B-32"
    pretrained: str | None = "openai"
    prompts: Prompts = field(default_factory=Prompts)
    device: str = "cpu"
    name: str = "open-clip"
    burst_frames: int = 1
    _loaded: Any = field(default=None, init=False, repr=False)

    def score(self, bursts: Iterable[Burst]) -> Iterator[FrameScore]:
        if self._loaded is None:
            try:
                import open_clip
                import torch
            except ImportError:
                raise _missing("open-clip", "open_clip_torch") from None
            net, _, preprocess = open_clip.create_model_and_transforms(
                self.model, pretrained=self.pretrained, device=self.device
            )
            tokenizer = open_clip.get_tokenizer(self.model)
            texts = [
                *self.prompts.present,
                *self.prompts.absent,
                *self.prompts.static,
                *self.prompts.dynamic,
            ]
            with torch.inference_mode():
                txt = net.encode_text(tokenizer(texts).to(self.device))
                txt = txt / txt.norm(dim=-1, keepdim=True)
            self._loaded = (torch, net, preprocess, txt)
        torch, net, preprocess, txt = self._loaded
        from PIL import Image

        for burst in bursts:
            image = preprocess(Image.fromarray(burst.frames[-1].image)).unsqueeze(0).to(self.device)
            with torch.inference_mode():
                img = net.encode_image(image)
                img = img / img.norm(dim=-1, keepdim=True)
                logits = (net.logit_scale.exp() * img @ txt.T).float().cpu().numpy()
            yield from scores_from_logits([burst.t_s], logits, self.prompts)


#: One prompt per category, in the order of :data:`skytrace.labelling.classify.CATEGORIES`.
CATEGORY_PROMPTS: tuple[str, ...] = (
    "a photo of a small drone flying in the sky",
    "a photo of a bird flying in the sky",
    "a photo of an airplane in the sky",
    "a photo of a helicopter in the sky",
    "a photo of clouds and empty sky",
)


@dataclass
class ClipCropClassifier:
    """Zero-shot crop classification with a CLIP-family model (``--classifier clip``).

    Categories come from :data:`CATEGORY_PROMPTS`, drone types from the catalog's names
    ("a photo of a DJI Mavic 3 drone"). Probabilities are the softmax of the model's own
    scaled logits over each prompt set, as in the frame scorer. Crops are taken with more
    context than the patch network's (the model resizes them to its input anyway).
    """

    model: str = "openai/clip-vit-base-patch32"
    device: str = "cpu"
    local_files_only: bool = False
    crop_px: int = 96
    context: float = 2.5
    name: str = "clip"
    _loaded: Any = field(default=None, init=False, repr=False)

    @property
    def drone_types(self) -> tuple[str, ...]:
        from skytrace.labelling import drones

        return drones.named_types()

    def _load(self) -> Any:
        if self._loaded is None:
            from skytrace.labelling import drones

            loaded = load_clip(self.model, self.device, self.local_files_only)
            names = [drones.get(s).name for s in self.drone_types]
            type_prompts = [f"a photo of a {n} drone" for n in names]
            tokens = loaded.tokens([*CATEGORY_PROMPTS, *type_prompts])
            with loaded.torch.inference_mode():
                text = loaded.net.get_text_features(**tokens)
                text = getattr(text, "pooler_output", text)
                text = text / text.norm(dim=-1, keepdim=True)
            self._loaded = (loaded, text)
        return self._loaded

    @property
    def crop_spec(self) -> tuple[int, float]:
        """(side in pixels, context factor) of the crops (see :func:`~skytrace.models.patch.crop_patch`)."""
        return self.crop_px, self.context

    def crop(self, gray: np.ndarray, xyxy_px: np.ndarray) -> np.ndarray:
        from skytrace.models.patch import crop_patch

        return crop_patch(gray, xyxy_px, self.crop_px, self.context)

    def predict(self, crops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        loaded, text = self._load()
        torch, net = loaded.torch, loaded.net
        n_cat = len(CATEGORY_PROMPTS)
        if len(crops) == 0:
            return np.zeros((0, n_cat)), np.zeros((0, len(self.drone_types)))
        rgb = [np.repeat(c[..., None], 3, axis=2) for c in crops]
        pixels = loaded.processor(images=rgb, return_tensors="pt")["pixel_values"].to(self.device)
        with torch.inference_mode():
            image = net.get_image_features(pixel_values=pixels)
            image = getattr(image, "pooler_output", image)
            image = image / image.norm(dim=-1, keepdim=True)
            logits = (net.logit_scale.exp() * image @ text.T).float().cpu().numpy()
        return softmax(logits[:, :n_cat], axis=1), softmax(logits[:, n_cat:], axis=1)
