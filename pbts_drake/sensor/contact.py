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
    ClippingRange, DepthRange, DepthRenderCamera, GeometryId, HydroelasticContactRepresentation,
    MakeRenderEngineVtk, QueryObject, RenderCameraCore, RenderEngine, RenderEngineVtkParams,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import CameraInfo

logger = logging.getLogger(__name__)

#: The name of the SceneGraph renderer the TacTip's depth probe uses.
TACTIP_RENDERER = "tactip_contact"
#: Where the VTK engine's pixel rays pass, in pixels along u and v, relative to the pixel centres
#: of Drake's documented camera model (see DepthProbe; checked by tests/test_contact_geometry.py).
RENDER_PIXEL_OFFSET = 0.5


def MakeTactipRenderEngine() -> RenderEngine:
    """The VTK engine of the depth probe (add it to SceneGraph as :data:`TACTIP_RENDERER`).

    Where OpenGL is Mesa's software rasteriser (llvmpipe, as on headless machines), a 64x64 depth
    image renders faster in the calling thread than split over rasteriser threads (0.6 against
    0.75-0.85 ms a frame on 2 cores), so ``LP_NUM_THREADS`` defaults to 0 here; a value already in
    the environment is kept. It takes effect where this process has not yet made a GL context."""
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
        self.camera = DepthRenderCamera(
            RenderCameraCore(renderer, render_info, ClippingRange(0.5 * near, 1.1 * far), RigidTransform()),
            DepthRange(near, far))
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

    def indentation(self, depth: np.ndarray) -> np.ndarray:
        """Indentation map (m, float32): how far inside the dome the object surface is, per ray."""
        distance = depth * self._ray_scale
        distance = np.where(depth <= 0, self._near, distance)  # closer than the near plane
        # inf (nothing) -> 0; np.maximum is np.clip's lower bound without its dispatch (NaN stays NaN)
        return np.maximum(self.radius - distance, 0.0).astype(np.float32, copy=False)


def EnsureHydroelastic(scene_graph, source_id, geometry_ids: Iterable[GeometryId],
                       resolution_hint: float = 0.005) -> list[GeometryId]:
    """Gives rigid hydroelastic properties to object geometries that have none, so that the
    TacTip's contact force is defined on any object; returns the ids it changed."""
    from pydrake.geometry import AddRigidHydroelasticProperties, ProximityProperties, RoleAssign

    changed = []
    inspector = scene_graph.model_inspector()
    for geometry_id in geometry_ids:
        properties = inspector.GetProximityProperties(geometry_id)
        if properties is None or properties.HasProperty("hydroelastic", "compliance_type"):
            continue
        updated = ProximityProperties(properties)
        AddRigidHydroelasticProperties(resolution_hint, updated)
        scene_graph.AssignRole(source_id, geometry_id, updated, RoleAssign.kReplace)
        changed.append(geometry_id)
    if changed:
        logger.info("gave %d object geometr%s rigid hydroelastic properties (for the contact force)",
                    len(changed), "y" if len(changed) == 1 else "ies")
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
