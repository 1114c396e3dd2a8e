"""Fast PoseNets: the network's shapes beyond the paper's, and the search of accuracy against latency
(Optuna's multi-objective study, its Pareto front, a point of it exported as a model)."""

import json

import numpy as np
import pytest
import torch
from test_learning import write_dataset

from pbts_drake.posenet.dataset import load_dataset, split
from pbts_drake.posenet.model import PoseNet, PoseNetConfig

optuna = pytest.importorskip("optuna")
pytestmark = pytest.mark.training

SHAPES = {
    "paper": PoseNetConfig(conv_layers=4, filters=8, dense_units=16),
    "stride": PoseNetConfig(conv_layers=4, filters=8, dense_units=16, downsample="stride"),
    "separable": PoseNetConfig(conv_layers=4, filters=(8, 16, 16, 16), dense_units=16, separable=True),
    "half resolution": PoseNetConfig(conv_layers=3, filters=8, dense_units=16, input_size=64, coord_channels=True),
    "kernel sizes": PoseNetConfig(conv_layers=3, filters=8, kernel_size=(5, 3, 3), dense_units=16),
}


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("fast") / "surface"
    write_dataset(root, n=80, seed=2)
    return split(load_dataset(root), 48, 32, seed=0)


@pytest.mark.parametrize("name", SHAPES)
def test_each_shape_maps_images_to_its_outputs(name):
    config = SHAPES[name]
    network = PoseNet(config, 3).eval()
    images = (torch.rand(2, 1, 128, 128) < 0.3).to(torch.uint8) * 255
    with torch.no_grad():
        features = network.features(network.with_coords(images.float() / 255))
        assert features.shape[-1] == config.feature_side(128)
        assert network(images).shape == (2, 3)
    # Only the paper's first layer (3x3 conv and pool of the full image) can be looked up.
    assert network.first_layer_is_tabulable is (name in ("paper", "separable"))


def test_separable_convolutions_and_striding_cut_the_work():
    plain = PoseNetConfig(conv_layers=4, filters=(8, 16, 16, 16), dense_units=16)
    weights = {name: sum(p.numel() for p in PoseNet(c, 3).features.parameters())
               for name, c in (("plain", plain), ("separable", plain.replace(separable=True)))}
    assert weights["separable"] < weights["plain"] / 2
    # A stride-2 first layer computes a quarter of the pooled one's outputs, to the same side.
    assert plain.replace(downsample="stride").feature_side(128) == plain.feature_side(128) == 8


@pytest.mark.parametrize("changes, field", [
    ({"input_size": 100}, "input_size"), ({"kernel_size": 4}, "kernel_size"),
    ({"kernel_size": (3, 3)}, "kernel_size"), ({"downsample": "average"}, "downsample"),
    ({"separable": "yes"}, "separable"), ({"input_size": 0}, "input_size")])
def test_bad_shapes_are_named(changes, field):
    with pytest.raises(ValueError, match=field):
        PoseNet(PoseNetConfig(conv_layers=4, filters=8, dense_units=16).replace(**changes), 3, 128)


def test_config_of_a_trial_makes_widths_and_kernels_per_layer():
    from pbts_drake.posenet.search import config_of

    base = PoseNetConfig(conv_layers=5, filters=(16, 32, 64, 64, 64), dense_units=256, dropout=0.1)
    config = config_of(base, {"conv_layers": 5, "width": 8, "growth": 2, "first_kernel_size": 5,
                              "separable": True, "dense_units": 64})
    assert config.layer_filters == (8, 16, 32, 64, 64)
    assert config.layer_kernel_sizes == (5, 3, 3, 3, 3)
    assert (config.separable, config.dense_units, config.dropout) == (True, 64, 0.1)
    shallow = config_of(base, {"conv_layers": 3})
    assert shallow.layer_filters == (16, 16, 16) and shallow.layer_kernel_sizes == (3, 3, 3)
    assert config_of(base, {"dropout": 0.2}) == base.replace(dropout=0.2)  # the paper's space: fields alone


def _dominated(a, b) -> bool:
    """Whether objectives ``a`` are dominated by ``b`` (both minimised)."""
    return all(y <= x for x, y in zip(a, b)) and any(y < x for x, y in zip(a, b))


@pytest.mark.slow
def test_the_accuracy_latency_search_reports_its_front_and_exports_a_point(sets, tmp_path):
    from pbts_drake.posenet.model_folder import load_model
    from pbts_drake.posenet.predictor import PosePredictor
    from pbts_drake.posenet.search import ARCHITECTURE_SPACE, export_best, search

    train_set, val_set = sets
    base = PoseNetConfig(conv_layers=4, filters=8, dense_units=16, batch_size=16, max_epochs=1, seed=0)
    storage = f"sqlite:///{tmp_path}/study.db"
    result = search(train_set, val_set, base, 4, storage=storage, study_name="fast", out_dir=tmp_path / "out",
                    sampler="random", objectives="mae,latency", space=ARCHITECTURE_SPACE)
    assert result["objectives"] == ["mae", "latency"] and result["n_complete"] == 4
    study = optuna.load_study(study_name="fast", storage=storage)
    values = {t.number: t.values for t in study.trials}
    front = [row["trial"] for row in result["front"]]
    assert front
    for trial in front:  # the front: no trial beats one of its points on both objectives
        assert not any(_dominated(values[trial], other) for other in values.values())
    for trial in set(values) - set(front):  # and every other trial is beaten by one of them
        assert any(_dominated(values[trial], values[f]) for f in front)
    for row in result["front"]:
        assert row["latency"] > 0 and row["mae"] > 0 and set(row["val_mae"]) == {"z_mm", "alpha_deg", "beta_deg"}
        assert row["mae"] == pytest.approx(max(row["val_mae"]["z_mm"] / 0.1, row["val_mae"]["alpha_deg"] / 0.4,
                                               row["val_mae"]["beta_deg"] / 0.5))
    table = (tmp_path / "out/pareto.md").read_text()
    assert all(f"| {trial} |" in table for trial in front) and "4 complete trials" in table
    assert (tmp_path / "out/pareto.png").stat().st_size > 5000
    assert json.loads((tmp_path / "out/pareto.json").read_text())["front"] == result["front"]

    with pytest.raises(ValueError, match="name a trial of its Pareto front"):
        export_best(storage, "fast", tmp_path / "best")
    point = result["front"][-1]
    exported = export_best(storage, "fast", tmp_path / "point", trial=point["trial"])
    assert exported["how"] == "copied"
    model = load_model(tmp_path / "point")
    assert model.meta["search"]["values"] == {"mae": point["mae"], "latency": point["latency"]}
    assert list(model.config.layer_filters) == point["filters"]
    assert PosePredictor(tmp_path / "point").predict(np.zeros((1, 128, 128), np.uint8)).shape == (1, 6)
    with pytest.raises(ValueError, match="no completed trial 99"):
        export_best(storage, "fast", tmp_path / "nothing", trial=99)

    # A study keeps its objectives; a feature the paper gives no MAE for is refused before training.
    with pytest.raises(ValueError, match=r"minimises \['mae', 'latency'\], not \['loss'\]"):
        search(train_set, val_set, base, 1, storage=storage, study_name="fast", out_dir=tmp_path / "out")
    with pytest.raises(ValueError, match="objectives must be distinct names"):
        search(train_set, val_set, base, 1, storage=storage, study_name="other", objectives="mae,speed")


@pytest.mark.slow
def test_cli_search_of_accuracy_and_latency(sets, tmp_path, capsys):
    from pbts_drake.apps.cli import main

    root = tmp_path / "data"
    write_dataset(root, n=40, seed=3)
    argv = ["search", "--data", str(root), "--n-train", "24", "--n-val", "16", "--epochs", "1", "--quiet",
            "--set", "conv_layers=3", "--set", "filters=4", "--set", "dense_units=8",
            "--storage", f"sqlite:///{tmp_path}/cli.db", "--study", "cli", "--out", str(tmp_path / "trials"),
            "--objectives", "mae,latency", "--space", "architecture", "--sampler", "nsga2"]
    assert main([*argv, "--trials", "2"]) == 0
    out = capsys.readouterr().out
    assert "Pareto front of mae, latency" in out and "pareto.md" in out
    front = json.loads((tmp_path / "trials/pareto.json").read_text())["front"]
    assert main([*argv, "--trials", "0", "--export-best", str(tmp_path / "m"),
                 "--export-trial", str(front[0]["trial"])]) == 0
    assert f"trial {front[0]['trial']}'s model" in capsys.readouterr().out


def _script(name: str):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[2] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_mirroring_and_latency_scripts_measure_the_shipped_model(tmp_path, capsys):
    from pbts_drake.core.paths import models_dir

    data = tmp_path / "surface"
    write_dataset(data, n=12, seed=4)
    model = models_dir() / "surface"
    assert _script("mirror_choice").main([str(model), str(data), "--repeats", "1", "--out", str(tmp_path / "m.json")]) == 0
    mirror = json.loads((tmp_path / "m.json").read_text())
    assert set(mirror["mae"][str(data)]) == {"one image", "image and mirror"}
    assert all(ms > 0 for ms in mirror["latency_ms"].values())
    assert _script("estimate_latency").main([str(model), "--image-data", str(data), "--rounds", "1"]) == 0
    assert "ms (" in capsys.readouterr().out
