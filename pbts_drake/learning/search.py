"""Bayesian hyperparameter search for PoseNet, as in the paper (TPE on the validation loss).

The paper fixed the architecture and optimised activation, dropout, L1 and L2 by Bayesian
optimisation (100 iterations) on the validation loss; here Optuna's TPE sampler does the same over
:data:`SEARCH_SPACE` (which adds Adam's learning rate). Every other field of the config is held
fixed. The study lives in an Optuna storage (default ``sqlite:///runs/search/<study>.db``) and is
opened with ``load_if_exists=True``: a search can be resumed, and several processes can add
trials to one study at the same time. Of the folders a storage may need, only the default's,
``runs/search``, is created: a SQLite file elsewhere must be in a folder that exists.

Each completed trial's model folder is kept under ``out_dir/trial_NNNN``; the best parameters go
to ``out_dir/best_params.json``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Optional

from pbts_drake.learning.dataset import TactileDataset
from pbts_drake.learning.model import PoseNetConfig
from pbts_drake.learning.train import train

logger = logging.getLogger(__name__)

#: name -> (kind, arguments) of the searched hyperparameters.
SEARCH_SPACE: dict[str, tuple[str, Any]] = {
    "activation": ("categorical", ("relu", "elu")),
    "dropout": ("float", (0.0, 0.5, False)),
    "l1": ("float", (1e-7, 1e-2, True)),
    "l2": ("float", (1e-6, 1e-1, True)),
    "learning_rate": ("float", (1e-4, 3e-3, True)),
}

BEST_PARAMS_FILE = "best_params.json"


#: The folder of the default storage and trial models (the one folder a search creates for its storage).
DEFAULT_FOLDER = Path("runs/search")


def default_storage(study_name: str) -> str:
    return f"sqlite:///{DEFAULT_FOLDER / study_name}.db"


def _check_file_name(study_name: str) -> None:
    """A study name that names the default files must be a plain file name (no folders)."""
    if not study_name or study_name in (".", "..") or Path(study_name).name != study_name:
        raise ValueError(f"study name {study_name!r} must be a plain name: it names {DEFAULT_FOLDER}/<study>.db "
                         f"and {DEFAULT_FOLDER}/<study> (or give the storage and the output folder)")


def _database_url(storage: str):
    """``storage`` parsed as a SQLAlchemy database URL; ValueError if it is not one."""
    import sqlalchemy

    try:
        return sqlalchemy.engine.make_url(storage)
    except sqlalchemy.exc.ArgumentError:
        raise ValueError(f"Optuna storage {storage!r} is not a database URL "
                         "(e.g. sqlite:///runs/search/study.db or postgresql://host/db)") from None


def shown_storage(storage: str) -> str:
    """``storage`` as it may be printed: a URL's password hidden."""
    return _database_url(storage).render_as_string(hide_password=True)


def open_storage(storage: str):
    """The Optuna storage at the database URL ``storage``; ValueError naming the URL and the problem.

    A SQLite file must be in a folder that exists (the folder is not created here)."""
    import optuna
    import sqlalchemy

    url = _database_url(storage)
    shown = url.render_as_string(hide_password=True)
    if url.get_backend_name() == "sqlite" and url.database not in (None, "", ":memory:"):
        folder = Path(url.database).parent
        if not folder.is_dir():
            raise ValueError(f"Optuna storage {shown}: the folder {folder} does not exist (create it first)")
    try:
        return optuna.storages.RDBStorage(storage)
    except sqlalchemy.exc.NoSuchModuleError:
        raise ValueError(f"Optuna storage {shown}: unknown database kind {url.drivername!r}") from None
    except ImportError as e:  # optuna's, for a database whose driver module is missing
        raise ValueError(f"Optuna storage {shown}: the driver of {url.drivername!r} is not installed "
                         f"({e.__cause__ or e})") from e
    except (sqlalchemy.exc.SQLAlchemyError, RuntimeError, ValueError) as e:  # unreachable, not a database, ...
        raise ValueError(f"Optuna storage {shown}: cannot open it: {str(e).splitlines()[0]}") from e


def suggest(trial, space: dict[str, tuple[str, Any]] = SEARCH_SPACE) -> dict[str, Any]:
    """The trial's suggestion for each hyperparameter of ``space``."""
    params = {}
    for name, (kind, args) in space.items():
        if kind == "categorical":
            params[name] = trial.suggest_categorical(name, list(args))
        elif kind == "float":
            low, high, log = args
            params[name] = trial.suggest_float(name, low, high, log=log)
        elif kind == "int":
            low, high = args
            params[name] = trial.suggest_int(name, low, high)
        else:
            raise ValueError(f"search space: unknown kind {kind!r} for {name!r}")
    return params


def search(train_set: TactileDataset, val_set: TactileDataset, base_config: PoseNetConfig, n_trials: int,
           storage: Optional[str] = None, study_name: str = "posenet", out_dir: str | Path | None = None,
           seed: int = 0, space: dict[str, tuple[str, Any]] = SEARCH_SPACE, prune: bool = True,
           progress: bool = False) -> dict:
    """Runs ``n_trials`` more TPE trials on the study and returns (and writes) the best so far.

    Returns ``{"study", "storage", "best_params", "best_value", "best_trial", "best_config",
    "n_complete", "n_trials_total"}``; the same goes to ``out_dir/best_params.json``
    (``out_dir`` defaults to ``runs/search/<study>``).
    """
    import optuna

    if n_trials < 0:
        raise ValueError(f"search: n_trials must be >= 0, got {n_trials}")
    unknown = sorted(set(space) - set(base_config.to_dict()))
    if unknown:
        raise ValueError(f"search: {unknown} are not PoseNetConfig fields")
    if storage is None or out_dir is None:
        _check_file_name(study_name)
    if storage is None:
        DEFAULT_FOLDER.mkdir(parents=True, exist_ok=True)
        storage = default_storage(study_name)
    rdb = open_storage(storage)
    out_dir = Path(out_dir) if out_dir is not None else DEFAULT_FOLDER / study_name
    out_dir.mkdir(parents=True, exist_ok=True)

    # Resuming with the same sampler seed would replay the first random suggestions: offset it.
    probe = optuna.create_study(study_name=study_name, storage=rdb, load_if_exists=True, direction="minimize")
    sampler = optuna.samplers.TPESampler(seed=seed + len(probe.trials))
    pruner = (optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=5) if prune
              else optuna.pruners.NopPruner())
    study = optuna.create_study(study_name=study_name, storage=rdb, load_if_exists=True,
                                direction="minimize", sampler=sampler, pruner=pruner)
    study.set_user_attr("feature", train_set.feature)
    study.set_user_attr("base_config", base_config.to_dict())

    def objective(trial) -> float:
        params = suggest(trial, space)
        config = base_config.replace(**params)

        def report(epoch: int, train_loss: float, val_loss: float) -> None:
            trial.report(val_loss, epoch)
            if trial.should_prune():
                raise optuna.TrialPruned(f"pruned at epoch {epoch} (val loss {val_loss:.3g})")

        metrics = train(train_set, val_set, config, out_dir / f"trial_{trial.number:04d}", progress=progress,
                        epoch_callback=report)
        trial.set_user_attr("epochs_run", metrics["epochs_run"])
        trial.set_user_attr("train_wall_time_s", metrics["train_wall_time_s"])
        trial.set_user_attr("val_mae", metrics["val_mae"])
        return metrics["best_val_loss"]

    if n_trials:
        study.optimize(objective, n_trials=n_trials, gc_after_trial=True)
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not complete:
        raise ValueError(f"search: study {study_name!r} in {shown_storage(storage)} has no completed trial")
    best = study.best_trial
    result = {
        "study": study_name,
        "storage": shown_storage(storage),
        "feature": train_set.feature,
        "best_params": dict(best.params),
        "best_value": best.value,
        "best_trial": best.number,
        "best_user_attrs": dict(best.user_attrs),
        "best_config": base_config.replace(**best.params).to_dict(),
        "n_complete": len(complete),
        "n_trials_total": len(study.trials),
    }
    (out_dir / BEST_PARAMS_FILE).write_text(json.dumps(result, indent=2) + "\n")
    return result
