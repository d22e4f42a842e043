"""Bad input: one line and exit 2 before any work; outputs that claim only what was measured."""

from __future__ import annotations

import json
import os
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import render_small

from skytrace.acquisition.catalog import Catalog
from skytrace.cli import run


@pytest.fixture(scope="module")
def small_clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 320x240, 3 s rendered Mavic 3 at 10-20 m."""
    return render_small(
        tmp_path_factory.mktemp("robust") / "small.mp4",
        width_px=320,
        height_px=240,
        duration_s=3.0,
        max_range_m=20.0,
        seed=3,
    )


def cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    code = run([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_user_error(result: tuple[int, str, str], needle: str) -> None:
    code, _, err = result
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and "Traceback" not in err, err
    assert len(lines) == 1 and lines[0].startswith("skytrace: error: ") and needle in lines[0], err


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--out", "{file}"], "exists and is not a folder"),
        (["--out", "{file}/sub"], "cannot write there"),
        (["--experts", "motion"], "name at least 2"),
        (["--experts", ","], "no expert named"),
        (["--experts", "motion,motion"], "name at least 2"),
        (["--intrinsics", "700,700,5000,-40"], "outside the 320x240 image"),
        (["--intrinsics", "nan,700,160,120"], "must be finite"),
        (["--camera-pitch", "400"], "between -90 and 90"),
    ],
)
def test_label_input_errors_are_one_line(capsys, tmp_path, small_clip, args, needle):
    (tmp_path / "afile").write_text("x")
    args = [a.replace("{file}", str(tmp_path / "afile")) for a in args]
    out = [] if "--out" in args else ["--out", str(tmp_path / "o")]
    assert_user_error(cli(capsys, "label", small_clip, *out, *args, "-q"), needle)
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_render_odd_size_is_refused(capsys, tmp_path):
    result = cli(capsys, "render", tmp_path / "o.mp4", "--width", "641", "--height", "361")
    assert_user_error(result, "needs even sides")
    assert "640x360" in result[2] and not list(tmp_path.iterdir())


def test_render_draws_an_aircraft_and_refuses_an_unknown_one(capsys, tmp_path):
    assert_user_error(
        cli(capsys, "render", tmp_path / "g.mp4", "--aircraft", "glider"), "aircraft must be"
    )
    args = ["--aircraft", "helicopter", "--min-range", "100", "--max-range", "200"]
    args += ["--width", "320", "--height", "192", "--duration", "0.5"]
    code, _, err = cli(capsys, "render", tmp_path / "h.mp4", *args)
    assert code == 0, err
    truth = json.loads((tmp_path / "h.truth.json").read_text())
    assert truth["drone"] == "helicopter"


def test_intrinsics_file_is_a_file_whatever_its_suffix(capsys, tmp_path, small_clip):
    cam = tmp_path / "cam.txt"
    cam.write_text(json.dumps({"fx": 300.0, "fy": 300.0, "cx": 160.0, "cy": 120.0}))
    code, _, err = cli(capsys, "label", small_clip, "--out", tmp_path / "o", "--intrinsics", cam)
    assert code == 0, err
    doc = json.loads((tmp_path / "o" / "label.json").read_text())
    assert doc["intrinsics"]["source"] == "file" and doc["intrinsics"]["fx"] == 300.0


def test_internal_errors_are_one_line_and_debug_shows_the_traceback(capsys, monkeypatch):
    import skytrace.labelling.drones as catalog

    def boom() -> None:
        raise ZeroDivisionError("deep inside")

    monkeypatch.setattr(catalog, "catalog", boom)
    code, _, err = cli(capsys, "drones")
    assert code == 1 and err.count("\n") == 1 and "Traceback" not in err
    assert "internal error: ZeroDivisionError: deep inside" in err and "--debug" in err
    code = run(["drones"], debug=True)
    assert code == 1 and "Traceback" in capsys.readouterr().err


def test_url_list_never_stalls_on_a_bad_line(capsys, caplog, tmp_path):
    port = closed_port()
    urls = tmp_path / "urls.txt"
    urls.write_bytes(
        b"file:///etc/passwd\n"
        b"http://bad\xff.example/x.mp4\n"
        b"ftp://127.0.0.1/x.mp4\n"
        + f"http://127.0.0.1:{port}/gone.mp4  # a server that is down\n".encode()
    )
    ds = tmp_path / "ds"
    for _ in range(2):  # a re-run neither crashes nor redoes what failed for good
        code, _, err = cli(
            capsys, "acquire", "--urls", urls, "--out", ds, "--retries", "0", "--sleep", "0", "-q"
        )
        assert code == 0 and "Traceback" not in err, err
    assert any("urls.txt:2: not UTF-8" in r.getMessage() for r in caplog.records)
    with Catalog(ds / "catalog.sqlite") as cat:
        videos = {v.url: v for v in cat.videos()}
    assert len(videos) == 3 and all(v.state == "failed" for v in videos.values())
    assert "refused file URL" in (videos["file:///etc/passwd"].reason or "")
    assert "refused ftp URL" in (videos["ftp://127.0.0.1/x.mp4"].reason or "")
    assert videos[f"http://127.0.0.1:{port}/gone.mp4"].attempts == 1


def test_catalog_table_prints_brackets_as_text(capsys, monkeypatch, tmp_path):
    monkeypatch.setenv("COLUMNS", "200")
    with Catalog(tmp_path / "catalog.sqlite") as cat:
        vid, _ = cat.add_video(source_key="url:x", source="urls", url="http://h/[generic].mp4")
        cat.fail(vid, "[generic] boom [bold]not bold[/bold]")
    code, out, err = cli(capsys, "catalog", tmp_path)
    assert code == 0, err
    assert "[generic] boom [bold]not bold[/bold]" in out and "[generic].mp4" in out


# -- honest outputs ----------------------------------------------------------------------


def test_3d_state_only_near_a_measurement():
    from skytrace.geometry.camera import from_hfov, project
    from skytrace.refine.config import RefineConfig
    from skytrace.refine.ekf import near_measurement, refine
    from skytrace.types import Track2D

    k = from_hfov(640, 360, 60.0)
    n, fps = 180, 30.0
    t = np.arange(n) / fps
    pos = np.column_stack([np.linspace(-2, 2, n), np.full(n, -1.0), np.linspace(20, 12, n)])
    uv = project(pos, k)
    h = 0.3 * k.fy / pos[:, 2]
    xyxy = np.column_stack([uv[:, 0] - h, uv[:, 1] - h / 2, uv[:, 0] + h, uv[:, 1] + h / 2])
    support = np.zeros(n, dtype=int)
    support[30:90] = 2  # 1-3 s, then 2 s without a box, then the last second
    support[150:] = 2
    xyxy[support == 0] = np.nan
    center = np.where(support[:, None] > 0, uv, np.nan)
    track = Track2D(np.arange(n), t, xyxy, np.ones(n), support, center, xyxy[:, 2:] - xyxy[:, :2])
    # The paper's model: it observes h alone, which these boxes (a 2:1 oblong, not the
    # generic silhouette) state consistently, so no measurement is gated after the gap.
    # One filter run over the whole clip (no restart after the 2 s gap), to see the horizon.
    paper = {"observation": "paper", "restart_after_s": np.inf}
    measured_t = t[support > 0]
    since = np.array(
        [np.min(t[i] - measured_t[measured_t <= t[i]], initial=np.inf) for i in range(n)]
    )
    for horizon in (0.5, 0.2):
        out = refine(track, k, "generic", fps, RefineConfig(report_horizon_s=horizon, **paper))
        reported = np.isfinite(out.state[:, 2])
        gap = np.array([np.min(np.abs(t[i] - t[support > 0])) for i in range(n)])
        # The filter starts at the first measurement: nothing is reported before it.
        assert np.array_equal(reported, (gap <= horizon + 1e-9) & (t >= t[30]))
        assert not reported[:30].any() and reported[30:90].all() and reported[150:].all()
        assert np.array_equal(out.measured, support > 0)
        assert np.array_equal(near_measurement(t, support > 0, horizon), gap <= horizon + 1e-9)
        # By default the filter stops 1 s into the gap and starts afresh at frame 150, so
        # the smoother carries nothing back from there: only the time since counts.
        fresh = refine(track, k, "generic", fps, RefineConfig(report_horizon_s=horizon))
        assert np.array_equal(np.isfinite(fresh.state[:, 2]), since <= horizon + 1e-9)
    # The forward filter alone: only the time since the last measurement counts.
    out = refine(track, k, "generic", fps, RefineConfig(method="ekf", **paper))
    assert np.array_equal(np.isfinite(out.state[:, 2]), since <= 0.5 + 1e-9)


def test_trajectory_table_columns_precision_and_metadata(tmp_path, small_clip):
    import pyarrow.parquet as pq

    import skytrace

    result = skytrace.label(small_clip, drone_class="dji-mavic-3", classifier="none")
    result.write(tmp_path / "o")
    df = result.to_pandas()
    has = df["support"] > 0
    assert has.sum() > 30
    np.testing.assert_allclose((df.x1 - df.x0)[has], df.w[has], atol=1e-9)
    np.testing.assert_allclose(((df.y0 + df.y1) / 2)[has], df.v[has], atol=1e-9)
    np.testing.assert_array_equal(
        df[["raw_x0", "raw_y0", "raw_x1", "raw_y1"]].to_numpy(), result.track2d.xyxy_px
    )
    np.testing.assert_allclose(df.w[has], result.track2d.size_px[has.to_numpy(), 0])
    assert df.loc[~has, ["u", "w", "x0", "raw_x0"]].isna().all().all()

    csv = (tmp_path / "o" / "trajectory.csv").read_text().splitlines()
    header = csv[0].split(",")
    times = [row.split(",")[header.index("time_s")] for row in csv[1:]]
    assert all(len(x.split(".")[-1]) <= 6 for x in times) and "0.1" in times  # not 0.1000000001

    table = pq.read_table(tmp_path / "o" / "trajectory.parquet")
    meta = json.loads(table.schema.metadata[b"skytrace"])
    assert meta["skytrace_version"] == skytrace.__version__ and meta["fps"] == pytest.approx(30.0)
    assert (
        meta["intrinsics"]["source"] in ("metadata", "fov-prior")
        and "z forward" in meta["frame_convention"]
    )
    assert all(f.metadata and b"unit" in f.metadata for f in table.schema)
    assert table.schema.field("Z").metadata[b"unit"] == b"m"


def test_files_follow_the_umask(tmp_path, small_clip):
    import skytrace
    from skytrace.io.cut import cut_clip

    result = skytrace.label(small_clip, drone_class="dji-mavic-3", classifier="none")
    old = os.umask(0o027)
    try:
        paths = result.write(tmp_path / "o")
        clip = cut_clip(small_clip, tmp_path / "clip.mp4", 0.0, 1.0)
    finally:
        os.umask(old)
    for p in [*paths.values(), clip.path]:
        assert stat.S_IMODE(Path(p).stat().st_mode) == 0o640, p


def test_clip_times_stay_inside_the_video(tmp_path, small_clip):
    from skytrace.io.cut import cut_clip
    from skytrace.io.video import probe

    duration = probe(small_clip).duration_s
    res = cut_clip(small_clip, tmp_path / "c.mp4", 1.0, duration + 5.0)
    assert res.end_s <= duration + 1e-6 and probe(res.path).duration_s <= duration


# -- the Python API ------------------------------------------------------------------------


def test_python_api_label_frames_equals_label(tmp_path, small_clip):
    import skytrace
    from skytrace.io.video import iter_frames, probe

    k = skytrace.Intrinsics(277.0, 277.0, 160.0, 120.0, 320, 240)
    a = skytrace.label(small_clip, intrinsics=k, drone_class="dji-mavic-3", camera_pitch_deg=8)
    b = skytrace.label(
        small_clip,
        intrinsics=(277.0, 277.0, 160.0, 120.0),
        drone_class="dji-mavic-3",
        camera_pitch_deg=8,
    )
    frames = (f.image for f in iter_frames(small_clip, "gray"))
    c = skytrace.label_frames(
        frames,
        fps=probe(small_clip).fps,
        intrinsics=k,
        drone_class="dji-mavic-3",
        camera_pitch_deg=8,
    )
    ta, tb, tc = (r.to_arrow().replace_schema_metadata(None) for r in (a, b, c))
    assert ta.equals(tb)
    # The same boxes; times (container timestamps against frame / fps) and so the filter's
    # steps agree to rounding.
    assert ta.column_names == tc.column_names
    for name in ta.column_names:
        x, y = ta[name].to_numpy(zero_copy_only=False), tc[name].to_numpy(zero_copy_only=False)
        np.testing.assert_allclose(x.astype(float), y.astype(float), rtol=1e-6, atol=1e-9)
    assert np.array_equal(a.track2d.xyxy_px, c.track2d.xyxy_px, equal_nan=True)
    assert a.parameters["refine"]["camera_pitch_deg"] == 8 and a.intrinsics.source == "given"
    assert a.label.category == c.label.category and c.video.frame_count == a.frames
    rgb = (f.image for f in iter_frames(small_clip, "rgb24"))
    d = skytrace.label_frames(rgb, fps=30.0, classifier="none", frame_count=90)
    assert d.frames == a.frames and d.video.width == 320
    written = d.write(tmp_path / "d")
    assert sorted(p.name for p in written.values()) == [
        "experts.parquet",
        "label.json",
        "trajectory.csv",
        "trajectory.parquet",
    ]
    with pytest.raises(skytrace.SkytraceError, match="frame 1 is 10x10"):
        skytrace.label_frames(
            [np.zeros((20, 20), np.uint8), np.zeros((10, 10), np.uint8)], fps=30.0
        )
    with pytest.raises(skytrace.SkytraceError, match="uint8"):
        skytrace.label_frames([np.zeros((20, 20), np.float32)], fps=30.0)
    with pytest.raises(skytrace.SkytraceError, match="refine must be"):
        skytrace.label(small_clip, refine="kalman")


def test_python_api_acquire(tmp_path, small_clip):
    import skytrace

    folder = tmp_path / "videos"
    folder.mkdir()
    (folder / "a.mp4").write_bytes(small_clip.read_bytes())
    (folder / "b.mp4").write_bytes(b"not a video")
    report = skytrace.acquire(tmp_path / "ds", folders=[folder])
    assert report.counts["failed"] == 1 and sum(report.counts.values()) == 2
    with pytest.raises(skytrace.SkytraceError, match="say where videos come from"):
        skytrace.acquire(tmp_path / "ds")


# -- killed mid-way ------------------------------------------------------------------------


def test_sigkill_during_label_then_rerun_leaves_complete_files(tmp_path, small_clip):
    import pyarrow.parquet as pq

    out = tmp_path / "o"
    args = [sys.executable, "-m", "skytrace.cli", "label", str(small_clip), "--out", str(out), "-q"]
    killed = 0
    for delay in (0.5, 1.5, 2.5, 3.5, 5.0):
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(delay)
        if proc.poll() is None:
            proc.kill()
            killed += 1
        proc.wait()
        # Whatever is under a final name is whole (each file is renamed into place complete).
        for name in ("trajectory.csv", "trajectory.parquet", "experts.parquet", "label.json"):
            if (out / name).exists() and name == "trajectory.parquet":
                assert pq.read_table(out / name).num_rows == 90
            elif (out / name).exists() and name == "experts.parquet":
                assert pq.read_table(out / name).column_names[:2] == ["frame", "expert"]
            elif (out / name).exists() and name.endswith(".json"):
                assert json.loads((out / name).read_text())["frames"] == 90
    assert killed >= 1
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        "experts.parquet",
        "label.json",
        "trajectory.csv",
        "trajectory.parquet",
    ]
    assert len((out / "trajectory.csv").read_text().splitlines()) == 91
