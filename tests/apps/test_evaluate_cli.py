"""`pbts evaluate`: a fresh test set through the station, MAE beside the paper's."""

import json

from pbts_drake.apps.cli import main


def test_evaluate_collects_fresh_data_and_writes_metrics(tiny_model, tmp_path, capsys):
    model_dir, _ = tiny_model
    rc = main(["evaluate", "--model", str(model_dir), "--samples", "6", "--seed", "77", "--out", str(tmp_path)])
    assert rc == 0, capsys.readouterr().err
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert set(metrics["mae"]) == {"x_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg"}
    assert all(v >= 0 for v in metrics["mae"].values())
    assert (tmp_path / "test_data" / "labels.csv").is_file()
    assert "paper" in capsys.readouterr().out


def test_evaluate_refuses_the_training_seed(tiny_model, tmp_path, capsys):
    model_dir, _ = tiny_model
    rc = main(["evaluate", "--model", str(model_dir), "--samples", "4", "--seed", "5", "--out", str(tmp_path)])
    assert rc == 2
    assert "seed of the model's training data" in capsys.readouterr().err


def test_evaluate_curved_is_for_the_surface(tiny_model, tmp_path, capsys):
    model_dir, _ = tiny_model  # an edge model: its data are the disk's rim
    rc = main(["evaluate", "--model", str(model_dir), "--samples", "4", "--seed", "77", "--curved",
               "--out", str(tmp_path)])
    assert rc == 2
    assert "curved collection is for the surface feature" in capsys.readouterr().err
