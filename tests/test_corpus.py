"""The corpus runner (local, process pool, Ray), its claims and resume, the dataset tables,
the manifest, and the YOLO/COCO/MOT exports read back by independent readers."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from conftest import render_small
from test_video_and_cli import run_cli

from skytrace.acquisition.catalog import SCHEMA_VERSION, Catalog
from skytrace.io import tables
from skytrace.io.export import ExportConfig, export_dataset, selected_boxes
from skytrace.run.corpus import RunConfig, run_corpus

VIDEOS = 7


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An acquired, not yet labelled dataset of rendered static-camera clips (4 s, 640x360),
    at most one per source video. Acquisition may reject some (with the shipped classifier
    it keeps 3 of these 7: short renders show too few drone crops, and since overlapping
    expert boxes are merged right, not dropped, the crops of the first 5 differ and 2 of
    them pass); the tests use what it cut, and need 3 clips to split between workers and
    runs. Acquisition accuracy is
    measured by benchmarks/acquire_filter.py, not here."""
    folder = tmp_path_factory.mktemp("corpus_videos")
    for i in range(VIDEOS):
        render_small(
            folder / f"clip{i}.mp4",
            seed=20 + i,
            duration_s=4.0,
        )
    ds = tmp_path_factory.mktemp("corpus") / "ds"
    proc = run_cli("acquire", "--folder", str(folder), "--out", str(ds), "-q")
    assert proc.returncode == 0, proc.stderr
    with Catalog(ds / "catalog.sqlite") as cat:
        assert len(cat.clips(state="cut")) >= 3, [c.state for c in cat.clips()]
    return ds


def _cut(ds: Path) -> int:
    with Catalog(ds / "catalog.sqlite") as cat:
        return len(cat.clips(state="cut"))


def _copy(corpus: Path, dst: Path) -> Path:
    shutil.copytree(corpus, dst)
    return dst


def _comparable(ds: Path) -> tuple[pa.Table, pa.Table]:
    read = tables.open_dataset(ds, verify=True)
    return read.clips.drop(["label_seconds"]), read.frames


def _label_attempts(ds: Path) -> dict[int, tuple[str, int]]:
    with Catalog(ds / "catalog.sqlite") as cat:
        return {c.id: (c.state, c.label_attempts) for c in cat.clips()}


def test_local_process_and_ray_write_the_same_dataset_row_for_row(corpus, tmp_path):
    n_clips = _cut(corpus)
    ray = pytest.importorskip("ray")
    local = _copy(corpus, tmp_path / "local")
    pool = _copy(corpus, tmp_path / "pool")
    on_ray = _copy(corpus, tmp_path / "ray")
    report = run_corpus(local, RunConfig())
    assert (report.labelled, report.failed, report.left) == (n_clips, 0, 0)
    assert run_corpus(pool, RunConfig(executor="process", workers=2)).labelled == n_clips
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        report = run_corpus(on_ray, RunConfig(executor="ray"))
        assert (report.executor, report.workers, report.labelled) == ("ray", 2, n_clips)
    finally:
        ray.shutdown()
    clips, frames = _comparable(local)
    assert clips.num_rows == n_clips and frames.num_rows == int(
        pa.compute.sum(clips["frames"]).as_py()
    )
    assert frames.column("support").to_numpy().max() >= 2  # something was found
    for other in (pool, on_ray):
        other_clips, other_frames = _comparable(other)
        assert other_clips.equals(clips), other
        assert other_frames.equals(frames), other
    assert set(_label_attempts(on_ray).values()) == {("labelled", 1)}


def test_frames_table_keeps_each_experts_boxes_and_the_covariance(corpus, tmp_path):
    ds = _copy(corpus, tmp_path / "ds")
    run_corpus(ds, RunConfig(max_clips=1))
    read = tables.open_dataset(ds, as_pandas=True)
    assert len(read.clips) == 1
    frames = read.frames
    labelled = Path(read.clips["clip_file"][0]).stem
    per_clip = pa.parquet.read_table(ds / "labels" / labelled / "trajectory.parquet").to_pandas()
    np.testing.assert_array_equal(frames["Z"].to_numpy(), per_clip["Z"].to_numpy())
    with_box = frames[frames["support"] >= 2]
    assert len(with_box) > 0
    for _, row in with_box.head(20).iterrows():
        experts = {b["expert"] for b in row["expert_boxes"]}
        assert len(experts) >= row["support"]  # the fused box's support came from these
    measured = frames[frames["measured"]]
    cov = np.stack(measured["covariance"].to_numpy()).reshape(-1, 6, 6)
    np.testing.assert_allclose(np.sqrt(cov[:, 2, 2]), measured["sigma_Z"], rtol=1e-9)
    meta = json.loads(
        pa.parquet.read_schema(tables.part_path(ds, "frames", 1)).metadata[b"skytrace"]
    )
    assert meta["clip_id"] == 1 and meta["units"]["Z"] == "m"


def test_sigkill_mid_run_then_resume_labels_every_clip_exactly_once(corpus, tmp_path):
    n_clips = _cut(corpus)
    ds = _copy(corpus, tmp_path / "ds")
    proc = subprocess.Popen(
        [sys.executable, "-m", "skytrace.cli", "run", str(ds), "-q"],
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    db = ds / "catalog.sqlite"
    deadline = time.monotonic() + 120
    labelled = 0
    while time.monotonic() < deadline and proc.poll() is None:
        with sqlite3.connect(db, timeout=30) as con:
            labelled = con.execute("SELECT COUNT(*) FROM clips WHERE state='labelled'").fetchone()[
                0
            ]
        if labelled >= 2:
            break
        time.sleep(0.05)
    assert proc.poll() is None and 2 <= labelled < n_clips, (labelled, proc.stderr)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = {cid for cid, (state, _) in _label_attempts(ds).items() if state == "labelled"}
    mtimes = {cid: tables.part_path(ds, "frames", cid).stat().st_mtime_ns for cid in done_before}

    again = run_cli("run", str(ds), "-q")
    assert again.returncode == 0, again.stderr
    states = _label_attempts(ds)
    assert {s for s, _ in states.values()} == {"labelled"}
    for cid in done_before:  # finished before the kill: not labelled again
        assert states[cid][1] == 1
        assert tables.part_path(ds, "frames", cid).stat().st_mtime_ns == mtimes[cid]
    assert sum(n for _, n in states.values()) <= n_clips + 1  # only the clip in flight twice
    leftovers = [p for p in ds.rglob(".*") if p.name not in (".lock",) and ".tmp" not in p.parts]
    assert leftovers == [] or all(p.is_dir() for p in leftovers), leftovers
    assert tables.verify_manifest(ds) == []
    read = tables.open_dataset(ds, verify=True)
    assert sorted(read.clips["clip_id"].to_pylist()) == sorted(states)
    keys = list(
        zip(read.frames["clip_id"].to_pylist(), read.frames["frame"].to_pylist(), strict=True)
    )
    assert len(keys) == len(set(keys))  # no frame twice


def test_two_runs_at_once_never_label_the_same_clip(corpus, tmp_path):
    n_clips = _cut(corpus)
    ds = _copy(corpus, tmp_path / "ds")
    env = os.environ | {"PYTHONWARNINGS": "ignore"}
    runs = [
        subprocess.Popen(
            [sys.executable, "-m", "skytrace.cli", "run", str(ds), "-q"],
            env=env,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    for r in runs:
        _, err = r.communicate(timeout=300)
        assert r.returncode == 0, err
    assert set(_label_attempts(ds).values()) == {("labelled", 1)}
    with sqlite3.connect(ds / "catalog.sqlite") as con:
        by_run = dict(con.execute("SELECT run_id, COUNT(*) FROM clips GROUP BY run_id").fetchall())
    assert sum(by_run.values()) == n_clips
    assert tables.verify_manifest(ds) == []


def test_a_failing_clip_is_recorded_and_the_run_goes_on(corpus, tmp_path):
    n_clips = _cut(corpus)
    ds = _copy(corpus, tmp_path / "ds")
    with Catalog(ds / "catalog.sqlite") as cat:
        victim = cat.clips()[1]
    (ds / "clips" / Path(victim.path or "").name).write_bytes(b"not a video at all")
    proc = run_cli("run", str(ds), "--executor", "process", "--workers", "2")
    assert proc.returncode == 0, proc.stderr
    assert f"{n_clips - 1} clip(s) labelled, 1 failed" in proc.stdout
    with Catalog(ds / "catalog.sqlite") as cat:
        failed = cat.clip(victim.id)
        assert failed.state == "failed" and "not a readable video" in (failed.reason or "")
        assert cat.video(victim.video_id).state == "labelled"  # its clips are all done
    assert tables.open_dataset(ds).clips.num_rows == n_clips - 1


def test_manifest_catches_a_changed_file_and_open_dataset_says_so(corpus, tmp_path):
    ds = _copy(corpus, tmp_path / "ds")
    run_corpus(ds, RunConfig(max_clips=2))
    manifest = json.loads((ds / "manifest.json").read_text())
    assert manifest["schema_version"] == tables.DATASET_SCHEMA_VERSION
    assert "README.md" in manifest["files"] and any(
        f.startswith("tables/frames/") for f in manifest["files"]
    )
    part = tables.part_path(ds, "frames", 1)
    data = bytearray(part.read_bytes())
    data[len(data) // 2] ^= 0xFF
    part.write_bytes(bytes(data))
    assert tables.verify_manifest(ds) == ["tables/frames/clip-0000001.parquet: checksum differs"]
    with pytest.raises(Exception, match="fail the manifest"):
        tables.open_dataset(ds, verify=True)
    card = (ds / "README.md").read_text()
    assert "2 static-view clips" in card and "| unknown | 2 |" in card  # folder videos: no licence


def test_catalog_of_schema_1_is_migrated_in_place(tmp_path):
    db = tmp_path / "catalog.sqlite"
    with sqlite3.connect(db) as con:
        con.executescript(
            """
            CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
            INSERT INTO meta VALUES ('schema_version', '1');
            CREATE TABLE clips (id INTEGER PRIMARY KEY, video_id INTEGER NOT NULL,
                start_s REAL NOT NULL, end_s REAL NOT NULL, path TEXT, method TEXT,
                state TEXT NOT NULL DEFAULT 'pending', reason TEXT, label_dir TEXT,
                UNIQUE (video_id, start_s));
            INSERT INTO clips (video_id, start_s, end_s, path, state) VALUES (1, 0, 3, 'a.mp4', 'cut');
            """
        )
    with Catalog(db) as cat:
        run = cat.start_run("local", 1)
        clip = cat.claim_clip(run, lease_s=60)
        assert clip is not None and clip.label_attempts == 1 and clip.state == "labelling"
        assert cat.claim_clip(run, lease_s=60) is None
    with sqlite3.connect(db) as con:
        assert con.execute("SELECT value FROM meta").fetchone()[0] == str(SCHEMA_VERSION)


def test_a_silent_run_loses_its_claims_after_the_lease(tmp_path):
    with Catalog(tmp_path / "catalog.sqlite") as cat:
        vid, _ = cat.add_video(source_key="file:/a", source="folder")
        cat.add_clip(vid, 0.0, 3.0)
        (clip,) = cat.clips()
        cat.update_clip(clip.id, state="cut", path="a.mp4")
        first = cat.start_run("ray", 4)
        assert cat.claim_clip(first, lease_s=60) is not None
        second = cat.start_run("ray", 4)
        assert cat.claim_clip(second, lease_s=60) is None  # held, and first is alive
        cat._exec("UPDATE runs SET heartbeat_at=heartbeat_at-120 WHERE id=?", [first])
        taken = cat.claim_clip(second, lease_s=60)
        assert taken is not None and taken.run_id == second and taken.label_attempts == 2
        # The first run wakes up and reports: its result no longer counts.
        assert not cat.finish_clip(clip.id, first, label_dir="x", frames=1, reason=None)
        assert cat.finish_clip(clip.id, second, label_dir="x", frames=1, reason=None)
        assert cat.video(vid).state == "labelled"


def test_run_bad_inputs_are_one_line(tmp_path, corpus):
    for argv, message in (
        (["run", str(tmp_path / "nothing")], "no catalog here"),
        (["run", str(corpus), "--executor", "nope"], "unknown executor 'nope'"),
        (["run", str(corpus), "--address", "auto"], "use it with --executor ray"),
        (["run", str(corpus), "--workers", "0", "--executor", "process"], "at least 1"),
        (["export", str(corpus), "-f", "voc", "--out", str(tmp_path / "x")], "format 'voc'"),
        (["export", str(corpus), "-f", "yolo", "--out", str(tmp_path / "x")], "no tables"),
        (
            ["export", str(corpus), "-f", "mot", "-o", str(tmp_path / "x"), "--every", "0"],
            "--every",
        ),
    ):
        proc = run_cli(*argv)
        assert proc.returncode == 2 and message in proc.stderr, (argv, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


# -- exports -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def labelled(corpus, tmp_path_factory) -> Path:
    ds = _copy(corpus, tmp_path_factory.mktemp("labelled") / "ds")
    assert run_corpus(ds, RunConfig()).labelled == _cut(corpus)
    return ds


def _expected(ds: Path, cfg: ExportConfig) -> dict[tuple[str, int], np.ndarray]:
    """(clip stem, frame) → the xyxy box an export must hold, from the frames table."""
    read = tables.open_dataset(ds)
    frames = read.frames
    out = {}
    for clip in read.clips.to_pylist():
        if cfg.categories is not None and clip["category"] not in cfg.categories:
            continue
        sel = pa.compute.equal(frames["clip_id"], clip["clip_id"])
        part = frames.filter(sel)
        rows = {
            c: part[c].to_numpy(zero_copy_only=False).astype(float)
            for c in ("frame", "support", "confidence", "x0", "y0", "x1", "y1")
        }
        rows |= {f"raw_{c}": rows[c] for c in ("x0", "y0", "x1", "y1")}
        f, xyxy, _, _ = selected_boxes(rows, clip["width"], clip["height"], cfg)
        for i, b in zip(f, xyxy, strict=True):
            out[(Path(clip["clip_file"]).stem, int(i))] = b
    return out


def _video_of(ds: Path) -> dict[str, str]:
    clips = tables.open_dataset(ds).clips.to_pylist()
    return {Path(c["clip_file"]).stem: c["source_key"] for c in clips}


def _category_of(ds: Path) -> dict[str, str]:
    """Clip stem → its voted category (the class an export gives its boxes by default)."""
    clips = tables.open_dataset(ds).clips.to_pylist()
    return {Path(c["clip_file"]).stem: c["category"] for c in clips}


def test_yolo_export_box_for_box(labelled, tmp_path):
    cfg = ExportConfig(val_fraction=0.4, every=2)
    report = export_dataset(labelled, "yolo", tmp_path / "yolo", cfg)
    expected = _expected(labelled, cfg)
    assert sum(report.boxes.values()) == len(expected) > 0
    category = _category_of(labelled)
    found, sides = {}, {}
    for txt in (tmp_path / "yolo" / "labels").rglob("*.txt"):
        stem, frame = txt.stem.rsplit("_", 1)
        (line,) = txt.read_text().splitlines()
        cls, cx, cy, w, h = line.split()
        W, H = 640, 360
        found[(stem, int(frame))] = np.array(
            [
                (float(cx) - float(w) / 2) * W,
                (float(cy) - float(h) / 2) * H,
                (float(cx) + float(w) / 2) * W,
                (float(cy) + float(h) / 2) * H,
            ]
        )
        assert (
            cls == str(report.names.index(category[stem]))
            and (txt.parent.parent.parent / "images" / txt.parent.name / f"{txt.stem}.jpg").exists()
        )
        sides.setdefault(stem, set()).add(txt.parent.name)
    assert found.keys() == expected.keys()
    for key, box in expected.items():
        np.testing.assert_allclose(found[key], box, atol=2e-3 * 640)
    # Split by source video: a video's frames all on one side, and both sides used.
    videos = _video_of(labelled)
    by_video: dict[str, set[str]] = {}
    for stem, side in sides.items():
        assert len(side) == 1
        by_video.setdefault(videos[stem], set()).update(side)
    assert all(len(s) == 1 for s in by_video.values())
    assert set().union(*by_video.values()) == {"train", "val"}
    assert "names:" in (tmp_path / "yolo" / "data.yaml").read_text()


def test_coco_export_reads_back_with_pycocotools(labelled, tmp_path):
    coco_mod = pytest.importorskip("pycocotools.coco")
    cfg = ExportConfig(val_fraction=0.4, categories=("drone",), min_confidence=0.3)
    report = export_dataset(labelled, "coco", tmp_path / "coco", cfg)
    expected = _expected(labelled, cfg)
    found = {}
    for split in ("train", "val"):
        api = coco_mod.COCO(str(tmp_path / "coco" / "annotations" / f"instances_{split}.json"))
        assert [c["name"] for c in api.loadCats(api.getCatIds())] == list(report.names)
        for img in api.loadImgs(api.getImgIds()):
            assert (tmp_path / "coco" / "images" / img["file_name"]).exists()
            (ann,) = api.loadAnns(api.getAnnIds(imgIds=img["id"]))
            x, y, w, h = ann["bbox"]
            stem = Path(img["file_name"]).stem.rsplit("_", 1)[0]
            found[(stem, img["frame_index"])] = np.array([x, y, x + w, y + h])
            assert ann["score"] >= 0.3 and ann["support"] >= 2
    assert found.keys() == expected.keys() and len(found) == sum(report.boxes.values())
    for key, box in expected.items():
        np.testing.assert_allclose(found[key], box, atol=1e-6)


def test_mot_export_box_for_box(labelled, tmp_path):
    cfg = ExportConfig(val_fraction=0.4, every=3)
    report = export_dataset(labelled, "mot", tmp_path / "mot", cfg)
    expected = _expected(labelled, cfg)
    category = _category_of(labelled)
    found = {}
    for gt in (tmp_path / "mot").glob("*/*/gt/gt.txt"):
        seq = gt.parent.parent
        info = (seq / "seqinfo.ini").read_text()
        assert "frameRate=10" in info and "imExt=.jpg" in info  # 30 fps / 3
        length = int(info.split("seqLength=")[1].splitlines()[0])
        assert len(list((seq / "img1").glob("*.jpg"))) == length
        for line in gt.read_text().splitlines():
            frame, track, x, y, w, h, flag, cls, vis = line.split(",")
            class_id = str(report.names.index(category[seq.name]) + 1)
            assert (track, flag, cls, vis) == ("1", "1", class_id, "1")
            assert (seq / "img1" / f"{int(frame):06d}.jpg").exists()
            found[(seq.name, (int(frame) - 1) * 3)] = np.array(
                [float(x), float(y), float(x) + float(w), float(y) + float(h)]
            )
        assert seq.name in (tmp_path / "mot" / "seqmaps" / f"{seq.parent.name}.txt").read_text()
    assert found.keys() == expected.keys() and len(found) == sum(report.boxes.values())
    for key, box in expected.items():
        np.testing.assert_allclose(found[key], box, atol=2e-3)


def test_dataset_loads_with_hugging_face_datasets(labelled, tmp_path, monkeypatch):
    datasets = pytest.importorskip("datasets")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    frames = datasets.load_dataset(
        "parquet",
        data_files=str(labelled / "tables" / "frames" / "*.parquet"),
        split="train",
        cache_dir=str(tmp_path / "hf"),
    )
    mine = tables.open_dataset(labelled).frames
    assert frames.num_rows == mine.num_rows
    assert frames.column_names == mine.column_names
    assert frames[10]["expert_boxes"] == mine.slice(10, 1).to_pylist()[0]["expert_boxes"]


def test_ray_serves_a_learned_classifier_from_one_actor_batching_across_clips(
    corpus, tiny_clip, tmp_path
):
    ray = pytest.importorskip("ray")
    from skytrace.labelling.classify import ClassifyConfig
    from skytrace.run.label import LabelConfig

    options = (("model", str(tiny_clip)), ("local_files_only", True))
    label = LabelConfig(classify=ClassifyConfig(classifier="clip", classifier_options=options))
    local = _copy(corpus, tmp_path / "local")
    on_ray = _copy(corpus, tmp_path / "ray")
    assert run_corpus(local, RunConfig(label=label)).model_batches == ()  # no actor locally
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        report = run_corpus(on_ray, RunConfig(executor="ray", label=label))
    finally:
        ray.shutdown()
    assert report.labelled == _cut(corpus) and report.model_batches
    a, b = tables.open_dataset(local).clips, tables.open_dataset(on_ray).clips
    votes = sum(sum(json.loads(v).values()) for v in b["votes"].to_pylist())
    assert sum(crops for _, crops in report.model_batches) >= votes > 0  # the actor saw them all
    for col in ("category", "class", "votes", "frames_with_box"):
        assert a[col].equals(b[col]), col
    fa, fb = tables.open_dataset(local).frames, tables.open_dataset(on_ray).frames
    assert fa["support"].equals(fb["support"])
    np.testing.assert_allclose(
        fa["Z"].to_numpy(zero_copy_only=False), fb["Z"].to_numpy(zero_copy_only=False), rtol=1e-9
    )


def test_model_server_answers_concurrent_callers_in_one_batch(rng):
    import threading

    from skytrace.labelling.classify import make_classifier
    from skytrace.run.serving import ModelServer

    server = ModelServer("patch", wait_ms=500)  # a wide window: the four calls arrive within it
    info = server.describe()
    size, k = info["crop_spec"][0], len(info["frame_lags_s"])
    requests = [rng.integers(0, 256, (n, k, size, size), dtype=np.uint8) for n in (3, 1, 5, 2)]
    answers: list[object] = [None] * len(requests)
    start = threading.Barrier(len(requests))

    def call(i: int) -> None:
        start.wait()
        answers[i] = server.predict(requests[i])

    threads = [threading.Thread(target=call, args=(i,)) for i in range(len(requests))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert server.batch_sizes() == [(4, 11)]  # four callers, eleven crops, one model call
    alone = make_classifier("patch")
    for crops, (cat_p, type_p) in zip(requests, answers, strict=True):  # type: ignore[misc]
        want_cat, want_type = alone.predict(crops)
        np.testing.assert_allclose(cat_p, want_cat, atol=1e-5)
        np.testing.assert_allclose(type_p, want_type, atol=1e-5)


def _dies_on_three(x: int) -> int:
    if x == 3:
        os._exit(1)  # a crash in native code, as the pool sees it
    return x * 10


def test_process_pool_survives_a_worker_that_dies():
    from skytrace.run.executors import ProcessExecutor

    pool = ProcessExecutor(workers=1)  # one at a time: only the crashing task is in flight
    try:
        out = dict(pool.map_unordered(_dies_on_three, iter(range(6))))
    finally:
        pool.close()
    assert "worker process died" in str(out.pop(3))
    assert out == {0: 0, 1: 10, 2: 20, 4: 40, 5: 50}


def test_a_split_of_two_or_more_videos_always_has_both_sides():
    from skytrace.io.export import _assign_splits, _video_hash

    names = [f"video-{i}" for i in range(200)]
    low = [n for n in names if _video_hash(n) < 0.4][:2]  # both would go to val by hash
    high = [n for n in names if _video_hash(n) >= 0.4][:2]  # both would go to train
    for keys in (low, high, low[:1] + high[:1]):
        clips = [{"clip_id": k, "source_key": key} for k, key in enumerate(keys)]
        side = _assign_splits(clips, 0.4)
        assert set(side.values()) == {"train", "val"}, keys
    # Where the hashes already split them, nothing moves; one video alone stays where it is.
    mixed = [{"clip_id": 0, "source_key": low[0]}, {"clip_id": 1, "source_key": high[0]}]
    assert _assign_splits(mixed, 0.4) == {0: "val", 1: "train"}
    assert _assign_splits([{"clip_id": 0, "source_key": low[0]}], 0.4) == {0: "val"}
    assert set(_assign_splits(mixed[:1] + mixed[1:], 0.0).values()) == {"train"}
