"""Tests of fine-tuning a trained PoseNet: ``pbts train --init MODEL_DIR``.

The shipped models are fine-tuned for an epoch or two on a few dozen samples collected through
the simulated station (about a second each).
"""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from pbts_drake.apps.cli import main
from pbts_drake.posenet.dataset import load_dataset, split
from pbts_drake.posenet.model import WeightedLoss
from pbts_drake.posenet.predictor import PosePredictor
from pbts_drake.posenet.train import FINE_TUNE_LR_FACTOR, fine_tuning_config, load_initial_model

pytestmark = pytest.mark.training

MODELS = Path(__file__).resolve().parents[2] / "models"
N = 48  # samples per dataset: --init splits them 38 / 10 by default
N_TRAIN, N_VAL = 38, 10


def _collect(feature, root, seed):
    from pbts_drake.apps.collect import Collect

    Collect(feature, N, seed, root, progress=False)
    return root


@pytest.fixture(scope="module")
def surface_dir(tmp_path_factory):
    return _collect("surface", tmp_path_factory.mktemp("data") / "surface", seed=11)


@pytest.fixture(scope="module")
def edge_dir(tmp_path_factory):
    return _collect("edge", tmp_path_factory.mktemp("data") / "edge", seed=12)


@pytest.fixture(scope="module")
def fine_tuned(surface_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("fine_tuned") / "surface"
    status = main(["train", "--init", str(MODELS / "surface"), "--data", str(surface_dir), "--out", str(out),
                   "--epochs", "2", "--quiet"])
    return status, out


def _state(model_dir):
    return torch.load(Path(model_dir) / "model.pt", weights_only=True)


def _sensor_config():
    from pbts_drake.tactip import config

    return (getattr(config, "SimTactip", None) or config.TactipSensorConfig)()  # (the name of either version)


def test_fine_tuning_starts_from_the_initial_model_and_records_it(fine_tuned, surface_dir, tmp_path):
    status, out = fine_tuned
    assert status == 0
    assert (out / "model.pt").is_file() and (out / "meta.json").is_file()
    meta = json.loads((out / "meta.json").read_text())
    initial = json.loads((MODELS / "surface" / "meta.json").read_text())
    # Provenance: the initial folder (and exactly which weights), its own data and metrics, the new data.
    source = meta["fine_tuned_from"]
    assert source["path"] == str(MODELS / "surface")
    assert source["model_sha256"] == hashlib.sha256((MODELS / "surface" / "model.pt").read_bytes()).hexdigest()
    assert source["dataset"] == initial["dataset"] and source["val_mae"] == initial["val_mae"]
    assert source["test_metrics"]["mae"] == initial["test_metrics"]["mae"]
    assert meta["dataset"]["path"] == str(surface_dir) and meta["dataset"]["seed"] == 11
    assert (meta["n_train"], meta["n_val"], meta["epochs_run"]) == (N_TRAIN, N_VAL, 2)
    # The initial network, label ranges and training config; a tenth of its learning rate.
    for key in ("feature", "components", "label_ranges", "image_size"):
        assert meta[key] == initial[key], key
    for key in ("conv_layers", "filters", "kernel_size", "dense_units", "activation", "coord_channels", "loss",
                "loss_weights", "mirror_augmentation", "batch_size", "patience"):
        assert meta["config"][key] == initial["config"][key], key
    assert meta["config"]["learning_rate"] == pytest.approx(initial["config"]["learning_rate"] * FINE_TUNE_LR_FACTOR)
    assert meta["config"]["max_epochs"] == 2

    # It started from the initial weights: their loss on the validation set, computed here, is
    # the one recorded before fine-tuning ...
    _, val_set = split(load_dataset(surface_dir), N_TRAIN, N_VAL, seed=0)
    shipped = PosePredictor(MODELS / "surface", mirror_average=False)  # in bfloat16 where trained so
    predicted = torch.from_numpy(val_set.scaler.scale(shipped.predict(val_set.images.numpy()[:, 0])))
    config = shipped.config
    loss = float(WeightedLoss(config.loss, config.component_weights(val_set.components))(predicted, val_set.targets()))
    assert source["val_loss_before"] == pytest.approx(loss, rel=1e-2)
    # ... its weights moved, but only a little from those ...
    before, after = _state(MODELS / "surface"), _state(out)
    assert before.keys() == after.keys()
    assert all(before[k].shape == after[k].shape for k in before)
    assert any(not torch.equal(before[k], after[k]) for k in before)
    for k in before:
        assert float((after[k] - before[k]).abs().max()) <= 0.05 * float(before[k].abs().max()) + 1e-6, k
    # ... and its first epoch's validation loss is far below a network's trained from scratch.
    scratch = tmp_path / "scratch"
    assert main(["train", "--data", str(surface_dir), "--out", str(scratch), "--n-train", str(N_TRAIN),
                 "--n-val", str(N_VAL), "--epochs", "1", "--quiet"]) == 0
    scratch_loss = json.loads((scratch / "meta.json").read_text())["history"][0]["val_loss"]
    assert meta["history"][0]["val_loss"] < 0.2 * scratch_loss, (meta["history"][0]["val_loss"], scratch_loss)
    assert meta["val_mae"]["z_mm"] < 0.3 and meta["val_mae"]["alpha_deg"] < 1.5


def test_fine_tuned_model_loads_in_the_predictor_and_the_estimator(fine_tuned, surface_dir):
    from pydrake.systems.sensors import ImageGrey8U

    from pbts_drake.servo.pose_estimator import PoseEstimator

    _, out = fine_tuned
    data = load_dataset(surface_dir)
    images = data.images.numpy()[:8, 0]
    predictor = PosePredictor(out)
    predicted = predictor.predict(images)
    assert predicted.shape == (8, 6) and np.all(np.isfinite(predicted))
    assert np.abs(predicted[:, 2] - data.poses.numpy()[:8, 2]).max() < 1.0  # depth, mm

    estimator = PoseEstimator(out, "surface", _sensor_config())
    context = estimator.CreateDefaultContext()
    image = ImageGrey8U(images.shape[2], images.shape[1])
    image.mutable_data[:, :, 0] = images[0]
    estimator.GetInputPort("tactile_image").FixValue(context, image)
    estimator.GetInputPort("in_contact").FixValue(context, [1.0])
    pose = estimator.GetOutputPort("pose_estimate").Eval(context)
    assert np.all(np.isfinite(pose))
    np.testing.assert_allclose(pose, predicted[0] * predictor.predicted_mask, atol=1e-4)


def test_a_fine_tuned_model_can_be_fine_tuned_again(fine_tuned, surface_dir, tmp_path, capsys):
    _, first = fine_tuned
    out = tmp_path / "again"
    assert main(["train", "--init", str(first), "--data", str(surface_dir), "--out", str(out), "--epochs", "1",
                 "--learning-rate", "3e-5", "--quiet"]) == 0
    assert f"validation loss of {first} on this data before fine-tuning" in capsys.readouterr().out
    meta = json.loads((out / "meta.json").read_text())
    assert meta["config"]["learning_rate"] == 3e-5
    assert meta["fine_tuned_from"]["path"] == str(first)
    assert meta["fine_tuned_from"]["fine_tuned_from"]["path"] == str(MODELS / "surface")


def _fail(argv, capsys):
    status = main(argv)
    return status, capsys.readouterr().err


def test_feature_mismatch_is_refused(edge_dir, tmp_path, capsys):
    status, err = _fail(["train", "--init", str(MODELS / "surface"), "--data", str(edge_dir),
                         "--out", str(tmp_path / "m"), "--epochs", "1", "--quiet"], capsys)
    assert status == 2
    assert "feature 'edge'" in err and "'surface'" in err and str(MODELS / "surface") in err
    assert not (tmp_path / "m").exists()


def _broken_copy(tmp_path, name):
    return Path(shutil.copytree(MODELS / "surface", tmp_path / name))


@pytest.mark.parametrize("damage, message", [
    ("garbage_weights", "model.pt is not a PoseNet weights file"),
    ("no_weights", "missing model weights .*model.pt"),
    ("unreadable_meta", "cannot read .*meta.json"),
    ("weights_do_not_fit", "model.pt do not fit the network of .*meta.json"),
    ("no_folder", "does not exist"),
])
def test_broken_initial_models_are_refused(damage, message, surface_dir, tmp_path, capsys):
    model = _broken_copy(tmp_path, "broken")
    if damage == "garbage_weights":
        (model / "model.pt").write_bytes(b"\x00garbage, not a torch file" * 10)
    elif damage == "no_weights":
        (model / "model.pt").unlink()
    elif damage == "unreadable_meta":
        (model / "meta.json").write_text('{"feature": "surface", ')
    elif damage == "weights_do_not_fit":
        meta = json.loads((model / "meta.json").read_text())
        meta["config"]["dense_units"] = 64
        (model / "meta.json").write_text(json.dumps(meta))
    else:
        model = tmp_path / "nowhere"
    status, err = _fail(["train", "--init", str(model), "--data", str(surface_dir), "--out", str(tmp_path / "m"),
                         "--epochs", "1", "--quiet"], capsys)
    assert status == 2
    assert err.startswith("pbts train: ") and "Traceback" not in err
    assert __import__("re").search(message, err), err


def test_the_initial_network_cannot_be_changed(surface_dir, tmp_path, capsys):
    base = ["train", "--init", str(MODELS / "surface"), "--data", str(surface_dir), "--out", str(tmp_path / "m"),
            "--epochs", "1", "--quiet"]
    status, err = _fail(base + ["--set", "dense_units=64"], capsys)
    assert status == 2 and "cannot change dense_units 128 -> 64" in err
    status, err = _fail(base + ["--config", "paper"], capsys)
    assert status == 2 and "--config" in err


def test_fine_tuning_the_edge_model_on_data_without_skin_state(edge_dir, tmp_path, capsys):
    """The shipped edge model learnt the skin's state as auxiliary outputs: on data without it
    (a real sensor's: no friction limits recorded) it is fine-tuned without them, with a note;
    on data with it the auxiliary outputs are trained again (fresh) and dropped from the saved network."""
    assert json.loads((MODELS / "edge" / "meta.json").read_text())["config"]["skin_aux_weight"] > 0
    real = Path(shutil.copytree(edge_dir, tmp_path / "real"))
    meta = json.loads((real / "meta.json").read_text())
    for key in ("shear_limit_per_depth", "torsion_limit_deg_per_depth"):
        del meta["sensor"][key]
    (real / "meta.json").write_text(json.dumps(meta))
    assert not load_dataset(real).has_skin_targets

    for data, aux in ((real, 0.0), (edge_dir, 1.0)):
        out = tmp_path / f"model_{aux}"
        assert main(["train", "--init", str(MODELS / "edge"), "--data", str(data), "--out", str(out),
                     "--epochs", "1", "--quiet"]) == 0
        printed = capsys.readouterr().out
        assert ("no skin state" in printed and "fine-tuning without" in printed) == (aux == 0.0)
        saved = json.loads((out / "meta.json").read_text())
        assert saved["config"]["skin_aux_weight"] == aux
        assert saved["fine_tuned_from"]["path"] == str(MODELS / "edge")
        state = _state(out)
        assert state["head.5.weight"].shape[0] == 5  # the pose alone
        predicted = PosePredictor(out).predict(load_dataset(data).images.numpy()[:4, 0])
        assert predicted.shape == (4, 6) and np.all(np.isfinite(predicted))


def test_fine_tuning_defaults():
    """A tenth of the learning rate; the weight average spans as many epochs as it did (fewer
    samples, fewer steps per epoch: a shorter average); options given are taken."""
    initial = load_initial_model(MODELS / "surface")
    base = initial.config
    assert (base.learning_rate, base.ema_decay, base.batch_size, initial.meta["n_train"]) == (1e-3, 0.998, 32, 5000)
    config = fine_tuning_config(initial, 320)  # 10 steps an epoch against 157
    assert config.learning_rate == pytest.approx(1e-4)
    assert config.ema_decay == pytest.approx(1 - 0.002 * 157 / 10)  # 0.9686
    assert config.precision == "float32" and config.device == "cpu"
    assert fine_tuning_config(initial, 5000).ema_decay == base.ema_decay
    config = fine_tuning_config(initial, 320, {"learning_rate": 5e-4, "ema_decay": 0.0, "max_epochs": 3})
    assert (config.learning_rate, config.ema_decay, config.max_epochs) == (5e-4, 0.0, 3)
    with pytest.raises(ValueError, match="cannot change filters"):
        fine_tuning_config(initial, 320, {"filters": 8})
