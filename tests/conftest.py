from __future__ import annotations

import json
import socket
from pathlib import Path
from typing import Any

import numpy as np
import pytest

HALMSTAD = Path(__file__).resolve().parents[2] / "shared" / "data" / "halmstad"


@pytest.fixture
def no_network(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any connection attempt fails the test (``pytest.mark.usefixtures("no_network")``)."""

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError(f"network access attempted: {args[1:] or kwargs}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def mavic_clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered 1280x720, 30 fps, 10 s clip of a DJI Mavic 3 at 8-40 m, with truth."""
    from skytrace.eval.synth import SceneConfig, render

    path = tmp_path_factory.mktemp("render") / "mavic3.mp4"
    render(
        path,
        SceneConfig(
            drone="dji-mavic-3", duration_s=10.0, min_range_m=8.0, max_range_m=40.0, seed=1
        ),
    )
    return path


def write_video(
    path: Path, frames: list[np.ndarray], fps: float = 30.0, rotation_deg: int = 0
) -> Path:
    from skytrace.io.files import VideoWriter

    h, w = frames[0].shape[:2]
    with VideoWriter(path, w, h, fps, rotation_deg=rotation_deg) as writer:
        for f in frames:
            writer.write(f)
    return path


def render_small(path: Path, **scene: object) -> Path:
    """A 640x360, 6 s rendered clip (Mavic 3 at 10-30 m unless told otherwise), with truth sidecars."""
    from skytrace.eval.synth import SceneConfig, render

    cfg = {
        "drone": "dji-mavic-3",
        "width_px": 640,
        "height_px": 360,
        "duration_s": 6.0,
        "min_range_m": 10.0,
        "max_range_m": 30.0,
        "horizon": True,
        "pitch_deg": 8.0,
    } | scene
    render(path, SceneConfig(**cfg))  # type: ignore[arg-type]
    return path


@pytest.fixture(scope="session")
def acquisition_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Rendered clips, good and bad, plus a non-video file and a corrupt mp4.

    good: static camera with a drone (2); bad: panning camera, hand-held shake,
    static view with no drone, a drone too small to see (300-400 m).
    """
    folder = tmp_path_factory.mktemp("acq")
    render_small(folder / "good_a.mp4", seed=11)
    render_small(folder / "good_b.mp4", seed=12, drone="dji-air-3", horizon=False, clouds=0.3)
    render_small(folder / "pan.mp4", seed=13, camera_motion="pan")
    render_small(folder / "shake.mp4", seed=14, camera_motion="shake")
    render_small(folder / "empty_sky.mp4", seed=15, draw_drone=False)
    render_small(
        folder / "tiny.mp4", seed=16, drone="dji-mini-2", min_range_m=300.0, max_range_m=400.0
    )
    (folder / "notes.txt").write_text("not a video\n")
    (folder / "broken.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 20)
    return folder


def _bytes_to_unicode() -> list[str]:
    """GPT-2/CLIP's printable stand-ins for the 256 byte values."""
    keep = (
        list(range(ord("!"), ord("~") + 1))
        + list(range(ord("¡"), ord("¬") + 1))
        + list(range(ord("®"), ord("ÿ") + 1))
    )
    chars, n = [], 0
    for b in range(256):
        if b in keep:
            chars.append(chr(b))
        else:
            chars.append(chr(256 + n))
            n += 1
    return chars


def byte_level_tokenizer(tokenizer_class: Any) -> Any:
    """A CLIP tokenizer over the 256 byte symbols, no merges: any text, no download."""
    chars = _bytes_to_unicode()
    tokens = ["<|startoftext|>", "<|endoftext|>"] + chars + [c + "</w>" for c in chars]
    return tokenizer_class(vocab={t: i for i, t in enumerate(tokens)}, merges=[])


def tiny_text_tower(tokenizer: Any, context: int) -> dict[str, int]:
    """A 2-layer, 32-wide text transformer for ``tokenizer`` with ``context`` positions."""
    return {
        "vocab_size": len(tokenizer.get_vocab()),
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "max_position_embeddings": context,
    }


@pytest.fixture(scope="session")
def tiny_clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random-weight CLIP (32 wide, 2 layers, byte-level vocabulary) saved as a model folder."""
    pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    torch = pytest.importorskip("torch")
    CLIPConfig, CLIPModel, CLIPTokenizer = (
        transformers.CLIPConfig,
        transformers.CLIPModel,
        transformers.CLIPTokenizer,
    )

    folder = tmp_path_factory.mktemp("tiny-clip")
    tokenizer = byte_level_tokenizer(CLIPTokenizer)
    torch.manual_seed(0)
    config = CLIPConfig(
        text_config={
            **tiny_text_tower(tokenizer, 77),
            "bos_token_id": 0,
            "eos_token_id": 1,
            "pad_token_id": 1,
        },
        vision_config={
            "image_size": 32,
            "patch_size": 8,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
        },
        projection_dim=16,
    )
    CLIPModel(config).save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    (folder / "preprocessor_config.json").write_text(
        json.dumps(
            {
                "image_mean": [0.48145466, 0.4578275, 0.40821073],
                "image_std": [0.26862954, 0.26130258, 0.27577711],
                "do_center_crop": True,
                "size": {"shortest_edge": 32},
                "crop_size": {"height": 32, "width": 32},
            }
        )
    )
    return folder
