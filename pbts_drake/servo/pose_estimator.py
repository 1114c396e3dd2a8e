"""The PoseNet estimator: tactile image in, sensor pose in the contact frame out."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, LeafSystem, ValueProducer
from pydrake.systems.sensors import ImageGrey8U

from pbts_drake.core.pose import mask_pose6, to_transform
from pbts_drake.posenet.predictor import PosePredictor
from pbts_drake.tactip.config import SimTactip

#: The sensor parameters a model must share with the sensor it is used on (the rest, such as noise
#: or the frame period, are conditions the model should be robust to).
COMPATIBILITY_KEYS = ("dome_radius_mm", "pin_rings", "max_pin_polar_angle_deg", "pin_length_mm",
                      "marker_radius_mm", "image_width", "image_height", "focal_length_px",
                      "camera_behind_centre_mm", "image_processing")


class NoContactError(RuntimeError):
    """The tactile frame shows no contact: there is no pose to estimate."""


def compatibility_params(config: SimTactip) -> dict:
    params = dataclasses.asdict(config)
    return {key: params[key] for key in COMPATIBILITY_KEYS}


class PoseEstimator(LeafSystem):
    """PoseNet: predicts F_P_S from the processed tactile image.

    The model folder (``pbts train``) is checked against the feature and the sensor it is used
    with; a mismatch is refused with an error naming it. A frame without contact raises
    :class:`NoContactError` (the servo cannot continue without touch). The estimate is computed
    once per new image. ``mirror_average`` (default: a pair where the network was trained with
    mirrors) averages each estimate over mirrors of the image (see
    :class:`~pbts_drake.posenet.predictor.PosePredictor`).

    .. pydrake_system::

        name: PoseEstimator
        input_ports:
        - tactile_image
        - in_contact
        output_ports:
        - X_FS_estimated
        - pose_estimate
    """

    def __init__(self, model_dir: Path, feature: str, sensor_config: Optional[SimTactip] = None,
                 device: str = "cpu", mirror_average: "bool | str | None" = None):
        super().__init__()
        self._predictor = PosePredictor(model_dir, device=device, mirror_average=mirror_average)
        size = sensor_config.image_processing.size if sensor_config else self._predictor.image_size
        self._predictor.check_compatible(feature, size,
                                         compatibility_params(sensor_config) if sensor_config else None)
        self._mask = self._predictor.predicted_mask
        self._image_port = self.DeclareAbstractInputPort("tactile_image", AbstractValue.Make(ImageGrey8U(size, size)))
        self._contact_port = self.DeclareVectorInputPort("in_contact", 1)
        self._estimate = self.DeclareCacheEntry(
            "estimate", ValueProducer(allocate=lambda: AbstractValue.Make(np.zeros(6)), calc=self._calc_estimate),
            {self.all_input_ports_ticket()})
        self.DeclareAbstractOutputPort("X_FS_estimated", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(to_transform(self._estimate.Eval(c))),
                                       {self._estimate.ticket()})
        self.DeclareVectorOutputPort("pose_estimate", 6, lambda c, o: o.SetFromVector(self._estimate.Eval(c)),
                                     {self._estimate.ticket()})

    @property
    def predictor(self) -> PosePredictor:
        return self._predictor

    def _calc_estimate(self, context: Context, value: AbstractValue) -> None:
        if self._contact_port.HasValue(context) and self._contact_port.Eval(context)[0] < 0.5:
            raise NoContactError("the tactile frame shows no contact: the sensor has lost the object")
        image = np.array(self._image_port.Eval(context).data[:, :, 0])  # a writable copy for torch
        value.set_value(mask_pose6(self._predictor.predict_one(image), self._mask))
