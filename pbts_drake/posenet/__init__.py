"""PoseNet learning: dataset, model, training, evaluation and hyperparameter search.

Plain PyTorch (plus OpenCV for reading images and Optuna for the search): nothing in this
package imports Drake, so a model can be trained or evaluated on a machine without it, and the
Drake-side pose estimator only needs :class:`~pbts_drake.posenet.predictor.PosePredictor`.

Poses at this boundary are the paper's 6-vectors ``(x, y, z [mm]; alpha, beta, gamma [deg])``
(extrinsic xyz Euler angles), the same convention as :mod:`pbts_drake.core.pose`.

Modules (imported lazily so that ``import pbts_drake.posenet`` stays cheap):

- :mod:`~pbts_drake.posenet.dataset`: the dataset folder format, ``load_dataset``,
  ``LabelScaler``, ``split``.
- :mod:`~pbts_drake.posenet.model`: ``PoseNetConfig``, the ``PAPER`` and ``CPU_DEFAULT``
  presets, ``PoseNet``.
- :mod:`~pbts_drake.posenet.train`: ``train`` (Adam, MSE or MAE, early stopping, LR on plateau).
- :mod:`~pbts_drake.posenet.predictor`: ``PosePredictor`` (trained model -> 6-vectors).
- :mod:`~pbts_drake.posenet.evaluate`: ``evaluate`` and the paper's accuracy table.
- :mod:`~pbts_drake.posenet.search`: Optuna TPE search over activation/dropout/L1/L2/LR.
- :mod:`~pbts_drake.apps.learning_cli`: argparse pieces for ``pbts train`` and ``pbts search``.
"""

import numpy as np

from pbts_drake.core.pose_vector import COMPONENTS, PREDICTED_COMPONENTS, UNITS  # noqa: F401  (no Drake there)

#: ``{component: "component_unit"}``, e.g. ``{"z": "z_mm", "alpha": "alpha_deg"}``.
COLUMN_NAMES: dict[str, str] = {c: f"{c}_{u}" for c, u in zip(COMPONENTS, UNITS)}

#: A trained model folder's files: the weights, their description and the loss curves.
MODEL_FILE = "model.pt"
META_FILE = "meta.json"
LOSS_FIGURE = "loss.png"
MODEL_OUTPUTS: tuple[str, ...] = (MODEL_FILE, META_FILE, LOSS_FIGURE)

#: The optional labels.csv columns after the displacement: the skin's shear (mm, in S) and twist
#: (deg) at capture, which the simulated collection records.
SKIN_COLUMNS: tuple[str, ...] = ("shear_x_mm", "shear_y_mm", "twist_deg")
#: The last labels.csv columns: the arm's measured sensor pose in B at capture (mm, deg), a record
#: of where each image was taken (not a training target).
MEASURED_COLUMNS: tuple[str, ...] = tuple(f"bs_{c}_{u}" for c, u in zip(COMPONENTS, UNITS))


def as_mirror_average(value) -> "bool | str | None":
    """``value`` as a PoseNet test-time mirroring choice: False (one image), "pair" (the image and
    its mirror through all the feature's mirrors), True (every mirror), or None (the model's
    default); ValueError for anything else. (Here, torch-free, so that scenarios check it too.)"""
    if value is None or (isinstance(value, str) and value == "pair"):
        return value
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise ValueError(f"mirror_average must be false, true, \"pair\" or null (the model's default), got {value!r}")


__all__ = ["COMPONENTS", "UNITS", "COLUMN_NAMES", "PREDICTED_COMPONENTS", "SKIN_COLUMNS", "MEASURED_COLUMNS",
           "as_mirror_average"]
