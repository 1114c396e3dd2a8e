"""Copies a trained and tested PoseNet folder into models/<feature>/ (the shipped models).

    python scripts/ship_model.py runs/learning_tuning/sM1 [--name surface_fast]

``--name`` ships it under another name (models/<name>/, e.g. a fast model beside the accurate
one, chosen with ``--model surface_fast``).

The folder must come from ``pbts train ... --test DATA`` (it holds test/metrics.json). The shipped
folder gets model.pt, loss.png, meta.json with the test metrics added as "test_metrics",
test_metrics.json and test_predictions.png.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from pbts_drake.core.paths import models_dir
from pbts_drake.posenet.predictor import PosePredictor


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="trained model folder with test/metrics.json")
    parser.add_argument("--name", help="the shipped folder's name (default: the model's feature)")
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
    target = models_dir() / (args.name or predictor.feature)
    target.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(args.run / "model.pt", target / "model.pt")
    shutil.copyfile(args.run / "loss.png", target / "loss.png")
    shutil.copyfile(args.run / "test" / "predictions.png", target / "test_predictions.png")
    (target / "test_metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    meta = dict(predictor.meta, test_metrics=metrics)
    (target / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"shipped {args.run} as {target}: test MAE " +
          ", ".join(f"{k} {v:.3f}" for k, v in metrics["mae"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
