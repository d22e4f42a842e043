"""The TOML config file: every section read and checked, flags over the file, and
``skytrace config show`` printing what a run will use (and reading back the same)."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest
from conftest import render_small
from test_video_and_cli import assert_one_line_error, run_cli

from skytrace.config import build, load
from skytrace.refine.config import RefineConfig
from skytrace.types import SkytraceError

FULL = """
[label]
experts = ["motion", "sky-contrast", "tracker"]
drone_class = "dji-mavic-3"
intrinsics = [560.0, 560.0, 320.0, 180.0]
[label.fusion]
iou_threshold = 0.45
[label.refine]
method = "ekf"
camera_pitch_deg = 8
[label.classify]
classifier = "patch"
sample_hz = 1
[experts.motion]
k_sigma = 4.5
lags_frames = [4, 8, 12]
[chat]
model = "local-vlm"
base_url = "http://127.0.0.1:9/v1"
[acquire]
scorer = "offline"
max_rounds = 2
[acquire.filter]
min_clip_s = 2.5
[acquire.limits]
max_duration_s = 600
[run]
executor = "process"
workers = 2
"""


@pytest.fixture(scope="module")
def tiny_clip_video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 640x360, 4 s rendered Mavic 3 (acquisition accepts it)."""
    return render_small(tmp_path_factory.mktemp("config") / "clip.mp4", seed=20, duration_s=4.0)


def _write(tmp_path: Path, text: str, name: str = "skytrace.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_every_section_is_read_into_its_config(tmp_path):
    cfg = load(_write(tmp_path, FULL))
    label = cfg.label
    assert label.drone_class == "dji-mavic-3" and label.fusion.iou_threshold == 0.45
    assert (label.refine.method, label.refine.camera_pitch_deg) == ("ekf", 8.0)
    assert isinstance(label.refine.camera_pitch_deg, float)  # TOML 8 is a float field's 8.0
    assert label.classify.sample_hz == 1.0 and label.classify.classifier == "patch"
    assert label.expert_options == (("motion", (("k_sigma", 4.5), ("lags_frames", [4, 8, 12]))),)
    assert cfg.intrinsics == [560.0, 560.0, 320.0, 180.0]
    assert cfg.chat.model == "local-vlm" and cfg.chat.base_url.startswith("http://127.0.0.1")
    assert cfg.acquire.max_rounds == 2 and cfg.acquire.filter.min_clip_s == 2.5
    assert cfg.acquire.policy.limits.max_duration_s == 600.0
    assert cfg.run == {"executor": "process", "workers": 2}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[labels]\n", "unknown key labels (did you mean label?)"),
        (
            "[label.refine]\nmethd = 'ekf'\n",
            "unknown key label.refine.methd (did you mean method?)",
        ),
        ("[label.refine]\nmethod = 'kalman'\n", "label.refine.method: must be none | ekf | rts"),
        (
            "[label.refine]\ncamera_pitch_deg = 'up'\n",
            "label.refine.camera_pitch_deg: expected a number",
        ),
        ("[label.refine]\ncamera_pitch_deg = 400\n", "camera_pitch_deg must be between -90 and 90"),
        ("[label.classify]\ndrop_non_drone = 1\n", "drop_non_drone: expected true or false"),
        ("[label]\nexperts = ['motion', 'nope']\n", "unknown expert 'nope'"),
        ("[experts.nope]\nx = 1\n", "experts.nope: not among label.experts"),
        ("[experts.motion]\nk_sigmaa = 1.0\n", "unknown key experts.motion.k_sigmaa"),
        ("[experts.motion]\nlags_frames = [4, 8]\n", "lags_frames must be 3 whole frame counts"),
        ("[experts.motion]\ncoarse_factor = 1\n", "coarse_factor must be 0 (off) or a whole"),
        ("[experts.sky-contrast]\ncoarse_factor = -8\n", "shrink factor >= 2, got -8"),
        ("[label]\nbackfill_frames = -1\n", "backfill_frames must be >= 0, got -1"),
        ("[label.fusion]\nmin_match_px = -2\n", "min_match_px must be >= 0, got -2"),
        ("[label.fusion]\niou_threshold = 0\n", "iou_threshold must be in (0, 1]"),
        (
            "[run]\nexecutor = 'process'\nlabel = 1\n",
            "run.label: the labelling settings go in [label]",
        ),
        ("[acquire]\nchat = 1\n", "acquire.chat is not set here"),
        ("label = 3\n", "label: expected a table"),
        ("x = [\n", "not valid TOML"),
    ],
)
def test_bad_config_is_one_line_naming_the_key(tmp_path, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(SkytraceError) as err:
        load(path)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_label_takes_the_file_and_flags_win(tmp_path, tiny_clip_video):
    config = _write(tmp_path, FULL)
    out = tmp_path / "out"
    proc = run_cli(
        "label",
        str(tiny_clip_video),
        "--out",
        str(out),
        "--config",
        str(config),
        "--camera-pitch",
        "3",
        "-q",
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((out / "label.json").read_text())
    p = doc["parameters"]
    assert p["refine"]["method"] == "ekf" and p["refine"]["camera_pitch_deg"] == 3.0  # the flag
    assert p["fusion"]["iou_threshold"] == 0.45 and p["classify"]["sample_hz"] == 1.0
    assert p["expert_options"] == [["motion", [["k_sigma", 4.5], ["lags_frames", [4, 8, 12]]]]]
    assert doc["intrinsics"]["source"] == "given" and doc["intrinsics"]["fx"] == 560.0
    bad = _write(tmp_path, "[label.refine]\nmethd = 'ekf'\n", "bad.toml")
    proc = run_cli("label", str(tiny_clip_video), "--out", str(out), "--config", str(bad))
    assert_one_line_error(proc, "unknown key label.refine.methd (did you mean method?)")


def test_config_show_prints_what_reads_back_the_same(tmp_path):
    config = _write(tmp_path, FULL)
    first = run_cli("config", "show", "--config", str(config))
    assert first.returncode == 0, first.stderr
    assert "[experts.motion]" in first.stdout and 'method = "ekf"' in first.stdout
    resolved = _write(tmp_path, first.stdout, "resolved.toml")
    again = run_cli("config", "show", "--config", str(resolved))
    body = lambda text: text.split("\n", 1)[1]  # noqa: E731 - the first line names the file
    assert body(again.stdout) == body(first.stdout)
    defaults = run_cli("config", "show")
    assert defaults.returncode == 0 and "# resolved from the defaults" in defaults.stdout
    assert f"r_size_px = {RefineConfig().r_size_px!r}" in defaults.stdout


def test_config_show_keeps_the_classifiers_options_their_types(tmp_path):
    """A shown ``local_files_only = false`` must read back false: shown as the string
    "False" it read back true."""
    from skytrace.config import load

    text = "[label.classify]\nclassifier = 'clip'\n[label.classify.options]\n"
    config = _write(tmp_path, text + "local_files_only = false\ncrop_px = 64\nmodel = 'm'\n")
    shown = run_cli("config", "show", "--config", str(config))
    assert shown.returncode == 0, shown.stderr
    assert "local_files_only = false" in shown.stdout and "crop_px = 64" in shown.stdout
    resolved = _write(tmp_path, shown.stdout, "resolved.toml")
    assert load(resolved).label.classify.classifier_options == (
        ("crop_px", 64),
        ("local_files_only", False),
        ("model", "m"),
    )


def test_classifier_options_read_the_same_as_a_table_or_inline(tmp_path):
    from skytrace.config import load

    table = "[label.classify]\nclassifier = 'patch'\n[label.classify.options]\nfolder = 'w'\n"
    inline = "[label.classify]\nclassifier = 'patch'\nclassifier_options = { folder = 'w' }\n"
    a, b = (load(_write(tmp_path, t, f"{n}.toml")) for n, t in (("a", table), ("b", inline)))
    assert a.label.classify.classifier_options == (("folder", "w"),)
    assert b.label.classify.classifier_options == a.label.classify.classifier_options


def test_run_takes_its_executor_from_the_file(tmp_path, tiny_clip_video):
    folder = tmp_path / "videos"
    folder.mkdir()
    (folder / "a.mp4").write_bytes(tiny_clip_video.read_bytes())
    ds = tmp_path / "ds"
    assert run_cli("acquire", "--folder", str(folder), "--out", str(ds), "-q").returncode == 0
    config = _write(tmp_path, "[run]\nexecutor = 'process'\nworkers = 1\n")
    proc = run_cli("run", str(ds), "--config", str(config), "-q")
    assert proc.returncode == 0, proc.stderr
    with sqlite3.connect(ds / "catalog.sqlite") as con:
        assert con.execute("SELECT executor, workers FROM runs").fetchall() == [("process", 1)]


def test_build_converts_lists_to_tuples_and_refuses_what_it_cannot_set():
    from skytrace.run.label import LabelConfig

    cfg = build(LabelConfig, {"experts": ["motion", "tracker"]}, "label")
    assert cfg.experts == ("motion", "tracker")
    with pytest.raises(SkytraceError, match="label.experts: expected a list"):
        build(LabelConfig, {"experts": "motion"}, "label")
