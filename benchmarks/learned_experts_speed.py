"""Frames/s of each learned adapter (yolo, owlv2, grounding-dino, and sam segmentation) at
their real sizes, on 1280x720 frames, at batch 1 and at a larger batch.

No weights can be downloaded here, so each model is built from its published
architecture's config (YOLOv8n and YOLO11n from Ultralytics' YAML; OWLv2 base/16 at 960 px;
Grounding DINO with its Swin-T backbone; SAM ViT-B at 1024 px) with random weights and
saved as a checkpoint is. Random weights cost what trained ones do: the arithmetic is
the architecture's. Only post-processing that depends on the number of boxes differs,
and it is negligible beside the networks. Each run goes through the skytrace adapter,
the same code path a real checkpoint takes.

    python benchmarks/learned_experts_speed.py                 # all, on the best device
    python benchmarks/learned_experts_speed.py --only yolo --batch 16 --frames 64
    python benchmarks/learned_experts_speed.py --device cpu --json speeds.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from skytrace.types import Detections, Frame

ADAPTERS = ("yolov8n", "yolo11n", "owlv2", "grounding-dino", "sam")


def _frames(n: int) -> list[Frame]:
    """720p frames of sky-like noise: the networks' cost does not depend on content."""
    rng = np.random.default_rng(0)
    base = np.linspace(120, 220, 720, dtype=np.float32)[:, None, None]
    out = []
    for i in range(n):
        noise = rng.normal(0, 6, (720, 1280, 3)).astype(np.float32)
        out.append(Frame(i, i / 30, np.clip(base + noise, 0, 255).astype(np.uint8)))
    return out


def _byte_tokenizer(transformers: Any) -> Any:
    """A CLIP tokenizer over the 256 byte symbols (no vocabulary file to fetch)."""
    printable = (
        list(range(ord("!"), ord("~") + 1)) + list(range(0xA1, 0xAD)) + list(range(0xAE, 0x100))
    )
    codes = printable + [256 + i for i, b in enumerate(b for b in range(256) if b not in printable)]
    chars = [chr(c) for c in codes]
    tokens = ["<|startoftext|>", "<|endoftext|>", *chars, *(c + "</w>" for c in chars)]
    return transformers.CLIPTokenizer(vocab={t: i for i, t in enumerate(tokens)}, merges=[])


def trained_like(net: Any) -> Any:
    """Weights of a trained network's scale: every matrix and kernel ~ N(0, 1/fan_in), norms
    at one. Some default initialisations (SAM's) shrink activations to ~1e-8 within a few
    layers; arithmetic on such tiny numbers runs into subnormal floats, which CPUs compute
    10-20x slower, and the timing would be the initialisation's, not the architecture's."""
    import torch

    with torch.no_grad():
        for name, p in net.named_parameters():
            if p.dim() >= 2:
                p.normal_(0.0, float(p[0].numel()) ** -0.5)
            elif name.endswith("weight"):  # a norm's scale
                p.fill_(1.0)
            else:
                p.zero_()
    return net


def build_yolo(folder: Path, scale_yaml: str) -> dict[str, Any]:
    import torch
    import ultralytics

    torch.manual_seed(0)
    model = ultralytics.YOLO(scale_yaml, task="detect")  # e.g. yolov8n.yaml: 80 classes
    net: Any = model.model
    trained_like(net)
    with torch.no_grad():  # a detector on sky footage: few boxes reach NMS, as in real use
        for branch in net.model[-1].cv3:
            branch[-1].bias.fill_(-6.0)
    model.save(str(folder / "model.pt"))
    return {"weights": str(folder / "model.pt")}


def build_owlv2(folder: Path) -> dict[str, Any]:
    import torch
    import transformers

    tokenizer = _byte_tokenizer(transformers)
    torch.manual_seed(0)
    config = transformers.Owlv2Config(
        text_config={
            "vocab_size": len(tokenizer.get_vocab()),
            "bos_token_id": 0,
            "eos_token_id": 1,
            "pad_token_id": 1,
        },
        vision_config={"image_size": 960},  # base/16 at 960 px: owlv2-base-patch16-ensemble
    )
    trained_like(transformers.Owlv2ForObjectDetection(config)).save_pretrained(folder)
    processor = transformers.Owlv2Processor(
        image_processor=transformers.Owlv2ImageProcessor(), tokenizer=tokenizer
    )
    processor.save_pretrained(folder)
    return {"model": str(folder), "threshold": 0.0}


def build_grounding_dino(folder: Path) -> dict[str, Any]:
    import torch
    import transformers

    words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "a", "drone", "quadcopter"]
    (folder / "vocab.txt").write_text("\n".join(words) + "\n")
    tokenizer = transformers.BertTokenizer(str(folder / "vocab.txt"))
    torch.manual_seed(0)
    # Swin-T backbone and BERT-base text encoder, as IDEA-Research/grounding-dino-tiny.
    # Transformers' own Swin, built here (not timm's, nor pretrained weights to fetch).
    no_timm: dict[str, Any] = {"use_pretrained_backbone": False, "use_timm_backbone": False}
    config = transformers.GroundingDinoConfig(
        text_config={"model_type": "bert", "vocab_size": len(words)},
        **no_timm,
    )
    trained_like(transformers.GroundingDinoForObjectDetection(config)).save_pretrained(folder)
    transformers.GroundingDinoProcessor(
        image_processor=transformers.GroundingDinoImageProcessor(), tokenizer=tokenizer
    ).save_pretrained(folder)
    return {"model": str(folder), "threshold": 0.0, "text_threshold": 0.0}


def build_sam(folder: Path) -> dict[str, Any]:
    import torch
    import transformers

    torch.manual_seed(0)
    trained_like(transformers.SamModel(transformers.SamConfig())).save_pretrained(folder)  # ViT-B
    transformers.SamProcessor(image_processor=transformers.SamImageProcessor()).save_pretrained(
        folder
    )
    return {"model": str(folder)}


def _detector(name: str, options: dict[str, Any], batch: int, device: str) -> Callable[..., Any]:
    if name.startswith("yolo"):
        from skytrace.experts.yolo import YoloConfig, YoloExpert

        expert: Any = YoloExpert(config=YoloConfig(**options, batch_size=batch, device=device))
    else:
        from skytrace.experts.learned import DetectorConfig, GroundingDinoExpert, Owlv2Expert

        cls = Owlv2Expert if name == "owlv2" else GroundingDinoExpert
        expert = cls(config=DetectorConfig(**options, batch_size=batch, device=device))
    return expert.detect_batch


def _segmenter(options: dict[str, Any], batch: int, device: str) -> Callable[..., Any]:
    from skytrace.experts.sam import SamSegmentConfig, SamSegmenter

    segmenter = SamSegmenter(config=SamSegmentConfig(**options, batch_size=batch, device=device))

    def run(frames: list[Frame]) -> list[Detections]:
        # Three boxes a frame, a drone's size: SAM encodes each frame once for all of them.
        boxes = [
            Detections.from_boxes(
                [[600, 300, 630, 318], [100, 100, 140, 130], [900, 500, 960, 540]],
                [0.9] * 3,
                "motion",
                f.index,
                f.t_s,
            )
            for f in frames
        ]
        return segmenter.tighten(frames, boxes)

    return run


def measure(
    name: str, batches: list[int], n_frames: int, device: str, root: Path
) -> list[dict[str, Any]]:
    folder = root / name
    folder.mkdir()
    builders: dict[str, Callable[[], dict[str, Any]]] = {
        "yolov8n": lambda: build_yolo(folder, "yolov8n.yaml"),
        "yolo11n": lambda: build_yolo(folder, "yolo11n.yaml"),
        "owlv2": lambda: build_owlv2(folder),
        "grounding-dino": lambda: build_grounding_dino(folder),
        "sam": lambda: build_sam(folder),
    }
    options = builders[name]()
    frames = _frames(max(batches))
    rows = []
    for batch in batches:
        run = (
            _segmenter(options, batch, device)
            if name == "sam"
            else _detector(name, options, batch, device)
        )
        run(frames[:batch])  # load, allocate, warm up
        seen, t0 = 0, time.perf_counter()
        while seen < n_frames:
            chunk = frames[:batch]
            run(chunk)
            seen += len(chunk)
        _sync(device)
        seconds = time.perf_counter() - t0
        rows.append({"adapter": name, "batch": batch, "frames": seen, "fps": seen / seconds})
        print(
            f"{name:15s} batch {batch:3d}: {seen / seconds:8.2f} frames/s ({seen} frames, {seconds:.1f} s)",
            flush=True,
        )
    return rows


def _sync(device: str) -> None:
    import torch

    if device.startswith("cuda") or (device == "auto" and torch.cuda.is_available()):
        torch.cuda.synchronize()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="*", choices=ADAPTERS, default=list(ADAPTERS))
    parser.add_argument("--batch", type=int, default=8, help="the larger batch (and 1)")
    parser.add_argument("--frames", type=int, default=8, help="frames timed per batch size")
    parser.add_argument("--device", default="auto", help="auto | cuda | mps | cpu")
    parser.add_argument("--json", type=Path, help="write the rows here too")
    args = parser.parse_args()
    os.environ.setdefault("YOLO_OFFLINE", "1")
    import torch

    from skytrace.experts.learned import pick_device

    device = pick_device(torch, args.device)
    name = (
        torch.cuda.get_device_name()
        if device.startswith("cuda")
        else f"cpu, {torch.get_num_threads()} threads"
    )
    print(f"device: {device} ({name}); torch {torch.__version__}; 1280x720 frames")
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("YOLO_CONFIG_DIR", str(Path(tmp) / "ultralytics"))
        for adapter in args.only:
            rows += measure(adapter, sorted({1, args.batch}), args.frames, device, Path(tmp))
    if args.json:
        args.json.write_text(
            json.dumps({"device": device, "device_name": name, "rows": rows}, indent=2)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
