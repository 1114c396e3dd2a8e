"""A TacTip on its own in front of objects: the sensor without the arm, posed anywhere.

For looking at what the sensor sees (``pbts render``, the notebook), for testing its physics and
for benchmarking it. The objects and the sensor are loaded from SDF as in the station; the TacTip
is a free body placed at each requested pose, and ``TactipSensor`` computes the frames.
"""

from __future__ import annotations

from typing import Iterable, Optional, Sequence

import numpy as np
from pydrake.geometry import Role
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.framework import DiagramBuilder

from pbts_drake.core.paths import AddModelsFrom
from pbts_drake.core.pose import to_transform
from pbts_drake.station.config import ObjectSpec
from pbts_drake.tactip.config import SimTactip
from pbts_drake.tactip.contact import TACTIP_RENDERER, EnsureHydroelastic, MakeTactipRenderEngine, primitive_ids
from pbts_drake.tactip.skin import SkinState
from pbts_drake.tactip.tactip_sensor import TactipFrame, TactipSensor

#: The longest slide (a local motion over one feature).
MAX_SLIDE_MM = 100.0
MAX_SLIDE_DEG = 90.0


class TactipRig:
    """Objects welded in B and a free-floating TacTip whose frame S can be put anywhere."""

    def __init__(self, objects: Sequence[ObjectSpec], config: Optional[SimTactip] = None,
                 sensor_file: str = "package://pbts_drake/tactip/tactip.sdf"):
        self.config = (config or SimTactip()).validate()
        builder = DiagramBuilder()
        plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
        scene_graph.AddRenderer(TACTIP_RENDERER, MakeTactipRenderEngine())
        (tactip,) = AddModelsFrom(Parser(plant), sensor_file, "sensor")
        for i, spec in enumerate(objects):
            (instance,) = AddModelsFrom(Parser(plant, f"object_{i}"), spec.file, f"object {i}")
            plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("__model__", instance), to_transform(spec.pose))
        body = plant.GetBodyByName("tactip_body", tactip)
        for geometry_id in scene_graph.model_inspector().GetGeometries(
                plant.GetBodyFrameIdOrThrow(body.index()), Role.kPerception):
            scene_graph.RemoveRole(plant.get_source_id(), geometry_id, Role.kPerception)
        plant.Finalize()
        dome_ids = list(plant.GetCollisionGeometriesForBody(body))
        object_ids = [g for b in range(plant.num_bodies()) if plant.get_body(BodyIndex(b)) != body
                      for g in plant.GetCollisionGeometriesForBody(plant.get_body(BodyIndex(b)))]
        EnsureHydroelastic(scene_graph, plant.get_source_id(), object_ids)
        refine = primitive_ids(scene_graph.model_inspector(), object_ids)
        self.sensor = builder.AddNamedSystem("tactip", TactipSensor(self.config, dome_ids, refine_on=refine))
        builder.Connect(scene_graph.get_query_output_port(), self.sensor.GetInputPort("query_object"))
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()
        self._plant, self._scene_graph, self._body = plant, scene_graph, body
        self._plant_context = plant.GetMyContextFromRoot(self.context)
        self._sensor_context = self.sensor.GetMyContextFromRoot(self.context)
        self._X_MS = plant.GetFrameByName("tactip_tip", tactip).GetFixedPoseInBodyFrame()
        self.state = SkinState.rest(RigidTransform())
        self._index = 0

    def _place(self, X_BS: RigidTransform):
        self._plant.SetFreeBodyPose(self._plant_context, self._body, X_BS @ self._X_MS.inverse())
        self.sensor.GetInputPort("X_BS_true").FixValue(self._sensor_context, X_BS)
        return self._scene_graph.get_query_output_port().Eval(self._scene_graph.GetMyContextFromRoot(self.context))

    def lift(self) -> None:
        """Takes the sensor out of contact: the skin relaxes to rest."""
        self.state = SkinState.rest(self.state.X_BS_previous)

    def frame(self, X_BS: RigidTransform) -> TactipFrame:
        """One sensor frame at X_BS, advancing the skin state from the previous frame."""
        query = self._place(X_BS)
        self._index += 1
        frame, self.state = self.sensor.CalcFrame(query, X_BS, self.state, self._index)
        return frame

    def press(self, X_BS: RigidTransform) -> TactipFrame:
        """The frame of a straight press to X_BS from out of contact (no shear)."""
        self.lift()
        return self.frame(X_BS)

    def slide(self, X_from: RigidTransform, X_to: RigidTransform, step: float = 0.25e-3) -> TactipFrame:
        """Touches down at X_from, slides in a straight line to X_to (frames every ``step`` m).

        A slide is a local motion over one feature: one longer than ``MAX_SLIDE_MM`` or turning
        more than ``MAX_SLIDE_DEG`` is refused (it would render for minutes)."""
        distance = np.linalg.norm(X_to.translation() - X_from.translation())
        angle = (X_from.rotation().inverse() @ X_to.rotation()).ToAngleAxis().angle()
        if distance * 1e3 > MAX_SLIDE_MM or np.degrees(angle) > MAX_SLIDE_DEG:
            raise ValueError(f"a slide of {distance * 1e3:.1f} mm and {np.degrees(angle):.1f} deg is longer than the "
                             f"limit of {MAX_SLIDE_MM:g} mm and {MAX_SLIDE_DEG:g} deg; start it nearer the end pose")
        self.press(X_from)
        n = max(1, int(np.ceil(max(distance / step, angle / np.radians(0.5)))))
        q0, q1 = X_from.rotation().ToQuaternion(), X_to.rotation().ToQuaternion()
        frame = None
        for k in range(1, n + 1):
            s = k / n
            p = (1 - s) * X_from.translation() + s * X_to.translation()
            frame = self.frame(RigidTransform(q0.slerp(s, q1), p))
        return frame

    def indentation_at_pins(self, X_BS: RigidTransform) -> np.ndarray:
        """The skin's raw indentation (m) along each pin's ray, from the depth probe (no smoothing)."""
        return self.sensor.SensedIndentation(self._place(X_BS), X_BS)[1]

    def force(self, X_BS: RigidTransform) -> np.ndarray:
        """Hydroelastic contact force on the dome at X_BS (N, in S)."""
        self._place(X_BS)
        return self.sensor.GetOutputPort("contact_force").Eval(self._sensor_context)


def poses(*poses6: Iterable[float]) -> list[RigidTransform]:
    """Paper 6-vectors (mm, deg) to transforms, for brevity in notebooks and tests."""
    return [to_transform(p) for p in poses6]
