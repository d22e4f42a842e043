"""Acquisition on disk: catalog, sampler, scorers, aggregation, cutting, the folder pipeline, kill and resume."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import render_small, write_video
from test_video_and_cli import assert_one_line_error, run_cli

from skytrace.acquisition.aggregate import FilterConfig, summarize
from skytrace.acquisition.catalog import Catalog, CatalogError
from skytrace.acquisition.decide import rule_decision
from skytrace.acquisition.offline_scorer import OfflineScorer
from skytrace.acquisition.queries import TemplateQueries
from skytrace.acquisition.sample import SampleStats, sample_bursts
from skytrace.io.cut import cut_clip, keyframe_times
from skytrace.io.video import iter_frames, probe
from skytrace.models.clip import Prompts, scores_from_logits
from skytrace.types import FrameScore

# -- catalog ------------------------------------------------------------------------------


def test_catalog_is_idempotent_and_transactional(tmp_path):
    with Catalog(tmp_path / "c.sqlite") as cat:
        vid, new = cat.add_video(source_key="file:/a.mp4", source="folder", path="/a.mp4")
        again, new2 = cat.add_video(source_key="file:/a.mp4", source="folder", path="/a.mp4")
        assert (vid, new, new2) == (again, True, False)
        with pytest.raises(RuntimeError), cat.transaction():
            cat.update_video(vid, state="scored")
            raise RuntimeError("killed mid-step")
        assert cat.video(vid).state == "discovered"  # rolled back
        with cat.transaction():
            cat.add_decision(vid, decider="rules", decision="accept", reason="ok", inputs={"a": 1})
            cat.add_clip(vid, 1.0, 5.0)
            cat.add_clip(vid, 1.0, 5.0)
            cat.update_video(vid, state="accepted")
        cat.add_decision(vid, decider="rules", decision="accept", reason="again", inputs={})
        assert len(cat.clips(vid)) == 1 and len(cat.decisions()) == 1
        assert cat.counts()["accepted"] == 1
    assert (
        sqlite3.connect(tmp_path / "c.sqlite").execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    )


def test_corrupted_catalog_is_one_clear_error(tmp_path):
    bad = tmp_path / "catalog.sqlite"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(CatalogError, match="not a usable skytrace catalog"):
        Catalog(bad)
    proc = run_cli("acquire", "--folder", str(tmp_path), "--out", str(tmp_path), "-q")
    assert_one_line_error(proc, "not a usable skytrace catalog")


# -- scores and decisions -----------------------------------------------------------------------


def test_softmax_scores_follow_the_paper_rules():
    prompts = Prompts(
        present=("drone",), absent=("no drone",), static=("static",), dynamic=("dynamic",)
    )
    logits = np.array(
        [
            [30.0, 28.0, 25.0, 24.0],  # drone wins, margin tanh(1)=0.76, static 0.46
            [28.0, 30.0, 24.0, 25.0],  # no drone wins
            [28.1, 28.0, 25.0, 25.0],
        ]
    )  # drone by a hair: margin < τ
    s = scores_from_logits([0.0, 0.5, 1.0], logits, prompts)
    assert s[0].drone_visible and abs(s[0].visibility_margin - np.tanh(1.0)) < 1e-9
    assert abs(s[0].relevance - 1 / (1 + np.exp(-2.0))) < 1e-9
    assert abs(s[0].static_confidence - np.tanh(0.5)) < 1e-9
    assert not s[1].drone_visible and s[1].static_confidence < 0
    assert s[2].drone_visible and s[2].visibility_margin < 0.3


def _scores(visible: list[bool], static: list[float], rel: float = 0.9) -> list[FrameScore]:
    return [
        FrameScore(i * 0.5, rel if v else 0.9, v, 0.8 if v else 0.8, st)
        for i, (v, st) in enumerate(zip(visible, static, strict=True))
    ]


def test_segments_and_rule_thresholds():
    cfg = FilterConfig(min_clip_s=3.0)
    # 8 s static with the drone, then 4 s of panning.
    s = summarize(_scores([True] * 16 + [True] * 8, [0.8] * 16 + [-0.9] * 8), cfg)
    assert len(s.qualifying) == 1
    seg = s.qualifying[0]
    assert seg.start_s == 0.0 and abs(seg.end_s - 7.75) < 1e-9  # last sample 7.5 s, ± half a step
    assert rule_decision(s, cfg)[0] == "accept"
    # Relevance just under 0.7 and static confidence just under 0.3 are rejected; at the threshold accepted.
    for rel, st, ok in ((0.69, 0.8, False), (0.7, 0.3, True), (0.9, 0.29, False)):
        d, why = rule_decision(summarize(_scores([True] * 10, [st] * 10, rel=rel), cfg), cfg)
        assert (d == "accept") == ok, (rel, st, why)
    # A drone in 2 of 12 samples (first and last) is not enough.
    d, why = rule_decision(summarize(_scores([True] + [False] * 10 + [True], [0.8] * 12), cfg), cfg)
    assert d == "reject" and "drone seen in" in why
    assert rule_decision(summarize([], cfg), cfg)[0] == "reject"


def test_template_queries_are_multilingual_and_new():
    q = TemplateQueries().propose("DJI Mavic 3 drone", "youtube", 8, exclude=["DJI Mavic 3 drone"])
    assert len(q) == 8 and len(set(q)) == 8 and "DJI Mavic 3 drone" not in q
    assert any("无人机" in x for x in q) and any("ドローン" in x for x in q)
    more = TemplateQueries().propose("DJI Mavic 3 drone", "youtube", 8, exclude=q)
    assert not set(more) & set(q)


# -- sampling and cutting ---------------------------------------------------------------------------


def _counter_video(path: Path, n: int, keyint: int, fps: float = 30.0) -> Path:
    """Frames whose brightness encodes their index, so decoded frames can be identified."""
    from skytrace.io.files import VideoWriter

    with VideoWriter(
        path, 64, 48, fps, keyint=keyint, metadata={"comment": "skytrace_intrinsics=50,50,32,24"}
    ) as w:
        for i in range(n):
            w.write(np.full((48, 64, 3), (i * 2) % 250, np.uint8))
    return path


def test_sampler_seeks_instead_of_decoding_everything(tmp_path):
    video = _counter_video(tmp_path / "long.mp4", 900, keyint=15)  # 30 s
    stats = SampleStats()
    bursts = list(sample_bursts(video, 0.25, burst_frames=3, stats=stats))
    assert len(bursts) == 8
    # The rate's grid whatever the burst: the first sample, at the video's first frame, holds
    # only that frame; every later one the two frames before it as well.
    assert [f.index for f in bursts[0].frames] == [0]
    assert np.allclose([b.t_s for b in bursts], np.arange(8) * 4.0, atol=1 / 30 + 1e-6)
    for b in bursts[1:]:
        assert len(b.frames) == 3
        idx = [f.index for f in b.frames]
        assert idx == list(range(idx[0], idx[0] + 3))  # consecutive
        assert abs(b.t_s - b.frames[-1].t_s) < 1e-9
        # The picture is the frame the timestamp says it is.
        assert abs(int(b.frames[-1].image[0, 0, 0]) - (b.frames[-1].index * 2) % 250) <= 3
    assert np.allclose(np.diff([b.t_s for b in bursts]), 4.0, atol=1 / 30 + 1e-6)
    assert stats.seeks >= 7 and stats.decoded < 900 / 4
    dense = SampleStats()
    assert len(list(sample_bursts(video, 2.0, stats=dense))) == 60
    assert dense.decoded <= 900 + 5


def test_cut_stream_copies_at_a_keyframe_and_reencodes_otherwise(tmp_path):
    video = _counter_video(tmp_path / "src.mp4", 300, keyint=30)  # keyframes every 1 s
    keys = keyframe_times(video)
    assert np.allclose(keys[:3], [0.0, 1.0, 2.0], atol=1e-6)
    copy = cut_clip(video, tmp_path / "copy.mp4", 2.9, 6.0)  # keyframe at 3.0 is within 0.5 s
    assert copy.method == "copy" and abs(copy.start_s - 3.0) < 1e-6
    frames = list(iter_frames(copy.path))
    assert len(frames) == 90 and abs(int(frames[0].image[0, 0]) - (90 * 2) % 250) <= 3
    assert probe(copy.path).metadata.get("comment", "").startswith("skytrace_intrinsics")
    enc = cut_clip(video, tmp_path / "enc.mp4", 2.4, 4.0)  # keyframes at 2.0 and 3.0: neither fits
    assert enc.method == "reencode"
    frames = list(iter_frames(enc.path))
    assert len(frames) == 48 and abs(int(frames[0].image[0, 0]) - (72 * 2) % 250) <= 3
    assert probe(enc.path).metadata.get("comment", "").startswith("skytrace_intrinsics")


# -- offline scorer on rendered clips -------------------------------------------------------------


def test_offline_scorer_tells_static_from_moving_cameras(acquisition_folder):
    scorer = OfflineScorer()

    def scored(name: str) -> list[FrameScore]:
        return list(
            scorer.score(
                sample_bursts(acquisition_folder / name, 2.0, burst_frames=scorer.burst_frames)
            )
        )

    good, pan, empty = scored("good_a.mp4"), scored("pan.mp4"), scored("empty_sky.mp4")
    assert np.mean([s.static_confidence >= 0.3 for s in good]) > 0.9
    assert np.mean([s.static_confidence >= 0.3 for s in pan]) < 0.2
    assert np.mean([s.drone_visible for s in good]) > 0.6
    assert not any(s.drone_visible for s in empty)


# -- the folder pipeline -----------------------------------------------------------------------------


def _states(dataset: Path) -> dict[str, str]:
    with Catalog(dataset / "catalog.sqlite") as cat:
        return {Path(v.path or v.source_key).name: v.state for v in cat.videos()}


def test_acquire_folder_end_to_end_and_rerun_is_idempotent(acquisition_folder, tmp_path):
    ds = tmp_path / "ds"
    proc = run_cli(
        "acquire", "--folder", str(acquisition_folder), "--out", str(ds), "--label", "-q"
    )
    assert proc.returncode == 0, proc.stderr
    assert "without a video extension" in proc.stderr  # notes.txt and the truth sidecars
    states = _states(ds)
    assert states["broken.mp4"] == "failed"
    assert states["good_a.mp4"] == states["good_b.mp4"] == "labelled"
    for bad in ("pan.mp4", "shake.mp4", "empty_sky.mp4", "tiny.mp4"):
        assert states[bad] == "rejected", (bad, states)
    with Catalog(ds / "catalog.sqlite") as cat:
        clips = cat.clips(state="labelled")
        assert len(clips) == 2
        for c in clips:
            assert Path(c.path).exists() and (Path(c.label_dir) / "trajectory.csv").exists()
            assert c.end_s - c.start_s >= 3.0
            video = cat.video(c.video_id)
            assert c.end_s <= (video.duration_s or 0) + 1e-6  # clip times stay inside the video
            end_in_name = float(Path(c.path).stem.rsplit("-", 1)[1])
            assert end_in_name <= (video.duration_s or 0) + 0.005
        before = (len(cat.videos()), len(cat.decisions()), len(cat.clips()), len(cat.scores(2)))
        failed = cat.videos("failed")[0]
        assert "not a readable video" in (failed.reason or "")
        decision = cat.decision(cat.videos("rejected")[0].id)
        assert decision and decision.decider == "rules" and decision.inputs["scores"]["samples"] > 0
    proc = run_cli(
        "acquire", "--folder", str(acquisition_folder), "--out", str(ds), "--label", "-q"
    )
    assert proc.returncode == 0, proc.stderr
    with Catalog(ds / "catalog.sqlite") as cat:
        assert (
            len(cat.videos()),
            len(cat.decisions()),
            len(cat.clips()),
            len(cat.scores(2)),
        ) == before
    out = run_cli("catalog", str(ds), "--json")
    assert out.returncode == 0 and len(out.stdout.splitlines()) == len(states)
    table = run_cli("catalog", str(ds))
    assert "labelled 2" in table.stdout and "failures" in table.stdout


def test_acquire_bad_inputs_are_one_line(tmp_path):
    (tmp_path / "empty").mkdir()
    assert_one_line_error(
        run_cli("acquire", "--folder", str(tmp_path / "empty"), "--out", str(tmp_path / "d")),
        "no video files to acquire",
    )
    assert_one_line_error(
        run_cli("acquire", "--folder", str(tmp_path / "nope"), "--out", str(tmp_path / "d")),
        "no such folder",
    )
    assert_one_line_error(
        run_cli("acquire", "--out", str(tmp_path / "d")), "say where videos come from"
    )
    assert_one_line_error(run_cli("catalog", str(tmp_path / "nothing")), "no catalog here")
    env = {k: v for k, v in os.environ.items() if k != "OPENAI_API_KEY"}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "skytrace.cli",
            "acquire",
            "--folder",
            str(tmp_path / "empty"),
            "--out",
            str(tmp_path / "d"),
            "--chat-model",
            "gpt-4o",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert_one_line_error(proc, "needs an API key in $OPENAI_API_KEY")


def test_sigkill_halfway_then_resume_loses_nothing(tmp_path):
    folder = tmp_path / "videos"
    folder.mkdir()
    for i in range(6):
        # Alternate good and bad so both decisions are in flight when the kill lands.
        render_small(
            folder / f"clip{i}.mp4", seed=40 + i, camera_motion="static" if i % 2 == 0 else "pan"
        )
    ds = tmp_path / "ds"
    args = [
        sys.executable,
        "-m",
        "skytrace.cli",
        "acquire",
        "--folder",
        str(folder),
        "--out",
        str(ds),
        "--label",
        "-q",
    ]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    decided = 0
    while time.time() < deadline and proc.poll() is None:
        if (ds / "catalog.sqlite").exists():
            try:
                with sqlite3.connect(ds / "catalog.sqlite", timeout=5) as db:
                    decided = db.execute("SELECT COUNT(*) FROM decisions").fetchone()[0]
            except sqlite3.OperationalError:
                decided = 0
            if decided >= 2:
                break
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed; make it longer"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 2 <= decided < 6
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    with Catalog(ds / "catalog.sqlite") as cat:
        videos = cat.videos()
        assert len(videos) == 6 and len({v.source_key for v in videos}) == 6
        assert all(v.state in ("labelled", "rejected") for v in videos), [v.state for v in videos]
        decisions = cat.decisions()
        assert sorted(d.video_id for d in decisions) == sorted(v.id for v in videos)
        for v in videos:
            assert len({s.t_s for s in cat.scores(v.id)}) == len(cat.scores(v.id)) > 0
        clips = cat.clips()
        assert clips and all(c.state == "labelled" for c in clips)
        assert sorted(Path(c.path).name for c in clips) == sorted(
            p.name for p in (ds / "clips").iterdir()
        )
    for c in clips:
        assert len(list(iter_frames(c.path))) >= 90  # ≥ 3 s at 30 fps: complete files
    assert not list((ds / "clips").glob(".*")) and not any((ds / ".tmp").iterdir())


def test_rotated_and_tiny_videos_are_handled(tmp_path):
    sky = np.full((96, 128, 3), (150, 180, 220), np.uint8)
    write_video(tmp_path / "rot.mp4", [sky] * 10, rotation_deg=90)
    bursts = list(sample_bursts(tmp_path / "rot.mp4", 2.0))
    assert bursts and bursts[0].frames[0].image.shape[:2] == (128, 96)


def test_edge_sharpness_separates_hard_edges_from_soft_clouds():
    import cv2

    from skytrace.acquisition.offline_scorer import OfflineScorerConfig, edge_sharpness

    sky = np.full((120, 160), 170, np.uint8)
    drone = sky.copy()
    drone[50:58, 60:76] = 60  # a dark, hard-edged body
    cloud = sky.astype(np.float32)
    cloud[45:65, 55:80] += 50
    cloud = cv2.GaussianBlur(cloud, (0, 0), 3.0).clip(0, 255).astype(np.uint8)  # a soft puff
    box = np.array([58.0, 48.0, 78.0, 60.0])
    threshold = OfflineScorerConfig().min_sharpness
    assert (
        edge_sharpness(drone, box)
        >= threshold
        > edge_sharpness(cloud, np.array([55.0, 45.0, 80.0, 65.0]))
    )
    assert edge_sharpness(sky, box) == 0.0  # no contrast, no object
