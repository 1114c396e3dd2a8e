"""PoseNet models' estimate latency, timed alternately in one process (one torch thread, as in the loop).

    python scripts/estimate_latency.py MODEL [MODEL ...] --image-data DATA [--rounds 7] [--out FILE.json]

Each model is loaded as the servo loop loads it (its default test-time mirroring, the first layer
its predictor chooses); each round times 100 batch-1 estimates of one image of ``DATA`` per model,
in turn, so that a change of load hits all alike; the median over the rounds is printed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from pbts_drake.core.outputs import WriteResultFile
from pbts_drake.posenet.benchmark import alternating_latency_ms
from pbts_drake.posenet.dataset import load_dataset
from pbts_drake.posenet.predictor import PosePredictor


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", type=Path, nargs="+")
    parser.add_argument("--image-data", type=Path, required=True, help="a dataset whose first image is estimated")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    predictors = {str(m): PosePredictor(m) for m in args.models}
    image = load_dataset(args.image_data).images.numpy()[0, 0]
    latency = alternating_latency_ms(predictors, image, args.rounds)
    result = {name: {"ms": latency[name], "first_layer": p.first_layer,
                     "mirror_average": p.mirror_average} for name, p in predictors.items()}
    for name, r in result.items():
        print(f"{name}: {r['ms']:.3f} ms ({r['first_layer']} first layer, mirror_average {r['mirror_average']})")
    if args.out:
        WriteResultFile(args.out, json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
