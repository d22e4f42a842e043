"""Video reading and every bad input a user can hand to `skytrace label`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import write_video

from skytrace.io.video import VideoError, iter_frames, probe


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "skytrace.cli", *args], capture_output=True, text=True, timeout=300
    )


def sky_frames(n: int, h: int = 120, w: int = 160) -> list[np.ndarray]:
    base = np.zeros((h, w, 3), np.uint8)
    base[:] = (150, 180, 220)
    return [base.copy() for _ in range(n)]


def assert_one_line_error(proc: subprocess.CompletedProcess[str], needle: str) -> None:
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert needle in lines[0]


def test_reader_streams_timestamps(tmp_path):
    path = write_video(tmp_path / "a.mp4", sky_frames(12), fps=24.0)
    info = probe(path)
    assert (info.width, info.height) == (160, 120) and abs(info.fps - 24.0) < 1e-6
    times = [f.t_s for f in iter_frames(path)]
    assert len(times) == 12
    np.testing.assert_allclose(np.diff(times), 1 / 24.0, atol=1e-3)


def test_rotation_flag_is_applied(tmp_path):
    frames = sky_frames(5, h=120, w=160)
    for f in frames:
        f[:10, :, :] = 0  # dark band along the top edge of the encoded picture
    path = write_video(tmp_path / "portrait.mp4", frames, rotation_deg=90)
    info = probe(path)
    assert info.rotation_deg in (90, 270) and (info.width, info.height) == (120, 160)
    first = next(iter_frames(path))
    assert first.image.shape == (160, 120)
    # The band is now along a vertical edge.
    assert min(first.image[:, :8].mean(), first.image[:, -8:].mean()) < 60


def test_missing_file(tmp_path):
    assert_one_line_error(
        run_cli("label", str(tmp_path / "nope.mp4"), "--out", str(tmp_path / "o")), "no such file"
    )


def test_not_a_video(tmp_path):
    bad = tmp_path / "notes.mp4"
    bad.write_text("this is not a video\n" * 50)
    assert_one_line_error(
        run_cli("label", str(bad), "--out", str(tmp_path / "o")), "not a readable video"
    )
    with pytest.raises(VideoError):
        probe(bad)


def test_unknown_drone_class_and_bad_intrinsics(tmp_path):
    path = write_video(tmp_path / "a.mp4", sky_frames(3))
    assert_one_line_error(
        run_cli("label", str(path), "--out", str(tmp_path / "o"), "--drone-class", "x"),
        "unknown drone class",
    )
    assert_one_line_error(
        run_cli("label", str(path), "--out", str(tmp_path / "o"), "--intrinsics", "1,2"),
        "--intrinsics must be four numbers",
    )


def test_truncated_mp4_keeps_what_decodes(tmp_path, mavic_clip):
    data = Path(mavic_clip).read_bytes()
    assert data[4:8] == b"ftyp" and data.find(b"moov") < data.find(b"mdat")  # skytrace: faststart
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    proc = run_cli("label", str(cut), "--out", str(tmp_path / "o"), "-q")
    assert proc.returncode == 0, proc.stderr
    assert "looks cut off" in proc.stderr
    rows = (tmp_path / "o" / "trajectory.csv").read_text().splitlines()
    assert 1 < len(rows) < 301


def test_mp4_cut_before_its_index_says_so(tmp_path):
    import av

    path = tmp_path / "camera.mp4"  # as most cameras write it: the moov box last
    with av.open(str(path), "w", format="mp4") as out:
        stream = out.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt = 160, 120, "yuv420p"
        for frame in sky_frames(30):
            out.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        out.mux(stream.encode())
    data = path.read_bytes()
    assert data.find(b"mdat") < data.find(b"moov")
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: data.find(b"moov") - 100])
    assert_one_line_error(run_cli("label", str(cut), "--out", str(tmp_path / "o")), "has no index")


def test_video_with_no_drone_gives_an_empty_well_formed_result(tmp_path):
    path = write_video(tmp_path / "empty.mp4", sky_frames(40))
    proc = run_cli("label", str(path), "--out", str(tmp_path / "o"), "-q")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((tmp_path / "o" / "label.json").read_text())
    assert doc["frames"] == 40 and doc["frames_with_box"] == 0
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "o" / "trajectory.parquet")
    assert table.num_rows == 40 and table.column("u").null_count == 40
    assert not any(table.column("measured").to_pylist())


def test_one_frame_video(tmp_path):
    path = write_video(tmp_path / "one.mp4", sky_frames(1))
    proc = run_cli("label", str(path), "--out", str(tmp_path / "o"), "-q")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((tmp_path / "o" / "label.json").read_text())["frames"] == 1


def test_drones_lists_the_mmaud_types():
    proc = run_cli("drones")
    assert proc.returncode == 0
    for slug in ("dji-mavic-2", "dji-mavic-3", "dji-phantom-4", "dji-avata", "dji-m300", "generic"):
        assert slug in proc.stdout


@pytest.mark.parametrize(
    ("codec", "pix_fmt", "size"),
    [
        ("libx264", "yuv420p", (96, 64)),  # limited range, the common case
        ("libx264", "yuvj420p", (96, 64)),  # full range (phones, JPEG-style)
        ("libx264", "yuv444p", (50, 34)),  # 4:4:4, a width the encoder pads
        ("mpeg4", "yuv420p", (64, 48)),
        ("png", "rgb24", (40, 30)),  # not planar YUV: the scaler converts it
    ],
)
def test_grey_frames_are_what_the_scaler_gives_whatever_the_encoding(
    tmp_path, codec, pix_fmt, size
):
    """Grey frames come from the luma plane through a table where the stream allows it;
    they must be what PyAV's own conversion gives, pixel for pixel."""
    import av

    w, h = size
    rng = np.random.default_rng(5)
    path = tmp_path / f"clip_{pix_fmt}.{'mov' if codec == 'png' else 'mp4'}"
    with av.open(str(path), "w") as out:
        stream = out.add_stream(codec, rate=10)
        stream.width, stream.height, stream.pix_fmt = w, h, pix_fmt
        for _ in range(6):
            rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            rgb[:, : w // 2] = np.linspace(0, 255, h, dtype=np.uint8)[:, None, None]  # every level
            for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    from skytrace.io.video import _LumaTable

    with av.open(str(path)) as clip:
        decoded = list(clip.decode(video=0))
        expected = [f.to_ndarray(format="gray") for f in decoded]
        # The table is used for planar YUV (else this test would pass on the scaler alone).
        assert (_LumaTable()._build(decoded[0]) is not None) == pix_fmt.startswith("yuv")
        # ... and limited range takes the arithmetic stretch, which must match it too.
        luma = _LumaTable()
        luma.convert(decoded[0])
        assert luma._stretch == (pix_fmt in ("yuv420p", "yuv444p"))
    ours = [f.image for f in iter_frames(path, "gray")]
    assert len(ours) == len(expected) == 6
    for a, b in zip(ours, expected, strict=True):
        assert a.shape == (h, w) and a.flags["C_CONTIGUOUS"]
        np.testing.assert_array_equal(a, b)
    with av.open(str(path)) as clip:  # colour frames still come from the scaler
        rgb = [f.to_ndarray(format="rgb24") for f in clip.decode(video=0)]
    for a, b in zip((f.image for f in iter_frames(path, "rgb24")), rgb, strict=True):
        assert a.shape == (h, w, 3)
        np.testing.assert_array_equal(a, b)


def test_a_replayed_head_is_let_go_item_by_item():
    import gc
    import weakref

    from skytrace.io.video import replayed

    class Item:
        pass

    head = [Item() for _ in range(3)]
    refs = [weakref.ref(x) for x in head]
    stream = replayed(head, iter([7, 8]))
    del head
    got = next(stream)
    assert got is refs[0]()
    del got
    gc.collect()
    assert refs[0]() is None and refs[1]() is not None  # passed on, then not held
    assert [x if isinstance(x, int) else "item" for x in stream] == ["item", "item", 7, 8]
