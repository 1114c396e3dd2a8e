"""Contact geometry for the simulated TacTip, from SceneGraph queries on the object geometry.

Indentation
    A depth camera sits at the centre C of the undeformed dome and looks out through the dome
    along the sensor axis (``QueryObject.RenderDepthImage`` with a VTK renderer). Each pixel is a
    ray from C; where the object's surface lies inside the dome sphere, at ray distance d < R, the
    skin there is pushed in along that ray (the dome normal) by ``R - d``. The map of these
    indentations over the field of view (``depth_fov_deg``, centred on the apex) is the contact
    geometry: exact for primitives and for true, non-convex meshes alike, and the same cost for
    both. Contact beyond the field of view (far round the dome's side) is not sensed.

Exact refinement on primitives
    VTK draws curved primitives (spheres, cylinders, ellipsoids) as polygons, a few tenths of a
    millimetre off the true surface on a 100 mm sphere. Where every object is a primitive, the
    indentation along each pin's ray is refined by Newton steps on the signed distance
    (``ComputeSignedDistanceToPoint``) along the ray, which is exact for primitives. Meshes are
    rendered as they are, so their depth is already exact and needs no refinement.

Object compliance
    Where the dome (skin hydroelastic modulus E_skin) and a compliant object (E_obj) overlap by d,
    both give way, as two springs in series: the skin by d * E_obj / (E_skin + E_obj), which is
    what the pins see, and the object by the rest. A rigid object (rigid hydroelastic, no modulus)
    gives nothing, so the skin takes all of d. The moduli are the geometries' hydroelastic
    properties in SceneGraph (the compliant objects marked so by ``EnsureHydroelastic``, which the
    station and the rig call on their objects). Each pixel's object is known from a label image
    (MultibodyPlant labels a body's perception geometry with its body index), rendered only where
    the objects' shares differ; the skin's share scales the indentation map, pixel by pixel.

Contact force
    The dome's proximity geometry is a compliant hydroelastic sphere; the object is rigid or
    compliant hydroelastic. ``ComputeContactSurfaces`` gives the contact surface with its pressure
    field; the force is the integral of pressure times the surface normal over it (newtons).
"""

from __future__ import annotations

import logging
import os
from typing import Iterable

import numpy as np
from pydrake.geometry import (
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    GeometryId,
    GeometryVersion,
    HydroelasticContactRepresentation,
    MakeRenderEngineVtk,
    QueryObject,
    RenderCameraCore,
    RenderEngine,
    RenderEngineVtkParams,
    Role,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import CameraInfo

logger = logging.getLogger(__name__)

#: The name of the SceneGraph renderer the TacTip's depth probe uses.
TACTIP_RENDERER = "tactip_contact"
#: Where the VTK engine's pixel rays pass, in pixels along u and v, relative to the pixel centres
#: of Drake's documented camera model (see DepthProbe; checked by tests/tactip/test_contact_geometry.py).
RENDER_PIXEL_OFFSET = 0.5


def MakeTactipRenderEngine() -> RenderEngine:
    """The VTK engine of the depth probe (add it to SceneGraph as :data:`TACTIP_RENDERER`).

    Where OpenGL is Mesa's software rasteriser (llvmpipe, as on headless machines), a 64x64 depth
    image is too small to split over rasteriser threads, so ``LP_NUM_THREADS`` defaults to 0 (render
    in the calling thread); a value already in the environment is kept. It takes effect where this
    process has not yet made a GL context (timings: docs/performance.md)."""
    os.environ.setdefault("LP_NUM_THREADS", "0")
    return MakeRenderEngineVtk(RenderEngineVtkParams())


class DepthProbe:
    """The depth camera at the dome centre and the conversion of its image to indentation (m)."""

    def __init__(self, dome_radius: float, size: int, fov_deg: float, renderer: str = TACTIP_RENDERER):
        self.radius = float(dome_radius)
        self.size = int(size)
        info = CameraInfo(self.size, self.size, np.radians(fov_deg))
        self.info = info  # the pixel rays everything here uses: pixel (u, v) centred at (u, v)
        # The VTK engine puts pixel (u, v)'s ray through (u + 1/2, v + 1/2) of the principal-point
        # model (measured on tilted planes: RenderEngineVtk, drake 1.51), so it is asked for the
        # principal point moved by that half pixel; then the rendered pixels are the rays of `info`.
        render_info = CameraInfo(self.size, self.size, info.focal_x(), info.focal_y(),
                                 info.center_x() + RENDER_PIXEL_OFFSET, info.center_y() + RENDER_PIXEL_OFFSET)
        near, far = 0.1 * self.radius, 1.25 * self.radius
        core = RenderCameraCore(renderer, render_info, ClippingRange(0.5 * near, 1.1 * far), RigidTransform())
        self.camera = DepthRenderCamera(core, DepthRange(near, far))
        self.label_camera = ColorRenderCamera(core, False)  # the same pixels, labelled by object
        # The camera frame D: z out through the apex (-z_S), x = x_S, y = -y_S, origin at C.
        self.X_SD = RigidTransform(RotationMatrix.MakeXRotation(np.pi), [0.0, 0.0, self.radius])
        u = (np.arange(self.size) - info.center_x()) / info.focal_x()
        v = (np.arange(self.size) - info.center_y()) / info.focal_y()
        uu, vv = np.meshgrid(u, v)
        self._ray_scale = np.sqrt(1.0 + uu ** 2 + vv ** 2).astype(np.float32)  # ray length per z-depth
        self._near = near

    def pixels_of(self, directions_S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Depth-image pixel coordinates (float) of unit directions from C given in S."""
        d_D = directions_S * np.array([1.0, -1.0, -1.0])
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.info.center_x() + self.info.focal_x() * d_D[:, 0] / d_D[:, 2]
            v = self.info.center_y() + self.info.focal_y() * d_D[:, 1] / d_D[:, 2]
        behind = d_D[:, 2] <= 1e-6
        u[behind] = -1e6
        v[behind] = -1e6
        return u.astype(np.float32), v.astype(np.float32)

    def render(self, query_object: QueryObject, X_BS: RigidTransform) -> np.ndarray:
        """The z-depth image (m) seen from the dome centre of the sensor at X_BS."""
        image = query_object.RenderDepthImage(self.camera, query_object.inspector().world_frame_id(),
                                              X_BS @ self.X_SD)
        return np.asarray(image.data)[:, :, 0]

    def render_labels(self, query_object: QueryObject, X_BS: RigidTransform) -> np.ndarray:
        """The render label (int) of the object each pixel of :meth:`render` sees."""
        image = query_object.RenderLabelImage(self.label_camera, query_object.inspector().world_frame_id(),
                                              X_BS @ self.X_SD)
        return np.asarray(image.data)[:, :, 0]

    def indentation(self, depth: np.ndarray) -> np.ndarray:
        """Indentation map (m, float32): how far inside the dome the object surface is, per ray."""
        distance = depth * self._ray_scale
        distance = np.where(depth <= 0, self._near, distance)  # closer than the near plane
        # nothing in front (inf) and the dome's outside give 0; NaN stays NaN
        return np.maximum(self.radius - distance, 0.0).astype(np.float32, copy=False)


#: The proximity property (group, name) that :func:`EnsureHydroelastic` gives compliant object
#: geometries. In a context SceneGraph fills its default modulus into rigid geometries too, and the
#: compliance type is not readable from Python; at build time a modulus marks a compliant geometry
#: (Drake's parser drops one declared on a rigid geometry).
COMPLIANT_OBJECT = ("tactip", "compliant_object")


def HydroelasticModulus(inspector, geometry_id: GeometryId) -> "float | None":
    """The hydroelastic modulus (Pa) of a proximity geometry; None where it has none."""
    properties = inspector.GetProximityProperties(geometry_id)
    if properties is None or not properties.HasProperty("hydroelastic", "hydroelastic_modulus"):
        return None
    return float(properties.GetProperty("hydroelastic", "hydroelastic_modulus"))


def ObjectModulus(inspector, geometry_id: GeometryId) -> "float | None":
    """An object geometry's hydroelastic modulus (Pa) where it is compliant (marked
    :data:`COMPLIANT_OBJECT`); None where it is rigid."""
    properties = inspector.GetProximityProperties(geometry_id)
    if properties is None or not properties.HasProperty(*COMPLIANT_OBJECT):
        return None
    return HydroelasticModulus(inspector, geometry_id)


def SkinShare(skin_modulus: "float | None", object_modulus: "float | None") -> float:
    """The skin's part of an overlap with an object, two springs in series (see module docstring):
    E_obj / (E_skin + E_obj); 1 against a rigid object (``object_modulus`` None). A dome without a
    modulus (``skin_modulus`` None) is not modelled as compliant: it takes the whole overlap."""
    if object_modulus is None or skin_modulus is None:
        return 1.0
    return object_modulus / (skin_modulus + object_modulus)


class ObjectCompliance:
    """The skin's share of the depth probe's indentation, object by object (see module docstring).

    The shares are read from the SceneGraph inspector of the query object and kept until its
    proximity or perception geometry changes."""

    def __init__(self, probe: DepthProbe, dome_ids: Iterable[GeometryId]):
        self._probe = probe
        self._dome_ids = list(dome_ids)
        self._version: "GeometryVersion | None" = None
        self._shares: dict[int, float] = {}  # render label -> the skin's share
        self._uniform: "float | None" = 1.0  # the share of every object, where they agree

    def _read(self, inspector) -> None:
        version = inspector.geometry_version()
        if self._version is not None and self._version.IsSameAs(version, Role.kProximity) \
                and self._version.IsSameAs(version, Role.kPerception):
            return
        dome = [m for m in (HydroelasticModulus(inspector, g) for g in self._dome_ids) if m is not None]
        skin_modulus = dome[0] if dome else None
        moduli: dict[int, "float | None"] = {}  # render label -> the modulus of that body's geometry
        for geometry_id in inspector.GetAllGeometryIds(Role.kPerception):
            perception = inspector.GetPerceptionProperties(geometry_id)
            if perception.HasProperty("label", "id"):  # a body's geometries share its label
                proximity = [g for g in inspector.GetGeometries(inspector.GetFrameId(geometry_id), Role.kProximity)
                             if g not in self._dome_ids]
                label = int(perception.GetProperty("label", "id"))
                moduli[label] = ObjectModulus(inspector, proximity[0]) if proximity else None
        if skin_modulus is None and any(m is not None for m in moduli.values()):
            logger.warning("the TacTip's dome has no hydroelastic modulus: compliant objects are sensed as rigid")
        shares = {label: SkinShare(skin_modulus, modulus) for label, modulus in moduli.items()}
        self._shares = {label: share for label, share in shares.items() if share != 1.0}
        values = set(shares.values())
        self._uniform = values.pop() if len(values) == 1 else (1.0 if not values else None)
        self._version = GeometryVersion(version)
        if self._shares:
            logger.info("TacTip skin modulus %s Pa; the skin's share of the indentation per object label: %s",
                        skin_modulus, self._shares)

    def share(self, query_object: QueryObject, X_BS: RigidTransform) -> "float | np.ndarray":
        """The skin's share of the indentation seen from the sensor at X_BS: one number where every
        object has the same (1 where all are rigid), else a map (float32) over the depth image."""
        self._read(query_object.inspector())
        if self._uniform is not None:
            return self._uniform
        labels = self._probe.render_labels(query_object, X_BS)
        shares = np.ones(labels.shape, np.float32)
        for label, share in self._shares.items():
            shares[labels == label] = share
        return shares


def EnsureHydroelastic(scene_graph, source_id, geometry_ids: Iterable[GeometryId],
                       resolution_hint: float = 0.005) -> list[GeometryId]:
    """Gives rigid hydroelastic properties to object geometries that have none, so that the
    TacTip's contact force is defined on any object, and marks the compliant ones
    (:data:`COMPLIANT_OBJECT`), so that the sensor senses their compliance; returns the ids it
    changed."""
    from pydrake.geometry import AddRigidHydroelasticProperties, ProximityProperties, RoleAssign

    made_rigid, changed = 0, []
    inspector = scene_graph.model_inspector()
    for geometry_id in geometry_ids:
        properties = inspector.GetProximityProperties(geometry_id)
        if properties is None or properties.HasProperty(*COMPLIANT_OBJECT):
            continue
        updated = ProximityProperties(properties)
        if not properties.HasProperty("hydroelastic", "compliance_type"):
            AddRigidHydroelasticProperties(resolution_hint, updated)
            made_rigid += 1
        elif properties.HasProperty("hydroelastic", "hydroelastic_modulus"):
            updated.AddProperty(*COMPLIANT_OBJECT, True)
        else:
            continue  # rigid already
        scene_graph.AssignRole(source_id, geometry_id, updated, RoleAssign.kReplace)
        changed.append(geometry_id)
    if made_rigid:
        logger.info("gave %d object geometr%s rigid hydroelastic properties (for the contact force)",
                    made_rigid, "y" if made_rigid == 1 else "ies")
    return changed


def primitive_ids(inspector, geometry_ids: Iterable[GeometryId]) -> "list[GeometryId] | None":
    """The ids, if every geometry is a primitive (no Mesh or Convex); else None."""
    from pydrake.geometry import Convex, Mesh

    ids = list(geometry_ids)
    if not ids or any(isinstance(inspector.GetShape(g), (Mesh, Convex)) for g in ids):
        return None
    return ids


def refine_along_rays(query_object: QueryObject, object_ids: frozenset, C_B: np.ndarray,
                      directions_B: np.ndarray, indentation: np.ndarray, radius: float,
                      iterations: int = 1) -> np.ndarray:
    """Exact indentation along rays from C_B (world), starting from the rendered estimate.

    Newton on f(t) = phi(C + t u) along each ray whose estimate is in contact (one step takes a
    0.3 mm facet error to under a micron on a 20 mm-radius curve); a ray at a grazing angle
    (|grad phi . u| < 0.2) keeps its rendered value."""
    refined = indentation.copy()
    rays = np.flatnonzero(indentation > 0)
    u = directions_B[rays]
    t = radius - indentation[rays].astype(float)
    refining = np.ones(len(rays), bool)  # rays still being refined (the others keep their render)
    signed_distances = query_object.ComputeSignedDistanceToPoint
    for _ in range(iterations):
        points = (C_B + t[:, None] * u).tolist()  # lists convert to Drake's vectors faster than rows
        distance, gradient = np.zeros(len(rays)), np.zeros((len(rays), 3))
        for k in np.flatnonzero(refining).tolist():
            nearest = None
            for result in signed_distances(points[k], 0.01):
                if result.id_G in object_ids and (nearest is None or result.distance < nearest.distance):
                    nearest = result
            if nearest is None:
                refining[k] = False
            else:
                distance[k] = nearest.distance
                gradient[k] = nearest.grad_W
        slope = np.einsum("ij,ij->i", gradient, u)
        refining &= np.abs(slope) >= 0.2
        t[refining] -= distance[refining] / slope[refining]
    refined[rays[refining]] = np.maximum(0.0, radius - t[refining])
    return refined


def contact_force(query_object: QueryObject, dome_ids: Iterable[GeometryId]) -> np.ndarray:
    """Net hydroelastic contact force (N) on the dome, in the world frame, summed over surfaces."""
    dome_ids = set(dome_ids)
    force = np.zeros(3)
    for surface in query_object.ComputeContactSurfaces(HydroelasticContactRepresentation.kPolygon):
        if surface.id_M() in dome_ids:
            sign = 1.0  # face normals point out of N into M: the pressure pushes M along them
        elif surface.id_N() in dome_ids:
            sign = -1.0
        else:
            continue
        mesh = surface.poly_mesh_W()
        pressure = surface.poly_e_MN()  # linear on each polygon: exact at the centroid
        for f in range(mesh.num_faces()):
            force += (sign * mesh.area(f) * pressure.EvaluateCartesian(f, mesh.element_centroid(f))
                      * mesh.face_normal(f))
    return force
