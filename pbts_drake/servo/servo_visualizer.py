"""Meshcat drawing of a servo run: the sensor's path and the estimated contact frames."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Cylinder, Meshcat, Rgba
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import Context, LeafSystem

_RED = Rgba(0.9, 0.1, 0.1, 1.0)
_BLUE = Rgba(0.1, 0.2, 0.9, 1.0)
_PATH = Rgba(0.1, 0.6, 0.1, 1.0)


class ServoVisualizer(LeafSystem):
    """Draws, once per control step, the sensor's path and a triad of the estimated contact frame.

    The estimated frame is ``X_BF = X_BS_measured * inverse(X_FS_estimated)``; its z-axis (the
    surface normal) is drawn red and, for edges, its x-axis (the edge normal) blue, as in the
    paper's figures. The path (green) joins the estimated contact points, lifted ``path_lift``
    along the normal so that the object does not hide it. While Meshcat records, each triad
    appears at its step in the replay.

    .. pydrake_system::

        name: ServoVisualizer
        input_ports:
        - X_BS_measured
        - X_FS_estimated
    """

    def __init__(self, meshcat: Meshcat, period_sec: float, draw_edge_normal: bool,
                 prefix: str = "servo", normal_length: float = 0.02, every_n_steps: int = 1,
                 path_lift: float = 0.002):
        super().__init__()
        self._meshcat = meshcat
        self._prefix = prefix
        self._length = normal_length
        self._draw_edge = draw_edge_normal
        self._every = max(1, int(every_n_steps))
        self._lift = path_lift
        self._measured_port = self.DeclareAbstractInputPort("X_BS_measured", AbstractValue.Make(RigidTransform()))
        self._estimate_port = self.DeclareAbstractInputPort("X_FS_estimated", AbstractValue.Make(RigidTransform()))
        self._path: list[np.ndarray] = []
        self._step = 0
        self.DeclarePeriodicPublishEvent(period_sec, 0.0, self._draw)
        meshcat.Delete(prefix)

    def _arrow(self, path: str, X_BF: RigidTransform, axis: int, rgba: Rgba, time: float) -> None:
        radius = 0.0008
        self._meshcat.SetObject(path, Cylinder(radius, self._length), rgba)
        # A Cylinder lies along its frame's z; rotate it onto the requested axis of F.
        R_FA = RotationMatrix() if axis == 2 else RotationMatrix.MakeYRotation(np.pi / 2)
        offset = np.zeros(3)
        offset[axis] = self._length / 2
        self._meshcat.SetTransform(path, X_BF @ RigidTransform(R_FA, offset))
        self._meshcat.SetProperty(path, "visible", False, 0.0)
        self._meshcat.SetProperty(path, "visible", True, time)

    def _draw(self, context: Context) -> None:
        X_BS = self._measured_port.Eval(context)
        X_BF = X_BS @ self._estimate_port.Eval(context).inverse()
        self._path.append(X_BF @ np.array([0.0, 0.0, self._lift]))
        t = context.get_time()
        if len(self._path) >= 2:
            points = np.array(self._path).T
            self._meshcat.SetLine(f"{self._prefix}/path", points, 3.0, _PATH)
        if self._step % self._every == 0:
            base = f"{self._prefix}/frames/{self._step:05d}"
            self._arrow(f"{base}/surface_normal", X_BF, 2, _RED, t)
            if self._draw_edge:
                self._arrow(f"{base}/edge_normal", X_BF, 0, _BLUE, t)
        self._step += 1
