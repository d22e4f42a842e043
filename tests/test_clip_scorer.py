"""The CLIP scorer end to end on a tiny CLIP built from a config with random weights (no download)."""

from __future__ import annotations

import numpy as np
import pytest

from skytrace.acquisition.catalog import Catalog
from skytrace.acquisition.sample import sample_bursts
from skytrace.acquisition.sources import FolderSource
from skytrace.models.clip import HFClipScorer, Prompts
from skytrace.run.acquire import AcquireConfig, acquire

torch = pytest.importorskip(
    "torch"
)  # a test dependency (make test installs it); here for a clear message
transformers = pytest.importorskip("transformers")


def test_clip_scorer_matches_an_independent_forward_pass(tiny_clip, acquisition_folder):
    from transformers import CLIPModel, CLIPTokenizer

    prompts = Prompts()
    scorer = HFClipScorer(
        model=str(tiny_clip), prompts=prompts, local_files_only=True, batch_size=3
    )
    bursts = list(sample_bursts(acquisition_folder / "good_a.mp4", 2.0))
    scores = list(scorer.score(bursts))
    assert len(scores) == len(bursts) == 12

    # The same numbers by hand: CLIP's own embeddings, cosine × logit scale, softmax per prompt set.
    net = CLIPModel.from_pretrained(tiny_clip).eval()
    tok = CLIPTokenizer.from_pretrained(tiny_clip)
    texts = [*prompts.present, *prompts.absent, *prompts.static, *prompts.dynamic]
    with torch.no_grad():
        t = net.get_text_features(**tok(texts, padding=True, return_tensors="pt"))
        t = getattr(t, "pooler_output", t)
        pixels = torch.stack(
            [torch.from_numpy(_reference_preprocess(b.frames[-1].image)) for b in bursts]
        )
        i = net.get_image_features(pixel_values=pixels)
        i = getattr(i, "pooler_output", i)
    t = t / t.norm(dim=-1, keepdim=True)
    i = i / i.norm(dim=-1, keepdim=True)
    logits = (net.logit_scale.exp() * i @ t.T).detach().numpy()
    n_vis = len(prompts.present) + len(prompts.absent)
    vis = np.exp(logits[:, :n_vis]) / np.exp(logits[:, :n_vis]).sum(1, keepdims=True)
    view = np.exp(logits[:, n_vis:]) / np.exp(logits[:, n_vis:]).sum(1, keepdims=True)
    for k, s in enumerate(scores):
        assert s.relevance == pytest.approx(vis[k].max(), abs=1e-4)
        assert s.visibility_margin == pytest.approx(vis[k].max() - vis[k].min(), abs=1e-4)
        assert s.drone_visible == (int(np.argmax(vis[k])) < len(prompts.present))
        assert s.static_confidence == pytest.approx(view[k, 0] - view[k, 1], abs=1e-4)
        assert s.t_s == pytest.approx(bursts[k].t_s)


def _reference_preprocess(rgb: np.ndarray) -> np.ndarray:
    """transformers' own CLIP image processor (PIL backend), as the reference for our preprocessing."""
    from transformers.models.clip.image_processing_pil_clip import CLIPImageProcessorPil

    proc = CLIPImageProcessorPil(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32})
    return proc(images=[rgb], return_tensors="np")["pixel_values"][0].astype(np.float32)


def test_clip_scorer_runs_inside_acquisition(tiny_clip, acquisition_folder, tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    (folder / "good_a.mp4").symlink_to(acquisition_folder / "good_a.mp4")
    cfg = AcquireConfig(
        scorer="clip", scorer_options=(("model", str(tiny_clip)), ("local_files_only", True))
    )
    acquire(tmp_path / "ds", [FolderSource(folder)], cfg)
    with Catalog(tmp_path / "ds" / "catalog.sqlite") as cat:
        (video,) = cat.videos()
        scores = cat.scores(video.id)
        assert len(scores) == 12 and {s.scorer for s in scores} == {"clip"}
        assert video.state in ("accepted", "rejected") and cat.decision(video.id) is not None


def test_missing_model_is_a_clear_error(tmp_path):
    from skytrace.types import SkytraceError

    scorer = HFClipScorer(model=str(tmp_path / "no-such-model"), local_files_only=True)
    with pytest.raises(SkytraceError, match="cannot load CLIP model"):
        list(scorer.score([]))
