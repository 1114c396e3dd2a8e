"""Faults at the learning boundary: bad search storages, bad config overrides, broken model folders.

Each is refused with one clear line naming the URL, the key or the file (and the field), through
``pbts`` where it is a command-line behaviour: exit status 2, no traceback, nothing created.
"""

import json
import math
import os
import pickle
import re
import shutil
from pathlib import Path

import pytest
import torch
from test_learning import write_dataset

from pbts_drake.apps.cli import main
from pbts_drake.posenet.model import CPU_DEFAULT, PoseNetConfig
from pbts_drake.posenet.predictor import PosePredictor

pytestmark = pytest.mark.training

MODELS = Path(__file__).resolve().parents[2] / "models"
#: A small network and split for the synthetic data (30 samples).
SMALL = ["--n-train", "20", "--n-val", "10", "--epochs", "1", "--quiet",
         "--set", "conv_layers=3", "--set", "filters=4", "--set", "dense_units=8"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults") / "surface"
    write_dataset(root, n=30, seed=3)
    return root


def _run(argv, capsys):
    """``pbts ARGV``'s exit status and its stderr, which must be one line without a traceback."""
    status = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return status, err


# --- pbts search: the storage URL ---------------------------------------------------------------------------


@pytest.mark.parametrize("url, message", [
    ("bogus://x", "unknown database kind 'bogus'"),
    ("not a url", "is not a database URL"),
    ("sqlite:///{tmp}/no/such/dir/x.db", "the folder .*no/such/dir does not exist"),
    ("postgresql://user:secret@nohost/db", "postgresql"),  # no driver installed, or no such host
    ("sqlite:///{tmp}/junk.db", "file is not a database"),
])
def test_search_refuses_a_bad_storage_by_its_url(url, message, data_dir, tmp_path, capsys):
    (tmp_path / "junk.db").write_bytes(os.urandom(512))
    url = url.format(tmp=tmp_path)
    status, err = _run(["search", "--data", str(data_dir), *SMALL, "--trials", "1", "--storage", url,
                        "--out", str(tmp_path / "out")], capsys)
    assert status == 2
    assert err.startswith("pbts search: Optuna storage ")
    assert re.search(message, err), err
    assert "secret" not in err  # a URL's password is not printed
    assert not (tmp_path / "no").exists() and not (tmp_path / "out").exists()


def test_search_creates_only_its_default_storage_folder(data_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    status, err = _run(["search", "--data", str(data_dir), *SMALL, "--trials", "1", "--study", "../escape"], capsys)
    assert status == 2 and "study name '../escape' must be a plain name" in err
    assert not (tmp_path / "runs").exists() and not list(tmp_path.parent.glob("escape*"))

    status, err = _run(["search", "--data", str(data_dir), *SMALL, "--trials", "0"], capsys)
    assert status == 2 and "has no completed trial" in err  # (no trials asked for)
    assert (tmp_path / "runs/search/posenet-surface-cpu.db").is_file()


# --- --set KEY=VALUE and the config's validation -------------------------------------------------------------


@pytest.mark.parametrize("item, message", [
    ("learning_rate=nan", "--set 'learning_rate=nan': learning_rate takes a finite number"),
    ("learning_rate=inf", "learning_rate takes a finite number"),
    ("learning_rate=fast", "learning_rate takes a finite number"),
    ("batch_size=2.5", "batch_size takes an integer"),
    ("mirror_augmentation=maybe", "mirror_augmentation takes true or false"),
    ("max_train_time_s=-inf", "max_train_time_s takes a finite number or none"),
    ("loss_weights=2", "loss_weights takes a JSON object"),
    ("learnig_rate=0.1", "unknown key 'learnig_rate'"),
    ("learning_rate", "expected KEY=VALUE"),
    ("dropout=1.5", r"PoseNetConfig.dropout must be a number in \[0, 1\), got 1.5"),
    ("learning_rate=-0.1", "PoseNetConfig.learning_rate must be a finite number > 0, got -0.1"),
    ("batch_size=0", "PoseNetConfig.batch_size must be a positive integer, got 0"),
    ('loss_weights={"z": NaN}', "PoseNetConfig.loss_weights must be .* got {'z': nan}"),
    ("activation=tanh", "PoseNetConfig.activation must be one of"),
])
def test_set_is_read_as_the_fields_type_and_checked(item, message, data_dir, tmp_path, capsys):
    status, err = _run(["train", "--data", str(data_dir), "--out", str(tmp_path / "m"), *SMALL, "--set", item],
                       capsys)
    assert status == 2 and err.startswith("pbts train: ")
    assert re.search(message, err), err
    assert not (tmp_path / "m").exists()


def test_set_reads_each_kind_of_field():
    from pbts_drake.apps.learning_cli import _parse_set

    assert _parse_set(["filters=16,32,64", "max_train_time_s=none", "cosine_anneal=true", "seed=7",
                       'loss_weights={"x": 2}', "learning_rate=3e-4", "activation=elu"]) == {
        "filters": (16, 32, 64), "max_train_time_s": None, "cosine_anneal": True, "seed": 7,
        "loss_weights": {"x": 2}, "learning_rate": 3e-4, "activation": "elu"}


def test_search_checks_set_the_same_way(data_dir, tmp_path, capsys):
    status, err = _run(["search", "--data", str(data_dir), *SMALL, "--trials", "1", "--set", "learning_rate=nan",
                        "--storage", f"sqlite:///{tmp_path}/s.db", "--out", str(tmp_path / "out")], capsys)
    assert status == 2 and "--set 'learning_rate=nan': learning_rate takes a finite number" in err


@pytest.mark.parametrize("options, message", [
    (["--learning-rate", "nan"], "PoseNetConfig.learning_rate must be a finite number > 0, got nan"),
    (["--time-limit", "nan"], "--time-limit nan: expected seconds >= 0"),
    (["--time-limit", "-5"], "--time-limit -5.0: expected seconds >= 0"),
    (["--epochs", "0"], "PoseNetConfig.max_epochs must be a positive integer, got 0"),
])
def test_options_are_checked_by_the_config(options, message, data_dir, tmp_path, capsys):
    status, err = _run(["train", "--data", str(data_dir), "--out", str(tmp_path / "m"), *SMALL, *options], capsys)
    assert status == 2 and message in err


@pytest.mark.parametrize("text, message", [
    ('{"dropout": NaN}', "PoseNetConfig.dropout must be a number in \\[0, 1\\), got nan"),
    ('{"best_params": {"l2": "0.1"}}', "PoseNetConfig.l2 must be a finite number >= 0, got '0.1'"),
    ('{"bogus": 1}', "--params .*params.json: \\['bogus'\\] are not PoseNetConfig fields"),
    ("[1, 2]", "--params .*params.json: expected a JSON object"),
    ("{", "--params .*params.json: cannot read it"),
])
def test_params_files_get_the_same_checks(text, message, data_dir, tmp_path, capsys):
    (tmp_path / "params.json").write_text(text)
    status, err = _run(["train", "--data", str(data_dir), "--out", str(tmp_path / "m"), *SMALL,
                        "--params", str(tmp_path / "params.json")], capsys)
    assert status == 2 and re.search(message, err), err


def test_config_validate_checks_types_and_finiteness():
    for changes, field in [({"learning_rate": math.nan}, "learning_rate"), ({"l1": math.inf}, "l1"),
                           ({"dropout": "0.1"}, "dropout"), ({"conv_layers": 5.0}, "conv_layers"),
                           ({"activation": ["relu"]}, "activation"), ({"seed": True}, "seed"),
                           ({"ema_decay": 10**400}, "ema_decay"), ({"device": "cuda:one"}, "device")]:
        with pytest.raises(ValueError, match=f"PoseNetConfig.{field} must be"):
            CPU_DEFAULT["surface"].replace(**changes)
    with pytest.raises(ValueError, match="PoseNetConfig.learning_rate must be"):
        PoseNetConfig.from_dict({**CPU_DEFAULT["surface"].to_dict(), "learning_rate": "1e-3"})
    CPU_DEFAULT["surface"].validate()  # the presets pass


# --- broken model folders: PosePredictor and pbts train --init ----------------------------------------------


class SystemCall:
    """A pickled call of os.system: loading it unsafely would run the command."""

    def __init__(self, command):
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


def _edit_meta(change):
    def damage(model):
        meta = json.loads((model / "meta.json").read_text())
        change(meta)
        (model / "meta.json").write_text(json.dumps(meta))
    return damage


def _edit_weights(change):
    def damage(model):
        state = torch.load(model / "model.pt", weights_only=True)
        change(state)
        torch.save(state, model / "model.pt")
    return damage


def _truncate(model):
    data = (model / "model.pt").read_bytes()
    (model / "model.pt").write_bytes(data[:len(data) // 3])


DAMAGES = {
    "truncated weights": (_truncate, "model.pt is not a PoseNet weights file \\(.*zip archive"),
    "random bytes": (lambda m: (m / "model.pt").write_bytes(os.urandom(4096)), "model.pt is not a PoseNet weights file"),
    "empty weights": (lambda m: (m / "model.pt").write_bytes(b""), "model.pt is not a PoseNet weights file"),
    "a list of tensors": (lambda m: torch.save([torch.zeros(3)], m / "model.pt"),
                          "model.pt is not a PoseNet weights file \\(it holds a list"),
    "no weights": (lambda m: (m / "model.pt").unlink(), "missing model weights file .*model.pt"),
    "no meta.json": (lambda m: (m / "meta.json").unlink(), "missing .*meta.json"),
    "invalid JSON": (lambda m: (m / "meta.json").write_text('{"feature": '), "cannot read .*meta.json"),
    "a JSON list": (lambda m: (m / "meta.json").write_text("[]"), "meta.json must hold a JSON object"),
    "no label_ranges": (_edit_meta(lambda meta: meta.pop("label_ranges")), "meta.json lacks \\['label_ranges'\\]"),
    "no config": (_edit_meta(lambda meta: meta.pop("config")), "meta.json lacks \\['config'\\]"),
    "a NaN range": (_edit_meta(lambda meta: meta["label_ranges"].update(z=[math.nan, 0.0])),
                    "meta.json: label_ranges\\['z'\\] = \\[nan, 0.0\\] is not a finite range"),
    "an infinite range": (_edit_meta(lambda meta: meta["label_ranges"].update(alpha=[-math.inf, 5])),
                          "meta.json: label_ranges\\['alpha'\\] = \\[-inf, 5.0\\] is not a finite range"),
    "a range of three": (_edit_meta(lambda meta: meta["label_ranges"].update(z=[-5, -1, 0])),
                         "meta.json: label_ranges\\['z'\\] must be two numbers"),
    "a range as text": (_edit_meta(lambda meta: meta["label_ranges"].update(z="-5")),
                        "meta.json: label_ranges\\['z'\\] must be two numbers"),
    "an empty predicted range": (_edit_meta(lambda meta: meta["label_ranges"].update(beta=[2, 2])),
                                 "meta.json: label_ranges\\['beta'\\] = \\[2.0, 2.0\\] is empty"),
    "unknown feature": (_edit_meta(lambda meta: meta.update(feature="corner")),
                        "meta.json: feature must be one of \\['surface', 'edge'\\], got 'corner'"),
    "components not a list": (_edit_meta(lambda meta: meta.update(components=3)), "meta.json: components must be"),
    "image size text": (_edit_meta(lambda meta: meta.update(image_size="128")),
                        "meta.json: image_size must be a positive integer, got '128'"),
    "image size too small": (_edit_meta(lambda meta: meta.update(image_size=16)),
                             "meta.json: image_size 16 does not fit the config"),
    "image size of other weights": (_edit_meta(lambda meta: meta.update(image_size=96)),
                                    "model.pt do not fit the network of .*meta.json: head.2.weight is \\(128, 1024\\)"),
    "a huge network": (_edit_meta(lambda meta: meta["config"].update(dense_units=10**9)),
                       "model.pt do not fit the network of .*meta.json"),
    "config NaN": (_edit_meta(lambda meta: meta["config"].update(learning_rate=math.nan)),
                   "meta.json: config: PoseNetConfig.learning_rate must be a finite number > 0, got nan"),
    "config unknown field": (_edit_meta(lambda meta: meta["config"].update(bogus=1)),
                             "meta.json: config: PoseNetConfig: unknown fields \\['bogus'\\]"),
    "newer format": (_edit_meta(lambda meta: meta.update(format=2)), "meta.json: format 2 is not 1"),
    "weights of other shapes": (_edit_weights(lambda s: s.update({"head.5.weight": torch.zeros(3, 64)})),
                                "model.pt do not fit .*head.5.weight is \\(3, 64\\), the network's \\(3, 128\\)"),
    "a missing tensor": (_edit_weights(lambda s: s.pop("head.5.bias")), "model.pt do not fit .*head.5.bias is missing"),
    "an extra tensor": (_edit_weights(lambda s: s.update(extra=torch.zeros(1))),
                        "model.pt do not fit .*extra is not the network's"),
    "integer weights": (_edit_weights(lambda s: s.update({"head.5.bias": torch.zeros(3, dtype=torch.int64)})),
                        "model.pt do not fit .*head.5.bias is torch.int64"),
    "NaN weights": (_edit_weights(lambda s: s["features.0.weight"].fill_(math.nan)),
                    "model.pt hold non-finite values \\(in features.0.weight\\)"),
}


def _broken(tmp_path, damage):
    model = Path(shutil.copytree(MODELS / "surface", tmp_path / "broken"))
    DAMAGES[damage][0](model)
    return model


@pytest.mark.parametrize("damage", DAMAGES)
def test_predictor_refuses_a_broken_model_by_file_and_field(damage, tmp_path):
    model = _broken(tmp_path, damage)
    with pytest.raises(ValueError, match=DAMAGES[damage][1]) as raised:
        PosePredictor(model)
    assert str(model) in str(raised.value) and "weights_only" not in str(raised.value)


@pytest.mark.parametrize("damage", DAMAGES)
def test_train_init_refuses_a_broken_model_by_file_and_field(damage, data_dir, tmp_path, capsys):
    model = _broken(tmp_path, damage)
    status, err = _run(["train", "--init", str(model), "--data", str(data_dir), "--out", str(tmp_path / "m"),
                        "--epochs", "1", "--quiet"], capsys)
    assert status == 2 and err.startswith("pbts train: ")
    assert re.search(DAMAGES[damage][1], err), err
    assert str(model) in err and "weights_only" not in err
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize("payload", ["torch.save", "plain pickle"])
def test_a_pickled_system_call_is_refused_and_not_run(payload, data_dir, tmp_path, capsys):
    model = Path(shutil.copytree(MODELS / "surface", tmp_path / "evil"))
    marker = tmp_path / "ran"
    call = SystemCall(f"touch {marker}")
    if payload == "torch.save":
        torch.save({"features.0.weight": call}, model / "model.pt")
    else:
        (model / "model.pt").write_bytes(pickle.dumps(call))
    with pytest.raises(ValueError, match="model.pt is not a PoseNet weights file"):
        PosePredictor(model)
    status, err = _run(["train", "--init", str(model), "--data", str(data_dir), "--out", str(tmp_path / "m"),
                        "--epochs", "1", "--quiet"], capsys)
    assert status == 2 and f"{model / 'model.pt'} is not a PoseNet weights file (" in err
    assert "weights_only" not in err
    assert not marker.exists()
