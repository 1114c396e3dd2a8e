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

from pbts_drake.apps.figures import CommandedAxisTilt, SweepSlopes
from pbts_drake.apps.paper import EXPERIMENTS, SETTLING_STEPS
from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.outputs import WriteAtomically

#: What differs from the paper and why, per experiment (our reading of the measured numbers).
DISCUSSION: dict[str, str] = {
    "sphere-directions": (
        "The depth stays within about 0.15 mm all the way out, where the paper's drifts to about "
        "0.4 mm as the tip turns horizontal: our gravity sag is small at these tilts (80 steps "
        "reach about 30 deg), and the surface PoseNet was trained on curved surfaces as well as "
        "the flat disk. Roll and pitch biases are a few tenths of a degree, in the paper a few "
        "degrees."),
    "sphere-yaw": "As in the paper, the circles close at the apex (to a few tenths of a mm).",
    "sphere-sweeps": (
        "Each true component follows its own reference with a slope near 1, the others staying "
        "within a few tenths; the paper's pitch deviation is smaller than its roll, ours is similar "
        "for both."),
    "disk": (
        "Depth and yaw within the paper's bounds (largest 0.12 mm and 1.7 deg). The horizontal "
        "position sits about 0.25 mm outward of the edge all the way round and reaches 0.38 mm, over "
        "the paper's 0.3 mm: the price of the edge PoseNet fine-tuned to hold the yaw over the r_x "
        "sweep (see below); the model trained on the paper's uniform data alone kept x within 0.28 mm "
        "but the depth 0.34 mm off."),
    "disk-sweeps": (
        "The true x follows r_x with a slope near 1 over the paper's range [-3, 2] mm, and z and yaw "
        "follow theirs. Over the r_x sweep the yaw stays within about 3.5 deg after the start, as in "
        "the paper; its largest value, at r_x = -2, is at step 10, the end of the start's transient. "
        "That needed an edge PoseNet fine-tuned on data taken in the servo's skin state (shear and "
        "twist at their friction limits), which is rare in the paper's uniform training data: the "
        "model trained on the uniform data alone let the yaw reach 8.2 deg at r_x = -1 "
        "(docs/tuning_edge_yaw.md). The yaw still wanders at the shallow contact of r_z = -2 mm and "
        "at the yaw reference of -10 deg."),
    "surfaces": (
        "All three traced. The wave's and head's steep flanks give the largest angular deviations "
        "(several degrees), where the surface curves faster than the PoseNet's training data did."),
    "planar-edges": (
        "As in the paper, full 3D control fails at the teardrop's point: the sensor rolls over the "
        "point, lies on its side and the wrist runs out of range (joint 5). Unlike the paper, the "
        "spiral is traced in 3D too: our model's inner tip is a 12.5 mm radius cap "
        "(sdf/objects/README.md), which the edge PoseNet follows; the paper's tip may be sharper."),
    "planar-edges-vertical": (
        "With the sensor kept vertical every planar contour is traced all the way round with the "
        "learned loop, as in the paper. The large yaw maxima are at the teardrop's point and the "
        "volute's corners, where the edge normal turns faster than the servo (it catches up within a "
        "few steps)."),
    "edges-3d": (
        "All three traced. The lid is traced about 2 mm inward of its rim: its top edge is rounded "
        "(5 mm radius), and the edge PoseNet, trained on the disk's square edge, reads the rounded "
        "profile as an edge further in than the ground truth's rim (where the top's tangent plane "
        "meets the wall). The wave edge's pitch is "
        "biased by several degrees where its top slopes."),
    "soft-brain": (
        "The brain is softer than the TacTip's skin (hydroelastic modulus 5e4 Pa against 1e5), so "
        "it takes two thirds of the shared deformation. The learned loop, trained on rigid objects, "
        "holds the sensed depth at 3 mm and so presses several millimetres further into the brain's "
        "undeformed surface than into a rigid object; the oracle (the geometric ground truth) holds "
        "3 mm. The paper does not report its depth on the brain."),
    "mounting-offset": (
        "As in the paper's Fig. 12c: with a 1.5 deg mounting error the arm does not know, the arm's "
        "sensor axis tilts 1.5 deg and the tilt's direction turns once round as the wrist goes round "
        "the disk, while the true sensor stays normal to the edge (the oracle: true roll and pitch "
        "within 0.13 deg). With the error entered as the TCP calibration there is no precession."),
    "posenet-accuracy": (
        "The shipped models meet the paper's MAE on every component, as the mean of three fresh test "
        "sets (seeds 1001-1003, not the training seed)."),
    "shear": (
        "A small study on the CPU (1500 training samples and 150 s of training each, against the "
        "paper's 5000 on a GPU): the network trained with the unlabelled displacement is better on "
        "test data with displacement, as the paper argues: 1.3-1.4 times in this run, 1.5-2 times in "
        "an earlier one (each training is time-limited, so the margin varies with the machine's load). The margin needs training to get "
        "far enough: with 1000 samples and 90 s each, both networks were undertrained and came out "
        "within 10 % of each other."),
}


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
    found = {name: json.loads((runs_dir / name / "results.json").read_text()) for name, e in EXPERIMENTS.items()
             if not e.beyond_paper and (runs_dir / name / "results.json").is_file()}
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
