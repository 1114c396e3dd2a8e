"""Accuracy of a trained PoseNet on a test set, beside the paper's.

:func:`evaluate` writes ``OUT/metrics.json`` (MAE, RMSE, max error, bias per predicted
component, in mm/deg) and ``OUT/predictions.png`` (prediction against truth per component).
:data:`PAPER_MAE` is the paper's Table "PoseNet accuracy" (2000 test samples).
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

import numpy as np

from pbts_drake.core.outputs import PrepareRunFolder, WriteAtomically
from pbts_drake.posenet import COLUMN_NAMES, COMPONENTS, UNITS
from pbts_drake.posenet.dataset import TactileDataset
from pbts_drake.posenet.predictor import PosePredictor

#: The paper's PoseNet test MAE per feature, keyed like the metrics (mm, deg).
PAPER_MAE: dict[str, dict[str, float]] = {
    "surface": {"z_mm": 0.1, "alpha_deg": 0.4, "beta_deg": 0.5},
    "edge": {"x_mm": 0.3, "z_mm": 0.2, "alpha_deg": 1.2, "beta_deg": 2.4, "gamma_deg": 4.1},
}

METRICS_FILE = "metrics.json"
PREDICTIONS_FIGURE = "predictions.png"


def _plot(truth: np.ndarray, predicted: np.ndarray, components, mae: dict, path: Path, title: str) -> None:
    from matplotlib.figure import Figure  # (no pyplot: the caller's backend is left alone)

    fig = Figure(figsize=(3.2 * len(components), 3.4), dpi=100)
    axes = fig.subplots(1, len(components), squeeze=False)
    for ax, c in zip(axes[0], components):
        i = COMPONENTS.index(c)
        t, p = truth[:, i], predicted[:, i]
        lo, hi = float(min(t.min(), p.min())), float(max(t.max(), p.max()))
        ax.plot([lo, hi], [lo, hi], color="grey", linewidth=1)
        ax.scatter(t, p, s=2, alpha=0.4, color="tab:blue", rasterized=True)
        unit = UNITS[i]
        ax.set_title(f"{c}: MAE {mae[COLUMN_NAMES[c]]:.3g} {unit}")
        ax.set_xlabel(f"true {c} ({unit})")
        ax.set_ylabel(f"predicted {c} ({unit})")
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png")
    WriteAtomically(path, png.getvalue())


def evaluate(predictor: PosePredictor, test_set: TactileDataset, out_dir: str | Path,
             overwrite: bool = False) -> dict:
    """Predicts every test image and writes metrics.json and predictions.png to ``out_dir`` (an
    earlier evaluation there is refused unless ``overwrite``).

    Returns ``{"mae": {"z_mm": ..., ...}, "rmse": ..., "max_abs_error": ..., "bias": ...,
    "paper_mae": ..., "n": ..., "feature": ..., ...}`` over the predicted components.
    """
    if len(test_set) == 0:
        raise ValueError("evaluate: empty test set")
    predictor.check_compatible(test_set.feature, test_set.image_size)
    missing = [c for c in predictor.components if c not in test_set.components]
    if missing:
        raise ValueError(f"evaluate: the test set {test_set.root} does not label {missing}")
    out_dir = PrepareRunFolder(out_dir, (METRICS_FILE, PREDICTIONS_FIGURE), overwrite)
    start = time.perf_counter()
    predicted = predictor.predict(test_set.images.numpy()[:, 0])
    seconds = time.perf_counter() - start
    truth = test_set.poses.numpy().astype(np.float64)
    errors = predicted - truth
    mae, rmse, worst, bias = {}, {}, {}, {}
    for c in predictor.components:
        i, key = COMPONENTS.index(c), COLUMN_NAMES[c]
        e = errors[:, i]
        mae[key] = float(np.mean(np.abs(e)))
        rmse[key] = float(np.sqrt(np.mean(e ** 2)))
        worst[key] = float(np.max(np.abs(e)))
        bias[key] = float(np.mean(e))
    paper = PAPER_MAE.get(predictor.feature, {})
    metrics = {
        "feature": predictor.feature,
        "model": str(predictor.model_dir),
        "test_set": str(test_set.root) if test_set.root else None,
        "n": len(test_set),
        "mae": mae,
        "rmse": rmse,
        "max_abs_error": worst,
        "bias": bias,
        "paper_mae": {k: v for k, v in paper.items() if k in mae},
        "meets_paper": {k: mae[k] <= v for k, v in paper.items() if k in mae},
        "predict_time_s": seconds,
        "mirror_average": predictor.mirror_average,
        "precision": predictor.precision,
    }
    WriteAtomically(out_dir / METRICS_FILE, json.dumps(metrics, indent=2) + "\n")
    _plot(truth, predicted, predictor.components, mae, out_dir / PREDICTIONS_FIGURE,
          f"{predictor.feature} PoseNet on {len(test_set)} test samples")
    return metrics


def format_comparison(metrics: dict) -> str:
    """A small text table of the measured MAE beside the paper's."""
    lines = [f"{'component':<12}{'MAE':>10}{'paper':>10}"]
    paper = PAPER_MAE.get(metrics.get("feature", ""), {})
    for key, value in metrics["mae"].items():
        ref = paper.get(key)
        lines.append(f"{key:<12}{value:>10.3f}{(f'{ref:.1f}' if ref is not None else '-'):>10}")
    return "\n".join(lines)
