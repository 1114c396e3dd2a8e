"""Copies a trained and tested PoseNet folder into models/<feature>/ (the shipped models).

    python scripts/ship_model.py runs/learning_tuning/sM1

The folder must come from ``pbts train ... --test DATA`` (it holds test/metrics.json). The shipped
folder gets model.pt, loss.png, meta.json with the test metrics added as "test_metrics",
test_metrics.json and test_predictions.png.

``--one-image`` ships the model for one image per estimate (no test-time mirroring: meta.json's
``"inference": {"mirror_average": false}``, the default of ``PosePredictor`` and the servo for
it). The test set is then evaluated again that way, and those are the shipped test metrics (the
mirror-averaged ones are kept as "test_metrics_mirror_averaged").
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from pbts_drake.learning.dataset import load_dataset
from pbts_drake.learning.evaluate import evaluate
from pbts_drake.learning.predictor import PosePredictor
from pbts_drake.paths import models_dir


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="trained model folder with test/metrics.json")
    parser.add_argument("--one-image", action="store_true",
                        help="ship for one image per estimate (no test-time mirroring), tested that way")
    args = parser.parse_args(argv)
    predictor = PosePredictor(args.run)  # refuses anything that does not load
    metrics_path = args.run / "test" / "metrics.json"
    if not metrics_path.is_file():
        print(f"ship_model: {metrics_path} is missing: train with --test DATA first", file=sys.stderr)
        return 2
    metrics = json.loads(metrics_path.read_text())
    if metrics.get("n", 0) < 2000:
        print(f"ship_model: {metrics_path} tests on {metrics.get('n')} samples; the shipped models are "
              "tested on 2000", file=sys.stderr)
        return 2
    meta = dict(predictor.meta)
    predictions = args.run / "test" / "predictions.png"
    if args.one_image:
        one_image_dir = args.run / "test_one_image"
        meta["test_metrics_mirror_averaged"] = metrics
        metrics = evaluate(PosePredictor(args.run, mirror_average=False), load_dataset(metrics["test_set"]),
                           one_image_dir)
        predictions = one_image_dir / "predictions.png"
        meta["inference"] = {"mirror_average": False}
    target = models_dir() / predictor.feature
    target.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(args.run / "model.pt", target / "model.pt")
    shutil.copyfile(args.run / "loss.png", target / "loss.png")
    shutil.copyfile(predictions, target / "test_predictions.png")
    (target / "test_metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    meta["test_metrics"] = metrics
    (target / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"shipped {args.run} as {target}: test MAE " +
          ", ".join(f"{k} {v:.3f}" for k, v in metrics["mae"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
