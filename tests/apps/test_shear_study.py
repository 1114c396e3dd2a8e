"""`pbts shear-study` at a tiny size: both datasets, both models, the comparison written."""

import csv
import json

import numpy as np

from pbts_drake.apps.shear_study import ShearStudy


def test_shear_study_trains_with_and_without_displacement(tmp_path):
    results = ShearStudy("surface", tmp_path, n_train=12, n_val=6, n_test=6, time_limit_s=0.5)
    saved = json.loads((tmp_path / "shear_study.json").read_text())
    assert saved == results
    for name in ("with_displacement", "without_displacement"):
        assert set(results[name]) == {"z_mm", "alpha_deg", "beta_deg"}
        assert all(np.isfinite(v) and v > 0 for v in results[name].values())
        assert (tmp_path / f"model_{name}" / "model.pt").is_file()
    assert results["ratio_without_to_with"]["z_mm"] == results["without_displacement"]["z_mm"] / \
        results["with_displacement"]["z_mm"]

    def displacements(folder):
        with open(tmp_path / folder / "labels.csv", newline="") as f:
            return np.array([[float(r[k]) for k in ("dx_mm", "dy_mm", "dalpha_deg")] for r in csv.DictReader(f)])

    assert np.all(displacements("data_without_displacement") == 0)
    assert np.any(displacements("data_with_displacement") != 0)
    assert np.any(displacements("test_with_displacement") != 0)
