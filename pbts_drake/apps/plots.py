"""Plots of servo runs (matplotlib, headless)."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Optional

import numpy as np
from matplotlib.figure import Figure

from pbts_drake.core.outputs import WriteAtomically
from pbts_drake.core.pose import COLUMN_SUFFIXES, COMPONENTS

_COLOURS = dict(zip(COMPONENTS, ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]))


def ReadTrajectory(path: Path) -> dict[str, np.ndarray]:
    """trajectory.csv as columns of floats (NaN for empty cells); ``feature`` as names."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {key: np.array([r[key] for r in rows]) if key == "feature"
            else np.array([float(r[key]) if r[key] != "" else np.nan for r in rows]) for key in rows[0]}


def PlotDeviations(trajectory_csv: Path, out_png: Path, summary: Optional[dict] = None) -> Path:
    """Ground-truth pose components (solid) and estimates (dotted) against step, as the paper's
    deviation figures: translations in mm on top, rotations in degrees below."""
    data = ReadTrajectory(Path(trajectory_csv))
    fig = Figure(figsize=(8, 6))
    ax_t, ax_r = fig.subplots(2, 1, sharex=True)
    predicted = set(summary["predicted_components"]) if summary else set(COMPONENTS)
    if data:
        steps = data["step"]
        for comp, suffix in zip(COMPONENTS, COLUMN_SUFFIXES):
            if comp not in predicted:
                continue
            ax = ax_t if suffix.endswith("_mm") else ax_r
            ax.plot(steps, data[f"true_{suffix}"], color=_COLOURS[comp], label=f"{comp} true")
            ax.plot(steps, data[f"est_{suffix}"], color=_COLOURS[comp], linestyle=":", label=f"{comp} estimated")
    ax_t.set_ylabel("deviation (mm)")
    ax_r.set_ylabel("deviation (deg)")
    ax_r.set_xlabel("control step")
    for ax in (ax_t, ax_r):
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize=8)
    if summary:
        on = Path(summary["object"]).name if summary.get("object") else "an unmodelled stimulus"
        fig.suptitle(f"{summary['feature']} servo on {on}, "
                     f"reference {tuple(round(v, 2) for v in summary['reference'])}")
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=110)
    return WriteAtomically(Path(out_png), png.getvalue())
