"""Ground truth of the sensor pose in the contact frame, F_P_S, from the object geometry itself.

Everything here goes through SceneGraph queries on the object's proximity geometry (primitives and
true, non-convex meshes alike); nothing knows which object it is looking at.

Surface feature
    Let p be the origin of S (the undeformed dome apex). ``ComputeSignedDistanceToPoint`` gives
    the signed distance d from p to the object and its gradient n (the outward normal at the
    nearest point c = p - d n). F has origin c and z = n; its x-axis is S's x-axis projected onto
    the tangent plane, so that F_P_S = (0, 0, d; alpha, beta, 0) exactly as paper eq. 4 expects.

Edge feature (prisms: side walls parallel to the model's +z axis, the "up" direction n)
    The object's extent along n comes from its oriented bounding boxes (``ComputeObbInWorld``).
    p is moved down along n by a probe depth (default: the smaller of 10 mm and half the
    object's thickness) to q, inside the slab; there the signed distance to the object is the
    in-plane distance to the side wall and its gradient g is the outward wall normal. Above the
    wall point, from a point just inside it and above the object, the signed distance finds the
    top surface and its normal. F has its origin on the rim, z = the top surface's normal there,
    x = g made orthogonal to z (the outward edge normal in the top face), y = z x x (along the
    edge), giving F_P_S = (x, 0, z; alpha, beta, gamma) (eq. 5). A rounded rim (a lid's fillet)
    is stepped over: the top is sought further in until its normal settles, and the rim is the
    top's tangent plane extended to the wall. A flat top gives z = n; a
    curved top (the saddle and wave edges, "3D edges") tilts F with the surface. Where the
    probe's nearest surface is not a side wall, the ground truth is unknown (``None``).
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
from pydrake.geometry import GeometryId, QueryObject
from pydrake.math import RigidTransform, RotationMatrix


class NoGroundTruth(RuntimeError):
    """Raised where the contact frame is not defined by the geometry (e.g. no geometry at all)."""


def _nearest(query_object: QueryObject, p_BQ: np.ndarray, geometry_ids: frozenset):
    nearest = None
    for result in query_object.ComputeSignedDistanceToPoint(p_BQ, np.inf):
        if result.id_G in geometry_ids and (nearest is None or result.distance < nearest.distance):
            nearest = result
    return nearest


def _unit(v: np.ndarray) -> Optional[np.ndarray]:
    norm = np.linalg.norm(v)
    return None if norm < 1e-9 else v / norm


def _frame(origin: np.ndarray, x_axis: np.ndarray, z_axis: np.ndarray) -> RigidTransform:
    y_axis = np.cross(z_axis, x_axis)
    return RigidTransform(RotationMatrix(np.column_stack([x_axis, y_axis, z_axis])), origin)


class SurfaceGroundTruth:
    """Contact frame of a surface feature at the point of the object nearest to the sensor apex."""

    def __init__(self, geometry_ids: Sequence[GeometryId]):
        if not geometry_ids:
            raise NoGroundTruth("the object has no proximity geometry to measure the surface against")
        self._ids = frozenset(geometry_ids)

    def CalcContactFrame(self, query_object: QueryObject, X_BS: RigidTransform) -> Optional[RigidTransform]:
        """X_BF for the sensor at X_BS, or None where the geometry gives no normal."""
        p = X_BS.translation()
        nearest = _nearest(query_object, p, self._ids)
        if nearest is None:
            return None
        z_axis = _unit(np.asarray(nearest.grad_W).reshape(3))
        if z_axis is None:
            return None
        x_S = X_BS.rotation().col(0)
        x_axis = _unit(x_S - x_S.dot(z_axis) * z_axis)
        if x_axis is None:  # S's x-axis along the normal: any tangent direction will do.
            x_axis = _unit(np.cross(X_BS.rotation().col(1), z_axis))
        return _frame(p - nearest.distance * z_axis, x_axis, z_axis)


class EdgeGroundTruth:
    """Contact frame of the top edge of a prism-like object, nearest to the sensor apex."""

    _INSETS = (0.5e-3, 1e-3, 2e-3, 4e-3, 8e-3)  # where the top surface is sought, inside the wall (m)

    def __init__(self, geometry_ids: Sequence[GeometryId], top_normal_B: np.ndarray,
                 probe_depth: Optional[float] = None):
        if not geometry_ids:
            raise NoGroundTruth("the object has no proximity geometry to find its edge on")
        self._ids = frozenset(geometry_ids)
        self._n = _unit(np.asarray(top_normal_B, dtype=float))
        if self._n is None:
            raise ValueError("the top-face normal must be non-zero")
        self._probe_depth = probe_depth
        self._slab: Optional[tuple[float, float, float]] = None  # (top, bottom, probe depth) along n

    def _calc_slab(self, query_object: QueryObject) -> tuple[float, float, float]:
        heights = []
        for geometry_id in self._ids:
            obb = query_object.ComputeObbInWorld(geometry_id)
            if obb is None:
                raise NoGroundTruth(f"geometry {geometry_id} has no bounding box (a half space has no edge)")
            X_WB, half = obb.pose(), obb.half_width()
            for sx in (-1, 1):
                for sy in (-1, 1):
                    for sz in (-1, 1):
                        corner = X_WB @ (half * np.array([sx, sy, sz]))
                        heights.append(float(corner.dot(self._n)))
        top, bottom = max(heights), min(heights)
        depth = self._probe_depth if self._probe_depth is not None else min(0.01, 0.5 * (top - bottom))
        if not 0 < depth < top - bottom:
            raise NoGroundTruth(f"edge probe depth {depth * 1e3:.1f} mm is outside the object's "
                                f"{(top - bottom) * 1e3:.1f} mm thickness")
        return top, bottom, depth

    def _surface_below(self, query_object: QueryObject, point: np.ndarray, top: float):
        """(point, normal) of the top surface straight below ``point`` along -n, by sphere
        tracing down from above the object; None where there is none."""
        n = self._n
        p = point + (top + 0.01 - point.dot(n)) * n
        for _ in range(40):
            hit = _nearest(query_object, p, self._ids)
            if hit is None:
                return None
            if hit.distance < 1e-6:
                # The gradient on the surface itself is ill-defined on a mesh: take it just above.
                above = _nearest(query_object, p + 1e-4 * n, self._ids)
                normal = None if above is None else _unit(np.asarray(above.grad_W).reshape(3))
                if normal is None or normal.dot(n) < 0.3:
                    return None
                return p, normal
            p = p - hit.distance * n
            if p.dot(n) < top - 0.2:
                return None
        return None

    def top_height(self, query_object: QueryObject) -> float:
        """The object's highest point along the up direction (m, in B)."""
        if self._slab is None:
            self._slab = self._calc_slab(query_object)
        return self._slab[0]

    def CalcContactFrame(self, query_object: QueryObject, X_BS: RigidTransform) -> Optional[RigidTransform]:
        """X_BF for the sensor at X_BS, or None where the nearest edge is not determined."""
        top = self.top_height(query_object)
        _, bottom, depth = self._slab
        n = self._n
        p = X_BS.translation()
        probe_height = min(max(p.dot(n) - depth, bottom + 1e-4), top - 1e-4)
        q = p - (p.dot(n) - probe_height) * n
        nearest = _nearest(query_object, q, self._ids)
        if nearest is None:
            return None
        grad = np.asarray(nearest.grad_W).reshape(3)
        # The nearest surface must be a side wall, not the top or bottom face (|grad . n| ~ 1). The
        # bound allows for a probe that lies on a mesh wall itself, where the gradient tilts a little.
        if abs(grad.dot(n)) > 1e-3:
            return None
        wall_normal = _unit(grad - grad.dot(n) * n)
        if wall_normal is None:
            return None
        wall_point = q - nearest.distance * wall_normal
        # The top surface above the wall, at growing insets from it until its normal settles: a
        # rounded (filleted) rim is stepped over, and the rim is the top's tangent plane extended
        # to the wall (the edge of the flat part).
        found = []
        for inset in self._INSETS:
            surface = self._surface_below(query_object, wall_point - inset * wall_normal, top)
            if surface is None:
                return None
            found.append((inset, *surface))
            if len(found) >= 2 and found[-2][2].dot(found[-1][2]) > np.cos(np.radians(2.0)):
                found.pop()
                break
        inset, top_point, z_axis = found[-1]
        x_axis = _unit(wall_normal - wall_normal.dot(z_axis) * z_axis)
        if x_axis is None:
            return None
        # Back out to the wall along the top surface's tangent plane.
        rim = top_point + (inset / x_axis.dot(wall_normal)) * x_axis
        return _frame(rim, x_axis, z_axis)
