"""``docs/results.md``: every experiment's numbers beside the paper's, its figure, and the differences.

Generated from the ``results.json`` files of ``pbts experiment all`` (its ``--report`` option).
The figures are copied next to the report (``results/NAME_*.png``) so that it can be committed
without the runs. What differs from the paper, and why, is our reading of the numbers:
:data:`DISCUSSION`, kept here beside the code that produces them.
"""

from __future__ import annotations

import json
import platform
import shutil
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from pbts_drake.experiments.figures import CommandedAxisTilt, SweepSlopes
from pbts_drake.experiments.paper import EXPERIMENTS, SETTLING_STEPS
from pbts_drake.experiments.plots import ReadTrajectory
from pbts_drake.outputs import WriteAtomically

#: What differs from the paper and why, per experiment (our reading of the measured numbers).
DISCUSSION: dict[str, str] = {}


def _fmt(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _deviation_cells(run: dict) -> str:
    cells = []
    for key, stats in run["deviation_after_settling"].items():
        worst = run["max_abs_deviation_after_settling"].get(key)
        cells.append(f"{key} {_fmt(stats['mean'])} ± {_fmt(stats['std'])} (max {_fmt(worst)})")
    return "; ".join(cells)


def _runs_table(results: dict) -> list[str]:
    lines = ["| run | traced | steps | deviation after settling: mean ± s.d. (max abs) | stopped by |",
             "|---|---|---|---|---|"]
    for run in results["runs"]:
        stopped = (run["stopped_by"] or "").replace("|", "/")[:120]
        lines.append(f"| {run['name']} | {'yes' if run['traced'] else 'no'} | {run['steps_recorded']}/"
                     f"{run['steps_requested']} | {_deviation_cells(run)} | {stopped} |")
    return lines


def _extra(name: str, results: dict) -> list[str]:
    """The experiment's own figures of merit."""
    if name.endswith("sweeps"):
        slopes = SweepSlopes(results)
        return ["Slopes of each true component against its own reference: "
                + ", ".join(f"r_{c} {s['slope']:.2f}" for c, s in slopes.items()) + "."]
    if name == "sphere-yaw":
        return ["Loop closure (nearest return to the start after leaving it by 20 mm): "
                + ", ".join(f"{r['name']} {_fmt(r.get('loop_closure_mm'))} mm" for r in results["runs"]) + "."]
    if name == "mounting-offset":
        lines = []
        for run in results["runs"]:
            tilt = CommandedAxisTilt(run)
            turned = np.degrees(np.unwrap(np.arctan2(tilt[:, 1], tilt[:, 0])))
            magnitude = np.hypot(*tilt.T)[SETTLING_STEPS:]
            lines.append(f"- {run['name']}: the arm's sensor axis tilts {magnitude.min():.2f}-{magnitude.max():.2f} deg "
                         f"from the start's, its direction turning {abs(turned[-1] - turned[SETTLING_STEPS]):.0f} deg "
                         "round the disk.")
        return lines
    if name == "planar-edges-vertical":
        tilts = []
        for run in results["runs"]:
            data = ReadTrajectory(Path(run["folder"]) / "trajectory.csv")
            tilt = np.degrees(np.arccos(np.clip(np.cos(np.radians(data["bs_alpha_deg"]))
                                                * np.cos(np.radians(data["bs_beta_deg"])), -1, 1)))
            tilts.append(f"{run['name']} {tilt.max():.4f} deg")
        return ["Largest tilt of the sensor axis from vertical: " + ", ".join(tilts) + "."]
    if name == "posenet-accuracy":
        lines = ["| feature | component | ours (mean of the sets) | each set | paper |", "|---|---|---|---|---|"]
        for feature, r in results["features"].items():
            for key, mean in r["mae_mean"].items():
                each = ", ".join(f"{s['mae'][key]:.3f}" for s in results["sets"] if s["feature"] == feature)
                lines.append(f"| {feature} | {key} | {mean:.3f} | {each} | {r['paper_mae'].get(key, '-')} |")
        return [f"Seeds {results['seeds']}, {results['n_per_set']} samples each.", ""] + lines
    if name == "shear":
        keys = list(results["with_displacement"])
        return ["| component | trained with displacement | without | ratio |", "|---|---|---|---|"] + [
            f"| {k} | {results['with_displacement'][k]:.3f} | {results['without_displacement'][k]:.3f} | "
            f"{results['ratio_without_to_with'][k]:.2f} |" for k in keys]
    return []


def WriteReport(runs_dir: Path, report: Path) -> Path:
    """Writes ``report`` from ``runs_dir/*/results.json``, copying the figures beside it."""
    runs_dir, report = Path(runs_dir), Path(report)
    figures_dir = report.parent / "results"
    figures_dir.mkdir(parents=True, exist_ok=True)
    found = {name: json.loads((runs_dir / name / "results.json").read_text()) for name in EXPERIMENTS
             if (runs_dir / name / "results.json").is_file()}
    if not found:
        raise ValueError(f"{runs_dir} holds no experiment results (run `pbts experiment all --out {runs_dir}`)")
    total = sum(r["wall_time_s"] for r in found.values())
    first = next(iter(found.values()))
    lines = ["# Results: the paper's experiments", "",
             f"Generated by `pbts experiment all --report {report}` on {datetime.now(timezone.utc):%Y-%m-%d} "
             f"({platform.processor() or platform.machine()}, estimator `{first['estimator']}`"
             f"{', quick' if first['quick'] else ''}); the experiments took {total / 60:.1f} min in all. "
             "Deviations are the true pose minus the reference, in mm and degrees, after the first 10 steps.", ""]
    for name, results in found.items():
        lines += [f"## {results['title']} (`{name}`)", "", f"**Paper:** {results['paper']}.", ""]
        if "runs" in results:
            lines += [f"Traced {results['traced']}; {results['wall_time_s']:.0f} s.", ""] + _runs_table(results)
        lines += [""] + _extra(name, results)
        for figure in results.get("figures", []):
            target = figures_dir / f"{name}_{Path(figure).name}"
            shutil.copyfile(figure, target)
            lines += ["", f"![{name}](results/{target.name})"]
        if name in DISCUSSION:
            lines += ["", f"**What differs, and why:** {DISCUSSION[name]}"]
        lines.append("")
    return WriteAtomically(report, "\n".join(lines))
