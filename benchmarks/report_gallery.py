"""How fast the HTML report's gallery opens in headless Chromium, for a 200-clip dataset.

    python benchmarks/report_gallery.py [--clips 200] [--workdir DIR] [--overlays] [--json F]

Renders short 640x360 videos (cached) until acquisition has cut ``--clips`` clips, labels them
(``skytrace run --executor process``), writes the report (without overlay videos unless
``--overlays``: the gallery shows thumbnails only), then opens ``index.html`` from disk in
Debian's Chromium through Playwright five times, each in a fresh page, and reports the
time to the ``load`` event (navigation timing) and until the gallery script has shown
every card. The target is under 2 s.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def skytrace(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "skytrace.cli", *args], check=True)


def _clips(ds: Path) -> int:
    if not (ds / "catalog.sqlite").exists():
        return 0
    from skytrace.acquisition.catalog import Catalog

    with Catalog(ds / "catalog.sqlite") as cat:
        return sum(c.path is not None for c in cat.clips())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--clips", type=int, default=200)
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "skytrace-bench")
    ap.add_argument("--overlays", action="store_true")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from skytrace.eval.synth import SceneConfig, render

    videos = args.workdir / "gallery_videos"
    videos.mkdir(parents=True, exist_ok=True)
    ds = args.workdir / "gallery_dataset"
    render_s = label_s = 0.0
    made = len(list(videos.glob("g*.mp4")))  # g0000 … already rendered
    # Acquisition rejects some renders (too little of the drone visible): render and
    # acquire in rounds until the dataset has --clips clips. Both steps are incremental.
    while _clips(ds) < args.clips or not (ds / "catalog.sqlite").exists():
        t0 = time.perf_counter()
        for _ in range(max(args.clips - _clips(ds), 10)):
            path = videos / f"g{made:04d}.mp4"
            if not path.exists():
                cfg = SceneConfig(
                    width_px=640,
                    height_px=360,
                    duration_s=4.0,
                    min_range_m=10.0,
                    max_range_m=30.0,
                    horizon=True,
                    pitch_deg=8.0,
                    seed=1000 + made,
                )
                render(path, cfg)
            made += 1
        render_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        skytrace("acquire", "--folder", str(videos), "--out", str(ds), "-q")
        label_s += time.perf_counter() - t0
        print(f"{made} videos rendered, {_clips(ds)} clips cut", flush=True)
    t0 = time.perf_counter()
    skytrace("run", str(ds), "--executor", "process", "--workers", "2", "-q")
    label_s += time.perf_counter() - t0
    out = args.workdir / "gallery_report"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    flags = ["--overlays" if args.overlays else "--no-overlays"]
    skytrace("report", str(ds), "--out", str(out), "--workers", "2", "-q", *flags)
    report_s = time.perf_counter() - t0

    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    loads, shown = [], []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
        for _ in range(5):
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            t = time.perf_counter()
            page.goto((out / "index.html").as_uri(), wait_until="load")
            page.wait_for_function("document.getElementById('shown').textContent.length > 0")
            shown.append(time.perf_counter() - t)
            nav = page.evaluate(
                "(() => { const n = performance.getEntriesByType('navigation')[0];"
                " return n.loadEventEnd - n.startTime; })()"
            )
            loads.append(nav / 1000.0)
            cards = page.locator(".card").count()
            page.close()
        browser.close()
    row = {
        "clips_in_report": cards,
        "render_s": render_s,
        "acquire_and_label_s": label_s,
        "report_build_s": report_s,
        "gallery_load_event_s": statistics.median(loads),
        "gallery_ready_s": statistics.median(shown),
        "index_html_bytes": (out / "index.html").stat().st_size,
        "thumbnails_bytes": sum(p.stat().st_size for p in (out / "media").glob("*.jpg")),
    }
    print(json.dumps(row, indent=2))
    verdict = "under" if row["gallery_ready_s"] < 2.0 else "OVER"
    print(f"gallery of {cards} clips ready in {row['gallery_ready_s']:.2f} s ({verdict} 2 s)")
    if args.json:
        args.json.write_text(json.dumps(row, indent=2))


if __name__ == "__main__":
    main()
