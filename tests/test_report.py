"""Overlay videos, trajectory plots and the HTML report, the report driven in headless
Chromium (Debian's, through Playwright): gallery → clip page, the video plays, no console
error, no request leaves the machine, untrusted text stays text."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from conftest import render_small
from test_video_and_cli import run_cli

from skytrace.acquisition.catalog import Catalog
from skytrace.io.video import iter_frames, probe
from skytrace.report.overlay import EXPERT_COLOURS, load_labels, write_overlay
from skytrace.run.corpus import RunConfig, run_corpus

EVIL_TITLE = "Drone <script>window.__pwned = 1</script> \"quoted\" 'single' </title><b>bold</b>"
EVIL_UPLOADER = '"><img src=x onerror="window.__pwned = 2">'
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two rendered clips acquired and labelled; the first video's metadata is hostile."""
    folder = tmp_path_factory.mktemp("report_videos")
    for i in range(2):
        render_small(folder / f"clip{i}.mp4", seed=20 + i, duration_s=4.0)
    ds = tmp_path_factory.mktemp("report") / "ds"
    proc = run_cli("acquire", "--folder", str(folder), "--out", str(ds), "-q")
    assert proc.returncode == 0, proc.stderr
    with Catalog(ds / "catalog.sqlite") as cat:
        first = cat.clips(state="cut")[0].video_id
        cat.update_video(
            first,
            title=EVIL_TITLE,
            uploader=EVIL_UPLOADER,
            url="javascript:window.__pwned=3",
            license="CC BY 4.0 | <i>x</i>",
        )
    assert run_corpus(ds, RunConfig()).labelled >= 1
    return ds


@pytest.fixture(scope="module")
def report(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("html") / "report"
    proc = run_cli("report", str(dataset), "--out", str(out), "-q")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"report: {(out / 'index.html').resolve()}"
    return out


def _labels_dir(dataset: Path) -> tuple[Path, Path]:
    with Catalog(dataset / "catalog.sqlite") as cat:
        clip = cat.clips(state="labelled")[0]
    return dataset / "clips" / Path(clip.path or "").name, Path(clip.label_dir or "")


def test_overlay_draws_each_expert_in_its_colour_and_plays_as_h264(dataset, tmp_path):
    clip, labels = _labels_dir(dataset)
    out = tmp_path / "overlay.mp4"
    proc = run_cli("overlay", str(clip), "--labels", str(labels), "--out", str(out), "-q")
    assert proc.returncode == 0, proc.stderr
    src, ov = probe(clip), probe(out)
    assert (ov.codec, ov.width, ov.height, ov.frame_count) == (
        "h264",
        src.width,
        src.height,
        src.frame_count,
    )
    data = load_labels(labels)
    f = data.frames
    row = int(np.flatnonzero(f["support"] >= 2)[0])
    frame = next(fr for fr in iter_frames(out, "rgb24") if fr.index == int(f["frame"][row]))
    x0, y0, x1, y1 = (int(f[c][row]) for c in ("raw_x0", "raw_y0", "raw_x1", "raw_y1"))
    top_edge = frame.image[max(y0 - 1, 0) : y0 + 2, x0 : x1 + 1].astype(int)
    assert (top_edge.min(axis=2) > 200).any()  # the fused box, white, survives H.264
    # The same, scaled down: even sides for 4:2:0.
    small = write_overlay(clip, data, tmp_path / "small.mp4", max_height=181)
    info = probe(small)
    assert info.height == 180 and info.width % 2 == 0


def test_painter_draws_each_expert_box_in_its_colour():
    from skytrace.report.overlay import FUSED, OverlayData, _Painter

    t = 3
    frames = {
        "frame": np.arange(t),
        "time_s": np.arange(t) / 30.0,
        **{c: np.full(t, np.nan) for c in ("u", "v", "x0", "y0", "x1", "y1", "Z", "sigma_Z")},
        "raw_x0": np.array([np.nan, 150.0, np.nan]),
        "raw_y0": np.array([np.nan, 20.0, np.nan]),
        "raw_x1": np.array([np.nan, 190.0, np.nan]),
        "raw_y1": np.array([np.nan, 50.0, np.nan]),
        "support": np.array([0, 2, 0]),
        "measured": np.zeros(t, bool),
    }
    names = np.array(list(EXPERT_COLOURS), dtype=object)
    xyxy = np.array([[10, 60, 40, 90], [60, 60, 90, 90], [110, 60, 140, 90]], float)
    data = OverlayData(frames, np.ones(3, np.int64), names, xyxy, "drone 0.90", tuple(names))
    image = np.full((180, 320, 3), 40, np.uint8)
    _Painter(data, 1.0, 180).draw(image, 1, np.arange(3))
    for name, (x0, y0, _, _) in zip(names, xyxy.astype(int), strict=True):
        assert tuple(image[y0, x0 + 5]) == EXPERT_COLOURS[name], name
    assert tuple(image[20, 170]) == FUSED  # the fused box's top edge


def test_overlay_refuses_a_folder_without_labels(dataset, tmp_path):
    clip, _ = _labels_dir(dataset)
    proc = run_cli(
        "overlay", str(clip), "--labels", str(tmp_path), "--out", str(tmp_path / "o.mp4")
    )
    assert proc.returncode == 2 and "no trajectory.parquet and label.json" in proc.stderr
    proc = run_cli(
        "overlay", str(clip), "--labels", str(tmp_path), "--out", str(tmp_path / "o.avi")
    )
    assert proc.returncode == 2 and "H.264 .mp4" in proc.stderr


def test_plots_label_every_axis_with_units_and_frame(dataset, tmp_path):
    clip, labels = _labels_dir(dataset)
    with Catalog(dataset / "catalog.sqlite") as cat:
        source = cat.video(cat.clips(state="labelled")[0].video_id).path
    proc = run_cli("plot", str(labels), "--out", str(tmp_path), "--truth", str(source))
    assert proc.returncode == 0, proc.stderr
    names = sorted(p.name for p in tmp_path.iterdir())
    assert len(names) == 6 and {Path(n).suffix for n in names} == {".png", ".svg"}
    axes = next(tmp_path.glob("*_axes.svg")).read_text()
    for text in ("X (m, camera frame)", "Z error (m)", "time (s)", "truth", "raw cue", "RTS"):
        assert text in axes, text
    views = next(tmp_path.glob("*_views.svg")).read_text()
    assert "X, right (m)" in views and "Y, down (m)" in views and "camera frame" in views


def test_report_escapes_untrusted_text_everywhere(report, dataset):
    pages = [report / "index.html", *sorted((report / "clips").glob("*.html"))]
    text = "\n".join(p.read_text() for p in pages)
    assert "<script>window.__pwned" not in text and "<img src=x" not in text
    assert "javascript:" not in text.replace("javascript:window.__pwned=3", "")  # only as text
    assert 'href="javascript' not in text
    assert "&lt;script&gt;window.__pwned = 1&lt;/script&gt;" in text
    assert "&lt;/title&gt;&lt;b&gt;bold&lt;/b&gt;" in text
    # Data for the scripts: no raw "<" inside the JSON blocks.
    for block in re.findall(r'<script type="application/json"[^>]*>(.*?)</script>', text, re.S):
        assert "<" not in block and json.loads(block)


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium (make test installs Debian's)")
def test_report_in_headless_chromium(report, tmp_path):
    playwright = pytest.importorskip("playwright.sync_api")
    shots = Path(os.environ.get("SKYTRACE_SCREENSHOTS", tmp_path / "screenshots"))
    shots.mkdir(parents=True, exist_ok=True)
    errors: list[str] = []
    outside: list[str] = []
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("requestfailed", lambda r: errors.append(f"failed: {r.url}"))
        page.on("request", lambda r: None if r.url.startswith("file://") else outside.append(r.url))
        page.goto((report / "index.html").as_uri())
        cards = page.locator(".card")
        assert cards.count() >= 1
        assert page.locator("#shown").text_content() == f"{cards.count()} of {cards.count()} clips"
        page.screenshot(path=str(shots / "gallery.png"), full_page=True)
        # Untrusted text is shown as text, and no script of it ran.
        assert page.evaluate("window.__pwned") is None
        assert EVIL_TITLE in page.locator(".card .title").all_text_contents()
        # Filtering: an impossible confidence hides every card.
        page.fill("#min-confidence", "1.5")
        assert page.locator(".card:visible").count() == 0
        page.fill("#min-confidence", "0")
        page.select_option("#sort", "distance")
        page.check("#descending")
        assert page.locator(".card:visible").count() == cards.count()
        page.locator(".card", has_text="Drone <script>").click()
        page.wait_for_load_state("load")
        assert page.title().startswith(EVIL_TITLE)
        assert page.locator("#clip-title").text_content() == EVIL_TITLE
        assert page.evaluate("window.__pwned") is None
        assert page.locator("a[href^='javascript']").count() == 0
        played = page.evaluate(
            """async () => {
                const v = document.getElementById('overlay');
                await v.play();
                await new Promise(r => setTimeout(r, 700));
                v.pause();
                return {t: v.currentTime, w: v.videoWidth, error: v.error && v.error.code};
            }"""
        )
        assert played["error"] is None and played["t"] > 0.2 and played["w"] > 0, played
        canvas = page.locator("#trajectory")
        assert canvas.get_attribute("data-drawn") == "1"
        before = page.evaluate("document.getElementById('trajectory').toDataURL()")
        box = canvas.bounding_box()
        page.mouse.move(box["x"] + 200, box["y"] + 200)
        page.mouse.down()
        page.mouse.move(box["x"] + 320, box["y"] + 240)
        page.mouse.up()
        assert page.evaluate("document.getElementById('trajectory').toDataURL()") != before
        page.screenshot(path=str(shots / "clip.png"), full_page=True)
        page.click("#back")
        page.wait_for_load_state("load")
        assert page.locator(".card").count() == cards.count()
        browser.close()
    assert errors == [] and outside == [], (errors, outside)
    assert (shots / "gallery.png").stat().st_size > 10_000 and (shots / "clip.png").exists()


def test_view_serves_the_report_on_loopback(dataset, report):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "skytrace.cli",
            "view",
            str(dataset),
            "--out",
            str(report),
            "--port",
            "0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        url = re.search(r"http://127\.0\.0\.1:\d+/", line)
        assert url, (line, proc.stderr.read() if proc.stderr else "")
        deadline = time.monotonic() + 20
        while True:
            try:
                with urllib.request.urlopen(url.group(0) + "index.html", timeout=5) as r:
                    body = r.read().decode()
                break
            except OSError:
                assert time.monotonic() < deadline
                time.sleep(0.1)
        assert "skytrace report" in body and 'class="card"' in body
    finally:
        proc.terminate()
        proc.wait(timeout=10)
