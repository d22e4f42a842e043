"""`skytrace bench` and `skytrace study` on the quick suite; suites are deterministic; pooled metrics are right."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import HALMSTAD

from skytrace.eval import bench
from skytrace.eval.metrics import trajectory_errors
from skytrace.refine.config import RefineConfig
from skytrace.types import SkytraceError

TABLE_I_COLUMNS = (
    "D_x_m",
    "D_y_m",
    "D_z_m",
    "e3d_mean_m",
    "e3d_rmse_m",
    "e3d_paper_m2",
    "accuracy",
    "fps_trajectory",
    "fps_end_to_end",
)


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    work = tmp_path_factory.mktemp("bench")
    out = work / "quick.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "skytrace.cli",
            "bench",
            "--suite",
            "quick",
            "--json",
            str(out),
            "--work",
            str(work / "cache"),
            "-q",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert "paper Table I, Ours" in proc.stdout and "per drone type" in proc.stdout
    return work, json.loads(out.read_text())


def test_quick_bench_json_has_every_table_i_column(quick):
    _, doc = quick
    assert doc["suite"] == "quick" and doc["seed"] == 0 and len(doc["sequences"]) == 3
    assert {s["drone"] for s in doc["sequences"]} == {"dji-mavic-3", "dji-phantom-4", "dji-m300"}
    assert all("seed" in s["scene"] for s in doc["sequences"])
    assert set(doc["methods"]) == {m.name for m in bench.TABLE_I_METHODS}
    for entry in doc["methods"].values():
        for scope in [entry["overall"], *entry["per_type"].values()]:
            assert all(c in scope for c in TABLE_I_COLUMNS)
        # Accuracy: the share of 30-frame pieces whose crop vote names the true type.
        seqs = entry["per_sequence"].values()
        chunks = sum(q["chunks"] for q in seqs)
        assert chunks == sum(-(-len_ // 30) for len_ in (q["frames"] for q in seqs))
        acc = entry["overall"]["accuracy"]
        assert 0.0 <= acc <= 1.0 and acc == sum(q["chunks_correct"] for q in seqs) / chunks
        assert entry["overall"]["frames_scored"] > 0
    default = doc["methods"]["skytrace (box model + RTS)"]["overall"]
    assert (
        np.isfinite(default["e3d_mean_m"])
        and default["fps_trajectory"] > default["fps_end_to_end"] > 0
    )
    assert 0.0 <= default["sigma_coverage"] <= 1.0  # the filter's sigmas against the truth
    # ... and over the frames whose box is on the drone, from those sequences' own counts
    seqs = doc["methods"]["skytrace (box model + RTS)"]["per_sequence"].values()
    n_on = sum(q["sigma_scored_on_target"] for q in seqs)
    assert 0 < n_on <= sum(q["sigma_scored"] for q in seqs)
    pooled = sum(
        q["sigma_coverage_on_target"] * q["sigma_scored_on_target"]
        for q in seqs
        if q["sigma_scored_on_target"]
    )
    assert np.isclose(default["sigma_coverage_on_target"], pooled / n_on)


def test_studies_write_tables_json_and_figures(quick, tmp_path):
    work, _ = quick
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "skytrace.cli",
            "study",
            "all",
            "--suite",
            "quick",
            "--work",
            str(work / "cache"),
            "--out",
            str(tmp_path),
            "-q",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    folder = tmp_path / "quick"
    from skytrace.eval.studies import STUDIES

    assert {"experts", "stages", "extents"} <= set(STUDIES)
    for name in STUDIES:  # "all" runs each of them
        assert (folder / f"study_{name}.json").exists() and (
            folder / f"study_{name}.txt"
        ).exists(), name
    for png in ("experts", "refinement", "sensitivity", "distance", "extents"):
        assert (folder / f"study_{png}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    sens = json.loads((folder / "study_sensitivity.json").read_text())
    assert (
        np.array(sens["e3d_mean_m"]).shape == (5, 5)
        and sens["gamma"][0] == 0.5
        and sens["gamma"][-1] == 2.0
    )
    experts = json.loads((folder / "study_experts.json").read_text())
    assert len(experts) == 7  # every non-empty subset of three experts
    stages = json.loads((folder / "study_stages.json").read_text())
    # Every stage is scored. (The truth boxes are the drawn pixels' box, coverage >= 10 %,
    # up to 1.8 px wider and taller than the outline the box model predicts: on these three
    # sequences they are no better in depth than the fused boxes, 3.2 against 3.0 m.)
    assert all(np.isfinite(row["D_z_m"]) and row["D_z_m"] > 0 for row in stages.values())
    assert {"truth boxes", "fused boxes (as run)", "truth boxes, model drawn"} <= set(stages)
    extents = json.loads((folder / "study_extents.json").read_text())
    # Every expert that boxed the drone, both fusions and the box model have a row.
    assert {"motion", "fused (paper)", "fused (label)", "box model at the truth"} <= set(extents)
    assert extents["box model at the truth"]["all"]["frames"] > 0
    # The catalog silhouette at the renderer's own heading and tilt, drawn as the truth is,
    # is the true box: the renderer's mesh and the box model's geometry agree (a motor that
    # stood above the rotor discs once made boxes 10-16 % taller than predicted).
    drawn = extents["true attitude, drawn"]["all"]
    assert drawn["frames"] == extents["box model at the truth"]["all"]["frames"]
    assert abs(drawn["w_median"]) < 0.03 and abs(drawn["h_median"]) < 0.03, drawn


def test_a_model_that_does_not_know_the_heading_is_nearer_the_rendered_attitude(quick):
    """The renderer turns a drone's nose to its course a second late, so at the true
    states the default model (heading unknown: the mean over headings) predicts the
    silhouette at the true attitude more closely than the same model flying nose first."""
    from skytrace.eval.bench import load_run, suite
    from skytrace.eval.studies import DRAWN_GROWTH_PX, predicted_boxes, true_attitude_boxes

    work, _ = quick
    errors: dict[str, list[np.ndarray]] = {"unknown": [], "travel": []}
    for seq in suite("quick"):
        run = load_run(seq, work / "cache")
        attitude = true_attitude_boxes(run)
        true_wh = attitude[:, 2:] - attitude[:, :2] - DRAWN_GROWTH_PX  # the outline's
        for heading, out in errors.items():
            box = predicted_boxes(run, RefineConfig(heading=heading))
            out.append(np.log((box[:, 2:] - box[:, :2]) / true_wh))
    rms = {}
    for heading, parts in errors.items():
        ratios = np.concatenate(parts)
        ratios = ratios[np.all(np.isfinite(ratios), axis=1)]
        assert len(ratios) > 100
        rms[heading] = float(np.sqrt(np.mean(ratios**2)))
    assert rms["unknown"] < 0.9 * rms["travel"], rms


def test_drawn_growth_is_what_pixels_covered_at_least_c_add_to_an_outline():
    from skytrace.eval.studies import DRAWN_GROWTH_PX
    from skytrace.eval.synth.sky import TRUTH_BOX_MIN_COVER

    # Outlines of random lengths at random places on a pixel grid; the drawn box spans the
    # pixels each covers by at least TRUTH_BOX_MIN_COVER. Simulated here, not derived.
    rng = np.random.default_rng(3)
    start = rng.uniform(0.0, 100.0, 200_000)
    length = rng.uniform(3.0, 40.0, start.size)
    end = start + length
    first_cover = np.ceil(start) - start  # the share of its first pixel an outline covers
    last_cover = end - np.floor(end)
    first = np.where(first_cover >= TRUTH_BOX_MIN_COVER, np.floor(start), np.ceil(start))
    last = np.where(last_cover >= TRUTH_BOX_MIN_COVER, np.ceil(end), np.floor(end))
    growth = (last - first) - length
    assert abs(growth.mean() - DRAWN_GROWTH_PX) < 0.005
    assert DRAWN_GROWTH_PX == pytest.approx(0.8)


def test_extent_study_measures_each_expert_against_the_true_box():
    from skytrace.eval.studies import (
        expert_boxes_on_target,
        extent_log_ratios,
        fused_boxes_on_target,
        summarise_log_ratios,
    )
    from skytrace.types import Detections, FusedBox

    truth = np.array([[100, 100, 140, 120], [100, 100, 140, 120], [np.nan] * 4], float)
    frames = []
    for t in range(3):
        exact = Detections.from_boxes([[100, 100, 140, 120]], [0.9], "a", t, t / 30)
        # "b" boxes the drone at 80 % width, once less confidently at full size, and a bird
        # far away more confidently than either.
        narrow = Detections.from_boxes(
            [[104, 100, 136, 120], [100, 100, 140, 120], [400, 50, 440, 70]],
            [0.8, 0.2, 0.99],
            "b",
            t,
            t / 30,
        )
        frames.append(Detections.concat([exact, narrow]))
    on = expert_boxes_on_target(frames, truth)
    assert set(on) == {"a", "b"}
    ratios = {e: extent_log_ratios(b, truth) for e, b in on.items()}
    np.testing.assert_allclose(ratios["a"][:2], 0.0, atol=1e-12)
    np.testing.assert_allclose(ratios["b"][:2, 0], np.log(0.8), atol=1e-6)
    np.testing.assert_allclose(ratios["b"][:2, 1], 0.0, atol=1e-12)
    assert np.all(np.isnan(ratios["a"][2]))  # the drone is not visible there
    s = summarise_log_ratios(ratios["b"])
    assert s["frames"] == 2 and np.isclose(s["w_median"], np.log(0.8)) and s["w_sigma"] < 1e-6
    # A fused box counts only where its centre lies in the true box.
    fused = [
        FusedBox(0, 0.0, np.array([102, 102, 142, 122], float), 0.9, 2),
        FusedBox(1, 1 / 30, np.array([400, 50, 440, 70], float), 0.9, 2),
        FusedBox(2, 2 / 30, np.full(4, np.nan), 0.0, 0),
    ]
    kept = fused_boxes_on_target(fused, truth)
    assert np.all(np.isfinite(kept[0])) and np.all(np.isnan(kept[1:]))


def test_suites_are_deterministic_and_cover_types_and_difficulties():
    a, b, c = bench.suite("standard", 0), bench.suite("standard", 0), bench.suite("standard", 1)
    assert a == b and a != c
    assert len(a) >= 50
    assert {s.drone for s in a} == set(bench.drones.MMAUD_TYPES)
    assert {(s.drone, s.difficulty) for s in a} == {
        (t, d) for t in bench.drones.MMAUD_TYPES for d in bench.DIFFICULTIES
    }
    assert {(s.scene.width_px, s.scene.height_px) for s in a} == {(1280, 720), (1920, 1080)}
    assert all(50 <= s.scene.hfov_deg <= 90 and 0 <= s.scene.pitch_deg <= 35 for s in a)
    with pytest.raises(bench.SkytraceError, match="unknown suite"):
        bench.suite("nope")


def test_pooled_errors_equal_errors_over_all_frames(rng):
    parts = [(rng.normal(0, 1, (n, 3)) + 20, rng.normal(0, 1, (n, 3)) + 20) for n in (50, 120, 7)]
    rows = []
    for est, gt in parts:
        e = trajectory_errors(est, gt).as_dict()
        rows.append(
            {
                **e,
                "frames": len(est),
                "box_rate": 1.0,
                "fps_trajectory": 100.0,
                "fps_end_to_end": 10.0,
            }
        )
    pooled = bench.aggregate(rows)
    ref = trajectory_errors(
        np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    )
    for key in ("D_x_m", "D_y_m", "D_z_m", "e3d_mean_m", "e3d_rmse_m", "e3d_paper_m2"):
        assert pooled[key] == pytest.approx(getattr(ref, key), rel=1e-12), key


@pytest.mark.skipif(not HALMSTAD.exists(), reason="needs ../shared/data/halmstad")
def test_halmstad_suite_takes_any_folder_in_that_layout(tmp_path):
    keep = ("V_DRONE_001", "V_DRONE_002", "V_DRONE_008", "V_BIRD_001")
    (tmp_path / "videos").mkdir()
    (tmp_path / "labels").mkdir()
    lines = (HALMSTAD / "clips.csv").read_text().splitlines()
    (tmp_path / "clips.csv").write_text(
        "\n".join([lines[0]] + [ln for ln in lines[1:] if ln.split(",")[0] in keep])
    )
    for clip in keep:
        shutil.copy(HALMSTAD / "videos" / f"{clip}.mp4", tmp_path / "videos")
        shutil.copy(HALMSTAD / "labels" / f"{clip}_LABELS.csv", tmp_path / "labels")
    out = tmp_path / "h.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "skytrace.cli",
            "bench",
            "--suite",
            "halmstad",
            "--folder",
            str(tmp_path),
            "--json",
            str(out),
            "-q",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert {c["clip"] for c in doc["clips"]} == set(keep)
    assert set(doc["per_bin"]) == {"CLOSE", "MEDIUM", "DISTANT"}
    order = doc["depth_ordering"]["dji-f450"]
    assert set(order["median_depth_m"]) == {"CLOSE", "MEDIUM", "DISTANT"} and isinstance(
        order["ordered"], bool
    )
    assert "depth ordering dji-f450" in proc.stdout


def test_a_suite_sequence_reproduces_bit_for_bit(quick, tmp_path):
    work, _ = quick
    seq = bench.suite("quick", 0)[0]
    bench.run_sequence(seq, tmp_path, ("motion", "sky-contrast", "tracker"))
    for suffix in (".mp4", ".truth.csv"):
        assert (tmp_path / f"{seq.name}{suffix}").read_bytes() == (
            work / "cache" / f"{seq.name}{suffix}"
        ).read_bytes()
    a, b = (np.load(d / f"{seq.name}.npz") for d in (tmp_path, work / "cache"))
    for key in ("frame", "xyxy", "conf", "expert"):
        np.testing.assert_array_equal(a[key], b[key])


def test_sigma_coverage_is_0_68_for_calibrated_errors(rng):
    truth = rng.normal(0, 10, (20000, 3))
    sigma = np.tile([0.5, 1.0, 3.0], (20000, 1))
    estimate = truth + rng.normal(0, 1, truth.shape) * sigma
    covered, scored = bench.sigma_coverage(estimate, sigma, truth)
    assert scored == 60000 and abs(covered - 0.6827) < 0.01
    over, _ = bench.sigma_coverage(estimate, sigma / 3, truth)  # too confident by 3x
    assert abs(over - 0.2611) < 0.01
    estimate[:100] = np.nan  # frames without an estimate are not scored
    assert bench.sigma_coverage(estimate, sigma, truth)[1] == 60000 - 300
    assert np.isnan(bench.sigma_coverage(estimate, np.full_like(sigma, np.nan), truth)[0])


def test_expert_options_reach_the_bench_and_its_cache_key(quick, tmp_path):
    work, _ = quick
    seq = bench.suite("quick", 0)[0]
    experts = ("motion", "sky-contrast", "tracker")
    deaf = (("motion", (("k_sigma", 1e6), ("min_abs_diff", 255.0))),)  # motion never fires
    assert bench._cache_key(seq, experts) != bench._cache_key(seq, experts, deaf)
    bench.run_sequence(seq, tmp_path, experts, deaf)
    mine, default = (np.load(d / f"{seq.name}.npz") for d in (tmp_path, work / "cache"))
    motion = list(mine["experts"]).index("motion")
    assert (mine["expert"] == motion).sum() == 0 < (default["expert"] == motion).sum()


def test_the_configured_crop_classifier_reaches_the_bench_and_its_cache_key(tmp_path):
    """--config's [label.classify] picks the bench's classifier: other weights change the
    cache key (so a rebuilt model re-runs the suite), and a folder without weights fails
    with the classifier's own one-line error, before any rendering."""
    import shutil

    from skytrace.labelling.classify import ClassifyConfig
    from skytrace.models.patch import WEIGHTS, weights_dir

    seq = bench.suite("quick", 0)[0]
    experts = ("motion", "sky-contrast", "tracker")
    mine = tmp_path / "weights"
    shutil.copytree(weights_dir(), mine)
    in_folder = ClassifyConfig(classifier_options=(("folder", str(mine)),))
    shipped = bench._cache_key(seq, experts)
    assert (
        json.loads(bench._cache_key(seq, experts, (), in_folder))["classifier"]["weights"]
        == (json.loads(shipped)["classifier"]["weights"])
    )
    (mine / WEIGHTS).write_bytes((mine / WEIGHTS).read_bytes() + b"\0")
    assert bench._cache_key(seq, experts, (), in_folder) != shipped
    empty = ClassifyConfig(classifier_options=(("folder", str(tmp_path / "none")),))
    with pytest.raises(SkytraceError, match="no patch classifier in"):
        bench.run_sequence(seq, tmp_path / "work", experts, (), empty)
    assert not (tmp_path / "work" / f"{seq.name}.mp4").exists()


def test_the_sequence_summary_names_the_sequence_with_the_fewest_boxes():
    seq = {
        "s_easy_a": {"difficulty": "easy", "depth_rel": 0.05, "box_rate": 0.9},
        "s_easy_b": {"difficulty": "easy", "depth_rel": 0.15, "box_rate": 0.4},
        "s_easy_c": {"difficulty": "easy", "depth_rel": 0.10, "box_rate": 1.0},
        "s_hard_a": {"difficulty": "hard", "depth_rel": float("nan"), "box_rate": 0.0},
    }
    lines = bench.sequence_summary({"m": {"per_sequence": seq}, "other": {}})
    assert lines[0].startswith("per sequence (m)")
    assert "|ΔZ|/Z mean 0.100, median 0.100" in lines[1]
    assert "least 0.40 (s_easy_b), 0 at zero" in lines[1]
    assert "|ΔZ|/Z n/a" in lines[2] and "1 at zero" in lines[2]
    assert len(lines) == 3  # no medium sequence, no line
    # The row that fuses as `label` does is summarised too, after the first.
    both = bench.sequence_summary(
        {"m": {"per_sequence": seq}, bench.LABEL_ROW: {"per_sequence": seq}}
    )
    assert len(both) == 6 and both[3] == f"per sequence ({bench.LABEL_ROW}), by difficulty:"


def test_the_type_vote_line_counts_right_generic_and_wrong_priors_costliest_first():
    def q(drone: str, prior: str, e3d: float) -> dict[str, object]:
        return {
            "difficulty": "easy",
            "depth_rel": 0.1,
            "box_rate": 1.0,
            "drone": drone,
            "size_prior": prior,
            "e3d_mean_m": e3d,
        }

    voted = {
        "a": q("dji-m300", "dji-m300", 1.0),
        "b": q("dji-m300", "generic", 3.0),
        "c": q("dji-mavic-2", "dji-m300", 22.4),
        "d": q("dji-avata", "hubsan-h107d", 2.0),
    }
    line = bench.type_vote_summary("no type", voted)
    assert line is not None and "the true type on 1, generic on 1, another on 2 of 4" in line
    assert line.index("c (dji-mavic-2 as dji-m300, 22.4 m)") < line.index("d (dji-avata")
    # A row given the true type, or one scored before the prior was recorded: no line.
    given = {n: {**v, "size_prior": v["drone"]} for n, v in voted.items()}
    assert bench.type_vote_summary("given", given) is None
    assert bench.type_vote_summary("old", {"a": {"difficulty": "easy"}}) is None
    lines = bench.sequence_summary(
        {"m": {"per_sequence": given}, "no type": {"per_sequence": voted}}
    )
    assert lines[-1] == line


def test_the_rows_that_fuse_as_label_does_check_boxes_as_the_config_says():
    from skytrace.labelling.classify import ClassifyConfig

    default = {m.name: m for m in bench.table_methods()}
    assert default[bench.LABEL_ROW].box_min_drone_p == ClassifyConfig().box_min_drone_p > 0
    assert default["skytrace (box model + RTS)"].box_min_drone_p == 0  # the paper's fusion
    off = {m.name: m for m in bench.table_methods(ClassifyConfig(box_min_drone_p=0.0))}
    wide = {m.name: m for m in bench.table_methods(ClassifyConfig(box_check_span_s=1.0))}
    for m in bench.TABLE_I_METHODS:
        if m.rank_clusters:
            assert off[m.name].box_min_drone_p == 0.0 and wide[m.name].box_check_span_s == 1.0
        else:
            assert off[m.name] == m == wide[m.name]
