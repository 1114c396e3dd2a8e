"""Feature switching: explore a surface until the edge detector sees an edge, then trace the edge."""

from __future__ import annotations

from typing import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, DiscreteValues, LeafSystem

from pbts_drake.core.features import Feature


class FeatureSwitch(LeafSystem):
    """Routes the servo from one feature to the next: the first feature's estimate (and ground
    truth) until the edge detector's ``edge_probability`` has reached ``confidence`` on
    ``frames`` control steps in a row, the second's from then on. The switch is one-way.

    At every ``period_sec`` (the controller's), while exploring, it reads the detector; once it
    switches it no longer does. Only the active feature's inputs are evaluated, so only its
    estimator runs.

    .. pydrake_system::

        name: FeatureSwitch
        input_ports:
        - edge_probability
        - X_FS_estimated_<feature> (one per feature)
        - X_FS_true_vector_<feature> (one per feature; optional)
        output_ports:
        - X_FS_estimated
        - X_FS_true_vector
        - feature_index

    State: one discrete group [the active feature's index, the detections in a row, the time of
    the switch (NaN before it)].
    """

    def __init__(self, features: Sequence[Feature], period_sec: float, confidence: float = 0.5, frames: int = 2):
        super().__init__()
        if len(features) != 2:
            raise ValueError(f"feature switch: expected two features (explore, then trace), got {len(features)}")
        if not 0 < confidence < 1:
            raise ValueError(f"feature switch: confidence must lie in (0, 1), got {confidence}")
        if frames < 1:
            raise ValueError(f"feature switch: frames must be at least 1, got {frames}")
        self._names = tuple(f.name for f in features)
        self._confidence = float(confidence)
        self._frames = int(frames)
        self._probability_port = self.DeclareVectorInputPort("edge_probability", 1)
        self._estimate_ports = [self.DeclareAbstractInputPort(f"X_FS_estimated_{name}",
                                                              AbstractValue.Make(RigidTransform()))
                                for name in self._names]
        self._truth_ports = [self.DeclareVectorInputPort(f"X_FS_true_vector_{name}", 6) for name in self._names]
        self._state_index = self.DeclareDiscreteState(np.array([0.0, 0.0, np.nan]))
        state_ticket = {self.discrete_state_ticket(self._state_index)}
        self.DeclareAbstractOutputPort(
            "X_FS_estimated", lambda: AbstractValue.Make(RigidTransform()),
            lambda c, o: o.set_value(self._estimate_ports[self.active_index(c)].Eval(c)),
            state_ticket | {self.all_input_ports_ticket()})
        self.DeclareVectorOutputPort(
            "X_FS_true_vector", 6, lambda c, o: o.SetFromVector(self._truth_ports[self.active_index(c)].Eval(c)),
            state_ticket | {self.all_input_ports_ticket()})
        self.DeclareVectorOutputPort("feature_index", 1, lambda c, o: o.SetAtIndex(0, self.active_index(c)),
                                     state_ticket)
        self.DeclarePeriodicDiscreteUpdateEvent(period_sec, 0.0, self._update)

    @property
    def feature_names(self) -> tuple[str, ...]:
        return self._names

    def active_index(self, context: Context) -> int:
        """0 while exploring, 1 once switched."""
        return int(context.get_discrete_state(self._state_index).get_value()[0])

    def switch_time(self, context: Context) -> float:
        """When the switch happened (s), or NaN."""
        return float(context.get_discrete_state(self._state_index).get_value()[2])

    def _update(self, context: Context, discrete_state: DiscreteValues) -> None:
        index, detections, switched_at = context.get_discrete_state(self._state_index).get_value()
        if index >= 1:
            return
        detected = self._probability_port.Eval(context)[0] >= self._confidence
        detections = detections + 1 if detected else 0
        if detections >= self._frames:
            index, switched_at = 1, context.get_time()
        discrete_state.set_value(self._state_index, [index, detections, switched_at])
