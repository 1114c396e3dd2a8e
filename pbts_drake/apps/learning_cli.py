"""Command-line pieces for the learning commands that need no Drake: train, evaluate, search.

The ``pbts`` command wires them in as sub-commands::

    p = sub.add_parser("train", help=...);  add_train_arguments(p);  -> run_train(args)

Each ``run_*`` returns a process exit status and prints a short summary. They also run
stand-alone: ``python -m pbts_drake.apps.learning_cli {train,evaluate-model,search} ...``.

``pbts train`` stops on Ctrl-C (or SIGTERM) after the current batch and writes the best model so
far (its meta.json says ``stop_reason`` "interrupted"), with one line on stderr and the shell's
status for the signal (130, 143); a second signal stops it at once, the same way.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import types
import typing
from pathlib import Path
from typing import Any, Optional, Sequence

logger = logging.getLogger(__name__)


def _parse_value(text: str, kind: Any) -> Any:
    """``text`` as a value of the type ``kind`` (a PoseNetConfig field's annotation); ValueError
    saying what the type takes. Ranges are the config's to check (:meth:`PoseNetConfig.validate`)."""
    origin, options = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):  # e.g. "float | None", "int | tuple[int, ...]"
        if type(None) in options and text.lower() in ("none", "null"):
            return None
        takes = []
        for option in options:
            if option is type(None):
                takes.append("none")
                continue
            try:
                return _parse_value(text, option)
            except ValueError as e:
                takes.append(str(e))
        raise ValueError(" or ".join(takes))
    if origin is tuple:  # "16,32,64" (or "[16, 32, 64]")
        try:
            return tuple(_parse_value(part.strip(), options[0]) for part in text.strip("[]()").split(","))
        except ValueError as e:
            raise ValueError(f"comma-separated values, each {e}") from None
    if origin is dict:
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = None
        if not isinstance(value, dict):
            raise ValueError('a JSON object, e.g. {"x": 2.0}')
        return value
    if kind is bool:
        if text.lower() not in ("true", "false"):
            raise ValueError("true or false")
        return text.lower() == "true"
    if kind is int:
        try:
            return int(text)
        except ValueError:
            raise ValueError("an integer") from None
    if kind is float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            raise ValueError("a finite number")
        return value
    if kind is str:
        return text
    raise TypeError(f"no reading of a {kind} from the command line")  # a new kind of PoseNetConfig field


def _parse_set(items: Sequence[str] | None) -> dict[str, Any]:
    """``["filters=24", "activation=elu"]`` -> ``{"filters": 24, "activation": "elu"}``: each
    value read as its PoseNetConfig field's type; ValueError naming the item for an unknown key
    or a value that is not of the type (a number that is not finite included)."""
    from pbts_drake.posenet.model import PoseNetConfig

    hints = typing.get_type_hints(PoseNetConfig)
    kinds = {f.name: hints[f.name] for f in dataclasses.fields(PoseNetConfig)}
    out = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        if key not in kinds:
            raise ValueError(f"--set {item!r}: unknown key {key!r}; the keys are {sorted(kinds)}")
        try:
            out[key] = _parse_value(text.strip(), kinds[key])
        except ValueError as e:
            raise ValueError(f"--set {item!r}: {key} takes {e}") from None
    return out


def _read_params(path: Path) -> dict[str, Any]:
    """Config overrides from a JSON file: a search's best_params.json (its ``best_params``) or a
    plain object of PoseNetConfig fields; ValueError naming the file. The values are the
    config's to check (:meth:`PoseNetConfig.validate`)."""
    from pbts_drake.posenet.model import PoseNetConfig

    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"--params {path}: cannot read it: {e}") from e
    params = data.get("best_params", data) if isinstance(data, dict) else data
    if not isinstance(params, dict):
        raise ValueError(f"--params {path}: expected a JSON object of PoseNetConfig fields")
    unknown = sorted(set(params) - {f.name for f in dataclasses.fields(PoseNetConfig)})
    if unknown:
        raise ValueError(f"--params {path}: {unknown} are not PoseNetConfig fields")
    return params


def _config_from_args(args: argparse.Namespace, feature: str, data=None, initial=None, n_train: int = 0):
    """The preset (or, fine-tuning, the ``initial`` model's config, see
    :func:`~pbts_drake.posenet.train.fine_tuning_config`) with the arguments' changes. On ``data``
    without the skin's state (a real sensor's) the auxiliary skin outputs are dropped, with a note;
    asked for, they are refused."""
    from pbts_drake.posenet.model import preset
    from pbts_drake.posenet.train import fine_tuning_config

    if initial is None:
        config = preset(getattr(args, "config", None) or "cpu", feature)
    elif getattr(args, "config", None):
        raise ValueError("--config: a fine-tuned network is the --init model's (give one or the other)")
    changes: dict[str, Any] = {}
    if getattr(args, "params", None):
        changes.update(_read_params(Path(args.params)))
    changes.update(_parse_set(getattr(args, "set", None)))
    if getattr(args, "epochs", None) is not None:
        changes["max_epochs"] = args.epochs
    if getattr(args, "seed", None) is not None:
        changes["seed"] = args.seed
    if getattr(args, "device", None):
        changes["device"] = args.device
    elif initial is None and (getattr(args, "config", None) or "cpu") == "paper":
        changes["device"] = "auto"  # the paper's network trains where the hardware is
    if getattr(args, "time_limit", None) is not None:
        if not (math.isfinite(args.time_limit) and args.time_limit >= 0):
            raise ValueError(f"--time-limit {args.time_limit}: expected seconds >= 0 (0: none)")
        changes["max_train_time_s"] = args.time_limit if args.time_limit > 0 else None
    if getattr(args, "learning_rate", None) is not None:
        changes["learning_rate"] = args.learning_rate
    if getattr(args, "batch_size", None) is not None:
        changes["batch_size"] = args.batch_size
    if initial is not None:
        config = fine_tuning_config(initial, n_train, changes)
    else:
        config = config.replace(**changes)  # validated; the keys are the config's (see _parse_set, _read_params)
        if (getattr(args, "config", None) or "cpu") == "paper" and "batch_size" not in changes:
            config = paper_on_gpu(config, learning_rate_given="learning_rate" in changes)
    if data is not None and config.skin_aux_weight > 0 and not data.has_skin_targets:
        if "skin_aux_weight" in changes:
            raise ValueError(f"skin_aux_weight {config.skin_aux_weight}: {data.root} has no skin state to learn "
                             "(its sensor records no friction limits, e.g. a real sensor's data): use 0")
        print(f"note: {data.root} has no skin state (e.g. a real sensor's data): "
              + ("training without the preset's" if initial is None else "fine-tuning without the initial model's")
              + " auxiliary skin outputs (skin_aux_weight 0)")
        config = config.replace(skin_aux_weight=0.0)
    return config


#: The paper preset's batch size on a GPU (where no --batch-size is given): the paper's 16 leaves
#: most of a GPU idle.
PAPER_GPU_BATCH_SIZE = 64


def paper_on_gpu(config, learning_rate_given: bool = False):
    """The paper preset's ``config`` as trained on a GPU: where its device resolves to CUDA, the
    batch size :data:`PAPER_GPU_BATCH_SIZE` and (unless given) the learning rate scaled by the
    square root of the batch's growth (a rule of thumb for Adam); else ``config`` as it is."""
    from pbts_drake.posenet.model import resolve_device

    if resolve_device(config.device).type != "cuda" or config.batch_size >= PAPER_GPU_BATCH_SIZE:
        return config
    changes: dict[str, Any] = {"batch_size": PAPER_GPU_BATCH_SIZE}
    if not learning_rate_given:
        changes["learning_rate"] = config.learning_rate * math.sqrt(PAPER_GPU_BATCH_SIZE / config.batch_size)
    return config.replace(**changes)


#: Training and validation samples each, by default, of a dataset of at least twice as many (the
#: paper-sized collection); a smaller one is split 80/20 whole.
DEFAULT_SPLIT = 5000


def _add_data_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True, help="dataset folder (from `pbts collect`)")
    p.add_argument("--config", choices=["cpu", "paper"], default="cpu",
                   help="PoseNet preset: cpu (small, trains on a CPU in minutes; default) or paper (the paper's)")
    p.add_argument("--seed", type=int, help="seed of the split and the training (default: the preset's, 0)")
    p.add_argument("--n-train", type=int,
                   help=f"training samples taken from --data (default {DEFAULT_SPLIT}; on fewer than "
                        f"{2 * DEFAULT_SPLIT} samples, 80%% of them)")
    p.add_argument("--n-val", type=int,
                   help=f"validation samples taken from --data (default {DEFAULT_SPLIT}; on fewer than "
                        f"{2 * DEFAULT_SPLIT} samples, the other 20%%)")
    p.add_argument("--device", choices=["cpu", "cuda", "auto"],
                   help="torch device (default cpu; with --config paper auto: CUDA where there is a GPU, "
                        f"then with batch size {PAPER_GPU_BATCH_SIZE} unless --batch-size is given)")
    p.add_argument("--no-amp", action="store_true",
                   help="on CUDA, train in float32 (default: mixed precision, float16 autocast with a GradScaler)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a PoseNetConfig field, e.g. --set filters=24 (repeatable)")
    p.add_argument("--params", type=Path, help="JSON of config overrides, e.g. a search's best_params.json")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``pbts train``."""
    _add_data_arguments(p)
    p.add_argument("--out", type=Path, required=True, help="model folder to write (model.pt, meta.json, loss.png)")
    p.add_argument("--overwrite", action="store_true", help="replace a model already in --out (else it is kept)")
    p.add_argument("--epochs", type=int, help="maximum epochs (default: the preset's)")
    p.add_argument("--time-limit", type=float, help="stop after the epoch that passes this many seconds (0: none)")
    p.add_argument("--learning-rate", type=float, help="Adam's initial learning rate (default: the preset's)")
    p.add_argument("--batch-size", type=int, help="training batch size (default: the preset's)")
    p.add_argument("--test", type=Path, help="also evaluate the trained model on this test dataset folder")
    p.add_argument("--init", metavar="MODEL",
                   help="fine-tune this trained model (a folder, a shipped network's name such as edge, or "
                        "package://pbts_drake/models/NAME) on --data: its network, "
                        "weights, label ranges and training config, with the options given here changed "
                        "(not the network's). Defaults differ from its own: the learning rate a tenth of "
                        "its (full steps would undo much of what it learnt, and overfit a small data set), "
                        "the moving average of the weights (ema_decay) spanning as many epochs as in its "
                        "training, precision float32, device cpu, and --n-val 20%% of "
                        "--data, --n-train the rest")
    # Unset: "cpu" unless --init (a --config with --init is refused).
    p.set_defaults(config=None)


def _load_split(args, fine_tuning: bool = False):
    from pbts_drake.posenet.dataset import check_labels_in_ranges, load_dataset, split

    data = load_dataset(args.data)
    check_labels_in_ranges(data, f"--data {args.data}")
    seed = args.seed if args.seed is not None else 0
    n_train, n_val = getattr(args, "n_train", None), getattr(args, "n_val", None)
    if fine_tuning or len(data) < 2 * DEFAULT_SPLIT:  # small data: a split of all of it by default
        n_val = n_val if n_val is not None else max(1, round(0.2 * len(data)))
        n_train = n_train if n_train is not None else len(data) - n_val
    train_set, val_set = split(data, DEFAULT_SPLIT if n_train is None else n_train,
                               DEFAULT_SPLIT if n_val is None else n_val, seed=seed)
    return data, train_set, val_set


def _outside_ranges(data, label_ranges: dict) -> list[str]:
    """The predicted components whose labels in ``data`` leave ``label_ranges``, with the count."""
    from pbts_drake.posenet import COMPONENTS

    poses = data.poses.numpy()
    out = []
    for c, (lo, hi) in label_ranges.items():
        values = poses[:, COMPONENTS.index(c)]
        n = int(((values < lo - 1e-6) | (values > hi + 1e-6)).sum())
        if n:
            out.append(f"{c} ({n} samples)")
    return out


def run_train(args: argparse.Namespace) -> int:
    """``pbts train``: trains a PoseNet, prints validation (and test) MAE; returns the exit status."""
    from pbts_drake.core.outputs import RefuseEarlierRun
    from pbts_drake.core.paths import ResolveNetworkFolder
    from pbts_drake.posenet import MODEL_OUTPUTS

    initial = None
    try:  # the arguments first, before torch is imported
        if not args.overwrite:  # refused now, not after the training
            RefuseEarlierRun(args.out, MODEL_OUTPUTS)
        if not args.data.is_dir():
            raise ValueError(f"--data {args.data}: no such dataset folder")
        init = ResolveNetworkFolder(args.init) if getattr(args, "init", None) is not None else None
        from pbts_drake.posenet.train import load_initial_model, train

        if init is not None:
            initial = load_initial_model(init)
        data, train_set, val_set = _load_split(args, fine_tuning=initial is not None)
        if initial is not None:
            initial.check_data(data)
        config = _config_from_args(args, data.feature, data, initial, len(train_set))
    except ValueError as e:
        print(f"pbts train: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pbts train: interrupted (SIGINT) before training: nothing written", file=sys.stderr)
        return 130
    if initial is None:
        print(f"training a {data.feature} PoseNet on {len(train_set)} samples (validation {len(val_set)}) "
              f"of {args.data}: {config}")
    else:
        ranges = {c: initial.meta["label_ranges"][c] for c in initial.meta["components"]}
        outside = _outside_ranges(data, ranges)
        if outside:
            print(f"note: labels of {args.data} leave the initial model's label ranges {ranges} in "
                  f"{', '.join(outside)}: scaled with its ranges all the same")
        print(f"fine-tuning {args.init} on {len(train_set)} samples (validation {len(val_set)}) "
              f"of {args.data}: {config}")
    from pbts_drake.servo.stop_request import StopRequest

    stop = StopRequest()
    try:
        with stop:
            metrics = train(train_set, val_set, config, args.out, progress=not args.quiet, init=initial,
                            overwrite=args.overwrite, mixed_precision=False if args.no_amp else None, stop=stop)
    except KeyboardInterrupt as e:  # a second signal before the training loop, or while the model was written
        received = getattr(e, "signal", None) or stop.signal
        name = received.name if received is not None else "SIGINT"
        print(f"pbts train: stopped at once ({name}): no complete model in {args.out}", file=sys.stderr)
        return _signal_status(name)
    if metrics.get("interrupted"):
        stopped = metrics["interrupted"]
        print(f"pbts train: interrupted ({stopped['signal']}) in epoch {stopped['epoch']}: wrote the best model "
              f"so far (epoch {metrics['best_epoch']}, validation loss {metrics['best_val_loss']:.4g}) to {args.out}",
              file=sys.stderr)
        return _signal_status(stopped["signal"])
    if initial is not None:
        print(f"validation loss of {args.init} on this data before fine-tuning: "
              f"{metrics['fine_tuned_from']['val_loss_before']:.4g}")
    print(f"{metrics['epochs_run']} epochs ({metrics['stop_reason']}) in {metrics['train_wall_time_s']:.0f} s; "
          f"best validation loss {metrics['best_val_loss']:.4g} at epoch {metrics['best_epoch']}")
    if (initial is not None and config.skin_aux_weight == 0  # (else "before" counts untrained skin outputs)
            and metrics["best_val_loss"] > metrics["fine_tuned_from"]["val_loss_before"]):
        print(f"note: the fine-tuned model's best validation loss is above {args.init}'s on this data "
              "(more data, more epochs or a lower --learning-rate may help)")
    print("validation MAE: " + ", ".join(f"{k} {v:.3f}" for k, v in metrics["val_mae"].items()))
    print(f"wrote {args.out}")
    if args.test:
        return _evaluate(args.out, args.test, args.out / "test", args.device or "cpu", args.overwrite)
    return 0


def _signal_status(name: str) -> int:
    """The shell's exit status of a process ended by the signal ``name`` (130 SIGINT, 143 SIGTERM)."""
    import signal

    return 128 + int(signal.Signals[name])


def add_evaluate_model_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``pbts evaluate-model`` (a trained PoseNet on a test dataset)."""
    p.add_argument("--model", required=True,
                   help="trained model: a folder, a shipped network's name or package://pbts_drake/models/NAME")
    p.add_argument("--data", type=Path, required=True, help="test dataset folder")
    p.add_argument("--out", type=Path, help="folder for metrics.json and predictions.png (default MODEL/test)")
    p.add_argument("--device", choices=["cpu", "cuda", "auto"], default="cpu", help="torch device (default cpu)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier evaluation in --out")


def _evaluate(model_dir: Path, data_dir: Path, out_dir: Path, device: str, overwrite: bool = False) -> int:
    from pbts_drake.posenet.dataset import load_dataset
    from pbts_drake.posenet.evaluate import evaluate, format_comparison
    from pbts_drake.posenet.predictor import PosePredictor

    try:
        predictor = PosePredictor(model_dir, device=device)
        test_set = load_dataset(data_dir)
        metrics = evaluate(predictor, test_set, out_dir, overwrite=overwrite)
    except ValueError as e:
        print(f"pbts evaluate-model: {e}", file=sys.stderr)
        return 2
    print(f"test MAE on {metrics['n']} samples of {data_dir} ({metrics['feature']}):")
    print(format_comparison(metrics))
    print(f"wrote {out_dir}")
    return 0


def run_evaluate_model(args: argparse.Namespace) -> int:
    """``pbts evaluate-model``: test MAE beside the paper's; returns the exit status."""
    from pbts_drake.core.paths import ResolveNetworkFolder

    try:
        model = ResolveNetworkFolder(args.model)
    except ValueError as e:
        print(f"pbts evaluate-model: {e}", file=sys.stderr)
        return 2
    return _evaluate(model, args.data, args.out or model / "test", args.device, args.overwrite)


def add_search_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``pbts search`` (Optuna over the regularisation, the network's shape, or both)."""
    from pbts_drake.posenet.search import DEFAULT_HEARTBEAT_S, OBJECTIVES, PRUNERS, SAMPLERS, SPACES

    _add_data_arguments(p)
    p.add_argument("--trials", type=int, default=20,
                   help="trials to add to the study (default 20); every worker of the study, on this machine "
                        "or another, runs them")
    p.add_argument("--study", default=None, help="study name (default posenet-<feature>-<config>)")
    p.add_argument("--storage", help="Optuna storage: any database URL Optuna takes, e.g. "
                                     "postgresql://user:password@host/db for many machines "
                                     "(default sqlite:///runs/search/<study>.db, for one)")
    p.add_argument("--out", type=Path, help="folder for trial models and best_params.json (default runs/search/<study>)")
    p.add_argument("--epochs", type=int, help="maximum epochs per trial (default: the preset's)")
    p.add_argument("--time-limit", type=float, help="per-trial training time limit, s (0: none)")
    p.add_argument("--workers", type=int, default=1,
                   help="worker processes on this machine, each running the study's trials (default 1: this process)")
    p.add_argument("--sampler", choices=SAMPLERS, default="tpe",
                   help="tpe (seeded; reproducible with one worker) or random (the trials' parameters drawn up "
                        "front from the seed: any number of workers evaluates the same trials)")
    p.add_argument("--pruner", choices=PRUNERS, default="median",
                   help="stop unpromising trials on their validation curve (default median)")
    p.add_argument("--no-prune", action="store_true", help="the same as --pruner none")
    p.add_argument("--heartbeat", type=int, default=DEFAULT_HEARTBEAT_S, metavar="S",
                   help=f"seconds between a running trial's heartbeats; a trial silent for 3 of them (its "
                        f"worker died) is run again by another worker (default {DEFAULT_HEARTBEAT_S})")
    p.add_argument("--objectives", default="loss", metavar="NAMES",
                   help=f"what to minimise, comma-separated, of {','.join(OBJECTIVES)}: loss (the validation loss, "
                        "the paper's), mae (the worst component's validation MAE over the paper's), latency (ms per "
                        "estimate on this machine); two or more make a multi-objective study and its Pareto front "
                        "(pareto.md, pareto.png in --out)")
    p.add_argument("--space", choices=sorted(SPACES), default="regularisation",
                   help="what to search: regularisation (the paper's: activation, dropout, L1, L2, learning rate), "
                        "architecture (layers, kernels, kernel sizes, striding, separable convolutions, input "
                        "resolution, dense units) or both")
    p.add_argument("--export-best", type=Path, metavar="DIR",
                   help="then write the study's best trial as a model folder (as pbts train writes): its "
                        "trial folder copied where it is on this machine, else trained again on --data")
    p.add_argument("--export-trial", type=int, metavar="N",
                   help="with --export-best: export trial N (e.g. a point of the Pareto front) instead of the best")
    p.add_argument("--overwrite", action="store_true", help="replace a model already in --export-best DIR")


def run_search(args: argparse.Namespace) -> int:
    """``pbts search``: adds trials to a resumable study, prints the best parameters (and exports them)."""
    import optuna

    from pbts_drake.posenet.search import SPACES, export_best, search

    if args.quiet:
        optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        if args.export_best is not None and not args.overwrite:  # refused now, not after the search
            from pbts_drake.core.outputs import RefuseEarlierRun
            from pbts_drake.posenet import MODEL_OUTPUTS

            RefuseEarlierRun(args.export_best, MODEL_OUTPUTS)
        data, train_set, val_set = _load_split(args)
        config = _config_from_args(args, data.feature, data)
        study = args.study or f"posenet-{data.feature}-{args.config}"
        result = search(train_set, val_set, config, args.trials, storage=args.storage, study_name=study,
                        out_dir=args.out, seed=config.seed, progress=not args.quiet, workers=args.workers,
                        sampler=args.sampler, pruner="none" if args.no_prune else args.pruner,
                        heartbeat_s=args.heartbeat, mixed_precision=False if args.no_amp else None,
                        objectives=args.objectives, space=SPACES[args.space])
        if "front" in result:
            print(f"study {result['study']} ({result['storage']}): {result['n_complete']} complete trials; "
                  f"Pareto front of {', '.join(result['objectives'])}:")
            for row in result["front"]:
                print(f"  trial {row['trial']}: " + ", ".join(f"{o} {row[o]:.4g}" for o in result["objectives"]))
            print(f"wrote the front's table and figure to {args.out or 'runs/search/' + study}/pareto.md, pareto.png")
        else:
            print(f"study {result['study']} ({result['storage']}): {result['n_complete']} complete trials "
                  f"({result['n_pruned']} pruned, {result['n_failed']} failed); best {args.objectives} "
                  f"{result['best_value']:.4g} (trial {result['best_trial']}) with {result['best_params']}")
        if result.get("n_waiting"):
            print(f"note: {result['n_waiting']} trials still wait in the study (a worker that died left them): "
                  "run pbts search again to run them")
        if args.export_best is not None:
            from pbts_drake.posenet.search import default_storage

            exported = export_best(args.storage or default_storage(study), study, args.export_best, train_set,
                                   val_set, overwrite=args.overwrite, trial=args.export_trial)
            print(f"wrote {args.export_best}: trial {exported['trial']}'s model, {exported['how']}")
    except ValueError as e:  # bad data, config or storage: one line
        print(f"pbts search: {e}", file=sys.stderr)
        return 2
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pbts_drake.apps.learning_cli", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    add_train_arguments(sub.add_parser("train", help="train a PoseNet"))
    add_evaluate_model_arguments(sub.add_parser("evaluate-model", help="test a trained PoseNet"))
    add_search_arguments(sub.add_parser("search", help="hyperparameter search (Optuna TPE)"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return {"train": run_train, "evaluate-model": run_evaluate_model, "search": run_search}[args.command](args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
