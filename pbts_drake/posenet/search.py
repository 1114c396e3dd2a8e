"""Bayesian hyperparameter search for PoseNet, as in the paper (TPE on the validation loss).

The paper fixed the architecture and optimised activation, dropout, L1 and L2 by Bayesian
optimisation (100 iterations) on the validation loss; here Optuna's TPE sampler does the same over
:data:`SEARCH_SPACE` (which adds Adam's learning rate). Every other field of the config is held
fixed. The study lives in an Optuna storage (default ``sqlite:///runs/search/<study>.db``, or any
database URL Optuna takes, e.g. ``postgresql://user@host/db``) and is opened with
``load_if_exists=True``: a search can be resumed, and processes on one or many machines can work
on one study at the same time. Of the folders a storage may need, only the default's,
``runs/search``, is created: a SQLite file elsewhere must be in a folder that exists.

Distribution is Optuna's own. A search adds its ``n_trials`` to the study as waiting trials
(:meth:`optuna.Study.enqueue_trial`, marked with a ``slot`` user attribute); each worker (this
process, ``workers`` spawned processes, or the same command on other machines) loads the study and
runs waiting trials one at a time until none is left: Optuna's storage hands each waiting trial to
exactly one worker. The trials run under Optuna's heartbeat; a trial whose worker died (no
heartbeat for a grace period) is failed by :func:`optuna.storages.fail_stale_trials` and queued
again with its parameters (:class:`optuna.storages.RetryHeartbeatStaleTrialCallback`), so that a
killed worker loses no trial and none runs twice. A trial a worker starts when another has just
taken the last waiting one is not in the budget: it fails at once, before training, with the user
attribute ``budget_spent``.

Samplers: ``"tpe"`` (seeded TPE; with several workers its suggestions interleave with the timing
of the trials, so only a one-worker search is reproducible) and ``"random"`` (the ``n_trials``
parameter sets drawn up front from a seeded random sampler and queued with their parameters: any
number of workers evaluates the same set and, training being seeded, finds the same best).
Pruners (``"median"``, ``"hyperband"``, ``"none"``) stop trials on the validation curve
(``trial.report`` after each epoch).

Each completed trial's model folder is kept under ``out_dir/trial_NNNN`` (its path, host and the
weights' SHA-256 are trial user attributes); the best parameters go to ``out_dir/best_params.json``.
:func:`export_best` turns the best trial into a model folder.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import multiprocessing
import os
import socket
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

from pbts_drake.core.machine import MachineName
from pbts_drake.core.outputs import CheckResultFile, WriteResultFile

if TYPE_CHECKING:  # torch is imported where a trial trains, so that the command line starts fast
    from pbts_drake.posenet.dataset import TactileDataset
    from pbts_drake.posenet.model import PoseNetConfig

logger = logging.getLogger(__name__)

#: name -> (kind, arguments) of the searched hyperparameters.
SEARCH_SPACE: dict[str, tuple[str, Any]] = {
    "activation": ("categorical", ("relu", "elu")),
    "dropout": ("float", (0.0, 0.5, False)),
    "l1": ("float", (1e-7, 1e-2, True)),
    "l2": ("float", (1e-6, 1e-1, True)),
    "learning_rate": ("float", (1e-4, 3e-3, True)),
}

#: The network's shape, for a search of fast networks (:func:`config_of` turns the parameters into
#: config fields): conv layers; ``width``, the first layer's kernels, and ``growth``, each next
#: layer's over its predecessor's (at most :data:`MAX_WIDTH`); the first layer's kernel size (the
#: others are 3x3); how a layer halves the image; separable convolutions; the input resolution;
#: the dense units.
ARCHITECTURE_SPACE: dict[str, tuple[str, Any]] = {
    "conv_layers": ("int", (3, 5)),
    "width": ("categorical", (8, 16, 32)),
    "growth": ("categorical", (1, 2)),
    "first_kernel_size": ("categorical", (3, 5)),
    "downsample": ("categorical", ("pool", "stride")),
    "separable": ("categorical", (False, True)),
    "input_size": ("categorical", (64, 128)),
    "dense_units": ("categorical", (32, 64, 128, 256)),
}
#: The search spaces by name: the paper's (regularisation), the network's shape, or both.
SPACES: dict[str, dict[str, tuple[str, Any]]] = {
    "regularisation": SEARCH_SPACE, "architecture": ARCHITECTURE_SPACE, "both": {**SEARCH_SPACE, **ARCHITECTURE_SPACE}}
#: Parameters that are not config fields but make them (:func:`config_of`).
DERIVED_PARAMS = ("width", "growth", "first_kernel_size")
#: The most kernels ``growth`` gives a layer.
MAX_WIDTH = 64
#: What a search can minimise: ``loss``, the validation loss (the paper's objective); ``mae``, the
#: worst predicted component's validation MAE over the paper's test MAE (at most 1: as accurate as
#: the paper everywhere); ``latency``, ms per estimate at batch 1 as the servo loop makes it (the
#: model's test-time mirroring), on the machine running the trial, in its process, after warm-up.
OBJECTIVES = ("loss", "mae", "latency")

BEST_PARAMS_FILE = "best_params.json"
#: The files of a multi-objective search's Pareto front, in its folder.
PARETO_FILES = ("pareto.md", "pareto.png", "pareto.json")

#: The samplers and pruners a search takes by name.
SAMPLERS = ("tpe", "nsga2", "random")
PRUNERS = ("median", "hyperband", "none")
#: Seconds between a running trial's heartbeats; a trial is stale after GRACE_BEATS of them missed.
DEFAULT_HEARTBEAT_S = 30
GRACE_BEATS = 3
#: How often a trial whose worker died is queued again.
MAX_RETRY = 2
#: The user attribute that marks a trial of a search's budget.
SLOT_ATTR = "slot"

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


def open_storage(storage: str, heartbeat_s: Optional[int] = None):
    """The Optuna storage at the database URL ``storage``; ValueError naming the URL and the problem.

    ``heartbeat_s``: running trials record a heartbeat this often, and one silent for
    :data:`GRACE_BEATS` heartbeats is failed and queued again (see the module docstring).
    A SQLite file must be in a folder that exists (the folder is not created here)."""
    import optuna
    import sqlalchemy

    url = _database_url(storage)
    shown = url.render_as_string(hide_password=True)
    if url.get_backend_name() == "sqlite" and url.database not in (None, "", ":memory:"):
        folder = Path(url.database).parent
        if not folder.is_dir():
            raise ValueError(f"Optuna storage {shown}: the folder {folder} does not exist (create it first)")
    heartbeat: dict[str, Any] = {}
    if heartbeat_s is not None:
        if not (isinstance(heartbeat_s, int) and heartbeat_s >= 1):
            raise ValueError(f"search: the heartbeat must be a whole number of seconds >= 1, got {heartbeat_s!r}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            retry = optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=MAX_RETRY)
        heartbeat = dict(heartbeat_interval=heartbeat_s, grace_period=GRACE_BEATS * heartbeat_s,
                         heartbeat_stale_trial_callback=retry)
    try:
        for attempt in range(3):
            try:
                with warnings.catch_warnings():  # (Optuna calls its heartbeat experimental)
                    warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                    return optuna.storages.RDBStorage(storage, **heartbeat)
            except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.ProgrammingError):
                if attempt == 2:  # (else: another process was creating Optuna's tables in the new database)
                    raise
                time.sleep(0.5 + attempt)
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


def make_pruner(pruner: Any, max_epochs: int):
    """An Optuna pruner: ``"median"`` (after 5 trials, past epoch 5, or a fifth of the epochs if
    fewer), ``"hyperband"`` (from 1 epoch to ``max_epochs``), ``"none"``, or a pruner object as it is."""
    import optuna

    if not isinstance(pruner, str):
        return pruner
    if pruner == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=min(5, max_epochs // 5))
    if pruner == "hyperband":
        return optuna.pruners.HyperbandPruner(min_resource=1, max_resource=max_epochs, reduction_factor=3)
    if pruner == "none":
        return optuna.pruners.NopPruner()
    raise ValueError(f"search: unknown pruner {pruner!r}; choose from {list(PRUNERS)}")


def draw_params(space: dict[str, tuple[str, Any]], n: int, seed: int) -> list[dict[str, Any]]:
    """``n`` parameter sets drawn by Optuna's RandomSampler seeded with ``seed`` (the same every time)."""
    import optuna

    scratch = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=seed))
    drawn = []
    for _ in range(n):
        trial = scratch.ask()
        drawn.append(suggest(trial, space))
        scratch.tell(trial, 0.0)
    return drawn


def config_of(base_config: PoseNetConfig, params: dict[str, Any]) -> PoseNetConfig:
    """``base_config`` with a trial's parameters: config fields as they are, and the
    :data:`DERIVED_PARAMS` turned into ``filters`` and ``kernel_size`` per layer. A depth other than
    the base's takes the base's first width and kernel size where the trial names none."""
    fields = {k: v for k, v in params.items() if k not in DERIVED_PARAMS}
    layers = fields.get("conv_layers", base_config.conv_layers)
    if {"width", "growth"} & set(params) or layers != base_config.conv_layers:
        width = params.get("width", base_config.layer_filters[0])
        growth = params.get("growth", 1)
        fields["filters"] = tuple(min(max(MAX_WIDTH, width), width * growth ** k) for k in range(layers))
    if "first_kernel_size" in params or layers != base_config.conv_layers:
        first = params.get("first_kernel_size", base_config.layer_kernel_sizes[0])
        fields["kernel_size"] = (first,) + (3,) * (layers - 1)
    return base_config.replace(**fields)


def latency_ms(model_dir: Path, repeats: int = 50) -> float:
    """Median ms of one estimate (batch 1, the model's test-time mirroring, as the servo loop
    makes it) of a binary tactile image inside the training data's mask, after a warm-up."""
    from pbts_drake.posenet.benchmark import median_time
    from pbts_drake.posenet.predictor import PosePredictor

    predictor = PosePredictor(model_dir)
    image = predictor.probe_image()
    return 1e3 * median_time(lambda: predictor.predict(image), repeats, warmup=10)


def worst_mae_ratio(feature: str, val_mae: dict[str, float]) -> float:
    """The largest of the components' validation MAE over the paper's test MAE (the ``mae`` objective)."""
    from pbts_drake.posenet.evaluate import PAPER_MAE

    paper = PAPER_MAE.get(feature)
    if not paper:
        raise ValueError(f"search: the paper gives no MAE for the {feature!r} feature (the mae objective)")
    return max((val_mae[key] / target for key, target in paper.items() if key in val_mae), default=float("nan"))


def check_objectives(objectives: Any) -> tuple[str, ...]:
    """``objectives`` as a tuple of :data:`OBJECTIVES` names, or ValueError naming what is wrong."""
    names = tuple(objectives.split(",")) if isinstance(objectives, str) else tuple(objectives)
    names = tuple(n.strip() for n in names)
    unknown = [n for n in names if n not in OBJECTIVES]
    if not names or unknown or len(set(names)) != len(names):
        raise ValueError(f"search: objectives must be distinct names of {list(OBJECTIVES)}, got {list(names)}")
    return names


class BudgetSpent(Exception):
    """A worker started a trial after the search's waiting trials were all taken."""


@dataclasses.dataclass(frozen=True)
class _Job:
    """What each worker needs: picklable, for spawned processes."""

    train_set: TactileDataset
    val_set: TactileDataset
    base_config: PoseNetConfig
    storage: str
    study_name: str
    out_dir: Path
    seed: int
    space: dict
    sampler: str
    pruner: Any
    heartbeat_s: int
    progress: bool
    torch_threads: Optional[int] = None
    log_level: int = logging.WARNING
    mixed_precision: Optional[bool] = None
    objectives: tuple[str, ...] = ("loss",)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _objective(job: _Job):
    import optuna

    from pbts_drake.posenet.model_folder import MODEL_FILE

    def objective(trial) -> float:
        if SLOT_ATTR not in trial.user_attrs:
            trial.set_user_attr("budget_spent", True)
            raise BudgetSpent(f"trial {trial.number}: the search's waiting trials were all taken")
        trial.set_user_attr("host", socket.gethostname())
        trial.set_user_attr("pid", os.getpid())
        params = suggest(trial, job.space)
        config = config_of(job.base_config, params)
        folder = (job.out_dir / f"trial_{trial.number:04d}").resolve()
        trial.set_user_attr("model_dir", str(folder))
        trial.set_user_attr("config", config.to_dict())  # (machines may search one study with different bases)

        def report(epoch: int, train_loss: float, val_loss: float) -> None:
            trial.report(val_loss, epoch)
            if epoch < config.max_epochs and trial.should_prune():  # (a trial that has run its epochs is kept)
                raise optuna.TrialPruned(f"pruned at epoch {epoch} (val loss {val_loss:.3g})")

        from pbts_drake.posenet.train import train

        single = len(job.objectives) == 1  # (Optuna prunes single-objective studies only)
        metrics = train(job.train_set, job.val_set, config, folder, progress=job.progress,
                        epoch_callback=report if single else None, mixed_precision=job.mixed_precision)
        trial.set_user_attr("epochs_run", metrics["epochs_run"])
        trial.set_user_attr("train_wall_time_s", metrics["train_wall_time_s"])
        trial.set_user_attr("val_mae", metrics["val_mae"])
        trial.set_user_attr("model_sha256", _sha256(folder / MODEL_FILE))
        trial.set_user_attr("cpu", MachineName())
        values = []
        for name in job.objectives:
            if name == "loss":
                values.append(metrics["best_val_loss"])
            elif name == "mae":
                values.append(worst_mae_ratio(job.train_set.feature, metrics["val_mae"]))
            else:
                values.append(latency_ms(folder))
            trial.set_user_attr(name, values[-1])
        return values[0] if single else tuple(values)

    return objective


def _work(job: _Job, index: int) -> None:
    """One worker: runs the study's waiting trials until none is left (see the module docstring)."""
    import optuna
    from optuna.trial import TrialState

    rdb = open_storage(job.storage, job.heartbeat_s)
    if job.sampler == "tpe":  # each worker its own stream, so that their first random trials differ
        sampler = optuna.samplers.TPESampler(seed=job.seed + 7919 * index, constant_liar=True)
    elif job.sampler == "nsga2":
        sampler = optuna.samplers.NSGAIISampler(seed=job.seed + 7919 * index)
    else:  # the queued trials carry their parameters
        sampler = optuna.samplers.RandomSampler(seed=job.seed + 7919 * index)
    study = optuna.load_study(study_name=job.study_name, storage=rdb, sampler=sampler,
                              pruner=make_pruner(job.pruner, job.base_config.max_epochs))
    objective = _objective(job)
    grace = GRACE_BEATS * job.heartbeat_s
    idle_until = None
    while True:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            optuna.storages.fail_stale_trials(study)  # a dead worker's trial: failed and queued again
        open_trials = study.get_trials(deepcopy=False, states=(TrialState.WAITING, TrialState.RUNNING))
        if any(t.state == TrialState.WAITING for t in open_trials):
            study.optimize(objective, n_trials=1, gc_after_trial=True, catch=(BudgetSpent,))
            idle_until = None
            continue
        if not open_trials:
            return
        # Trials still run elsewhere: stay long enough for one whose worker died to go stale and be queued again.
        if idle_until is None:
            idle_until = time.monotonic() + grace + 2 * job.heartbeat_s
            logger.info("worker %d: nothing waits; staying %d s while %d trials run elsewhere", index,
                        grace + 2 * job.heartbeat_s, len(open_trials))
        elif time.monotonic() > idle_until:
            logger.info("worker %d: leaving %d running trials to their workers", index, len(open_trials))
            return
        time.sleep(job.heartbeat_s)


def _worker_main(job: _Job, index: int) -> None:
    """A spawned worker process: its logging and share of the CPU threads, then :func:`_work`."""
    import optuna
    import torch

    logging.basicConfig(level=job.log_level, format=f"%(levelname)s worker {index} %(name)s: %(message)s")
    optuna.logging.set_verbosity(job.log_level)
    if job.torch_threads:
        torch.set_num_threads(job.torch_threads)
    _work(job, index)


def _run_workers(job: _Job, workers: int) -> None:
    """``workers`` spawned processes, each a full worker; returns when all have ended."""
    context = multiprocessing.get_context("spawn")
    processes = [context.Process(target=_worker_main, args=(job, i), name=f"pbts-search-{i}", daemon=False)
                 for i in range(workers)]
    for p in processes:
        p.start()
    try:
        for p in processes:
            p.join()
    except KeyboardInterrupt:  # the workers had the signal too: each fails its trial and stops
        for p in processes:
            p.join(timeout=30)
            if p.is_alive():
                p.terminate()
        raise
    for i, p in enumerate(processes):
        if p.exitcode:
            how = f"was killed by signal {-p.exitcode}" if p.exitcode < 0 else f"exited with status {p.exitcode}"
            logger.warning("search worker %d %s (a trial it left running is queued again by the others)", i, how)


def search(train_set: TactileDataset, val_set: TactileDataset, base_config: PoseNetConfig, n_trials: int,
           storage: Optional[str] = None, study_name: str = "posenet", out_dir: str | Path | None = None,
           seed: int = 0, space: dict[str, tuple[str, Any]] = SEARCH_SPACE, prune: bool = True,
           progress: bool = False, *, workers: int = 1, sampler: str = "tpe", pruner: Any = None,
           heartbeat_s: int = DEFAULT_HEARTBEAT_S, mixed_precision: Optional[bool] = None,
           objectives: Any = ("loss",)) -> dict:
    """Adds ``n_trials`` trials to the study, runs them with ``workers`` workers, returns (and writes) the best so far.

    ``objectives``: names of :data:`OBJECTIVES` to minimise (a list, or "mae,latency"); with more
    than one the study is Optuna's multi-objective study, nothing is pruned, the best is the Pareto
    front, and its table and figure are written (:func:`pareto_report`). A study keeps the
    objectives it was created with.

    ``workers`` 1 runs them in this process; more spawns that many worker processes (each with an
    equal share of torch's CPU threads). Other machines may work on the same study at the same
    time (see the module docstring). ``pruner``: a name of :data:`PRUNERS` or an Optuna pruner
    (default ``"median"``, ``"none"`` if not ``prune``). ``mixed_precision``: each trial's, see
    :func:`~pbts_drake.posenet.train.train`.

    Returns ``{"study", "storage", "best_params", "best_value", "best_trial", "best_config",
    "n_complete", "n_pruned", "n_failed", "n_trials_total"}``; the same goes to
    ``out_dir/best_params.json`` (``out_dir`` defaults to ``runs/search/<study>``).
    """
    import optuna
    import torch

    if n_trials < 0:
        raise ValueError(f"search: n_trials must be >= 0, got {n_trials}")
    if not (isinstance(workers, int) and workers >= 1):
        raise ValueError(f"search: workers must be a whole number >= 1, got {workers!r}")
    if sampler not in SAMPLERS:
        raise ValueError(f"search: unknown sampler {sampler!r}; choose from {list(SAMPLERS)}")
    objectives = check_objectives(objectives)
    pruner = pruner if pruner is not None else ("median" if prune else "none")
    make_pruner(pruner, base_config.max_epochs)  # (checks the name)
    if len(objectives) > 1:
        pruner = "none"
    if "mae" in objectives:
        worst_mae_ratio(train_set.feature, {})  # (refuses a feature the paper gives no MAE for)
    unknown = sorted(set(space) - set(base_config.to_dict()) - set(DERIVED_PARAMS))
    if unknown:
        raise ValueError(f"search: {unknown} are not PoseNetConfig fields")
    if storage is None or out_dir is None:
        _check_file_name(study_name)
    if storage is None:
        DEFAULT_FOLDER.mkdir(parents=True, exist_ok=True)
        storage = default_storage(study_name)
    rdb = open_storage(storage, heartbeat_s)
    out_dir = Path(out_dir) if out_dir is not None else DEFAULT_FOLDER / study_name
    out_dir.mkdir(parents=True, exist_ok=True)
    CheckResultFile(out_dir / BEST_PARAMS_FILE)  # a link planted there is refused before any trial
    _claim_trial_folder(out_dir, storage, study_name)

    study = optuna.create_study(study_name=study_name, storage=rdb, load_if_exists=True,
                                directions=["minimize"] * len(objectives))
    held = tuple(study.user_attrs.get("objectives", ["loss"] if study.trials else objectives))
    if held != objectives or len(study.directions) != len(objectives):
        raise ValueError(f"search: study {study_name!r} in {shown_storage(storage)} minimises {list(held)}, "
                         f"not {list(objectives)}: give this search another --study")
    study.set_user_attr("objectives", list(objectives))
    study.set_user_attr("feature", train_set.feature)
    study.set_user_attr("base_config", base_config.to_dict())
    # Resuming with the same seed would replay the first suggestions: offset it by the trials so far.
    offset = len(study.trials)
    if sampler == "random":
        for i, params in enumerate(draw_params(space, n_trials, seed + offset)):
            study.enqueue_trial(params, user_attrs={SLOT_ATTR: offset + i})
    else:
        for i in range(n_trials):
            study.enqueue_trial({}, user_attrs={SLOT_ATTR: offset + i})
    job = _Job(train_set, val_set, base_config, storage, study_name, out_dir, seed + offset, dict(space),
               sampler, pruner, heartbeat_s, progress and workers == 1,
               torch_threads=max(1, torch.get_num_threads() // workers) if workers > 1 else None,
               log_level=logging.getLogger().getEffectiveLevel(), mixed_precision=mixed_precision,
               objectives=objectives)
    if workers == 1:
        _work(job, 0)
    else:
        _run_workers(job, workers)
    if len(objectives) > 1:
        return pareto_report(storage, study_name, out_dir)
    return _summary(study_name, storage, rdb, base_config, train_set.feature, out_dir)


#: The file of a search's folder that names the study whose trials it holds.
STUDY_FILE = "study.json"


def _claim_trial_folder(out_dir: Path, storage: str, study_name: str) -> None:
    """Trial folders are numbered by their study: a folder holds one study's. A folder that holds
    another study's (the same name in another storage, say) is refused before a trial runs."""
    from pbts_drake.core.outputs import WriteAtomically

    claim = {"study": study_name, "storage": _database_url(storage).render_as_string(hide_password=True)}
    path = out_dir / STUDY_FILE
    if path.exists():
        try:
            held = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"search: cannot read {path}: {e}") from None
        if held != claim:
            raise ValueError(f"search: {out_dir} holds the trials of study {held.get('study')!r} in "
                             f"{held.get('storage')}, not of {study_name!r} in {claim['storage']}: give this "
                             "search another --out (or --study)")
        return
    WriteAtomically(path, json.dumps(claim, indent=2) + "\n")


def _summary(study_name, storage, rdb, base_config, feature, out_dir) -> dict:
    import optuna
    from optuna.trial import TrialState

    study = optuna.load_study(study_name=study_name, storage=rdb)
    trials = study.get_trials(deepcopy=False)
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    if not complete:
        raise ValueError(f"search: study {study_name!r} in {shown_storage(storage)} has no completed trial")
    best = study.best_trial
    result = {
        "study": study_name,
        "storage": shown_storage(storage),
        "feature": feature,
        "best_params": dict(best.params),
        "best_value": best.value,
        "best_trial": best.number,
        "best_user_attrs": dict(best.user_attrs),
        "best_config": config_of(base_config, best.params).to_dict(),
        "n_complete": len(complete),
        "n_pruned": sum(t.state == TrialState.PRUNED for t in trials),
        "n_failed": sum(t.state == TrialState.FAIL for t in trials),
        "n_waiting": sum(t.state == TrialState.WAITING for t in trials),
        "n_trials_total": len(trials),
    }
    WriteResultFile(out_dir / BEST_PARAMS_FILE, json.dumps(result, indent=2) + "\n")
    return result


def _front(study) -> list:
    """The study's Pareto-optimal complete trials, fastest first (its best trial if it has one objective)."""
    if len(study.directions) == 1:
        return [study.best_trial]
    return sorted(study.best_trials, key=lambda t: tuple(reversed(t.values)))


def pareto_report(storage: str, study_name: str, out_dir: str | Path) -> dict:
    """Writes the Pareto front of a multi-objective study into ``out_dir`` (:data:`PARETO_FILES`): a
    table of the front's trials (their objectives, the network's shape, the validation MAE per
    component) and a figure of every complete trial's first two objectives, the front marked.
    Returns what ``pareto.json`` holds."""
    import optuna
    from matplotlib.figure import Figure
    from optuna.trial import TrialState

    rdb = open_storage(storage)
    study = optuna.load_study(study_name=study_name, storage=rdb)
    objectives = list(study.user_attrs.get("objectives", ["loss"]))
    trials = study.get_trials(deepcopy=False)
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    if not complete:
        raise ValueError(f"search: study {study_name!r} in {shown_storage(storage)} has no completed trial")
    front = _front(study)
    base = study.user_attrs.get("base_config") or {}
    from pbts_drake.posenet.model import PoseNetConfig

    def shape(trial) -> dict:
        config = PoseNetConfig.from_dict(trial.user_attrs["config"]) if "config" in trial.user_attrs else \
            config_of(PoseNetConfig.from_dict(base), trial.params)
        return {"filters": list(config.layer_filters), "kernel_sizes": list(config.layer_kernel_sizes),
                "downsample": config.downsample, "separable": config.separable,
                "input_size": config.input_size or "full", "dense_units": config.dense_units}

    rows = [{"trial": t.number, **dict(zip(objectives, t.values)), **shape(t),
             "val_mae": t.user_attrs.get("val_mae", {}), "model_dir": t.user_attrs.get("model_dir"),
             "cpu": t.user_attrs.get("cpu")} for t in front]
    machines = sorted({str(t.user_attrs.get("cpu")) for t in complete})
    result = {"study": study_name, "storage": shown_storage(storage), "feature": study.user_attrs.get("feature"),
              "objectives": objectives, "n_complete": len(complete), "n_trials_total": len(trials),
              "machines": machines, "front": rows}
    out_dir = Path(out_dir)
    WriteResultFile(out_dir / "pareto.json", json.dumps(result, indent=2) + "\n")

    units = {"loss": "validation loss", "mae": "worst MAE / paper's", "latency": "ms per estimate"}
    lines = [f"# Pareto front of study {study_name} ({result['feature']})", "",
             f"{len(complete)} complete trials of {len(trials)}, on {', '.join(machines)}; objectives "
             f"{', '.join(f'{o} ({units[o]})' for o in objectives)}, all minimised.", "",
             "| trial | " + " | ".join(objectives) + " | filters | kernels | downsample | separable | input | dense |"
             " validation MAE |", "|" + "---|" * (len(objectives) + 8)]
    for r in rows:
        mae = ", ".join(f"{k} {v:.3f}" for k, v in r["val_mae"].items())
        lines.append(f"| {r['trial']} | " + " | ".join(f"{r[o]:.4g}" for o in objectives) +
                     f" | {'-'.join(map(str, r['filters']))} | {'-'.join(map(str, r['kernel_sizes']))} | "
                     f"{r['downsample']} | {'yes' if r['separable'] else 'no'} | {r['input_size']} | "
                     f"{r['dense_units']} | {mae} |")
    WriteResultFile(out_dir / "pareto.md", "\n".join(lines) + "\n")

    fig = Figure(figsize=(6.4, 4.4), dpi=100)
    ax = fig.subplots()
    x_name, y_name = (objectives[1], objectives[0]) if len(objectives) > 1 else (objectives[0], objectives[0])
    if "latency" in objectives and "latency" != x_name:
        x_name, y_name = "latency", next(o for o in objectives if o != "latency")
    at = {o: i for i, o in enumerate(objectives)}
    ax.scatter([t.values[at[x_name]] for t in complete], [t.values[at[y_name]] for t in complete], s=14,
               color="0.6", label=f"trials ({len(complete)})")
    fx, fy = [t.values[at[x_name]] for t in front], [t.values[at[y_name]] for t in front]
    ax.plot(fx, fy, "o-", color="tab:red", label=f"Pareto front ({len(front)})", drawstyle="steps-post")
    for t, x, y in zip(front, fx, fy):
        ax.annotate(str(t.number), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
    if y_name == "mae":
        ax.axhline(1.0, color="tab:blue", linestyle="--", linewidth=1, label="the paper's accuracy")
        ax.set_yscale("log")
    ax.set_xlabel(units[x_name])
    ax.set_ylabel(units[y_name])
    ax.set_title(f"{result['feature']}: {study_name} on {machines[0] if len(machines) == 1 else 'several machines'}",
                 fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    WriteResultFile(out_dir / "pareto.png", buffer.getvalue())
    return result


def export_best(storage: str, study_name: str, out: str | Path, train_set: Optional[TactileDataset] = None,
                val_set: Optional[TactileDataset] = None, overwrite: bool = False,
                trial: Optional[int] = None) -> dict:
    """Writes the study's best trial (or its trial number ``trial``, e.g. a point of a Pareto
    front) as a model folder at ``out`` (the layout of ``pbts train``).

    The trial's own model folder is copied where it is on this machine with the weights it
    recorded (SHA-256); else, given the data, the trial is trained again with the config it
    recorded (its parameters on its search's base config; the same weights only on the same data,
    seed, machine and torch build). meta.json gains ``search`` (study, trial, value, how it was made). Returns that record
    with the folder; ValueError naming what is missing."""
    import optuna

    from pbts_drake.core.outputs import PrepareRunFolder, ReplaceFile, WriteAtomically
    from pbts_drake.posenet.model_folder import META_FILE, MODEL_FILE, load_model
    from pbts_drake.posenet.train import MODEL_OUTPUTS

    rdb = open_storage(storage)
    try:
        study = optuna.load_study(study_name=study_name, storage=rdb)
    except KeyError:
        raise ValueError(f"export: no study {study_name!r} in {shown_storage(storage)}") from None
    from optuna.trial import TrialState

    if trial is not None:
        chosen = [t for t in study.get_trials(deepcopy=False) if t.number == trial]
        if not chosen or chosen[0].state != TrialState.COMPLETE:
            raise ValueError(f"export: study {study_name!r} in {shown_storage(storage)} has no completed trial "
                             f"{trial}")
        best = chosen[0]
    elif len(study.directions) > 1:
        front = ", ".join(str(t.number) for t in _front(study))
        raise ValueError(f"export: study {study_name!r} minimises {len(study.directions)} objectives: name a trial "
                         f"of its Pareto front ({front})")
    else:
        try:
            best = study.best_trial
        except ValueError:
            raise ValueError(f"export: study {study_name!r} in {shown_storage(storage)} has no completed "
                             "trial") from None
    out = PrepareRunFolder(out, MODEL_OUTPUTS, overwrite)
    source = Path(best.user_attrs.get("model_dir", "")) if best.user_attrs.get("model_dir") else None
    sha = best.user_attrs.get("model_sha256")
    record = {"study": study_name, "storage": shown_storage(storage), "trial": best.number,
              "value": best.values[0] if len(best.values) == 1 else None,
              "values": dict(zip(study.user_attrs.get("objectives", ["loss"]), best.values)),
              "params": dict(best.params), "trial_host": best.user_attrs.get("host"),
              "trial_model_dir": str(source) if source else None}
    if source is not None and (source / MODEL_FILE).is_file() and sha == _sha256(source / MODEL_FILE):
        for name in MODEL_OUTPUTS:
            if (source / name).is_file():
                ReplaceFile(out / name, (source / name).read_bytes())
        record["how"] = "copied"
    else:
        if train_set is None or val_set is None:
            raise ValueError(f"export: trial {best.number}'s model folder {source} is not on this machine "
                             "(or not as it was trained): give the data to train it again")
        from pbts_drake.posenet.model import PoseNetConfig
        from pbts_drake.posenet.train import train

        recorded = best.user_attrs.get("config")
        base = study.user_attrs.get("base_config")
        if isinstance(recorded, dict):
            config = PoseNetConfig.from_dict(recorded)
        elif isinstance(base, dict):
            config = config_of(PoseNetConfig.from_dict(base), best.params)
        else:
            raise ValueError(f"export: study {study_name!r} records no config to train trial {best.number} with")
        train(train_set, val_set, config, out, progress=False, overwrite=True)
        record["how"] = "retrained"
    meta = json.loads((out / META_FILE).read_text())
    meta["search"] = record
    WriteAtomically(out / META_FILE, json.dumps(meta, indent=2) + "\n")
    load_model(out)  # the folder reads back as a model
    logger.info("exported trial %d of %s to %s (%s)", best.number, study_name, out, record["how"])
    return {**record, "out": str(out)}
