"""Records a servo run once per control step, and appends each row to its CSV as it is made.

A run on a real arm may end at any step (a fault, Ctrl-C, a kill): a row that is written the
moment it is sampled is never lost, and one a full disk refuses is cut off whole (a
:class:`~pbts_drake.core.outputs.LineWriter`). The recorder samples at the control period (and
at initialisation), after the step's updates, as Drake's vector loggers do, and keeps its log
in the Context, as they do: each fresh context starts an empty log.
"""

from __future__ import annotations

import copy
import math
from typing import Optional, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, EventStatus, LeafContext, LeafSystem

from pbts_drake.core.outputs import LineWriter
from pbts_drake.core.pose import COLUMN_SUFFIXES, from_transform, si_to_pose6

#: The recorded 6-vectors (mm, deg), in column order: measured pose, estimate, truth, error, correction.
PREFIXES = ("bs", "est", "true", "err", "u")
TRAJECTORY_COLUMNS = ["step", "t_s"] + [f"{p}_{s}" for p in PREFIXES for s in COLUMN_SUFFIXES] + ["force_n",
                                                                                                   "feature"]


class TrajectoryLog:
    """The rows of a run: kept in memory and, once given a file, written one by one.

    At most ``max_rows`` are kept (the steps a run asked for). ``feature`` is the name of the
    feature each step servoed on."""

    def __init__(self, max_rows: Optional[int] = None):
        self._lines: Optional[LineWriter] = None
        self._max_rows = max_rows
        self._t: list[float] = []
        self._values: dict[str, list] = {name: [] for name in PREFIXES + ("force", "feature")}

    def __deepcopy__(self, memo) -> "TrajectoryLog":
        """A copy of the rows that writes nowhere (a context's copy must not write into the file)."""
        duplicate = TrajectoryLog(self._max_rows)
        duplicate._t = list(self._t)
        duplicate._values = copy.deepcopy(self._values, memo)
        return duplicate

    def WriteTo(self, lines: LineWriter) -> None:
        """Writes the header (and any rows so far) to ``lines``, and each later row as it comes."""
        self._lines = lines
        lines.WriteRow(TRAJECTORY_COLUMNS)
        for k, t in enumerate(self._t):
            self._write(k, t, {p: self._values[p][k] for p in PREFIXES}, self._values["force"][k],
                        self._values["feature"][k])

    def __len__(self) -> int:
        return len(self._t)

    def Append(self, t: float, sample: dict[str, np.ndarray], force: Optional[float], feature: str = "") -> None:
        """Adds one step (6-vectors in mm/deg by prefix; NaN where unknown) and writes it out."""
        if self._max_rows is not None and len(self._t) >= self._max_rows:
            return
        if self._lines is not None:  # first: a row the disk refuses is not kept in memory either
            self._write(len(self._t), t, sample, force, feature)
        self._t.append(t)
        for prefix in PREFIXES:
            self._values[prefix].append(sample[prefix])
        self._values["force"].append(math.nan if force is None else force)
        self._values["feature"].append(feature)

    def _write(self, step: int, t: float, sample: dict[str, np.ndarray], force: Optional[float],
               feature: str) -> None:
        row = [step, f"{t:.6f}"]
        for prefix in PREFIXES:
            row += ["" if math.isnan(v) else f"{v:.6f}" for v in sample[prefix]]
        row.append("" if force is None or math.isnan(force) else f"{force:.4f}")
        row.append(feature)
        self._lines.WriteRow(row)

    def Last(self, prefix: str) -> Optional[np.ndarray]:
        """The newest row's 6-vector of ``prefix`` (mm, deg; NaN where unknown), or None before the first."""
        return np.asarray(self._values[prefix][-1], dtype=float) if self._t else None

    def Recorded(self) -> dict[str, np.ndarray]:
        """The rows as arrays: ``t`` (n,), each prefix (n, 6), ``feature`` (n,) names, and ``force``
        (n,) if it was sensed."""
        n = len(self._t)
        recorded = {"t": np.array(self._t)}
        for prefix in PREFIXES:
            recorded[prefix] = np.array(self._values[prefix], dtype=float).reshape(n, 6)
        recorded["feature"] = np.array(self._values["feature"], dtype=str)
        force = np.array(self._values["force"], dtype=float)
        if n and not np.all(np.isnan(force)):
            recorded["force"] = force
        return recorded


class TrajectoryRecorder(LeafSystem):
    """Samples the servo's poses at ``period_sec`` into the :class:`TrajectoryLog` of its context
    (``GetLog``), at most ``max_rows`` of them (None: no bound).

    ``X_FS_true_vector`` (SI 6-vector) and ``contact_force`` (N, 3) may be left unconnected: no
    ground truth (no modelled object), no force (a real sensor). ``feature_index`` picks the
    recorded feature name out of ``feature_names`` (unconnected: the first).

    .. pydrake_system::

        name: TrajectoryRecorder
        input_ports:
        - X_BS_measured
        - X_FS_estimated
        - X_FS_true_vector
        - pose_error
        - control_correction
        - contact_force
        - feature_index
    """

    def __init__(self, period_sec: float, feature_names: Sequence[str] = ("",), max_rows: Optional[int] = None):
        super().__init__()
        self._log_index = self.DeclareAbstractState(AbstractValue.Make(TrajectoryLog(max_rows)))
        self._feature_names = tuple(feature_names)
        self._measured = self.DeclareAbstractInputPort("X_BS_measured", AbstractValue.Make(RigidTransform()))
        self._estimated = self.DeclareAbstractInputPort("X_FS_estimated", AbstractValue.Make(RigidTransform()))
        self._true = self.DeclareVectorInputPort("X_FS_true_vector", 6)
        self._error = self.DeclareVectorInputPort("pose_error", 6)
        self._correction = self.DeclareVectorInputPort("control_correction", 6)
        self._force = self.DeclareVectorInputPort("contact_force", 3)
        self._feature_index = self.DeclareVectorInputPort("feature_index", 1)
        self.DeclarePeriodicPublishEvent(period_sec, 0.0, self._record)

    def GetLog(self, context: Context) -> TrajectoryLog:
        """The log of ``context`` (this system's context, or the root context of its diagram)."""
        if not isinstance(context, LeafContext):  # a diagram's root context
            context = self.GetMyContextFromRoot(context)
        return context.get_abstract_state(self._log_index).get_value()

    def _record(self, context: Context) -> EventStatus:
        sample = {
            "bs": from_transform(self._measured.Eval(context)),
            "est": from_transform(self._estimated.Eval(context)),
            "true": (si_to_pose6(self._true.Eval(context)) if self._true.HasValue(context)
                     else np.full(6, np.nan)),
            "err": si_to_pose6(self._error.Eval(context)),
            "u": si_to_pose6(self._correction.Eval(context)),
        }
        force = float(np.linalg.norm(self._force.Eval(context))) if self._force.HasValue(context) else None
        index = int(self._feature_index.Eval(context)[0]) if self._feature_index.HasValue(context) else 0
        # In place, as Drake's loggers write their context's log: a publish event changes no state.
        self.GetLog(context).Append(context.get_time(), sample, force, self._feature_names[index])
        return EventStatus.Succeeded()
