"""Test-time mirroring or not: a model's test MAE and its estimate's latency with and without it.

    python scripts/mirror_choice.py MODEL TEST_DATA [TEST_DATA ...] [--repeats 7] [--out FILE.json]

For each test set, the MAE per component of one image per estimate (``mirror_average: false``)
and of the image with its mirror (``pair``, one batched forward pass of both); the latency of
each (batch 1, as the servo loop estimates) timed alternately, the median of ``--repeats``
rounds of 50 estimates. This is how docs/posenet.md decides whether a model keeps the mirroring.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pbts_drake.core.outputs import WriteResultFile
from pbts_drake.posenet.benchmark import alternating_latency_ms
from pbts_drake.posenet.dataset import load_dataset
from pbts_drake.posenet.predictor import PosePredictor
from pbts_drake.posenet.train import mae_per_component

CHOICES = {"one image": False, "image and mirror": "pair"}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("data", type=Path, nargs="+")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    predictors = {name: PosePredictor(args.model, mirror_average=choice) for name, choice in CHOICES.items()}
    result = {"model": str(args.model), "mae": {}, "latency_ms": {}}
    for folder in args.data:
        test_set = load_dataset(folder)
        images = test_set.images.numpy()[:, 0]  # (N, 1, H, W) -> (N, H, W)
        result["mae"][str(folder)] = {name: mae_per_component(test_set, p.predict(images))
                                      for name, p in predictors.items()}
    result["latency_ms"] = alternating_latency_ms(predictors, images[0], args.repeats, n=50)
    result["first_layer"] = {name: p.first_layer for name, p in predictors.items()}  # each predictor's own choice
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        WriteResultFile(args.out, text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
