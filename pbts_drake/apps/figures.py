"""The paper's figures, drawn from an experiment's ``results.json`` and its runs' trajectories.

- :func:`TrajectoriesFigure`: 3D sensor paths with the predicted surface normals (z, red) and
  edge normals (x, blue), over the true contact path (grey) (Figs 11a, 12a, 14-16);
- :func:`SphereDirectionsFigure`: the sphere's 8 directions: paths, deviations against step, and
  mean +- s.d. against the direction phi (Fig. 11);
- :func:`SweepFigure`: mean +- s.d. of each true pose component against each swept reference
  component, with the fitted slope (Figs 10, 13);
- :func:`MountingOffsetFigure`: the commanded sensor axis's tilt round the disk (Fig. 12c);
- :func:`AccuracyFigure`, :func:`ShearFigure`: PoseNet test MAE beside the paper's.

Each returns the PNG files it wrote (atomically; an earlier one is kept unless ``overwrite``).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.outputs import CheckOutputPath, WriteAtomically
from pbts_drake.core.pose import COLUMN_SUFFIXES, COMPONENTS, PREDICTED_COMPONENTS, UNITS, to_transform

COLOURS = {"x": "tab:blue", "y": "tab:olive", "z": "tab:red", "alpha": "tab:orange", "beta": "tab:green",
           "gamma": "tab:purple"}
SETTLE = 10


def _save(fig, path: Path, overwrite: bool) -> Path:
    CheckOutputPath(path, overwrite)
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=100)
    return WriteAtomically(path, png.getvalue())


def _poses(data: dict, prefix: str) -> np.ndarray:
    return np.stack([data[f"{prefix}_{s}"] for s in COLUMN_SUFFIXES], axis=1)


def _path_and_normals(run: dict, every: int):
    """Sensor positions (mm, B), and every ``every`` steps the estimated contact frame's z and x
    axes in B (the predicted surface and edge normals), and the true contact points (mm, B)."""
    data = ReadTrajectory(Path(run["folder"]) / "trajectory.csv")
    if not data:
        return None
    bs, est, true = _poses(data, "bs"), _poses(data, "est"), _poses(data, "true")
    points, normals, contact = bs[:, :3], [], []
    for k in range(len(bs)):
        X_BS = to_transform(bs[k])
        if k % every == 0 and np.all(np.isfinite(est[k])):
            R_BF = (X_BS @ to_transform(est[k]).inverse()).rotation().matrix()
            normals.append((bs[k, :3], R_BF[:, 2], R_BF[:, 0]))
        if np.all(np.isfinite(true[k])):
            contact.append((X_BS @ to_transform(true[k]).inverse()).translation() * 1e3)
    return points, normals, np.array(contact).reshape(-1, 3)


def _draw_3d(ax, run: dict, every: int = 10, length: float = 8.0, label: bool = True) -> None:
    drawn = _path_and_normals(run, every)
    if drawn is None:
        return
    points, normals, contact = drawn
    if len(contact):
        ax.plot(*contact.T, color="0.6", linewidth=2.5, alpha=0.6, label="true contact" if label else None)
    ax.plot(*points.T, color="k", linewidth=1, label="sensor" if label else None)
    for i, (p, z, x) in enumerate(normals):
        ax.quiver(*p, *(length * z), color="red", linewidth=0.8, label="surface normal" if label and i == 0 else None)
        if run["feature"] == "edge":
            ax.quiver(*p, *(length * x), color="blue", linewidth=0.8,
                      label="edge normal" if label and i == 0 else None)
    _equal_axes(ax, points)


def _equal_axes(ax, points: np.ndarray) -> None:
    centre, half = points.mean(axis=0), max(np.ptp(points, axis=0).max() / 2, 10.0)
    for set_lim, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
        set_lim(c - half, c + half)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")


def _run_title(run: dict) -> str:
    state = "traced" if run["traced"] else f"stopped at step {run['steps_recorded']}"
    return f"{run['name']}: {state}"


def TrajectoriesFigure(results: dict, folder: Path, overwrite: bool = False) -> list[Path]:
    runs = results["runs"]
    columns = min(len(runs), 4)
    rows = int(np.ceil(len(runs) / columns))
    fig = Figure(figsize=(4.2 * columns, 4.0 * rows))
    for i, run in enumerate(runs):
        ax = fig.add_subplot(rows, columns, i + 1, projection="3d")
        _draw_3d(ax, run, every=max(1, run["steps_recorded"] // 40), label=i == 0)
        ax.set_title(_run_title(run), fontsize=9)
    fig.legend(loc="lower center", ncol=4, fontsize=7, frameon=False)
    fig.suptitle(results["title"])
    return [_save(fig, folder / "trajectories.png", overwrite)]


def _deviation_axes(fig, spec, run: dict, components) -> None:
    data = ReadTrajectory(Path(run["folder"]) / "trajectory.csv")
    if not data:
        return
    reference = dict(zip(COMPONENTS, run["reference"]))
    for ax, unit in zip(spec, ("mm", "deg")):
        for c, u in zip(COMPONENTS, UNITS):
            if c in components and u == unit:
                ax.plot(data["step"], data[f"true_{c}_{u}"] - reference[c], color=COLOURS[c], linewidth=0.8)


def SphereDirectionsFigure(results: dict, folder: Path, overwrite: bool = False) -> list[Path]:
    runs = results["runs"]
    fig = Figure(figsize=(15, 4.5))
    ax3d = fig.add_subplot(1, 4, 1, projection="3d")
    for i, run in enumerate(runs):
        _draw_3d(ax3d, run, every=10, length=6, label=i == 0)
    ax3d.set_title("(a) paths and predicted normals", fontsize=9)
    ax_t, ax_r = fig.add_subplot(1, 4, 2), fig.add_subplot(1, 4, 3)
    for run in runs:
        _deviation_axes(fig, (ax_t, ax_r), run, PREDICTED_COMPONENTS["surface"])
    ax_t.set(title="(c) z deviation", xlabel="step", ylabel="mm")
    ax_r.set(title="(c) alpha (orange), beta (green) deviation", xlabel="step", ylabel="deg")
    ax_phi = fig.add_subplot(1, 4, 4)
    phis = [run["swept"]["value"] for run in runs]
    for key in runs[0]["deviation_after_settling"]:
        c = key.split("_")[0]
        means = [run["deviation_after_settling"][key]["mean"] for run in runs]
        stds = [run["deviation_after_settling"][key]["std"] for run in runs]
        ax_phi.errorbar(phis, means, yerr=stds, color=COLOURS[c], marker="o", capsize=3, label=key)
    ax_phi.set(title="mean +- s.d. after settling", xlabel="phi (deg)")
    ax_phi.legend(fontsize=8)
    for ax in (ax_t, ax_r, ax_phi):
        ax.grid(True, alpha=0.3)
    fig.suptitle(results["title"])
    fig.tight_layout()
    return [_save(fig, folder / "sphere_directions.png", overwrite)]


def SweepSlopes(results: dict) -> dict[str, dict]:
    """Per swept component: the least-squares slope of its true mean against its reference, and
    the largest spread of the other components' means over the sweep."""
    slopes = {}
    for component in dict.fromkeys(r["swept"]["component"] for r in results["runs"]):
        runs = [r for r in results["runs"] if r["swept"]["component"] == component and r["true_after_settling"]]
        key = next((k for k in runs[0]["true_after_settling"] if k.split("_")[0] == component), None) if runs else None
        points = [(r["swept"]["value"], r["true_after_settling"][key]["mean"]) for r in runs
                  if key and r["true_after_settling"][key]["mean"] is not None]
        if len(points) >= 2:
            x, y = np.array(points).T
            slopes[component] = {"slope": float(np.polyfit(x, y, 1)[0]), "n": len(points)}
    return slopes


def SweepFigure(results: dict, folder: Path, overwrite: bool = False) -> list[Path]:
    swept = list(dict.fromkeys(r["swept"]["component"] for r in results["runs"]))
    slopes = SweepSlopes(results)
    fig = Figure(figsize=(4.5 * len(swept), 7))
    axes = fig.subplots(2, len(swept), squeeze=False)
    for j, component in enumerate(swept):
        runs = [r for r in results["runs"] if r["swept"]["component"] == component]
        values = [r["swept"]["value"] for r in runs]
        for key in runs[0]["true_after_settling"]:
            c = key.split("_")[0]
            ax = axes[0 if key.endswith("_mm") else 1, j]
            means = [r["true_after_settling"].get(key, {}).get("mean") for r in runs]
            stds = [r["true_after_settling"].get(key, {}).get("std") for r in runs]
            keep = [i for i, m in enumerate(means) if m is not None]
            ax.errorbar([values[i] for i in keep], [means[i] for i in keep], yerr=[stds[i] for i in keep],
                        color=COLOURS[c], marker="o", capsize=3, label=key)
        if component in slopes:
            unit = "mm" if component in ("x", "y", "z") else "deg"
            ax = axes[0 if unit == "mm" else 1, j]
            ax.plot(values, values, color="0.5", linestyle=":", label="true = reference")
            axes[0, j].set_title(f"r_{component} sweep: slope {slopes[component]['slope']:.2f}", fontsize=9)
        for ax in axes[:, j]:
            ax.set_xlabel(f"reference r_{component}")
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)
    axes[0, 0].set_ylabel("true pose after settling (mm)")
    axes[1, 0].set_ylabel("true pose after settling (deg)")
    fig.suptitle(results["title"])
    fig.tight_layout()
    return [_save(fig, folder / "sweeps.png", overwrite)]


def CommandedAxisTilt(run: dict) -> np.ndarray:
    """Per step, the (x, y) components (deg) of the arm's sensor axis tilt from the start's: the
    horizontal part of R_B,start^T z_S, in degrees."""
    data = ReadTrajectory(Path(run["folder"]) / "trajectory.csv")
    bs = _poses(data, "bs")
    R0 = to_transform(bs[0]).rotation().matrix()
    z0 = R0[:, 2]
    tilts = []
    for pose in bs:
        z = to_transform(pose).rotation().matrix()[:, 2]
        tilts.append(np.degrees(np.arcsin(np.clip(z - z0 * (z @ z0), -1, 1)))[:2])
    return np.array(tilts)


def MountingOffsetFigure(results: dict, folder: Path, overwrite: bool = False) -> list[Path]:
    fig = Figure(figsize=(11, 4))
    axes = fig.subplots(1, 2)
    for run in results["runs"]:
        tilt = CommandedAxisTilt(run)
        line = "-" if "uncalibrated" in run["name"] else ":"
        if "uncalibrated" in run["name"]:  # the precession: the tilt's two components in B
            axes[0].plot(tilt[:, 0], label=f"{run['name']}: x")
            axes[0].plot(tilt[:, 1], label=f"{run['name']}: y")
        else:
            axes[0].plot(np.hypot(*tilt.T), linestyle=line, label=f"{run['name']}: |tilt|")
        data = ReadTrajectory(Path(run["folder"]) / "trajectory.csv")
        true_tilt = np.degrees(np.arccos(np.cos(np.radians(data["true_alpha_deg"]))
                                         * np.cos(np.radians(data["true_beta_deg"]))))
        axes[1].plot(true_tilt, linestyle=line, label=run["name"])
    axes[0].set(title="arm's sensor axis: tilt from the start, in B (deg)", xlabel="step")
    axes[1].set(title="true sensor tilt from the edge's normal (deg)", xlabel="step")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(results["title"])
    fig.tight_layout()
    return [_save(fig, folder / "mounting_offset.png", overwrite)]


def _bars(ax, keys, ours, paper, title, spread=None) -> None:
    x = np.arange(len(keys))
    ax.bar(x - 0.2, [ours[k] for k in keys], 0.4, label="ours", color="tab:blue")
    ax.bar(x + 0.2, [paper.get(k, np.nan) for k in keys], 0.4, label="paper", color="0.6")
    if spread:
        for i, k in enumerate(keys):
            ax.plot([x[i] - 0.2] * len(spread[k]), spread[k], "k.", markersize=4)
    ax.set_xticks(x, keys, rotation=30, fontsize=8)
    ax.set_title(title, fontsize=9)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)


def AccuracyFigure(results: dict, folder: Path, overwrite: bool = False) -> list[Path]:
    fig = Figure(figsize=(10, 4))
    axes = fig.subplots(1, 2)
    for ax, (feature, r) in zip(axes, results["features"].items()):
        keys = list(r["mae_mean"])
        spread = {k: [s["mae"][k] for s in results["sets"] if s["feature"] == feature] for k in keys}
        _bars(ax, keys, r["mae_mean"], r["paper_mae"], f"{feature}: test MAE, mean of {len(results['seeds'])} "
              f"sets of {results['n_per_set']}", spread)
    fig.tight_layout()
    return [_save(fig, folder / "accuracy.png", overwrite)]


def ShearFigure(results: dict, folder: Path, overwrite: bool = False) -> list[Path]:
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    keys = list(results["with_displacement"])
    _bars(ax, keys, results["with_displacement"], results["without_displacement"],
          "test MAE on data with displacement")
    ax.legend(["trained with displacement", "trained without"], fontsize=8)
    fig.tight_layout()
    return [_save(fig, folder / "shear.png", overwrite)]
