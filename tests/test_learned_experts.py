"""The learned experts (OWLv2, Grounding DINO) end to end on tiny random-weight models
built from configs, through the loading code a real checkpoint takes, with the network
cut off: mixed with the offline experts from a TOML file, batched, boxes in frame pixels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import byte_level_tokenizer, render_small, tiny_text_tower
from test_video_and_cli import assert_one_line_error, run_cli

from skytrace.types import Frame, SkytraceError

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")


# Any connection attempt fails these tests: weights never come from the Internet.
pytestmark = pytest.mark.usefixtures("no_network")


@pytest.fixture(scope="module")
def tiny_owlv2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """OWLv2 with 2-layer, 32-wide towers on 64 px inputs (4x4 patches). Its box head's last
    layer is zero, so every box is its patch's prior, which the test can compute."""
    folder = tmp_path_factory.mktemp("tiny-owlv2")
    tokenizer = byte_level_tokenizer(transformers.CLIPTokenizer)
    torch.manual_seed(0)
    config = transformers.Owlv2Config(
        text_config={
            **tiny_text_tower(tokenizer, 16),
            "bos_token_id": 0,
            "eos_token_id": 1,
            "pad_token_id": 1,
        },
        vision_config={
            "image_size": 64,
            "patch_size": 16,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
        },
        projection_dim=32,
    )
    net = transformers.Owlv2ForObjectDetection(config)
    with torch.no_grad():
        net.box_head.dense2.weight.zero_()
        net.box_head.dense2.bias.zero_()
    net.save_pretrained(folder)
    processor = transformers.Owlv2Processor(
        image_processor=transformers.Owlv2ImageProcessor(size={"height": 64, "width": 64}),
        tokenizer=tokenizer,
    )
    processor.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def tiny_grounding_dino(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Grounding DINO with a 2-stage Swin, a 1-layer BERT and 20 queries."""
    folder = tmp_path_factory.mktemp("tiny-grounding-dino")
    words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "a", "drone", "quadcopter"]
    (folder / "vocab.txt").write_text("\n".join(words) + "\n")
    tokenizer = transformers.BertTokenizer(str(folder / "vocab.txt"))
    torch.manual_seed(0)
    config = transformers.GroundingDinoConfig(
        backbone_config={
            "model_type": "swin",
            "embed_dim": 16,
            "depths": [1, 1],
            "num_heads": [1, 2],
            "window_size": 4,
            "image_size": 64,
            "out_features": ["stage1", "stage2"],
        },
        text_config={
            "model_type": "bert",
            "vocab_size": len(words),
            "hidden_size": 32,
            "num_hidden_layers": 1,
            "num_attention_heads": 2,
            "intermediate_size": 64,
            "max_position_embeddings": 32,
        },
        d_model=32,
        encoder_layers=1,
        decoder_layers=2,
        encoder_ffn_dim=64,
        decoder_ffn_dim=64,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        num_queries=20,
        num_feature_levels=2,
        encoder_n_points=2,
        decoder_n_points=2,
        max_text_len=32,
        use_pretrained_backbone=False,
        use_timm_backbone=False,
    )
    transformers.GroundingDinoForObjectDetection(config).save_pretrained(folder)
    processor = transformers.GroundingDinoProcessor(
        image_processor=transformers.GroundingDinoImageProcessor(
            size={"shortest_edge": 64, "longest_edge": 96}
        ),
        tokenizer=tokenizer,
    )
    processor.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def clip_video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_small(tmp_path_factory.mktemp("learned") / "clip.mp4", seed=20, duration_s=2.0)


def _frames(n: int, h: int = 180, w: int = 320) -> list[Frame]:
    rng = np.random.default_rng(0)
    return [Frame(i, i / 30, rng.integers(0, 256, (h, w, 3), dtype=np.uint8)) for i in range(n)]


def test_owlv2_boxes_are_in_frame_pixels(tiny_owlv2):
    from skytrace.experts.learned import DetectorConfig, Owlv2Expert

    expert = Owlv2Expert(config=DetectorConfig(model=str(tiny_owlv2), threshold=0.0, max_boxes=50))
    frames = _frames(3)
    found = expert.detect_batch(frames)
    # The expected boxes: each patch's prior (sigmoid of the model's box bias), normalised to
    # the frame padded to a 320x320 square at the bottom and right, clipped to 320x180.
    net = expert._load()[1]
    prior = torch.sigmoid(net.box_bias).numpy()
    xyxy = np.concatenate([prior[:, :2] - prior[:, 2:] / 2, prior[:, :2] + prior[:, 2:] / 2], 1)
    xyxy = np.clip(xyxy * 320.0, 0, [320, 180, 320, 180])
    expected = xyxy[(xyxy[:, 2] - xyxy[:, 0] >= 1) & (xyxy[:, 3] - xyxy[:, 1] >= 1)]
    for d in found:
        assert len(d) == len(expected) > 0 and set(d.expert) == {"owlv2"}
        for box in d.xyxy_px:
            assert np.abs(expected - box).max(axis=1).min() < 1e-3, box
        assert np.all((d.confidence >= 0) & (d.confidence <= 1))
    one_at_a_time = [expert.detect_batch([f])[0] for f in frames]
    for a, b in zip(found, one_at_a_time, strict=True):  # batching changes nothing
        np.testing.assert_allclose(a.xyxy_px, b.xyxy_px, atol=1e-3)
        np.testing.assert_allclose(a.confidence, b.confidence, atol=1e-4)


def test_grounding_dino_batches_and_thresholds(tiny_grounding_dino):
    from skytrace.experts.learned import DetectorConfig, GroundingDinoExpert

    cfg = DetectorConfig(model=str(tiny_grounding_dino), threshold=0.0, text_threshold=0.0)
    expert = GroundingDinoExpert(config=cfg)
    frames = _frames(3)
    found = expert.detect_batch(frames)
    assert [len(d) for d in found] == [6, 6, 6]  # max_boxes
    for d, f in zip(found, frames, strict=True):
        assert d.frame_index == f.index and (d.xyxy_px[:, 2] <= 320).all()
        assert (d.xyxy_px[:, 3] <= 180).all() and (d.xyxy_px >= 0).all()
    for a, f in zip(found, frames, strict=True):
        (b,) = expert.detect_batch([f])
        np.testing.assert_allclose(a.xyxy_px, b.xyxy_px, atol=1e-3)
    picky = GroundingDinoExpert(
        config=DetectorConfig(model=str(tiny_grounding_dino), threshold=1.0)
    )
    assert all(len(d) == 0 for d in picky.detect_batch(frames))


def test_missing_weights_are_one_line_and_never_fetched(tmp_path):
    from skytrace.experts.learned import DetectorConfig, Owlv2Expert

    expert = Owlv2Expert(config=DetectorConfig(model="google/owlv2-not-on-this-machine"))
    with pytest.raises(SkytraceError, match="never downloads at run time") as err:
        expert.detect_batch(_frames(1))
    assert "huggingface-cli download google/owlv2-not-on-this-machine" in str(err.value)
    assert "\n" not in str(err.value)


def test_mixed_offline_and_learned_experts_from_a_config_file(
    tiny_owlv2, tiny_grounding_dino, clip_video, tmp_path
):
    import skytrace
    from skytrace.config import load

    config = tmp_path / "mixed.toml"
    config.write_text(
        f"""
[label]
experts = ["motion", "sky-contrast", "tracker", "owlv2", "grounding-dino"]
[experts.owlv2]
model = "{tiny_owlv2}"
threshold = 0.0
batch_size = 4
[experts.grounding-dino]
model = "{tiny_grounding_dino}"
threshold = 0.0
text_threshold = 0.0
batch_size = 3
"""
    )
    cfg = load(config).label
    result = skytrace.label(clip_video, config=cfg, classifier="none")
    counts = result.detections_per_expert
    assert set(counts) == {"motion", "sky-contrast", "tracker", "owlv2", "grounding-dino"}
    assert counts["owlv2"] > 0 and counts["grounding-dino"] == 6 * result.frames
    assert set(result.expert_boxes.expert) >= {"owlv2", "grounding-dino"}
    # The same file through the command line (a fresh process: nothing cached).
    out = tmp_path / "out"
    proc = run_cli("label", str(clip_video), "--out", str(out), "--config", str(config), "-q")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((out / "label.json").read_text())
    assert doc["detections_per_expert"]["owlv2"] == counts["owlv2"]
    assert doc["parameters"]["expert_options"][0][0] == "grounding-dino"


def test_a_learned_expert_without_its_model_is_a_clear_error(clip_video, tmp_path):
    config = tmp_path / "c.toml"
    config.write_text(
        '[label]\nexperts = ["motion", "owlv2"]\n[experts.owlv2]\nmodel = "nowhere/owl"\n'
    )
    proc = run_cli("label", str(clip_video), "--out", str(tmp_path / "o"), "--config", str(config))
    assert_one_line_error(proc, "owlv2: no weights for 'nowhere/owl' on this machine")
