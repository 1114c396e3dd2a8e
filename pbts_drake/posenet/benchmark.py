"""Timing of PoseNet on this machine: inference latency/throughput and training step cost.

    python -m pbts_drake.posenet.benchmark [--model DIR] [--feature surface] [--out FILE.json]

Measures (median of repeats, after warm-up, wall clock, torch's default thread count):
- ``PosePredictor.predict`` on one image (latency, ms) and on batches of 64 (images/s), for the
  model in ``--model`` (or an untrained ``CPU_DEFAULT`` network);
- one training step (forward + backward + Adam, with the L1/L2 penalty) on a batch of 16 for the
  ``PAPER`` and ``CPU_DEFAULT`` configs, and their ratio.
Other processes sharing the CPU inflate every number: the JSON records the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from pbts_drake.core.outputs import WriteResultFile
from pbts_drake.posenet import PREDICTED_COMPONENTS
from pbts_drake.posenet.model import CPU_DEFAULT, PAPER, PoseNet, PoseNetConfig


def median_time(fn, repeats: int, warmup: int = 2) -> float:
    """Median seconds of ``repeats`` calls of ``fn``, each timed alone, after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def train_step_time(config: PoseNetConfig, n_outputs: int, batch: int = 16, repeats: int = 10,
                    image_size: int = 128) -> float:
    """Median seconds of one forward + backward + Adam step on a random binary batch."""
    torch.manual_seed(0)
    model = PoseNet(config, n_outputs, image_size).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    x = (torch.rand(batch, 1, image_size, image_size) < 0.16).to(torch.uint8) * 255
    y = torch.zeros(batch, n_outputs)

    def step():
        optimizer.zero_grad(set_to_none=True)
        loss = torch.nn.functional.mse_loss(model(x), y) + model.penalty()
        loss.backward()
        optimizer.step()

    return median_time(step, repeats, warmup=2)


def inference_times(predictor, repeats_single: int = 200, repeats_batch: int = 20) -> dict:
    size = predictor.image_size
    rng = np.random.default_rng(0)
    images = ((rng.random((64, size, size)) < 0.16) * 255).astype(np.uint8)
    single = median_time(lambda: predictor.predict(images[0]), repeats_single, warmup=10)
    batch = median_time(lambda: predictor.predict(images), repeats_batch, warmup=3)
    return {"batch1_ms_per_image": 1e3 * single, "batch64_images_per_s": 64 / batch,
            "batch64_ms_per_image": 1e3 * batch / 64}


def alternating_latency_ms(predictors: dict, image: np.ndarray, rounds: int = 7, n: int = 100) -> dict[str, float]:
    """Median ms of a batch-1 estimate of ``image`` for each named predictor, timed in turn
    (``n`` estimates each, ``rounds`` times, after a warm-up), so that a change of load hits all alike."""
    times = {name: [] for name in predictors}
    for _ in range(rounds):
        for name, predictor in predictors.items():
            for _ in range(5):
                predictor.predict(image)
            start = time.perf_counter()
            for _ in range(n):
                predictor.predict(image)
            times[name].append((time.perf_counter() - start) / n * 1e3)
    return {name: statistics.median(t) for name, t in times.items()}


def _untrained_model_dir(feature: str, config: PoseNetConfig, root: Path) -> Path:
    """A model folder of an untrained network (for timing only)."""
    from pbts_drake.posenet.train import META_FILE, MODEL_FILE

    components = PREDICTED_COMPONENTS[feature]
    model = PoseNet(config, len(components))
    torch.save({k: v.contiguous() for k, v in model.state_dict().items()}, root / MODEL_FILE)
    ranges = {c: [-1.0, 1.0] for c in ("x", "y", "z", "alpha", "beta", "gamma")}
    (root / META_FILE).write_text(json.dumps({"feature": feature, "components": list(components),
                                              "label_ranges": ranges, "image_size": 128,
                                              "config": config.to_dict()}))
    return root


def run(model_dir: Path | None, feature: str, paper_repeats: int = 5, cpu_repeats: int = 20) -> dict:
    from pbts_drake.posenet.predictor import PosePredictor

    with tempfile.TemporaryDirectory() as tmp:
        if model_dir is None:
            model_dir = _untrained_model_dir(feature, CPU_DEFAULT[feature], Path(tmp))
        predictor = PosePredictor(model_dir)
        inference = inference_times(predictor)
        config = predictor.config
    n = len(PREDICTED_COMPONENTS[feature])
    cpu_step = train_step_time(CPU_DEFAULT[feature], n, 16, cpu_repeats)
    paper_step = train_step_time(PAPER[feature], n, 16, paper_repeats)
    return {
        "feature": feature,
        "model": str(model_dir),
        "model_config": config.to_dict(),
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "inference": inference,
        "train_step_batch16_s": {"cpu_default": cpu_step, "paper": paper_step},
        "paper_over_cpu_default": paper_step / cpu_step,
        "torch_version": torch.__version__,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m pbts_drake.posenet.benchmark", description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, help="trained model folder (default: an untrained CPU_DEFAULT network)")
    p.add_argument("--feature", choices=sorted(PREDICTED_COMPONENTS), default="surface")
    p.add_argument("--paper-repeats", type=int, default=5)
    p.add_argument("--out", type=Path, help="also write the results to this JSON file")
    args = p.parse_args(argv)
    result = run(args.model, args.feature, args.paper_repeats)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        WriteResultFile(args.out, text + "\n")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
