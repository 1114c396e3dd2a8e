"""Training a PoseNet: Adam on the MSE (or MAE) of scaled labels, early stopping, LR on plateau.

:func:`train` writes a model folder::

    OUT/model.pt    the network's state dict (plain tensors: loads with weights_only=True)
    OUT/meta.json   feature, components, label_ranges, image_size, sensor (from the dataset),
                    the full training config, epochs run, best val loss, wall time,
                    validation MAE per component (mm, deg), version
    OUT/loss.png    training and validation loss per epoch

Fine-tuning (``init=``, :func:`load_initial_model`, :func:`fine_tuning_config`) starts from a
trained model folder's weights, label ranges and architecture; its meta.json then also records
``fine_tuned_from`` (the initial folder, its weights' SHA-256, its own data and metrics, and its
validation loss on the new data before fine-tuning).

The run is seeded (Python, NumPy, torch; deterministic algorithms on CPU), so the same data,
config and seed give the same weights on the same machine and torch build.

Labels outside the data's own ``label_ranges`` are refused before anything is written
(:func:`~pbts_drake.posenet.dataset.check_labels_in_ranges`). Given a ``stop`` (``pbts train``
passes its :class:`~pbts_drake.servo.stop_request.StopRequest`), a first Ctrl-C or SIGTERM
ends the training after the current batch (a second one, or KeyboardInterrupt, at once): the
epoch cut short is validated, and the best weights so far are written as ever, with
``stop_reason`` "interrupted" and ``interrupted`` (the signal, the epoch, its batches done) in
meta.json.

On CUDA the training uses mixed precision by default (:func:`mixed_precision_dtype`: float16
autocast with a GradScaler), cuDNN's autotuner, and keeps the data on the GPU where they fit
(:func:`data_on_device`; else each batch is copied from pinned memory). The data are tensors in
memory, so there is no DataLoader and no loader workers. The CPU path is the float32 one.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
import io
import json
import logging
import math
import random
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Protocol

import numpy as np
import torch
from tqdm.auto import tqdm

from pbts_drake.core.outputs import PrepareRunFolder, WriteAtomically
from pbts_drake.posenet import COLUMN_NAMES, LOSS_FIGURE, MODEL_OUTPUTS  # noqa: F401  (MODEL_OUTPUTS re-exported)
from pbts_drake.posenet.augment import MirrorAugmentation
from pbts_drake.posenet.dataset import SKIN_OUTPUTS, TactileDataset, check_labels_in_ranges
from pbts_drake.posenet.model import PoseNet, PoseNetConfig, WeightedLoss, resolve_device
from pbts_drake.posenet.model_folder import META_FILE, MODEL_FILE, MODEL_FORMAT, load_model

logger = logging.getLogger(__name__)

#: Called after every epoch with (epoch (1-based), train loss, val loss); may raise to stop
#: (e.g. ``optuna.TrialPruned``).
EpochCallback = Callable[[int, float, float], None]


class StopFlag(Protocol):
    """What :func:`train` watches to stop early: ``signal`` is set (e.g. by a
    :class:`~pbts_drake.servo.stop_request.StopRequest`) when a stop was asked for."""

    signal: Any


def package_version() -> str:
    try:
        from pbts_drake import __version__
        return __version__
    except ImportError:  # pragma: no cover
        return "unknown"


#: The config fields that make the network's function: fixed when fine-tuning.
ARCHITECTURE_FIELDS = ("conv_layers", "filters", "kernel_size", "dense_units", "activation", "coord_channels",
                       "downsample", "separable", "input_size")
#: Fine-tuning's default learning rate, as a fraction of the initial model's: Adam's first steps
#: are about the learning rate in every weight, and at the from-scratch rate they would undo much
#: of the trained network before its moments settle (and overfit a small data set).
FINE_TUNE_LR_FACTOR = 0.1


@dataclasses.dataclass(frozen=True, eq=False)
class InitialModel:
    """A trained model folder to fine-tune (:func:`load_initial_model`): its meta.json, config and weights."""

    path: Path
    meta: dict
    config: PoseNetConfig
    state: dict[str, torch.Tensor]
    sha256: str

    @property
    def feature(self) -> str:
        return self.meta["feature"]

    @property
    def image_size(self) -> int:
        return self.meta["image_size"]

    def check_data(self, dataset: TactileDataset) -> None:
        """ValueError unless ``dataset`` is of this model's feature and image size."""
        where = f"data {dataset.root}" if dataset.root else "the data"
        if dataset.feature != self.feature:
            raise ValueError(f"{where} are of feature {dataset.feature!r} but the initial model {self.path} "
                             f"predicts a {self.feature!r}")
        if dataset.image_size != self.image_size:
            raise ValueError(f"{where} have {dataset.image_size}x{dataset.image_size} images but the initial "
                             f"model {self.path} takes {self.image_size}x{self.image_size}")

    def relabel(self, dataset: TactileDataset) -> TactileDataset:
        """``dataset`` (checked) with this model's components and label ranges: its targets scaled as the model's."""
        self.check_data(dataset)
        meta = {**dataset.meta, "components": list(self.meta["components"]),
                "label_ranges": {c: list(r) for c, r in self.meta["label_ranges"].items()}}
        return TactileDataset(images=dataset.images, poses=dataset.poses, displacements=dataset.displacements,
                              indices=dataset.indices, meta=meta, root=dataset.root, skin=dataset.skin)

    def provenance(self) -> dict[str, Any]:
        """What meta.json's ``fine_tuned_from`` records of this model."""
        keys = ("dataset", "n_train", "n_val", "best_val_loss", "val_mae", "test_metrics", "fine_tuned_from",
                "created", "version")
        return {"path": str(self.path), "model_sha256": self.sha256,
                **{k: self.meta[k] for k in keys if k in self.meta}}


def load_initial_model(model_dir: str | Path) -> InitialModel:
    """Reads a model folder to fine-tune (:func:`~pbts_drake.posenet.model_folder.load_model`:
    weights with ``weights_only=True``); ValueError naming the file and what is wrong."""
    loaded = load_model(model_dir)
    weights = loaded.path / MODEL_FILE
    return InitialModel(loaded.path, loaded.meta, loaded.config, loaded.state,
                        hashlib.sha256(weights.read_bytes()).hexdigest())


def fine_tuning_config(initial: InitialModel, n_train: int, changes: Mapping[str, Any] = ()) -> PoseNetConfig:
    """The initial model's config for fine-tuning on ``n_train`` samples, with ``changes``.

    Defaults that differ from the initial model's: the learning rate times
    :data:`FINE_TUNE_LR_FACTOR`; the moving average of the weights (``ema_decay``) over as many
    epochs as in the initial training (on fewer samples, fewer steps: else it would hardly leave
    the initial weights); precision float32 (bfloat16, where the model was trained in it, is
    asked for with ``changes``); device "cpu". ``changes`` may not alter :data:`ARCHITECTURE_FIELDS`."""
    base = initial.config
    defaults: dict[str, Any] = {"learning_rate": base.learning_rate * FINE_TUNE_LR_FACTOR, "device": "cpu"}
    if base.precision == "bfloat16":
        defaults["precision"] = "float32"
    changes = dict(changes)
    batch_size = changes.get("batch_size", base.batch_size)
    n0 = initial.meta.get("n_train")
    if base.ema_decay > 0 and isinstance(n0, int) and n0 > 0 and isinstance(batch_size, int) and batch_size > 0:
        steps0, steps = math.ceil(n0 / base.batch_size), math.ceil(n_train / batch_size)
        if steps < steps0:  # the same span in epochs: (1 - decay) times steps per epoch kept
            defaults["ema_decay"] = max(0.0, round(1.0 - (1.0 - base.ema_decay) * steps0 / steps, 6))
    try:
        config = base.replace(**{**defaults, **changes})
    except TypeError as e:
        raise ValueError(f"bad config override: {e}") from e
    changed = [f"{f} {getattr(base, f)!r} -> {getattr(config, f)!r}" for f in ARCHITECTURE_FIELDS
               if getattr(config, f) != getattr(base, f)]
    if changed:
        raise ValueError(f"fine-tuning keeps the initial model's network ({initial.path}): cannot change "
                         + ", ".join(changed))
    return config


def mixed_precision_dtype(config: PoseNetConfig, device: torch.device,
                          mixed_precision: Optional[bool] = None) -> Optional[torch.dtype]:
    """The autocast dtype of training steps: float16 (with a GradScaler) for a float32 config on
    CUDA, unless ``mixed_precision`` is False; None (no autocast) elsewhere. ``mixed_precision``
    None means on CUDA only; True on another device is refused (ValueError: there, ask for
    precision bfloat16). A bfloat16 config keeps its own autocast of the conv layers."""
    if mixed_precision is None:
        mixed_precision = device.type == "cuda"
    if not mixed_precision or config.precision != "float32":
        return None
    if device.type != "cuda":
        raise ValueError(f"train: mixed precision (float16 with a GradScaler) is for CUDA, not {device}; "
                         "use precision bfloat16 there")
    return torch.float16


def data_on_device(nbytes: int, device: torch.device, free_bytes: Optional[int] = None) -> bool:
    """Whether training data of ``nbytes`` are moved to ``device`` whole: never for the CPU; on an
    accelerator if they take at most half of its free memory (``free_bytes``, else asked of CUDA;
    unknown: yes)."""
    if device.type == "cpu":
        return False
    if free_bytes is None and device.type == "cuda":
        free_bytes = torch.cuda.mem_get_info(device)[0]
    return free_bytes is None or nbytes <= free_bytes // 2


def seed_everything(seed: int) -> None:
    """Seeds Python's, NumPy's and torch's generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _check_compatible_sets(train_set: TactileDataset, val_set: TactileDataset) -> None:
    for name in ("feature", "components", "label_ranges", "image_size"):
        a, b = getattr(train_set, name), getattr(val_set, name)
        if a != b:
            raise ValueError(f"train: training and validation sets differ in {name}: {a!r} vs {b!r}")
    if len(train_set) == 0 or len(val_set) == 0:
        raise ValueError("train: empty training or validation set")


@torch.inference_mode()
def predict_scaled(model: PoseNet, images: torch.Tensor, device: torch.device, batch_size: int = 32) -> torch.Tensor:
    """(N, k) scaled network outputs for uint8 (N, 1, H, W) images, in eval mode, on the CPU.

    Small batches, so that the first layers' activations stay in the CPU's caches."""
    was_training = model.training
    model.eval()
    outputs = [model(images[i:i + batch_size].to(device)).float().cpu() for i in range(0, len(images), batch_size)]
    model.train(was_training)
    return torch.cat(outputs) if outputs else torch.zeros((0, model.n_outputs))


def mae_per_component(dataset: TactileDataset, predicted6: np.ndarray) -> dict[str, float]:
    """``{"z_mm": MAE, ...}`` of (N, 6) predictions over the dataset's predicted components."""
    truth = dataset.poses.numpy().astype(np.float64)
    return {COLUMN_NAMES[c]: float(np.mean(np.abs(predicted6[:, i] - truth[:, i])))
            for c, i in zip(dataset.scaler.components, dataset.scaler.indices)}


def _plot_losses(history: list[dict], best_epoch: int, path: Path, title: str, loss: str) -> None:
    from matplotlib.figure import Figure  # (no pyplot: the caller's backend is left alone)

    epochs = [h["epoch"] for h in history]
    fig = Figure(figsize=(6, 4), dpi=100)
    ax = fig.subplots()
    ax.semilogy(epochs, [h["train_loss"] for h in history], label=f"train ({loss.upper()})")
    ax.semilogy(epochs, [h["val_loss"] for h in history], label=f"validation ({loss.upper()})")
    if best_epoch:
        ax.axvline(best_epoch, color="grey", linestyle=":", label=f"best (epoch {best_epoch})")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss on labels scaled to [-1, 1]")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png")
    WriteAtomically(path, png.getvalue())


def train(train_set: TactileDataset, val_set: TactileDataset, config: PoseNetConfig, out_dir: str | Path,
          progress: bool = True, epoch_callback: Optional[EpochCallback] = None,
          init: Optional[InitialModel] = None, overwrite: bool = False,
          mixed_precision: Optional[bool] = None, stop: Optional[StopFlag] = None) -> dict:
    """Trains a PoseNet on ``train_set``, early-stopped on ``val_set``; writes ``out_dir``.

    A folder that holds a model is refused before training starts, unless ``overwrite``.
    ``mixed_precision``: see :func:`mixed_precision_dtype` (default: on CUDA).

    ``init``: fine-tune this model (its weights the start, its label ranges the scaling; ``config``
    must keep its architecture, see :func:`fine_tuning_config`).
    ``stop``: once its ``signal`` is set, training ends after the current batch and the best
    weights so far are written (see the module docstring); so does a KeyboardInterrupt then.
    Labels outside either set's ``label_ranges`` are refused (ValueError naming the sample).
    Returns the metrics written to meta.json (``epochs_run``, ``best_epoch``, ``best_val_loss``,
    ``train_wall_time_s``, ``val_mae`` per component in mm/deg, ``history``, ...; with ``init``
    also ``fine_tuned_from``).
    """
    for name, data in (("training", train_set), ("validation", val_set)):  # before any rescaling to init's
        check_labels_in_ranges(data, f"train: {name} data" + (f" {data.root}" if data.root else ""))
    if init is not None:
        train_set, val_set = init.relabel(train_set), init.relabel(val_set)
        changed = [f for f in ARCHITECTURE_FIELDS if getattr(config, f) != getattr(init.config, f)]
        if changed:
            raise ValueError(f"train: the config changes the initial model's network in {changed}")
    _check_compatible_sets(train_set, val_set)
    device = resolve_device(config.device)
    amp_dtype = mixed_precision_dtype(config, device, mixed_precision)
    out_dir = PrepareRunFolder(out_dir, MODEL_OUTPUTS, overwrite)
    seed_everything(config.seed)
    deterministic_before = torch.are_deterministic_algorithms_enabled()
    benchmark_before = torch.backends.cudnn.benchmark
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True)
    elif device.type == "cuda":  # fixed image size: let cuDNN pick the fastest convolutions
        torch.backends.cudnn.benchmark = True
    # Subnormal floats (tiny gradients and Adam moments late in training) are slow on x86 CPUs.
    flush_denormal_set = torch.set_flush_denormal(True)
    try:
        return _train(train_set, val_set, config, out_dir, device, progress, epoch_callback, init, amp_dtype, stop)
    finally:
        torch.use_deterministic_algorithms(deterministic_before)
        torch.backends.cudnn.benchmark = benchmark_before
        if flush_denormal_set:
            torch.set_flush_denormal(False)


def _signal_name(received: Any) -> str:
    """A stop request's signal as meta.json records it ("SIGINT"); "SIGINT" where none was recorded."""
    if received is None:
        return "SIGINT"
    return getattr(received, "name", str(received))


def _progress(config: PoseNetConfig, epochs_done: float, elapsed_s: float) -> float:
    """How much of the training budget is spent (0..1): epochs or wall time, whichever is further."""
    spent = epochs_done / config.max_epochs
    if config.max_train_time_s is not None:
        spent = max(spent, elapsed_s / config.max_train_time_s)
    return min(1.0, spent)


def _load_initial_weights(model: PoseNet, state: Mapping[str, torch.Tensor], n_outputs: int) -> None:
    """Loads a saved network's weights (pose outputs only) into ``model``; auxiliary outputs after
    the first ``n_outputs`` keep their fresh initialisation."""
    merged = model.state_dict()
    last = f"head.{len(model.head) - 1}."
    for key, value in state.items():
        target = merged[key]
        if key.startswith(last) and value.shape[0] == n_outputs and target.shape[0] > n_outputs:
            target = target.clone()
            target[:n_outputs] = value
            merged[key] = target
        else:
            merged[key] = value
    model.load_state_dict(merged, strict=True)


def _train(train_set, val_set, config, out_dir, device, progress, epoch_callback, init=None,
           amp_dtype: Optional[torch.dtype] = None, stop: Optional[StopFlag] = None) -> dict:
    scaler = train_set.scaler
    n_skin = len(SKIN_OUTPUTS) if config.skin_aux_weight > 0 else 0  # auxiliary outputs, trained only
    model = PoseNet(config, scaler.n_outputs + n_skin, train_set.image_size).to(device)
    if init is not None:
        _load_initial_weights(model, init.state, scaler.n_outputs)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    plateau = torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimizer, mode="min", factor=config.lr_factor, patience=config.lr_patience,
        min_lr=config.min_learning_rate)
    weights = torch.cat([config.component_weights(scaler.components), torch.full((n_skin,), config.skin_aux_weight)])
    loss_fn = WeightedLoss(config.loss, weights).to(device)
    augment = (MirrorAugmentation(train_set.feature, scaler.components, scaler.centre,
                                  tuple(SKIN_OUTPUTS.values()) if n_skin else ())
               if config.mirror_augmentation else None)
    # The weights validated, kept and saved: the raw ones, or their moving average.
    averaged = (torch.optim.swa_utils.AveragedModel(
        model, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(config.ema_decay))
        if config.ema_decay > 0 else None)
    evaluated = averaged.module if averaged is not None else model
    x_train, y_train = train_set.images, train_set.targets()
    x_val, y_val = val_set.images, val_set.targets()
    if n_skin:
        y_train = torch.cat([y_train, train_set.skin_targets()], dim=1)
        y_val = torch.cat([y_val, val_set.skin_targets()], dim=1)
    pin = False
    if data_on_device(x_train.nbytes + y_train.nbytes, device):  # small enough to live on the accelerator
        x_train, y_train = x_train.to(device), y_train.to(device)
    else:  # on the host; on CUDA each batch is copied from pinned memory
        pin = device.type == "cuda"
    grad_scaler = torch.amp.GradScaler("cuda") if amp_dtype == torch.float16 else None
    generator = torch.Generator().manual_seed(config.seed)
    n = len(train_set)
    # The initial model's loss on this validation set (with untrained auxiliary outputs, if any).
    init_val_loss = float(loss_fn(predict_scaled(evaluated, x_val, device), y_val)) if init is not None else None

    history: list[dict] = []
    best_val, best_epoch, best_state = math.inf, 0, copy.deepcopy(evaluated.state_dict())
    stop_reason = "max_epochs"
    start, cpu_start = time.perf_counter(), time.process_time()
    # One tick a batch, so that a long epoch shows progress; the total is cut to what ran if training stops early.
    batches = math.ceil(n / config.batch_size)
    bar = tqdm(total=config.max_epochs * batches, desc=f"train {train_set.feature} PoseNet", unit="batch",
               disable=not progress, leave=True)
    plateau_lr = config.learning_rate  # the learning rate as the plateau rule sets it
    interrupted: Optional[dict] = None  # a stop request's signal, the epoch and its batches done
    epoch, count = 0, 0
    try:
        for epoch in range(1, config.max_epochs + 1):
            bar.set_description(f"train {train_set.feature} PoseNet, epoch {epoch}/{config.max_epochs}")
            model.train()
            order = torch.randperm(n, generator=generator)
            total, count = 0.0, 0
            for i in range(0, n, config.batch_size):
                if stop is not None and stop.signal is not None:
                    interrupted = {"signal": _signal_name(stop.signal), "epoch": epoch,
                                   "batches": math.ceil(count / config.batch_size), "of_batches": batches}
                    break
                if config.cosine_anneal:
                    fraction = _progress(config, epoch - 1 + i / n, time.perf_counter() - start)
                    lr = max(config.min_learning_rate, plateau_lr * 0.5 * (1 + math.cos(math.pi * fraction)))
                    for group in optimizer.param_groups:
                        group["lr"] = lr
                rows = order[i:i + config.batch_size]
                xb, yb = x_train[rows.to(x_train.device)], y_train[rows.to(y_train.device)]
                if pin:
                    xb, yb = xb.pin_memory(), yb.pin_memory()
                xb, yb = xb.to(device, non_blocking=True), yb.to(device, non_blocking=True)
                if augment is not None:
                    xb, yb = augment(xb, yb, generator)
                optimizer.zero_grad(set_to_none=True)
                with (torch.autocast(device.type, dtype=amp_dtype) if amp_dtype is not None
                      else contextlib.nullcontext()):
                    predicted_b = model(xb)
                fit = loss_fn(predicted_b.float(), yb)
                loss = fit + model.penalty() if (config.l1 > 0 or config.l2 > 0) else fit
                if grad_scaler is not None:  # float16 gradients scaled up, so that small ones do not vanish
                    grad_scaler.scale(loss).backward()
                    grad_scaler.step(optimizer)
                    grad_scaler.update()
                else:
                    loss.backward()
                    optimizer.step()
                if averaged is not None:
                    averaged.update_parameters(model)
                total += float(fit.detach()) * len(rows)
                count += len(rows)
                bar.update()
            if interrupted is not None and count == 0:  # stopped before this epoch's first batch
                break
            train_loss = total / count
            if not math.isfinite(train_loss):
                stop_reason = "diverged"
                logger.warning("training diverged at epoch %d (loss %s)", epoch, train_loss)
                history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": math.nan,
                                "lr": optimizer.param_groups[0]["lr"], "time_s": time.perf_counter() - start})
                break
            val_loss = float(loss_fn(predict_scaled(evaluated, x_val, device), y_val))
            used_lr = optimizer.param_groups[0]["lr"]  # the last step's (annealed) learning rate
            if interrupted is None:
                for group in optimizer.param_groups:
                    group["lr"] = plateau_lr
                plateau.step(val_loss)
                plateau_lr = optimizer.param_groups[0]["lr"]
            elapsed = time.perf_counter() - start
            history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss,
                            "lr": used_lr, "time_s": elapsed,
                            "cpu_s": time.process_time() - cpu_start}
                           | ({"partial": True, "batches": interrupted["batches"]} if interrupted else {}))
            if val_loss < best_val:  # (the weights first: a second signal between leaves a true pair)
                best_state = copy.deepcopy(evaluated.state_dict())
                best_val, best_epoch = val_loss, epoch
            bar.set_postfix(train=f"{train_loss:.2e}", val=f"{val_loss:.2e}", best=f"{best_val:.2e}",
                            lr=f"{used_lr:.1e}")
            if interrupted is not None:
                break
            if epoch_callback is not None:
                epoch_callback(epoch, train_loss, val_loss)
            if epoch - best_epoch >= config.patience:
                stop_reason = "early_stopping"
                break
            if config.max_train_time_s is not None and elapsed >= config.max_train_time_s:
                stop_reason = "time_limit"
                break
    except KeyboardInterrupt:  # a second signal (or Ctrl-C) mid-step: the best weights so far are kept
        if stop is None:
            raise
        interrupted = {"signal": _signal_name(getattr(stop, "signal", None)), "epoch": epoch,
                       "batches": math.ceil(count / config.batch_size), "of_batches": batches, "at_once": True}
        logger.warning("training stopped at once in epoch %d", epoch)
    if interrupted is not None:
        stop_reason = "interrupted"
        if not history:  # stopped before any validation: the weights as they are, validated now
            best_state = copy.deepcopy(evaluated.state_dict())
            best_val = float(loss_fn(predict_scaled(evaluated, x_val, device), y_val))
    if not bar.disable and bar.n < bar.total:  # stopped early: the bar ends full at what ran, and says why
        bar.total = bar.n
        bar.set_postfix_str(f"{bar.postfix}, stopped: {stop_reason}" if bar.postfix else f"stopped: {stop_reason}")
    bar.close()
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    model.load_state_dict(best_state)
    model.keep_outputs(scaler.n_outputs)  # the saved network predicts the pose alone
    model.eval()

    predicted = scaler.unscale(predict_scaled(model, val_set.images, device).numpy())
    val_mae = mae_per_component(val_set, predicted)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    weights = io.BytesIO()
    torch.save(state, weights)
    WriteAtomically(out_dir / MODEL_FILE, weights.getvalue())
    metrics = {
        "epochs_run": len(history),
        "best_epoch": best_epoch,
        "best_val_loss": best_val,
        "stop_reason": stop_reason,
        "train_wall_time_s": wall,
        "train_cpu_time_s": cpu,
        "torch_threads": torch.get_num_threads(),
        "val_mae": val_mae,
        "n_train": len(train_set),
        "n_val": len(val_set),
        "history": history,
    }
    if interrupted is not None:
        metrics["interrupted"] = interrupted
    if init is not None:
        metrics["fine_tuned_from"] = {**init.provenance(), "val_loss_before": init_val_loss}
    dataset_meta = train_set.meta
    meta = {
        "format": MODEL_FORMAT,
        "feature": train_set.feature,
        "components": list(scaler.components),
        "label_ranges": {c: list(map(float, r)) for c, r in train_set.label_ranges.items()},
        "image_size": train_set.image_size,
        "sensor": train_set.sensor,
        "config": config.to_dict(),
        "device": str(device),
        "mixed_precision": str(amp_dtype).removeprefix("torch.") if amp_dtype is not None else None,
        **metrics,
        "dataset": {"path": str(train_set.root) if train_set.root else None,
                    "seed": dataset_meta.get("seed"), "version": dataset_meta.get("version")},
        "version": package_version(),
        "torch_version": torch.__version__,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    WriteAtomically(out_dir / META_FILE, json.dumps(meta, indent=2) + "\n")
    _plot_losses(history, best_epoch, out_dir / LOSS_FIGURE,
                 f"{train_set.feature} PoseNet: best val {best_val:.3g} at epoch {best_epoch}", config.loss)
    return metrics
