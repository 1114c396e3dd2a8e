"""Alternating runs of the learned servo step in two checkouts of this project (old and new code).

    python scripts/compare_step.py OLD_CHECKOUT NEW_CHECKOUT [--pairs 5] [--steps 60] [--out FILE.json]
                                   [--old-models DIR] [--new-models DIR]

Each run is a fresh process with the checkout first on ``PYTHONPATH``: it builds the learned loop
(sensor, PoseNet, controller, kinematic arm; no recorder) for the sphere and the disk, steps it 10
times to warm up, then times each of the next ``--steps`` steps and takes their median (robust to
the odd stall of a shared machine). Runs alternate old, new, old, new, ... so that a change of
load hits both alike; the medians over the pairs and the new/old ratio are printed. This is how a
speed path is judged (docs/performance.md). ``--old-models`` / ``--new-models``: a folder holding
``surface/`` and ``edge/`` model folders that side's loops use instead of the checkout's shipped
models (the same checkout twice then compares two pairs of models).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

CHILD = r"""
import json, statistics, sys, time
import torch
torch.set_num_threads(1)
import pbts_drake
from pydrake.systems.analysis import Simulator
from pbts_drake.servo.builder import BuildServoDiagram
from pbts_drake.core.paths import scenarios_file
from pbts_drake.servo.scenario import LoadScenario, PoseNet
steps = int(sys.argv[1])
models = sys.argv[2] if len(sys.argv) > 2 else None
result = {"package": pbts_drake.__file__}
for name, feature in (("sphere", "surface"), ("disk", "edge")):
    scenario = LoadScenario(filename=scenarios_file(), scenario_name=name)
    scenario.experiment.estimator = PoseNet(model=f"{models}/{feature}" if models else None)
    scenario.experiment.recording.contact_force = False
    scenario.experiment.steps = steps + 12
    period = scenario.experiment.period_sec
    servo = BuildServoDiagram(scenario, record=False)
    simulator = Simulator(servo.diagram)
    simulator.Initialize()
    simulator.AdvanceTo(10 * period)
    times = []
    for k in range(11, 11 + steps):
        start = time.perf_counter()
        simulator.AdvanceTo(k * period)
        times.append(time.perf_counter() - start)
    result[name] = statistics.median(times) * 1e3
print(json.dumps(result))
"""


def _run(checkout: Path, steps: int, models: "Path | None" = None) -> dict:
    env = dict(os.environ, PYTHONPATH=str(checkout), OMP_NUM_THREADS="1")
    extra = [str(models.resolve())] if models else []
    done = subprocess.run([sys.executable, "-c", CHILD, str(steps), *extra], env=env, check=True,
                          capture_output=True, text=True, cwd=checkout)
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if not Path(result.pop("package")).resolve().is_relative_to(checkout.resolve()):
        raise RuntimeError(f"{checkout}: the child imported pbts_drake from elsewhere")
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--steps", type=int, default=60, help="timed steps per scenario (the sphere's arc allows about 80)")
    parser.add_argument("--out", type=Path)
    parser.add_argument("--old-models", type=Path, help="surface/ and edge/ models for the old side's loops")
    parser.add_argument("--new-models", type=Path, help="surface/ and edge/ models for the new side's loops")
    args = parser.parse_args(argv)
    runs = {"old": [], "new": []}
    for _ in range(args.pairs):
        runs["old"].append(_run(args.old, args.steps, args.old_models))
        runs["new"].append(_run(args.new, args.steps, args.new_models))
    summary = {"old": str(args.old), "new": str(args.new), "pairs": args.pairs, "runs": runs,
               "old_models": str(args.old_models or "shipped"), "new_models": str(args.new_models or "shipped")}
    for name in ("sphere", "disk"):
        old = statistics.median(r[name] for r in runs["old"])
        new = statistics.median(r[name] for r in runs["new"])
        summary[name] = {"old_ms": old, "new_ms": new, "new_over_old": new / old}
        print(f"{name}: old {old:.3f} ms, new {new:.3f} ms, new/old {new / old:.3f}")
    if args.out:
        args.out.write_text(json.dumps(summary, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
