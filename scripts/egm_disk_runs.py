"""The learned velocity loop round the disk over the EGM emulator, run after run.

Each run starts ``pbts egm-emulator`` on loopback (250 Hz, ``--latency-ms``, ``--jitter-ms``,
``--loss``, its own ``--seed``), runs ``pbts servo --robot egm://...`` against it, stops the
emulator and prints a Markdown row: status, loop closure, the largest x, z and yaw deviations
after settling, the driver's loss and worst extra delay. Usage::

    python scripts/egm_disk_runs.py --out runs/egm [--runs 5] [--first-seed 0] [--speed 20]
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import subprocess
import sys
from pathlib import Path

from pbts_drake.apps.paper import MaxAbsDeviation

DISK_START = "405,0,197,0,0,0"


def _pbts() -> list[str]:
    return [sys.executable, "-m", "pbts_drake.apps.cli"]


def _wait_for_line(process: subprocess.Popen, pattern: str) -> None:
    for line in process.stderr:
        if pattern in line:
            return
    raise RuntimeError(f"the emulator ended before it logged {pattern!r}")


def run_once(args: argparse.Namespace, seed: int, out: Path) -> str:
    emulator = subprocess.Popen(
        _pbts() + ["egm-emulator", "--sensor", f"127.0.0.1:{args.port}", "--latency-ms", str(args.latency_ms),
                   "--jitter-ms", str(args.jitter_ms), "--loss", str(args.loss), "--seed", str(seed),
                   "--start", DISK_START, "--report", str(out / "emulator.json")],
        stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_line(emulator, "press Ctrl-C to stop")
        servo = subprocess.run(
            _pbts() + ["servo", "--robot", f"egm://127.0.0.1:{args.port}", "--feature", "edge", "--estimator",
                       "posenet", "--control", "velocity", "--speed", str(args.speed), "--steps", str(args.steps),
                       "--out", str(out), "--overwrite"],
            capture_output=True, text=True)
    finally:
        emulator.send_signal(signal.SIGTERM)
        emulator.communicate(timeout=30)
    (out / "servo.log").write_text(servo.stderr)
    summary = json.loads((out / "summary.json").read_text())
    worst = MaxAbsDeviation(out, summary["reference"], summary["predicted_components"])
    link = re.search(r"lost \(([0-9.]+) %\).*worst extra delay ([0-9.]+) ms", servo.stderr)
    loss, delay = link.groups() if link else ("?", "?")
    return (f"| {seed} | {summary['status']} | {summary['loop_closed_at_step']} | {worst['x_mm']:.3f} | "
            f"{worst['z_mm']:.3f} | {worst['gamma_deg']:.2f} | {loss} | {delay} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--speed", type=float, default=20.0, help="mm/s")
    parser.add_argument("--steps", type=int, default=180)
    parser.add_argument("--latency-ms", type=float, default=4.0)
    parser.add_argument("--jitter-ms", type=float, default=1.0)
    parser.add_argument("--loss", type=float, default=0.01)
    parser.add_argument("--port", type=int, default=6510)
    args = parser.parse_args()
    print("| seed | status | loop closed at step | x mm | z mm | yaw deg | lost % | worst extra delay ms |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|")
    for k in range(args.runs):
        seed = args.first_seed + k
        out = args.out / f"seed{seed}_run{k}"
        out.mkdir(parents=True, exist_ok=True)
        print(run_once(args, seed, out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
