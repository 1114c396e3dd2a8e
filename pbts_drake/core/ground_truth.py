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
    object's thickness) to q, kept at least that depth (at most half the thickness) inside the
    slab however high or low the sensor is; there the signed distance to the object is the
    in-plane distance to the side wall and its gradient g is the outward wall normal. Above the
    wall point, from a point just inside it and above the object, the signed distance finds the
    top surface and its normal. F has its origin on the rim, z = the top surface's normal there,
    x = g made orthogonal to z (the outward edge normal in the top face), y = z x x (along the
    edge), giving F_P_S = (x, 0, z; alpha, beta, gamma) (eq. 5). A rounded rim (a lid's fillet)
    is stepped over: the top is sought further in until its normal settles, and the rim is where
    the top's tangent plane meets the wall above the wall point. A flat top gives z = n; a curved
    top (the saddle and wave edges, "3D edges") tilts F with the surface.

Corners: F is the nearest feature's frame
    F belongs to the point of the object nearest to the probe, with the signed distance's gradient
    there as its normal. Outside a convex corner that point is the corner itself and the normal
    points from it to the probe, so F turns about the corner as the sensor goes round it; inside,
    and at a concave corner, it is the foot on the nearer wall (on the bisector, either wall, as the
    query finds it). On the surface itself (|d| < 10 um) the gradient is not defined at a corner or
    a mesh edge (Drake returns an arbitrary direction there), so the normal is the gradient
    averaged over a 0.05 mm ring (edge, in the plane normal to n) or cross (surface) about the
    point: a wall's own normal, and at a symmetric corner the bisector of its two walls' normals.
    The top is sought inward along the negated averaged normal at the wall point (into the corner
    at a corner, where the probe's own normal may point past it); an inset that leaves a narrow top
    (near a sharp point) ends the search.

Where it is undefined
    An edge has no frame where the probe is nearer the top or bottom face than any wall (the sensor
    more than the probe depth, 10 mm by default, in from every wall) or no top is found above the
    wall: ``CalcContactFrame`` returns ``None``. Nothing here raises for a sensor pose;
    :class:`NoGroundTruth` is a configuration error (no geometry, a half space for an edge, a probe
    deeper than the object).

Locating a feature (``pbts collect``)
    :func:`FirstSurfaceAlong` casts a ray against the object (sphere tracing the signed distance),
    :func:`ExtentAlong` bounds it along a direction and :func:`NearestSurface` is the signed
    distance to it: collection finds where a stimulus's surface or rim is from them and the
    contact frames above, before its arm moves.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
from pydrake.geometry import GeometryId, QueryObject
from pydrake.math import RigidTransform, RotationMatrix


class NoGroundTruth(RuntimeError):
    """The ground truth cannot be set up for this object and feature (a configuration error)."""


#: Within this distance of the surface the signed distance's own gradient is not used (m).
_ON_SURFACE = 1e-5
#: Radius of the ring (edge) or cross (surface) over which the gradient is averaged there (m).
_AVERAGING_RADIUS = 5e-5


def _nearest(query_object: QueryObject, p_BQ: np.ndarray, geometry_ids: frozenset):
    nearest = None
    for result in query_object.ComputeSignedDistanceToPoint(p_BQ, np.inf):
        if result.id_G in geometry_ids and (nearest is None or result.distance < nearest.distance):
            nearest = result
    return nearest


def NearestSurface(query_object: QueryObject, p_BQ: np.ndarray, geometry_ids):
    """The signed distance from ``p_BQ`` (in B) to the nearest of ``geometry_ids``, as
    ``ComputeSignedDistanceToPoint`` gives it (``distance``, ``grad_W``, ...), or None where
    none of them answers."""
    return _nearest(query_object, np.asarray(p_BQ, dtype=float), frozenset(geometry_ids))


def _averaged_gradient(query_object: QueryObject, p_BQ: np.ndarray, geometry_ids: frozenset,
                       directions: np.ndarray) -> Optional[np.ndarray]:
    """The signed distance's gradient at ``p_BQ`` as a central difference over the symmetric set
    ``directions`` (unit rows) at ``_AVERAGING_RADIUS``: defined at corners and on mesh edges too."""
    gradient = np.zeros(3)
    for u in directions:
        hit = _nearest(query_object, p_BQ + _AVERAGING_RADIUS * u, geometry_ids)
        if hit is None:
            return None
        gradient += hit.distance * u
    return _unit(gradient)


def _unit(v: np.ndarray) -> Optional[np.ndarray]:
    norm = np.linalg.norm(v)
    return None if norm < 1e-9 else v / norm


def _frame(origin: np.ndarray, x_axis: np.ndarray, z_axis: np.ndarray) -> RigidTransform:
    y_axis = np.cross(z_axis, x_axis)
    return RigidTransform(RotationMatrix(np.column_stack([x_axis, y_axis, z_axis])), origin)


_CROSS = np.vstack([np.eye(3), -np.eye(3)])


def ExtentAlong(query_object: QueryObject, geometry_ids, direction: np.ndarray) -> tuple[float, float]:
    """(lowest, highest) projection onto ``direction`` (unit, in B) of the geometries' oriented
    bounding boxes (m): where the object lies along it. A geometry without a box (a half space)
    raises :class:`NoGroundTruth`."""
    heights = []
    for geometry_id in geometry_ids:
        obb = query_object.ComputeObbInWorld(geometry_id)
        if obb is None:
            raise NoGroundTruth(f"geometry {geometry_id} has no bounding box (a half space is unbounded)")
        X_WB, half = obb.pose(), obb.half_width()
        for sx in (-1, 1):
            for sy in (-1, 1):
                for sz in (-1, 1):
                    corner = X_WB @ (half * np.array([sx, sy, sz]))
                    heights.append(float(corner.dot(direction)))
    if not heights:
        raise NoGroundTruth("there is no geometry to bound")
    return min(heights), max(heights)


#: Sphere tracing stops this near the surface (m).
_ON_RAY_SURFACE = 1e-7


def FirstSurfaceAlong(query_object: QueryObject, geometry_ids, origin: np.ndarray, direction: np.ndarray,
                      max_distance: float, max_steps: int = 500) -> Optional[np.ndarray]:
    """The first point of the geometries' surface on the ray from ``origin`` along the unit
    ``direction`` (in B), within ``max_distance`` (m): where the ray enters the object from
    outside, or leaves it from inside. A ray cast by sphere tracing the signed distance (each
    step as long as the distance to the nearest surface, so none is stepped over); None where
    the ray meets no surface."""
    ids = frozenset(geometry_ids)
    origin, direction = np.asarray(origin, dtype=float), np.asarray(direction, dtype=float)
    t = 0.0
    for _ in range(max_steps):
        point = origin + t * direction
        hit = _nearest(query_object, point, ids)
        if hit is None:
            return None
        if abs(hit.distance) < _ON_RAY_SURFACE:
            return point
        t += abs(hit.distance)
        if t > max_distance:
            return None
    return None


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
        if abs(nearest.distance) < _ON_SURFACE:
            z_axis = _averaged_gradient(query_object, p, self._ids, _CROSS)
        else:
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

    _INSETS = (0.05e-3, 0.5e-3, 1e-3, 2e-3, 4e-3, 8e-3)  # where the top is sought, inside the wall (m)
    _RING_POINTS = 8  # directions of the averaging ring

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
        e1 = _unit(np.cross(self._n, [1.0, 0, 0]))
        if e1 is None:
            e1 = _unit(np.cross(self._n, [0, 1.0, 0]))
        e2 = np.cross(self._n, e1)
        angles = 2 * np.pi * np.arange(self._RING_POINTS) / self._RING_POINTS
        self._ring = np.outer(np.cos(angles), e1) + np.outer(np.sin(angles), e2)  # in the plane normal to n

    def _calc_slab(self, query_object: QueryObject) -> tuple[float, float, float]:
        bottom, top = ExtentAlong(query_object, self._ids, self._n)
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
                # The gradient on the surface itself is ill-defined on a mesh: take it just above
                # (close enough that a rim nearby, at a narrow point of the top, is not nearer).
                above = _nearest(query_object, p + 1e-6 * n, self._ids)
                normal = None if above is None else _unit(np.asarray(above.grad_W).reshape(3))
                if normal is None or normal.dot(n) < 0.3:
                    return None
                return p, normal
            p = p - hit.distance * n
            if p.dot(n) < top - 0.2:
                return None
        return None

    def CalcTopHeight(self, query_object: QueryObject) -> float:
        """The object's highest point along the up direction (m, in B)."""
        if self._slab is None:
            self._slab = self._calc_slab(query_object)
        return self._slab[0]

    def CalcProbeHeight(self, query_object: QueryObject) -> float:
        """The height along the up direction (m, in B) at which a sensor at or above the top
        probes for the side wall: the probe depth (at most half the thickness) below the top."""
        top = self.CalcTopHeight(query_object)
        _, bottom, depth = self._slab
        return top - min(depth, 0.5 * (top - bottom))

    def _wall_normal(self, query_object: QueryObject, point: np.ndarray) -> Optional[np.ndarray]:
        """The averaged outward wall normal at ``point`` in the plane normal to n (module docstring)."""
        gradient = _averaged_gradient(query_object, point, self._ids, self._ring)
        return None if gradient is None else _unit(gradient - gradient.dot(self._n) * self._n)

    def _top_inside(self, query_object: QueryObject, wall_point: np.ndarray, inward: np.ndarray, top: float):
        """(point, normal) of the top surface, sought at growing insets from ``wall_point`` along
        ``inward`` until its normal settles (a rounded rim is stepped over, and insets that leave
        a narrow top end the search); None where none of them is over the top."""
        found = []
        for inset in self._INSETS:
            surface = self._surface_below(query_object, wall_point + inset * inward, top)
            if surface is None:
                if found:
                    break
                continue
            found.append(surface)
            if len(found) >= 2 and found[-2][1].dot(found[-1][1]) > np.cos(np.radians(2.0)):
                found.pop()
                break
        return found[-1] if found else None

    def CalcContactFrame(self, query_object: QueryObject, X_BS: RigidTransform) -> Optional[RigidTransform]:
        """X_BF for the sensor at X_BS, or None where the nearest edge is not determined."""
        top = self.CalcTopHeight(query_object)
        _, bottom, depth = self._slab
        n = self._n
        p = X_BS.translation()
        # At least the probe depth (or half the thickness) from the top and bottom faces, however
        # high or low the sensor is, so that the probe's nearest surface is a wall within that range.
        margin = min(depth, 0.5 * (top - bottom))
        probe_height = min(max(p.dot(n) - depth, bottom + margin), top - margin)
        q = p - (p.dot(n) - probe_height) * n
        nearest = _nearest(query_object, q, self._ids)
        if nearest is None:
            return None
        if abs(nearest.distance) < _ON_SURFACE:  # on the wall: there the gradient is averaged
            wall_normal = averaged_normal = self._wall_normal(query_object, q)
            if wall_normal is None:
                return None
            wall_point = q
        else:
            grad = np.asarray(nearest.grad_W).reshape(3)
            # The nearest surface must be a side wall, not the top or bottom face (|grad . n| ~ 1).
            if abs(grad.dot(n)) > 1e-3:
                return None
            wall_normal = _unit(grad - grad.dot(n) * n)
            if wall_normal is None:
                return None
            wall_point = q - nearest.distance * wall_normal
            averaged_normal = self._wall_normal(query_object, wall_point)
        # Inward along the averaged normal: the wall's own normal, or at a corner into the corner.
        surface = None if averaged_normal is None else self._top_inside(query_object, wall_point, -averaged_normal, top)
        if surface is None:
            return None
        top_point, z_axis = surface
        x_axis = _unit(wall_normal - wall_normal.dot(z_axis) * z_axis)
        if x_axis is None:
            return None
        # The rim straight above the wall point, on the top's tangent plane (the edge of its flat part).
        rim = wall_point + ((top_point - wall_point).dot(z_axis) / n.dot(z_axis)) * n
        return _frame(rim, x_axis, z_axis)
