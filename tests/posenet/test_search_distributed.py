"""pbts search across processes on a real PostgreSQL: workers, a killed worker, pruning, --export-best;
and the device and mixed-precision choices of training on a GPU (decided without one).

The server is the one of :mod:`postgres_fixture` (skipped, with the reason, where PostgreSQL is not
installed). Each training is tiny: 3 conv layers of 4 kernels, 1-3 epochs on 20 samples.
"""

import json
import os
import signal
import threading
import time

import numpy as np
import pytest
import torch
from postgres_fixture import postgres  # noqa: F401  (the fixture)
from test_learning import write_dataset

from pbts_drake.posenet.dataset import load_dataset, split
from pbts_drake.posenet.model import PoseNetConfig, preset

optuna = pytest.importorskip("optuna")
from optuna.trial import TrialState  # noqa: E402

pytestmark = [pytest.mark.network, pytest.mark.training]

#: A network that trains on 20 samples in a fraction of a second.
TINY = PoseNetConfig(conv_layers=3, filters=4, dense_units=8, batch_size=8, learning_rate=3e-3,
                     max_epochs=2, patience=8, lr_patience=3, seed=0)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("search") / "surface"
    write_dataset(root, n=30, seed=5)
    return root


@pytest.fixture(scope="module")
def sets(data_dir):
    return split(load_dataset(data_dir), 20, 10, seed=0)


def _trials(url, name="s"):
    return optuna.load_study(study_name=name, storage=url).get_trials(deepcopy=False)


def _params_key(params):
    return tuple(sorted(params.items()))


@pytest.mark.slow
def test_two_workers_find_the_best_of_one_worker(postgres, sets, tmp_path):  # noqa: F811
    from pbts_drake.posenet.search import SEARCH_SPACE, draw_params, search

    train_set, val_set = sets
    runs = {}
    for workers in (1, 2):
        url = postgres.new_database(f"same_best_{workers}")
        runs[workers] = search(train_set, val_set, TINY, 4, storage=url, study_name="s",
                               out_dir=tmp_path / f"w{workers}", seed=3, sampler="random", pruner="none",
                               workers=workers, heartbeat_s=1)
        # A worker that asks for a trial once the waiting ones are taken records one failed with
        # budget_spent (search.py): under load that can happen, and is no lost or extra trial.
        trials = [t for t in _trials(url) if not t.user_attrs.get("budget_spent")]
        assert [t.state for t in trials] == [TrialState.COMPLETE] * 4
        runs[workers]["evaluated"] = sorted(_params_key(t.params) for t in trials)
        pids = {t.user_attrs["pid"] for t in trials}
        assert pids == {os.getpid()} if workers == 1 else (len(pids) <= 2 and os.getpid() not in pids)
    drawn = sorted(_params_key(p) for p in draw_params(SEARCH_SPACE, 4, 3))
    assert runs[1]["evaluated"] == runs[2]["evaluated"] == drawn  # the same four trials, each once
    assert runs[1]["best_params"] == runs[2]["best_params"]
    assert runs[1]["best_trial"] == runs[2]["best_trial"]
    assert runs[1]["best_value"] == pytest.approx(runs[2]["best_value"], rel=1e-4)


@pytest.mark.slow
def test_a_killed_worker_loses_no_trial(postgres, sets, tmp_path):  # noqa: F811
    from pbts_drake.posenet.search import SEARCH_SPACE, draw_params, open_storage, search

    train_set, val_set = sets
    url = postgres.new_database("killed")
    polled = open_storage(url)  # (Optuna's tables made here, not by two processes at once)
    config = TINY.replace(max_epochs=4, patience=10)  # trials long enough to be killed in
    done = {}
    thread = threading.Thread(target=lambda: done.update(search(
        train_set, val_set, config, 4, storage=url, study_name="s", out_dir=tmp_path / "out", seed=1,
        sampler="random", pruner="none", workers=2, heartbeat_s=1)))
    thread.start()
    killed = None
    deadline = time.monotonic() + 60
    while killed is None and time.monotonic() < deadline and thread.is_alive():
        try:
            running = [t for t in _trials(polled) if t.state == TrialState.RUNNING and "pid" in t.user_attrs]
        except KeyError:  # the study is not created yet
            running = []
        if running:
            killed = running[0]
            os.kill(killed.user_attrs["pid"], signal.SIGKILL)
        time.sleep(0.05)
    thread.join(timeout=120)
    assert killed is not None and not thread.is_alive()
    trials = _trials(url)
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    failed = [t for t in trials if t.state == TrialState.FAIL]
    assert len(complete) == 4 and done["n_complete"] == 4
    assert len({_params_key(t.params) for t in complete}) == 4  # none ran twice to the end
    assert [t.number for t in failed] == [killed.number]  # the killed trial is failed, as stale
    (retry,) = [t for t in complete if t.system_attrs.get("failed_trial") == killed.number]
    # ... and run again with its parameters (those it had suggested when killed, and the rest queued)
    assert retry.user_attrs["slot"] == failed[0].user_attrs["slot"]
    assert retry.params == draw_params(SEARCH_SPACE, 4, 1)[retry.user_attrs["slot"]]
    assert failed[0].params.items() <= retry.params.items()
    assert sorted(t.user_attrs["slot"] for t in complete) == list(range(4))  # every slot of the budget, once


def test_pruning_prunes(postgres, sets, tmp_path):  # noqa: F811
    from pbts_drake.posenet.search import search

    train_set, val_set = sets
    url = postgres.new_database("pruning")
    pruner = optuna.pruners.MedianPruner(n_startup_trials=1, n_warmup_steps=0)
    result = search(train_set, val_set, TINY.replace(max_epochs=3), 5, storage=url, study_name="s",
                    out_dir=tmp_path / "out", seed=0, pruner=pruner, heartbeat_s=1)
    trials = _trials(url)
    pruned = [t for t in trials if t.state == TrialState.PRUNED]
    assert pruned and result["n_pruned"] == len(pruned)
    assert all(len(t.intermediate_values) < 3 for t in pruned)  # stopped before the last epoch
    assert result["n_complete"] + len(pruned) == 5


def test_cli_workers_and_export_best(postgres, data_dir, tmp_path, capsys):  # noqa: F811
    from pbts_drake.apps.cli import main
    from pbts_drake.posenet.model_folder import load_model
    from pbts_drake.posenet.predictor import PosePredictor

    url = postgres.new_database("cli")
    argv = ["search", "--data", str(data_dir), "--n-train", "20", "--n-val", "10", "--epochs", "1", "--quiet",
            "--set", "conv_layers=3", "--set", "filters=4", "--set", "dense_units=8", "--storage", url,
            "--study", "c", "--out", str(tmp_path / "trials"), "--heartbeat", "1"]
    status = main([*argv, "--trials", "3", "--workers", "1", "--sampler", "random", "--pruner", "hyperband",
                   "--export-best", str(tmp_path / "best")])
    out = capsys.readouterr().out
    assert status == 0, out
    assert "3 complete trials" in out and "copied" in out
    best = load_model(tmp_path / "best")
    assert best.meta["search"]["how"] == "copied" and best.meta["search"]["study"] == "c"
    assert PosePredictor(tmp_path / "best").predict_one(np.zeros((128, 128), np.uint8)).shape == (6,)
    trial = best.meta["search"]["trial"]
    saved = json.loads((tmp_path / "trials/best_params.json").read_text())
    assert saved["best_trial"] == trial and saved["best_params"] == best.meta["search"]["params"]

    # Without the trial's folder (it ran on another machine): trained again with its parameters.
    for f in (tmp_path / f"trials/trial_{trial:04d}").iterdir():
        f.unlink()
    assert main([*argv, "--trials", "0", "--export-best", str(tmp_path / "best")]) == 2  # kept unless --overwrite
    assert "give --overwrite" in capsys.readouterr().err
    assert main([*argv, "--trials", "0", "--export-best", str(tmp_path / "again")]) == 0
    assert "retrained" in capsys.readouterr().out
    again = load_model(tmp_path / "again")
    assert again.meta["search"]["how"] == "retrained" and again.meta["config"] == best.meta["config"]
    assert again.meta["best_val_loss"] == pytest.approx(best.meta["best_val_loss"], rel=1e-3)


# --- training where the hardware is (no GPU here: the choices, not the speed) -------------------------------


def test_mixed_precision_is_float16_on_cuda_only():
    from pbts_drake.posenet.train import mixed_precision_dtype

    cuda, cpu = torch.device("cuda"), torch.device("cpu")
    assert mixed_precision_dtype(TINY, cuda) == torch.float16
    assert mixed_precision_dtype(TINY, cuda, mixed_precision=False) is None
    assert mixed_precision_dtype(TINY.replace(precision="bfloat16"), cuda) is None  # the config's own autocast
    assert mixed_precision_dtype(TINY, cpu) is None
    with pytest.raises(ValueError, match="mixed precision .* is for CUDA"):
        mixed_precision_dtype(TINY, cpu, mixed_precision=True)


def test_data_live_on_the_gpu_where_they_fit():
    from pbts_drake.posenet.train import data_on_device

    assert not data_on_device(10, torch.device("cpu"))
    assert data_on_device(100, torch.device("cuda"), free_bytes=1000)
    assert not data_on_device(600, torch.device("cuda"), free_bytes=1000)  # pinned host memory instead


def test_train_refuses_mixed_precision_on_the_cpu(sets, tmp_path):
    from pbts_drake.posenet.train import train

    with pytest.raises(ValueError, match="is for CUDA"):
        train(*sets, TINY, tmp_path / "m", progress=False, mixed_precision=True)
    assert not (tmp_path / "m").exists()


def test_the_mixed_precision_steps_run(sets, tmp_path):
    """The float16 autocast and GradScaler steps, run on the CPU (where the scaler passes the loss
    through): the loop a GPU runs, without the GPU."""
    import math
    import warnings

    from pbts_drake.posenet import train as training
    from pbts_drake.posenet.model_folder import load_model

    out = training.PrepareRunFolder(tmp_path / "m", training.MODEL_OUTPUTS)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*GradScaler is enabled, but CUDA is not available")
        metrics = training._train(*sets, TINY.replace(l2=1e-4), out, torch.device("cpu"), False, None,
                                  amp_dtype=torch.float16)
    assert metrics["epochs_run"] == 2 and math.isfinite(metrics["best_val_loss"])
    assert load_model(out).meta["mixed_precision"] == "float16"


@pytest.mark.parametrize("cuda, argv, expected", [
    (False, ["--config", "paper"], ("auto", 16, 1e-4)),
    (True, ["--config", "paper"], ("auto", 64, 2e-4)),  # sized for a GPU
    (True, ["--config", "paper", "--batch-size", "16"], ("auto", 16, 1e-4)),
    (True, ["--config", "paper", "--learning-rate", "1e-3"], ("auto", 64, 1e-3)),
    (True, ["--config", "paper", "--device", "cpu"], ("cpu", 16, 1e-4)),
    (True, [], ("cpu", 32, 1e-3)),  # the CPU preset stays on the CPU
])
def test_the_paper_preset_trains_where_the_hardware_is(cuda, argv, expected, data_dir, tmp_path, monkeypatch):
    import argparse

    from pbts_drake.apps import learning_cli as cli

    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    parser = argparse.ArgumentParser()
    cli.add_train_arguments(parser)
    args = parser.parse_args(["--data", str(data_dir), "--out", str(tmp_path / "m"), *argv])
    config = cli._config_from_args(args, "surface")
    assert (config.device, config.batch_size) == expected[:2]
    assert config.learning_rate == pytest.approx(expected[2])
    assert preset("cpu", "surface").device == "cpu"


def test_a_database_that_is_not_there_is_named(postgres, data_dir, tmp_path, capsys):  # noqa: F811
    from pbts_drake.apps.cli import main

    url = postgres.url("no_such_db")
    status = main(["search", "--data", str(data_dir), "--n-train", "20", "--n-val", "10", "--quiet",
                   "--storage", url, "--trials", "1", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert status == 2 and len(err.strip().splitlines()) == 1, err
    assert err.startswith("pbts search: Optuna storage postgresql+psycopg2://pbts@/no_such_db") and "does not exist" in err
    assert not (tmp_path / "out").exists()
