"""The edge detector as a system: tactile image in, the probability that an edge is in contact out."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import Context, LeafSystem, ValueProducer
from pydrake.systems.sensors import ImageGrey8U

from pbts_drake.posenet.edge_detector import load_edge_detector
from pbts_drake.posenet.predictor import sensor_mismatches
from pbts_drake.servo.pose_estimator import compatibility_params
from pbts_drake.tactip.config import SimTactip


class EdgeDetector(LeafSystem):
    """P(edge) of each new tactile image, from the small classifier of
    :mod:`pbts_drake.posenet.edge_detector`. The detector folder is checked against the sensor it
    is used with (the image size, and a simulated sensor's geometry and image processing).

    .. pydrake_system::

        name: EdgeDetector
        input_ports:
        - tactile_image
        output_ports:
        - edge_probability
    """

    def __init__(self, model_dir: Path, sensor_config: Optional[SimTactip] = None):
        super().__init__()
        self._model = load_edge_detector(model_dir)
        size = self._model.image_size
        problems = []
        if sensor_config is not None:
            if sensor_config.image_processing.size != size:
                problems.append(f"image size {sensor_config.image_processing.size}, the detector takes {size}")
            problems += sensor_mismatches(self._model.meta.get("sensor", {}), compatibility_params(sensor_config))
        if problems:
            raise ValueError(f"edge detector {model_dir} is not compatible: " + "; ".join(problems))
        self._image_port = self.DeclareAbstractInputPort("tactile_image", AbstractValue.Make(ImageGrey8U(size, size)))
        probability = self.DeclareCacheEntry(
            "edge probability", ValueProducer(allocate=lambda: AbstractValue.Make(0.0), calc=self._calc),
            {self._image_port.ticket()})
        self.DeclareVectorOutputPort("edge_probability", 1, lambda c, o: o.SetAtIndex(0, probability.Eval(c)),
                                     {probability.ticket()})

    @property
    def threshold(self) -> float:
        """The probability above which the detector's validation counted an edge."""
        return self._model.threshold

    def _calc(self, context: Context, value: AbstractValue) -> None:
        value.set_value(self._model.probability(np.array(self._image_port.Eval(context).data[:, :, 0])))
