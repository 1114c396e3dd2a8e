"""The TacTip sensor contract: what every TacTip system (simulated or a real camera) offers.

Both :class:`~pbts_drake.tactip.tactip_sensor.TactipSensor` (simulated from SceneGraph geometry)
and :class:`~pbts_drake.tactip.tactip_camera.TactipCameraSensor` (an OpenCV camera or a video)
derive from :class:`TactileSensorSystem`, so that the station and the procedures that take frames
at chosen instants (data collection) use either through one interface:

- output ports :data:`SENSOR_OUTPUT_PORTS`: ``camera_image`` (ImageGrey8U, the raw frame),
  ``tactile_image`` (ImageGrey8U, the processed image), ``marker_positions`` (2 N, camera pixels),
  ``in_contact`` (1: 0 or 1) and ``contact_force`` (3, N in S; NaN where not measured);
- :meth:`~TactileSensorSystem.CaptureFrame` takes a frame now into a context and returns it (a
  :class:`SensorFrame`); :meth:`~TactileSensorSystem.GetFrame` returns the frame held there;
- :meth:`~TactileSensorSystem.RelaxSkin` and :meth:`~TactileSensorSystem.GetSkinShear`: the skin's
  shear state, where the sensor models it;
- :meth:`~TactileSensorSystem.Close` releases the device (a camera); a sensor is a context manager.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
from pydrake.systems.framework import Context, LeafSystem

from pbts_drake.core.shared_value import SharedWhenCopied

#: The output ports every TacTip system has, in this order.
SENSOR_OUTPUT_PORTS = ("camera_image", "tactile_image", "marker_positions", "in_contact", "contact_force")


class SensorFrame(SharedWhenCopied):
    """One TacTip frame: what the sensor's outputs show until the next frame.

    Attributes every frame has: ``camera_image`` ((H, W) uint8 grey, the raw frame),
    ``tactile_image`` ((size, size) uint8 0/255), ``marker_px`` ((N, 2) camera pixels, NaN where a
    marker was not found), ``in_contact`` (bool) and ``index`` (the frame's number in its context;
    the rest frame is 0). A frame is immutable once made, so copies share its arrays."""

    camera_image: np.ndarray
    tactile_image: np.ndarray
    marker_px: np.ndarray
    in_contact: bool
    index: int


class TactileSensorSystem(LeafSystem):
    """The base of both TacTip systems (see the module docstring); its methods that raise
    NotImplementedError are the ones each sensor defines."""

    #: The output ports every TacTip system declares.
    OUTPUT_PORTS = SENSOR_OUTPUT_PORTS

    def GetFrame(self, context: Context) -> SensorFrame:
        """The last frame held in ``context`` (the sensor's own context)."""
        raise NotImplementedError(f"{type(self).__name__} does not define GetFrame")

    def CaptureFrame(self, context: Context, draw: bool = True, noise_key: Optional[int] = None) -> SensorFrame:
        """Takes a frame now into ``context`` (the sensor's own) and returns it, for procedures that
        take frames at chosen instants, like data collection.

        ``draw=False`` advances what the sensor keeps between frames without producing a frame (the
        simulated skin's shear state; a camera does nothing) and returns the frame held.
        ``noise_key`` seeds a simulated frame's camera noise (default: the frame's index); a real
        camera's noise is its own, so it ignores it."""
        raise NotImplementedError(f"{type(self).__name__} does not define CaptureFrame")

    def RelaxSkin(self, context: Context) -> None:
        """Puts the skin at rest at the present pose, with no shear (the sensor must be out of
        contact). A real skin relaxes by itself: nothing happens, unless a sensor models it."""

    def GetSkinShear(self, context: Context) -> Optional[np.ndarray]:
        """The skin's shear state held in ``context``: (shear x, shear y in S (m), twist about S's
        z (rad)), or None where the sensor does not know it (a real TacTip)."""
        return None

    def Close(self) -> None:
        """Releases the sensor's device, if it has one (safe to call twice)."""

    def __enter__(self) -> "TactileSensorSystem":
        return self

    def __exit__(self, *exc) -> None:
        self.Close()
