"""``pbts shear-study``: is the PoseNet's shear insensitivity real?

Two PoseNets of the same configuration, sizes and seed are trained: one on data collected with
the paper's unlabelled displacement (touch down displaced, slide to the labelled pose), one on
data without it (pressed straight down). Both are tested on fresh data collected *with* the
displacement, as the sensor meets it while servoing. The first should do measurably better.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Optional

from pbts_drake.apps.collect import Collect

logger = logging.getLogger(__name__)


def ShearStudy(feature: str, out_dir: Path, *, n_train: int = 2000, n_val: int = 1000, n_test: int = 1000,
               seed: int = 500, config: str = "cpu", time_limit_s: Optional[float] = None,
               with_data: Optional[Path] = None, progress: bool = False, overwrite: bool = False) -> dict:
    """Runs the study and writes ``out_dir/shear_study.json``; returns its content.

    The collected data resume; an earlier study's models and results are refused (before anything
    is collected) unless ``overwrite``."""
    from pbts_drake.core.outputs import PrepareRunFolder, RefuseEarlierRun, WriteAtomically
    from pbts_drake.posenet.dataset import load_dataset, split
    from pbts_drake.posenet.evaluate import METRICS_FILE, PREDICTIONS_FIGURE, evaluate
    from pbts_drake.posenet.model import preset
    from pbts_drake.posenet.predictor import PosePredictor
    from pbts_drake.posenet.train import MODEL_OUTPUTS, train

    out_dir = PrepareRunFolder(out_dir, ["shear_study.json"], overwrite)
    if not overwrite:  # refused before anything is collected
        for name in ("with_displacement", "without_displacement"):
            RefuseEarlierRun(out_dir / f"model_{name}", MODEL_OUTPUTS)
            RefuseEarlierRun(out_dir / f"test_{name}", (METRICS_FILE, PREDICTIONS_FIGURE))
    n = n_train + n_val
    data = {
        "with_displacement": with_data or out_dir / "data_with_displacement",
        "without_displacement": out_dir / "data_without_displacement",
    }
    if with_data is None:
        Collect(feature, n, seed, data["with_displacement"], progress=progress)
    Collect(feature, n, seed + 1, data["without_displacement"], displacement=False, progress=progress)
    test_dir = out_dir / "test_with_displacement"
    Collect(feature, n_test, seed + 2, test_dir, progress=progress)
    test_set = load_dataset(test_dir)
    network = preset(config, feature)
    if time_limit_s is not None:
        network = network.replace(max_train_time_s=time_limit_s)
    results = {"feature": feature, "n_train": n_train, "n_val": n_val, "n_test": n_test, "config": config}
    for name, folder in data.items():
        train_set, val_set = split(load_dataset(folder), n_train, n_val, seed=0)
        model_dir = out_dir / f"model_{name}"
        train(train_set, val_set, network, model_dir, progress=progress, overwrite=overwrite)
        evaluation = evaluate(PosePredictor(model_dir), test_set, out_dir / f"test_{name}", overwrite=overwrite)
        results[name] = evaluation["mae"]
        logger.info("%s: test MAE %s", name, results[name])
    results["ratio_without_to_with"] = {
        k: results["without_displacement"][k] / max(results["with_displacement"][k], 1e-12)
        for k in results["with_displacement"]}
    WriteAtomically(out_dir / "shear_study.json", json.dumps(results, indent=2))
    return results
