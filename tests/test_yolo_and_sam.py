"""The yolo expert and SAM box refinement, end to end on tiny random-weight models built
from configs (Ultralytics' model YAML; a transformers SamConfig) and saved as a real
checkpoint is, through the loading code a real one takes, with the network cut off.

Where the models' heads are set by hand, the test knows what they must answer: a YOLO
whose box branch is zero predicts, at every anchor, a square 15 strides wide; a SAM whose
mask hypernetwork is constant returns a full (or empty) mask."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from conftest import render_small
from test_video_and_cli import assert_one_line_error, run_cli

from skytrace.types import Detections, Frame, SkytraceError

# Any connection attempt fails these tests: weights never come from the Internet.
pytestmark = pytest.mark.usefixtures("no_network")


def _frames(n: int, h: int = 180, w: int = 320) -> list[Frame]:
    rng = np.random.default_rng(0)
    return [Frame(i, i / 30, rng.integers(0, 256, (h, w, 3), dtype=np.uint8)) for i in range(n)]


# --- yolo --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_yolo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A YOLOv8n-shaped detector for classes {0: drone, 1: bird}, from Ultralytics' own model
    YAML, saved as a checkpoint. Its box branch ends in zeros, so each anchor's box is 7.5
    strides to every side (the mean of a uniform 16-bin distribution); its class branch ends
    in biases that make every box a drone with probability sigmoid(4)."""
    folder = tmp_path_factory.mktemp("tiny-yolo")
    os.environ.setdefault("YOLO_CONFIG_DIR", str(folder / "settings"))  # not the user's home
    os.environ.setdefault("YOLO_OFFLINE", "1")
    ultralytics = pytest.importorskip("ultralytics")
    torch = pytest.importorskip("torch")
    yaml_text = (Path(ultralytics.__file__).parent / "cfg/models/v8/yolov8.yaml").read_text()
    assert "nc: 80" in yaml_text
    (folder / "tiny.yaml").write_text(yaml_text.replace("nc: 80", "nc: 2"))
    torch.manual_seed(0)
    model = ultralytics.YOLO(str(folder / "tiny.yaml"), task="detect")
    model.model.names = {0: "drone", 1: "bird"}
    head = model.model.model[-1]
    with torch.no_grad():
        for branch in head.cv2:
            branch[-1].weight.zero_()
            branch[-1].bias.zero_()
        for branch in head.cv3:
            branch[-1].weight.zero_()
            branch[-1].bias.copy_(torch.tensor([4.0, 0.0]))
    model.save(str(folder / "drone.pt"))
    return folder / "drone.pt"


def test_yolo_boxes_are_letterbox_free_frame_pixels(tiny_yolo):
    from skytrace.experts.yolo import YoloConfig, YoloExpert

    cfg = YoloConfig(weights=str(tiny_yolo), image_size=640, threshold=0.5, max_boxes=300)
    expert = YoloExpert(config=cfg)
    frames = _frames(3)  # 320x180: Ultralytics scales by 2 and pads 12 px above and below
    found = expert.detect_batch(frames)
    for d, f in zip(found, frames, strict=True):
        assert len(d) > 20 and d.frame_index == f.index and set(d.expert) == {"yolo"}
        np.testing.assert_allclose(d.confidence, 1 / (1 + np.exp(-4.0)), atol=1e-3)
        b = d.xyxy_px
        assert (b >= 0).all() and (b[:, 2] <= 320).all() and (b[:, 3] <= 180).all()
        inner = (b[:, 0] > 0) & (b[:, 1] > 0) & (b[:, 2] < 320) & (b[:, 3] < 180)
        assert inner.sum() > 3
        # 15 strides of 8 or 16 input pixels, halved back to the frame.
        widths = b[inner, 2] - b[inner, 0]
        assert set(np.round(widths, 2)) <= {60.0, 120.0}
        np.testing.assert_allclose(b[inner, 3] - b[inner, 1], widths, atol=1e-3)
        # Anchor centres lie at (i + 0.5) strides of the input: x = 2 cx, y = 2 cy + 12.
        stride = widths * 2 / 15
        cx = (b[inner, 0] + b[inner, 2]) / 2
        cy = (b[inner, 1] + b[inner, 3]) / 2
        np.testing.assert_allclose((2 * cx) % stride, stride / 2, atol=1e-3)
        np.testing.assert_allclose((2 * cy + 12) % stride, stride / 2, atol=1e-3)
    for a, f in zip(found, frames, strict=True):  # batching changes nothing
        (b1,) = expert.detect_batch([f])
        np.testing.assert_allclose(a.xyxy_px, b1.xyxy_px, atol=1e-3)


def test_yolo_class_filter_by_name_and_id(tiny_yolo):
    from skytrace.experts.yolo import YoloConfig, YoloExpert

    frames = _frames(1)

    def count(classes: tuple[str | int, ...]) -> int:
        cfg = YoloConfig(weights=str(tiny_yolo), image_size=320, threshold=0.5, classes=classes)
        return len(YoloExpert(config=cfg).detect_batch(frames)[0])

    assert count(("drone",)) == count((0,)) == count(()) == 6  # max_boxes
    assert count(("Bird",)) == count((1,)) == 0  # every box's best class is drone
    with pytest.raises(SkytraceError, match=r"class 'kite' is not in .*0: drone, 1: bird"):
        count(("kite",))


def test_yolo_never_downloads_a_missing_checkpoint(tmp_path):
    from skytrace.experts.yolo import YoloConfig, YoloExpert

    # Ultralytics would fetch "yolov8n.pt" from GitHub; skytrace stops first.
    expert = YoloExpert(config=YoloConfig(weights="yolov8n.pt"))
    with pytest.raises(SkytraceError, match="never downloads at run time") as err:
        expert.detect_batch(_frames(1))
    assert "\n" not in str(err.value)
    with pytest.raises(SkytraceError, match="no weights named"):
        YoloExpert().detect_batch(_frames(1))
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    with pytest.raises(SkytraceError, match=r"yolo: cannot load .*broken\.pt"):
        YoloExpert(config=YoloConfig(weights=str(broken))).detect_batch(_frames(1))


def test_yolo_without_ultralytics_names_the_extra(monkeypatch, tiny_yolo):
    import builtins

    from skytrace.experts.yolo import YoloConfig, YoloExpert

    real_import = builtins.__import__

    def no_ultralytics(name, *args, **kwargs):
        if name == "ultralytics":
            raise ImportError("No module named 'ultralytics'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ultralytics)
    with pytest.raises(SkytraceError, match=r"pip install 'skytrace\[yolo\]'"):
        YoloExpert(config=YoloConfig(weights=str(tiny_yolo))).detect_batch(_frames(1))


def test_yolo_config_is_checked():
    from skytrace.experts.yolo import YoloConfig, ultralytics_device

    with pytest.raises(SkytraceError, match="multiple of 32"):
        YoloConfig(image_size=100)
    assert [ultralytics_device(d) for d in ("cuda", "cuda:1", "cpu", "mps")] == [
        "0",
        "1",
        "cpu",
        "mps",
    ]


# --- sam ---------------------------------------------------------------------------------


def test_tighten_to_mask_takes_the_extent_within_the_window():
    from skytrace.experts.segment import tighten_to_mask

    mask = np.zeros((100, 200), bool)
    mask[40:50, 60:75] = True  # the object, inside the box below
    box = np.array([50.0, 30.0, 90.0, 60.0])
    np.testing.assert_array_equal(
        tighten_to_mask(box, mask, margin=0.25, min_mask_px=4), [60, 40, 75, 50]
    )
    # A mask leaking to the frame's edge is cut at the window: 10 px (25 %) beyond the box.
    mask[45, :] = True
    np.testing.assert_array_equal(
        tighten_to_mask(box, mask, margin=0.25, min_mask_px=4), [40, 40, 100, 50]
    )
    # Too few mask pixels: the box stays as it was.
    few = np.zeros_like(mask)
    few[41, 61:63] = True
    np.testing.assert_array_equal(tighten_to_mask(box, few, margin=0.25, min_mask_px=4), box)
    # The window never leaves the frame.
    full = np.ones_like(mask)
    edge = np.array([0.0, 90.0, 20.0, 100.0])
    np.testing.assert_array_equal(
        tighten_to_mask(edge, full, margin=0.5, min_mask_px=4), [0, 85, 30, 100]
    )


def _tiny_sam(folder: Path, mask_bias: float) -> Path:
    """SAM with a 2-layer 32-wide ViT on 64 px inputs. Its mask hypernetwork ends in a
    constant ``mask_bias`` and the upscaled embedding is a positive constant, so every mask
    logit has the sign of ``mask_bias``: full masks (> 0) or empty ones (< 0)."""
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    torch.manual_seed(0)
    config = transformers.SamConfig(
        vision_config={
            "hidden_size": 32,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "mlp_dim": 64,
            "image_size": 64,
            "patch_size": 16,
            "output_channels": 16,
            "global_attn_indexes": [1],
            "window_size": 2,
            "num_pos_feats": 8,
        },
        prompt_encoder_config={
            "hidden_size": 16,
            "image_size": 64,
            "patch_size": 16,
            "mask_input_channels": 4,
        },
        mask_decoder_config={
            "hidden_size": 16,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "mlp_dim": 32,
            "iou_head_hidden_dim": 16,
        },
    )
    net = transformers.SamModel(config)
    decoder = net.mask_decoder
    with torch.no_grad():
        decoder.upscale_conv2.weight.zero_()
        decoder.upscale_conv2.bias.fill_(1.0)
        for mlp in decoder.output_hypernetworks_mlps:
            mlp.proj_out.weight.zero_()
            mlp.proj_out.bias.fill_(mask_bias)
    net.save_pretrained(folder)
    image_processor = transformers.SamImageProcessor(
        size={"longest_edge": 64}, pad_size={"height": 64, "width": 64}
    )
    transformers.SamProcessor(image_processor=image_processor).save_pretrained(folder)
    return folder


def _tiny_sam2(folder: Path, mask_bias: float) -> Path:
    """SAM 2 with a 4-stage Hiera 8-64 wide on 64 px inputs, its masks made constant as in
    :func:`_tiny_sam` (SAM 2 also adds high-resolution backbone features, zeroed here)."""
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    torch.manual_seed(0)
    hiera = {
        "model_type": "sam2_hiera_det_model",
        "hidden_size": 8,
        "num_attention_heads": 1,
        "blocks_per_stage": [1, 1, 2, 1],
        "embed_dim_per_stage": [8, 16, 32, 64],
        "num_attention_heads_per_stage": [1, 1, 1, 1],
        "window_size_per_stage": [4, 4, 4, 4],
        "global_attention_blocks": [3],
        "image_size": [64, 64],
        "window_positional_embedding_background_size": [2, 2],
    }
    config = transformers.Sam2Config(
        vision_config={
            "backbone_config": hiera,
            "backbone_channel_list": [64, 32, 16, 8],
            "backbone_feature_sizes": [[16, 16], [8, 8], [4, 4]],
            "fpn_hidden_size": 32,
        },
        prompt_encoder_config={
            "hidden_size": 32,
            "image_size": 64,
            "patch_size": 16,
            "mask_input_channels": 4,
        },
        mask_decoder_config={
            "hidden_size": 32,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "mlp_dim": 32,
            "iou_head_hidden_dim": 16,
        },
    )
    net = transformers.Sam2Model(config)
    decoder = net.mask_decoder
    with torch.no_grad():
        for conv in (decoder.conv_s0, decoder.conv_s1, decoder.upscale_conv2):
            conv.weight.zero_()
            conv.bias.zero_()
        decoder.upscale_conv2.bias.fill_(1.0)
        for mlp in decoder.output_hypernetworks_mlps:
            mlp.proj_out.weight.zero_()
            mlp.proj_out.bias.fill_(mask_bias)
    net.save_pretrained(folder)
    image_processor = transformers.Sam2ImageProcessor(size={"height": 64, "width": 64})
    transformers.Sam2Processor(image_processor=image_processor).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def sam_full(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _tiny_sam(tmp_path_factory.mktemp("sam-full"), 1.0)


def _boxes(frames: list[Frame], per_frame: list[list[list[float]]]) -> list[Detections]:
    return [
        Detections.from_boxes(np.array(b).reshape(-1, 4), [0.9] * len(b), "motion", f.index, f.t_s)
        for f, b in zip(frames, per_frame, strict=True)
    ]


@pytest.fixture(scope="module", params=["sam", "sam2"])
def sam_pair(request, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A full-mask and an empty-mask model of SAM, then of SAM 2."""
    make = _tiny_sam if request.param == "sam" else _tiny_sam2
    return (
        make(tmp_path_factory.mktemp(f"{request.param}-full"), 1.0),
        make(tmp_path_factory.mktemp(f"{request.param}-empty"), -1.0),
    )


def test_sam_tightens_each_frame_with_its_own_boxes(sam_pair):
    from skytrace.experts.sam import SamSegmentConfig, SamSegmenter

    sam_full, sam_empty = sam_pair
    frames = _frames(3)
    given = _boxes(frames, [[[100, 50, 140, 70], [300, 170, 318, 178]], [], [[10, 10, 30, 40]]])
    full = SamSegmenter(config=SamSegmentConfig(model=str(sam_full), margin=0.25, batch_size=3))
    out = full.tighten(frames, given)
    # A full mask fills the window: the box widened by 25 % of its sides, inside the frame.
    np.testing.assert_array_equal(out[0].xyxy_px, [[90, 45, 150, 75], [295, 168, 320, 180]])
    assert len(out[1]) == 0
    np.testing.assert_array_equal(out[2].xyxy_px, [[5, 2, 35, 48]])
    for a, b in zip(out, given, strict=True):
        np.testing.assert_array_equal(a.confidence, b.confidence)
        assert a.frame_index == b.frame_index and list(a.expert) == list(b.expert)
    empty = SamSegmenter(config=SamSegmentConfig(model=str(sam_empty)))
    for a, b in zip(empty.tighten(frames, given), given, strict=True):  # nothing segmented
        np.testing.assert_array_equal(a.xyxy_px, b.xyxy_px)


def test_sam_without_weights_is_one_line():
    from skytrace.experts.sam import SamSegmentConfig, SamSegmenter

    frames = _frames(1)
    segmenter = SamSegmenter(config=SamSegmentConfig(model="facebook/sam-not-on-this-machine"))
    with pytest.raises(SkytraceError, match="never downloads at run time") as err:
        segmenter.tighten(frames, _boxes(frames, [[[1, 1, 9, 9]]]))
    assert "\n" not in str(err.value)


def test_sam_without_transformers_names_the_extra(monkeypatch):
    import builtins

    from skytrace.experts.sam import SamSegmentConfig, SamSegmenter

    real_import = builtins.__import__

    def no_transformers(name, *args, **kwargs):
        if name == "transformers":
            raise ImportError("No module named 'transformers'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_transformers)
    frames = _frames(1)
    with pytest.raises(SkytraceError, match=r"pip install 'skytrace\[detectors\]'"):
        SamSegmenter(config=SamSegmentConfig()).tighten(frames, _boxes(frames, [[[1, 1, 9, 9]]]))


# --- both, from a config file ------------------------------------------------------------


@pytest.fixture(scope="module")
def clip_video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_small(tmp_path_factory.mktemp("yolo") / "clip.mp4", seed=21, duration_s=2.0)


def test_yolo_and_sam_segmented_motion_from_a_config_file(
    tiny_yolo, sam_full, clip_video, tmp_path
):
    from dataclasses import replace

    import skytrace
    from skytrace.config import load
    from skytrace.experts.segment import tighten_to_mask

    config = tmp_path / "mixed.toml"
    config.write_text(
        f"""
[label]
experts = ["motion", "sky-contrast", "tracker", "yolo"]
[experts.yolo]
weights = "{tiny_yolo}"
image_size = 320
threshold = 0.5
batch_size = 4
[experts.yolo.segment]
method = "sam"
model = "{sam_full}"
margin = 0.0
[experts.motion.segment]
model = "{sam_full}"
margin = 0.1
"""
    )
    cfg = load(config).label
    result = skytrace.label(clip_video, config=cfg, classifier="none")
    counts = result.detections_per_expert
    assert counts["yolo"] == 6 * result.frames and counts["motion"] > 0
    # Motion ignores the consensus, so its boxes without refinement are the same boxes; a
    # full mask turns each into its window, 10 % wider on every side, inside the frame.
    unrefined = tuple(
        (name, tuple(kv for kv in opts if kv[0] != "segment")) for name, opts in cfg.expert_options
    )
    plain = skytrace.label(
        clip_video, config=replace(cfg, expert_options=unrefined), classifier="none"
    ).expert_boxes
    refined = result.expert_boxes
    before = plain.xyxy_px[np.asarray(plain.expert) == "motion"]
    after = refined.xyxy_px[np.asarray(refined.expert) == "motion"]
    everywhere = np.ones((360, 640), bool)
    expected = [tighten_to_mask(b, everywhere, margin=0.1, min_mask_px=4) for b in before]
    np.testing.assert_array_equal(after, np.array(expected).reshape(-1, 4))
    assert (after[:, 2] - after[:, 0] > before[:, 2] - before[:, 0]).all()
    # The same file through the command line; label.json records the segment tables.
    out = tmp_path / "out"
    proc = run_cli("label", str(clip_video), "--out", str(out), "--config", str(config), "-q")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((out / "label.json").read_text())
    assert doc["detections_per_expert"]["yolo"] == counts["yolo"]
    options = dict((n, dict(o)) for n, o in doc["parameters"]["expert_options"])
    assert options["motion"]["segment"]["margin"] == 0.1
    assert options["yolo"]["segment"]["method"] == "sam"


def test_a_bad_segment_table_is_a_clear_error(clip_video, tmp_path):
    config = tmp_path / "c.toml"
    config.write_text(
        '[label]\nexperts = ["motion", "sky-contrast"]\n'
        '[experts.motion.segment]\nmethod = "sam"\nmargn = 0.1\n'
    )
    proc = run_cli("label", str(clip_video), "--out", str(tmp_path / "o"), "--config", str(config))
    assert_one_line_error(proc, "unknown key experts.motion.segment.margn (did you mean margin?)")
    config.write_text(
        '[label]\nexperts = ["motion", "sky-contrast"]\n[experts.motion.segment]\nmethod = "grabcut"\n'
    )
    proc = run_cli("label", str(clip_video), "--out", str(tmp_path / "o"), "--config", str(config))
    assert_one_line_error(proc, "unknown segmenter 'grabcut'; available: sam")
