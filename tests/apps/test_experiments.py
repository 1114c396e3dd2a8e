"""`pbts experiment`: every experiment of the paper runs (quick), writes its results and its figure."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pbts_drake.apps.cli import main
from pbts_drake.apps.paper import EXPERIMENTS, ExperimentSettings, RunExperiments
from pbts_drake.apps.report import WriteReport


@pytest.fixture(scope="module")
def quick_results(tmp_path_factory):
    out = tmp_path_factory.mktemp("experiments")
    return out, RunExperiments(["all"], ExperimentSettings(out, quick=True, jobs=2))


def test_the_list_names_every_experiment(capsys):
    assert main(["experiment", "--list"]) == 0
    listed = capsys.readouterr().out
    for name in list(EXPERIMENTS) + ["all"]:
        assert name in listed


def test_an_unknown_experiment_is_refused_by_name(tmp_path, capsys):
    assert main(["experiment", "sphere-everything", "--out", str(tmp_path)]) == 2
    assert "sphere-everything" in capsys.readouterr().err


@pytest.mark.slow
def test_every_experiment_writes_results_and_figures(quick_results):
    out, results = quick_results
    assert set(results) == {name for name, e in EXPERIMENTS.items() if not e.beyond_paper}  # "all": the paper's
    for name, r in results.items():
        on_disk = json.loads((out / name / "results.json").read_text())
        assert on_disk["experiment"] == name and on_disk["quick"]
        if "runs" in r:
            assert r["runs"], name
            for run in r["runs"]:
                assert {"reference", "traced", "stopped_by", "deviation_after_settling"} <= set(run)
                assert run["steps_recorded"] > 0, (name, run["name"], run["stopped_by"])
                assert (out / name / run["name"] / "trajectory.csv").is_file()
        assert r["figures"], name
        for figure in r["figures"]:
            image = cv2.imread(figure)
            assert image is not None and image.shape[0] > 200 and image.shape[1] > 200, figure
            assert np.std(image) > 10, f"{figure} is blank"


def test_quick_servo_experiments_trace_what_they_start(quick_results):
    _, results = quick_results
    for name in ("sphere-directions", "sphere-yaw", "sphere-sweeps", "disk", "disk-sweeps", "surfaces",
                 "planar-edges-vertical", "edges-3d", "soft-brain", "mounting-offset"):
        runs = results[name]["runs"]
        assert all(run["traced"] for run in runs), [(r["name"], r["stopped_by"]) for r in runs]


def test_the_accuracy_experiment_reports_each_set_and_the_paper(quick_results):
    _, results = quick_results
    accuracy = results["posenet-accuracy"]
    assert {s["feature"] for s in accuracy["sets"]} == {"surface", "edge"}
    for feature, r in accuracy["features"].items():
        assert set(r["paper_mae"]) == set(r["mae_mean"]) and all(v > 0 for v in r["mae_mean"].values())


def test_the_report_has_every_experiment_and_its_figures(quick_results, tmp_path):
    out, results = quick_results
    report = WriteReport(out, tmp_path / "results.md")
    text = report.read_text()
    for name, r in results.items():
        assert f"(`{name}`)" in text
        for figure in r["figures"]:
            copied = tmp_path / "results" / f"{name}_{figure.rsplit('/', 1)[-1]}"
            assert copied.is_file() and f"results/{copied.name}" in text


def test_an_experiment_keeps_an_earlier_one_unless_overwrite(quick_results, capsys):
    out, _ = quick_results
    before = (out / "disk" / "results.json").read_bytes()
    assert main(["experiment", "disk", "--quick", "--out", str(out), "--jobs", "1"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "disk" / "results.json").read_bytes() == before


@pytest.mark.slow
def test_experiments_run_on_the_models_they_are_given(tmp_path, capsys):
    """``--models DIR``: every PoseNet run of an experiment reads DIR's model of its feature."""
    from pbts_drake.core.paths import models_dir

    models = tmp_path / "models"
    models.mkdir()
    for feature in ("surface", "edge"):
        (models / feature).symlink_to(models_dir() / feature, target_is_directory=True)
    out = tmp_path / "out"
    assert main(["experiment", "sphere-directions", "disk", "--quick", "--jobs", "1", "--models", str(models),
                 "--out", str(out)]) == 0
    for name, feature in (("sphere-directions", "surface"), ("disk", "edge")):
        results = json.loads((out / name / "results.json").read_text())
        assert results["models"] == str(models)
        runs = [p for p in (out / name).iterdir() if (p / "summary.json").is_file()]
        assert runs
        for run in runs:
            assert json.loads((run / "summary.json").read_text())["model"] == str(models / feature)
    # A feature the folder has no model for keeps the shipped one; a folder of neither is refused.
    (models / "edge").unlink()
    assert main(["experiment", "disk", "--quick", "--jobs", "1", "--models", str(models),
                 "--out", str(tmp_path / "shipped")]) == 0
    run = next(p for p in (tmp_path / "shipped/disk").iterdir() if (p / "summary.json").is_file())
    assert json.loads((run / "summary.json").read_text())["model"] == str(models_dir() / "edge")
    (models / "surface").unlink()
    assert main(["experiment", "disk", "--quick", "--models", str(models), "--out", str(tmp_path / "again")]) == 2
    assert "holds neither a surface/ nor an edge/ model folder" in capsys.readouterr().err
