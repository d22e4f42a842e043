"""Fuzzing the command line: whatever the input, exit 0 or 2, one line, never a traceback.

Generated intrinsics strings and JSON files, URL lists (text and bytes), and videos cut at
random offsets or with bytes flipped go through :func:`skytrace.cli.run`, the same code as
the ``skytrace`` command. URLs are built so that none can leave this machine: the only
``http`` ones point at a closed port on 127.0.0.1.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest
from conftest import render_small
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from skytrace.acquisition.catalog import Catalog
from skytrace.cli import run

FUZZ = settings(
    deadline=None,
    derandomize=True,  # the same cases on every CI run; a new failure is a new bug, not noise
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
FINAL_STATES = {"failed", "rejected", "accepted", "labelled"}


@pytest.fixture(scope="module")
def clip_bytes(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = render_small(
        tmp_path_factory.mktemp("fuzz") / "c.mp4",
        width_px=96,
        height_px=64,
        duration_s=4.0,
        seed=5,
    )
    return path.read_bytes()


@pytest.fixture(scope="module")
def port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def assert_clean_exit(code: int, err: str) -> None:
    event(f"exit {code}")  # --hypothesis-show-statistics counts the outcomes
    assert code in (0, 2), err
    assert "Traceback" not in err and "internal error" not in err, err
    if code == 2:
        assert err.strip().splitlines()[-1].startswith("skytrace: error: "), err


def label(capsys, video: Path, out: Path, *extra: str) -> int:
    code = run(["label", str(video), "--out", str(out), "-q", *extra])
    assert_clean_exit(code, capsys.readouterr().err)
    return code


numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(10**9), 10**9),
    st.sampled_from([0, 1, 48, 64, 96, 1e-300, 1e300]),
)
intrinsics_text = st.one_of(
    st.text(max_size=30),
    st.lists(numbers, max_size=6).map(lambda xs: ",".join(map(str, xs))),
    st.lists(st.floats(0.5, 200), min_size=4, max_size=4).map(lambda xs: ",".join(map(str, xs))),
)


@settings(FUZZ, max_examples=100)
@given(text=intrinsics_text)
def test_fuzz_intrinsics_strings(capsys, tmp_path, clip_bytes, text):
    video = tmp_path / "c.mp4"
    video.write_bytes(clip_bytes)
    # "--intrinsics=..." so that a text starting with "-" stays the option's value.
    label(capsys, video, tmp_path / "o", f"--intrinsics={text}", "--classifier", "none")


json_values = st.recursive(
    st.none() | st.booleans() | numbers | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=4)
    ),
    max_leaves=12,
)
intrinsics_docs = st.one_of(
    json_values,
    st.fixed_dictionaries(
        {k: numbers for k in ("fx", "fy", "cx", "cy")},
        optional={"width": numbers, "height": numbers},
    ),
    st.fixed_dictionaries({"K": st.lists(st.lists(numbers, max_size=4), max_size=4)}),
)


@settings(FUZZ, max_examples=100)
@given(doc=intrinsics_docs, raw=st.none() | st.binary(max_size=40))
def test_fuzz_intrinsics_files(capsys, tmp_path, clip_bytes, doc, raw):
    video = tmp_path / "c.mp4"
    video.write_bytes(clip_bytes)
    cam = tmp_path / "cam.json"
    cam.write_bytes(raw if raw is not None else json.dumps(doc).encode())
    label(capsys, video, tmp_path / "o", "--intrinsics", str(cam), "--classifier", "none")


def url_lines(port: int):
    no_colon = st.characters(blacklist_characters=":\n\r", blacklist_categories=("Cs",))
    return st.one_of(
        st.text(no_colon, max_size=30).map(str.encode),  # never a scheme: nothing is fetched
        st.binary(max_size=30).filter(lambda b: b":" not in b),
        st.sampled_from(
            [
                b"file:///etc/passwd",
                b"ftp://127.0.0.1/x.mp4",
                b"javascript:alert(1)",
                b"# a comment",
                b"\xef\xbb\xbf",
                b"   ",
            ]
        ),
        st.text(no_colon, max_size=12).map(lambda p: f"http://127.0.0.1:{port}/{p}".encode()),
    )


@settings(FUZZ, max_examples=25)
@given(data=st.data())
def test_fuzz_url_lists(capsys, tmp_path_factory, port, data):
    lines = data.draw(st.lists(url_lines(port), max_size=6))
    sep = data.draw(st.sampled_from([b"\n", b"\r\n", b"\r"]))
    work = tmp_path_factory.mktemp("urls")
    urls = work / "urls.txt"
    urls.write_bytes(sep.join(lines))
    args = ["acquire", "--urls", str(urls), "--out", str(work / "ds"), "-q"]
    for _ in range(2):  # and the re-run
        code = run([*args, "--retries", "0", "--sleep", "0"])
        assert_clean_exit(code, capsys.readouterr().err)
    if (work / "ds" / "catalog.sqlite").exists():
        with Catalog(work / "ds" / "catalog.sqlite") as cat:
            assert {v.state for v in cat.videos()} <= FINAL_STATES


def damaged(clip: bytes, data: st.DataObject) -> bytes:
    cut = int(data.draw(st.floats(0, 1), label="cut at fraction") * len(clip))
    out = bytearray(clip[:cut])
    for _ in range(data.draw(st.integers(0, 8), label="flips")):
        if out:
            i = data.draw(st.integers(0, len(out) - 1))
            out[i] = data.draw(st.integers(0, 255))
    return bytes(out)


@settings(FUZZ, max_examples=200)
@given(data=st.data())
def test_fuzz_damaged_videos_label(capsys, tmp_path_factory, clip_bytes, data):
    work = tmp_path_factory.mktemp("video")
    video = work / "v.mp4"
    video.write_bytes(damaged(clip_bytes, data))
    if label(capsys, video, work / "o") == 0:
        doc = json.loads((work / "o" / "label.json").read_text())
        rows = (work / "o" / "trajectory.csv").read_text().splitlines()
        assert len(rows) == doc["frames"] + 1


@settings(FUZZ, max_examples=10)
@given(data=st.data())
def test_fuzz_damaged_videos_acquire(capsys, tmp_path_factory, clip_bytes, data):
    work = tmp_path_factory.mktemp("acq")
    folder = work / "videos"
    folder.mkdir()
    for i in range(data.draw(st.integers(1, 4))):
        (folder / f"v{i}.mp4").write_bytes(damaged(clip_bytes, data))
    code = run(["acquire", "--folder", str(folder), "--out", str(work / "ds"), "-q"])
    assert_clean_exit(code, capsys.readouterr().err)
    with Catalog(work / "ds" / "catalog.sqlite") as cat:
        videos = cat.videos()
        assert len(videos) == len(list(folder.iterdir()))
        assert {v.state for v in videos} <= FINAL_STATES
        assert all(v.reason for v in videos if v.state == "failed")
