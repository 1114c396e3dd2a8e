"""Domain randomisation's effect: PoseNets trained with and without it, tested on each variant.

Collects (with ``pbts collect --workers``) a randomised and a nominal surface training set, trains a
PoseNet on each (``pbts train``, the CPU preset under a time limit), collects one test set per
sensor/object variant (one parameter fixed at a level, the rest nominal) and prints the test MAE
of both models on each as a Markdown table. Every step is skipped where its output exists, so a
rerun only remakes the table. Usage::

    python scripts/randomised_table.py --out runs/randomised [--samples 1500] [--time-limit 200]
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

logger = logging.getLogger("randomised_table")

FEATURE = "surface"
RANDOMISE = "stiffness,pins,noise,mounting,curvature"
#: Test variants: (row name, --randomise YAML, or None for the nominal sensor on the flat disk).
VARIANTS = [
    ("nominal (127 pins, fall-off 2.5 mm, noise 3, no mount error, flat)", None),
    ("331 pins", {"pins": [331]}),
    ("low stiffness (fall-off 1.5 mm)", {"stiffness": [1.5]}),
    ("high stiffness (fall-off 3.5 mm)", {"stiffness": [3.5]}),
    ("noise 6 grey levels", {"noise": [6.0]}),
    ("mounting error (+-1 mm, +-2 deg)", {"mounting": [1.0, 2.0]}),
    ("curved: sphere r 250 mm", {"curvature": [250.0]}),
    ("curved: sphere r 80 mm", {"curvature": [80.0]}),
]


def _run(*args: str) -> None:
    logger.info("$ %s", " ".join(args))
    start = time.perf_counter()
    subprocess.run(args, check=True)
    logger.info("  %.0f s", time.perf_counter() - start)


def _collect(out: Path, samples: int, seed: int, workers: int, randomise: str | None) -> Path:
    if not (out / "labels.csv").exists() or sum(1 for _ in open(out / "labels.csv")) <= samples:
        _run(sys.executable, "-m", "pbts_drake.apps.cli", "collect", "--feature", FEATURE, "--samples", str(samples),
             "--seed", str(seed), "--out", str(out), "--workers", str(workers),
             *(["--randomise", randomise] if randomise else []))
    return out


def _train(data: Path, out: Path, samples: int, time_limit: float) -> Path:
    if not (out / "model.pt").exists():
        n_val = max(1, samples // 5)
        _run(sys.executable, "-m", "pbts_drake.apps.cli", "train", "--data", str(data), "--out", str(out), "--config", "cpu",
             "--n-train", str(samples - n_val), "--n-val", str(n_val), "--time-limit", str(time_limit), "--quiet")
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/randomised"))
    parser.add_argument("--samples", type=int, default=1500, help="training samples per model")
    parser.add_argument("--test-samples", type=int, default=200, help="samples per test variant")
    parser.add_argument("--time-limit", type=float, default=200.0, help="training time limit per model (s)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    models = {}
    for name, randomise in (("randomised", RANDOMISE), ("nominal", None)):
        data = _collect(out / f"train_{name}", args.samples, 1, args.workers, randomise)
        models[name] = _train(data, out / f"model_{name}", args.samples, args.time_limit)
    tests = []
    for i, (row, spec) in enumerate(VARIANTS):
        randomise = None
        if spec is not None:
            path = out / f"test_{i}.yaml"
            path.write_text(json.dumps(spec) + "\n")  # JSON is YAML
            randomise = str(path)
        tests.append((row, _collect(out / f"test_{i}", args.test_samples, 1000, args.workers, randomise)))

    from pbts_drake.posenet.dataset import load_dataset
    from pbts_drake.posenet.evaluate import evaluate
    from pbts_drake.posenet.predictor import PosePredictor

    predictors = {name: PosePredictor(path) for name, path in models.items()}
    keys = None
    lines = []
    for i, (row, data) in enumerate(tests):
        test_set = load_dataset(data)
        cells = []
        for name, predictor in predictors.items():
            mae = evaluate(predictor, test_set, out / f"eval_{name}_{i}", overwrite=True)["mae"]
            keys = keys or list(mae)
            cells.append(" / ".join(f"{mae[k]:.2f}" for k in keys))
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    header = " / ".join(keys)
    table = "\n".join([f"| test set ({args.test_samples} samples) | trained randomised: MAE {header} "
                       f"| trained nominal: MAE {header} |", "|---|---|---|"] + lines)
    (out / "table.md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
