#!/usr/bin/env python3
"""Writes the paper's irregular-object library (OBJ meshes + SDF models) into sdf/objects/.

    .venv/bin/python scripts/make_objects.py [--out DIR]

Every object is a closed, consistently outward-oriented triangle mesh (each edge shared by exactly
two faces, positive signed volume) with per-corner normals (smooth within a surface, sharp across
creases), so that Drake's signed-distance queries are well defined and its VTK renderer accepts it.
Only numpy and the standard library are used, and the output is byte-for-byte reproducible: the
committed files in sdf/objects/ are exactly what this script writes.

Geometry is built in millimetres and written in metres.

- Surfaces (model origin directly below the start point, the top centre, which is at (0, 0, H)):
  ``saddle``, ``wave``, ``head`` (a face looking up +z, non-convex eye sockets) and ``brain``
  (a bumpy dome, compliant hydroelastic).
- Planar edges (20 mm prisms, flat top at model z = 0, origin at the centre of the top face):
  ``volute``, ``teardrop``, ``clover``, ``spiral``; and ``lid`` (15 mm, rounded top edge).
- 3D edges (height-field topped prisms; origin at the footprint centre, at the top surface
  height there): ``saddle_edge``, ``wave_edge``.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

REPO = Path(__file__).resolve().parent.parent
DEFAULT_OUT = REPO / "sdf" / "objects"
CREASE_DEG = 35.0  # faces meeting at more than this share no normal (sharp edge)


# --------------------------------------------------------------------------------------- meshes


@dataclass
class Solid:
    """A closed triangle mesh (mm) and what the SDF says about it."""

    name: str
    vertices: np.ndarray  # (n, 3) mm
    faces: np.ndarray  # (m, 3) int, counter-clockwise seen from outside
    feature: str  # surface / edge / 3D edge
    frame: str  # where the model frame is
    description: str
    start_mm: tuple  # the natural start point in the model frame (mm)
    start_normal: tuple = (0.0, 0.0, 1.0)  # outward surface normal (surface) or edge normal (edge)
    density: float = 700.0  # kg/m^3 (a 3D print with partial infill)
    compliant: bool = False
    colour: str = "0.88 0.88 0.86 1"


def resample_closed(loop: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """m points of the closed polyline ``loop`` uniformly in arc length from loop[0]; their params."""
    closed = np.vstack([loop, loop[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.arange(m) / m * s[-1]
    pts = np.column_stack([np.interp(t, s, closed[:, k]) for k in range(2)])
    return pts, t / s[-1]


def loop_params(loop: np.ndarray) -> np.ndarray:
    """Normalised arc-length parameter in [0, 1) of each vertex of a closed polyline."""
    closed = np.vstack([loop, loop[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)[:-1]]) / seg.sum()


def zip_rings(a: np.ndarray, ta: np.ndarray, b: np.ndarray, tb: np.ndarray) -> list:
    """Triangles between an inner ring a and an outer ring b (both CCW, params in [0, 1))."""
    tris = []
    i = j = 0
    na, nb = len(a), len(b)
    while i < na or j < nb:
        ta_next = ta[i + 1] if i + 1 < na else 1.0
        tb_next = tb[j + 1] if j + 1 < nb else 1.0
        if j < nb and (i >= na or tb_next <= ta_next):
            tris.append((a[i % na], b[j], b[(j + 1) % nb]))
            j += 1
        else:
            tris.append((a[i], b[j % nb], a[(i + 1) % na]))
            i += 1
    return tris


def polar_cap(boundary: np.ndarray, n_rings: int, decimate: float = 1.0, multiple: int = 1,
              centre=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A triangulation of a region star-shaped about ``centre``: rings that are scaled copies of
    the boundary. The boundary's vertices come first, in order (CCW); the interior rings have
    about len(boundary) * rho / decimate points (a multiple of ``multiple``)."""
    centre = np.asarray(centre, dtype=float)
    m = len(boundary)
    params = loop_params(boundary)
    rings = [(np.arange(m), params)]
    pts = [boundary]
    count = m
    for i in range(n_rings - 1, 0, -1):
        rho = i / n_rings
        k = max(6, multiple * max(1, round(m * rho / decimate / multiple)))
        ring, t = resample_closed(boundary, k)
        pts.append(centre + rho * (ring - centre))
        rings.append((np.arange(count, count + k), t))
        count += k
    pts.append(centre[None, :])
    tris = []
    for (outer, t_out), (inner, t_in) in zip(rings[:-1], rings[1:]):
        tris += zip_rings(inner, t_in, outer, t_out)
    inner, _ = rings[-1]
    tris += [(count, inner[q], inner[(q + 1) % len(inner)]) for q in range(len(inner))]
    return np.vstack(pts), np.array(tris, dtype=np.int64)


def extrude(top_xy, top_tris, top_z, bottom_xy, bottom_tris, bottom_z: float, m: int):
    """A solid between a top cap (heights top_z) and a flat bottom cap, joined by vertical walls
    along their common boundary (the first m vertices of both caps, CCW)."""
    top = np.column_stack([top_xy, top_z])
    bottom = np.column_stack([bottom_xy, np.full(len(bottom_xy), bottom_z)])
    if not np.allclose(top_xy[:m], bottom_xy[:m]):
        raise ValueError("the caps do not share their boundary")
    off = len(top)
    faces = [top_tris, bottom_tris[:, ::-1] + off]
    k = np.arange(m)
    ta, tb, ba, bb = k, (k + 1) % m, k + off, (k + 1) % m + off
    faces += [np.column_stack([ta, ba, bb]), np.column_stack([ta, bb, tb])]
    return np.vstack([top, bottom]), np.vstack(faces)


def height_field_solid(boundary, n_rings, height, bottom_z, decimate=1.0, multiple=1,
                       bottom_rings=8, bottom_decimate=6.0):
    top_xy, top_tris = polar_cap(boundary, n_rings, decimate, multiple)
    bot_xy, bot_tris = polar_cap(boundary, bottom_rings, bottom_decimate, multiple)
    return extrude(top_xy, top_tris, height(top_xy[:, 0], top_xy[:, 1]), bot_xy, bot_tris, bottom_z,
                   len(boundary))


def flat_prism(boundary, thickness, n_rings=14, decimate=4.0):
    xy, tris = polar_cap(boundary, n_rings, decimate)
    return extrude(xy, tris, np.zeros(len(xy)), xy, tris, -thickness, len(boundary))


# -------------------------------------------------------------------------------------- outlines


def square(half: float, m: int) -> np.ndarray:
    """CCW square outline from (half, 0), m points (a multiple of 8 so that corners are kept)."""
    corners = np.array([[half, 0], [half, half], [-half, half], [-half, -half], [half, -half]])
    pts, _ = resample_closed(corners, m)
    return pts


def ellipse(ax: float, ay: float, m: int) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    pts, _ = resample_closed(np.column_stack([ax * np.cos(t), ay * np.sin(t)]), m)
    return pts


def polar_outline(r: Callable, m: int, dense: int = 40000) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, dense, endpoint=False)
    rr = r(t)
    pts, _ = resample_closed(np.column_stack([rr * np.cos(t), rr * np.sin(t)]), m)
    return pts


def smooth_window(rho2, width=0.15):
    """1 inside, falling smoothly to 0 at the rim of a footprint (rho2 = normalised radius^2)."""
    s = np.clip((1 - rho2) / width, 0, 1)
    return s * s * (3 - 2 * s)


# -------------------------------------------------------------------------------------- objects

SADDLE = dict(half=80.0, a=1 / 250.0, H=42.0)
WAVE = dict(half=80.0, A=8.0, L=90.0, H=25.0)
HEAD = dict(ax=65.0, ay=80.0, dome=40.0, plinth=10.0, eye=(27.0, 6.0), eye_depth=5.0, eye_sigma=10.0)
BRAIN = dict(ax=75.0, ay=60.0, dome=38.0, plinth=6.0, gyri=1.2, wavelength=40.0, meander=0.8,
             fissure=1.5, fissure_sigma=10.0)
EDGE_R = 70.0  # footprint radius of the 3D-edge slabs


def saddle_height(x, y):
    return SADDLE["H"] + SADDLE["a"] * (x ** 2 - y ** 2)


def wave_height(x, y):
    k = 2 * np.pi / WAVE["L"]
    return WAVE["H"] + WAVE["A"] * np.cos(k * x) * np.cos(k * y)


def head_height(x, y):
    p = HEAD
    rho2 = np.minimum((x / p["ax"]) ** 2 + (y / p["ay"]) ** 2, 1.0)
    dome = p["dome"] * (1 - rho2) ** 0.6
    ex, ey = p["eye"]
    s2 = 2 * p["eye_sigma"] ** 2
    eyes = -p["eye_depth"] * (np.exp(-((x - ex) ** 2 + (y - ey) ** 2) / s2)
                              + np.exp(-((x + ex) ** 2 + (y - ey) ** 2) / s2))
    brow = 3.5 * np.exp(-((y - 19) / 8) ** 2) * np.exp(-(x / 34) ** 4)
    along = np.where(y >= -22, np.exp(-((y + 22) / 11) ** 2), np.exp(-((y + 22) / 10) ** 2))
    nose = 10.0 * np.exp(-x ** 2 / (2 * 9.5 ** 2)) * along
    cheeks = 2.5 * np.exp(-((np.abs(x) - 30) ** 2 + (y + 18) ** 2) / (2 * 12 ** 2))
    mouth = -1.5 * np.exp(-((y + 42) / 4.5) ** 2) * np.exp(-(x / 16) ** 4)
    chin = 3.0 * np.exp(-(x / 16) ** 2 - ((y + 60) / 9) ** 2)
    features = (eyes + brow + nose + cheeks + mouth + chin) * smooth_window(rho2)
    return p["plinth"] + dome + features


def brain_height(x, y):
    p = BRAIN
    rho2 = np.minimum((x / p["ax"]) ** 2 + (y / p["ay"]) ** 2, 1.0)
    dome = p["dome"] * (1 - rho2) ** 0.55
    a = np.radians(35)
    u = x * np.cos(a) + np.abs(y) * np.sin(a)
    v = -x * np.sin(a) + np.abs(y) * np.cos(a)
    gyri = p["gyri"] * np.cos(2 * np.pi / p["wavelength"] * u + p["meander"] * np.sin(2 * np.pi / 50 * v))
    gyri *= 1 - np.exp(-(y / 8) ** 2)
    fissure = -p["fissure"] * np.exp(-(y / p["fissure_sigma"]) ** 2) * np.exp(-(x / 62) ** 8)
    return p["plinth"] + dome + (gyri + fissure) * smooth_window(rho2, 0.25)


def make_saddle() -> Solid:
    half = SADDLE["half"]
    v, f = height_field_solid(square(half, 256), 32, saddle_height, 0.0, multiple=8)
    H = SADDLE["H"]
    return Solid(
        "saddle", v, f, "surface",
        f"origin at the centre of the base footprint, directly below the start point (the saddle "
        f"point, top centre) which is at model (0, 0, {H:g}) mm; top surface z = {H:g} + (x^2 - y^2)/250 mm",
        f"3D saddle surface: z = a (x^2 - y^2), a = 1/250 per mm, over a {2 * half:g} x {2 * half:g} mm "
        f"square on a solid block (top from {H - 25.6:g} to {H + 25.6:g} mm above the base); curvature "
        f"radius 125 mm at the saddle point",
        (0.0, 0.0, H))


def make_wave() -> Solid:
    half, H = WAVE["half"], WAVE["H"]
    v, f = height_field_solid(square(half, 256), 32, wave_height, 0.0, multiple=8)
    return Solid(
        "wave", v, f, "surface",
        f"origin at the centre of the base footprint, directly below the start point (a crest, top "
        f"centre) which is at model (0, 0, {H + WAVE['A']:g}) mm",
        f"3D wave surface: z = {H:g} + {WAVE['A']:g} cos(2 pi x / {WAVE['L']:g}) cos(2 pi y / {WAVE['L']:g}) mm "
        f"over a {2 * half:g} x {2 * half:g} mm square on a solid block; crests and troughs have a "
        f"25.6 mm curvature radius, slopes stay below 30 deg",
        (0.0, 0.0, H + WAVE["A"]))


def _normal_of(height, x, y, h=1e-3):
    gx = (height(x + h, y) - height(x - h, y)) / (2 * h)
    gy = (height(x, y + h) - height(x, y - h)) / (2 * h)
    n = np.array([-gx, -gy, 1.0])
    return tuple(float(c) for c in n / np.linalg.norm(n))


def make_head() -> Solid:
    p = HEAD
    v, f = height_field_solid(ellipse(p["ax"], p["ay"], 252), 40, head_height, 0.0)
    H = float(head_height(np.array(0.0), np.array(0.0)))
    ex, ey = p["eye"]
    return Solid(
        "head", v, f, "surface",
        f"origin at the centre of the elliptical footprint, directly below the start point (the bridge "
        f"of the nose between the eyes, top centre) which is at model (0, 0, {H:.2f}) mm; the face "
        f"looks up +z, +y is up the face (forehead), -y towards the chin",
        f"head surface: a face on an elliptical dome ({2 * p['ax']:g} x {2 * p['ay']:g} mm footprint, "
        f"{p['plinth']:g} mm plinth) with a brow ridge, a nose (tip at y = -22 mm), cheeks, mouth, "
        f"chin and two eye sockets: concave dimples {p['eye_depth']:g} mm deep centred at "
        f"(+-{ex:g}, {ey:g}) mm (so the mesh is not convex)",
        (0.0, 0.0, H), start_normal=_normal_of(head_height, 0.0, 0.0), colour="0.90 0.82 0.74 1")


def make_brain() -> Solid:
    p = BRAIN
    v, f = height_field_solid(ellipse(p["ax"], p["ay"], 240), 40, brain_height, 0.0)
    H = float(brain_height(np.array(0.0), np.array(0.0)))
    return Solid(
        "brain", v, f, "surface",
        f"origin at the centre of the elliptical footprint, directly below the start point (the top "
        f"centre, in the longitudinal fissure) which is at model (0, 0, {H:.2f}) mm; x runs front to back",
        f"'squishy brain': a bumpy ellipsoidal dome ({2 * p['ax']:g} x {2 * p['ay']:g} mm footprint, "
        f"{p['plinth']:g} mm plinth) with meandering gyri ({p['gyri']:g} mm ridges, {p['wavelength']:g} mm "
        f"wavelength, curvature radii 17 mm and up) and a {p['fissure']:g} mm deep longitudinal fissure along "
        f"x. COMPLIANT: soft hydroelastic (modulus 5e4 Pa), it yields "
        f"under the sensor in dynamic mode (the kinematic oracle sees the undeformed shape; Drake builds "
        f"a compliant OBJ's pressure field on its convex hull, signed distance uses the true mesh)",
        (0.0, 0.0, H), density=250.0, compliant=True, colour="0.93 0.62 0.66 1")


def _rim_start(boundary: np.ndarray) -> tuple[tuple, tuple]:
    """The rim point on the +x axis (largest x) and the outward edge normal there (2D)."""
    n = len(boundary)
    d = np.roll(boundary, -1, axis=0) - boundary  # segment q runs from vertex q to vertex q + 1
    seg_normal = np.column_stack([d[:, 1], -d[:, 0]]) / np.linalg.norm(d, axis=1, keepdims=True)
    best = None  # (x, normal) of the crossing of the +x axis furthest out
    for q in range(n):
        p0, p1 = boundary[q], boundary[(q + 1) % n]
        if p0[1] == 0 and p0[0] > 0:  # on a vertex: the mean of its two segments' normals
            x, normal = p0[0], seg_normal[q] + seg_normal[q - 1]
        elif (p0[1] < 0 < p1[1]) or (p1[1] < 0 < p0[1]):
            x = p0[0] + p0[1] / (p0[1] - p1[1]) * (p1[0] - p0[0])
            normal = seg_normal[q]  # CCW: outward is to the right
        else:
            continue
        if x > 0 and (best is None or x > best[0]):
            best = (x, normal / np.linalg.norm(normal))
    x, normal = best
    return (float(x), 0.0, 0.0), (float(normal[0]), float(normal[1]), 0.0)


def _planar(name, boundary, description, frame_extra="", colour="0.88 0.88 0.86 1", n_rings=14):
    v, f = flat_prism(boundary, 20.0, n_rings=n_rings)
    start, normal = _rim_start(boundary)
    return Solid(
        name, v, f, "edge",
        "origin at the centre of the TOP face (like disk.sdf): the top face is the plane z = 0 with "
        "outward normal +z, the bottom is z = -20 mm" + frame_extra,
        description, start, start_normal=normal, colour=colour)


def volute_radius(t):
    """One turn of a scroll: r grows 35 -> 70 mm, then returns smoothly over 24 deg (at -x)."""
    r0, r1, ret = 35.0, 70.0, np.radians(24)
    start = np.pi + ret / 2  # the growth starts just past -x, the return ends there
    psi = np.mod(t - start, 2 * np.pi)
    grow = 2 * np.pi - ret
    s = np.where(psi < grow, psi / grow, 0.5 * (1 + np.cos(np.pi * (psi - grow) / ret)))
    return r0 + (r1 - r0) * s


def make_volute() -> Solid:
    b = polar_outline(volute_radius, 520)
    return _planar("volute", b,
                   "planar volute: one turn of a scroll, r growing linearly from 35 to 70 mm with angle, "
                   "closed by a smooth 24 deg return near -x that makes a rounded convex corner (radius "
                   "~11 mm) and a tight concave one (radius ~4 mm); 20 mm thick",
                   ", centre of the scroll at the origin", colour="0.80 0.86 0.92 1")


def teardrop_outline(m: int, R=45.0, D=100.0) -> np.ndarray:
    """A circle of radius R with a sharp point at (-D, 0): the convex hull of both (CCW from +x)."""
    alpha = math.acos(R / D)  # the tangent points are at angles pi -+ alpha about the centre
    arc = np.linspace(-(np.pi - alpha), np.pi - alpha, 20001)  # from lower to upper tangent point
    circle = np.column_stack([R * np.cos(arc), R * np.sin(arc)])
    upper, lower = circle[-1], circle[0]
    line1 = np.linspace(upper, [-D, 0.0], 4000, endpoint=False)[1:]
    line2 = np.linspace([-D, 0.0], lower, 4000, endpoint=False)
    dense = np.vstack([circle[10000:], line1, line2, circle[:10000]])  # starts at (R, 0)
    # resample by arc length, but keep the point exactly
    closed = np.vstack([dense, dense[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    i_tip = int(np.argmin(np.linalg.norm(dense - [-D, 0.0], axis=1)))
    s_tip, total = s[i_tip], s[-1]
    n1 = round(m * s_tip / total)
    t = np.concatenate([np.linspace(0, s_tip, n1, endpoint=False),
                        np.linspace(s_tip, total, m - n1, endpoint=False)])
    pts = np.column_stack([np.interp(t, s, closed[:, k]) for k in range(2)])
    pts[n1] = [-D, 0.0]
    return pts


def make_teardrop() -> Solid:
    b = teardrop_outline(520)
    return _planar("teardrop", b,
                   "planar teardrop: a round body (circle of radius 45 mm about the origin) with one sharp "
                   "point at (-100, 0) mm, tangent straight flanks (53 deg point); 145 x 90 mm, 20 mm thick",
                   ", centre of the round body at the origin, the point towards -x", colour="0.92 0.86 0.74 1")


def make_clover() -> Solid:
    b = polar_outline(lambda t: 52.0 + 9.0 * np.cos(4 * t), 520)
    return _planar("clover", b,
                   "planar clover: r = 52 + 9 cos(4 theta) mm (four lobes, r 43..61 mm; lobe tips have a "
                   "17 mm curvature radius, the concave valleys 16 mm); 122 mm across, 20 mm thick",
                   ", centre of the clover at the origin, lobe tips on the +-x and +-y axes",
                   colour="0.76 0.90 0.76 1")


SPIRAL = dict(r0=19.0, k=6.6, w=25.0, turns=1.42)


def spiral_solid():
    """A thick Archimedean spiral arm, with round end caps; top cap as a 2-column strip."""
    p = SPIRAL
    r0, k, w, te = p["r0"], p["k"], p["w"], 2 * np.pi * p["turns"]
    th = np.linspace(0, te, 40001)
    r = r0 + k * th
    c = np.column_stack([r * np.cos(th), r * np.sin(th)])
    d = np.column_stack([k * np.cos(th) - r * np.sin(th), k * np.sin(th) + r * np.cos(th)])
    t = d / np.linalg.norm(d, axis=1, keepdims=True)
    nl = np.column_stack([-t[:, 1], t[:, 0]])  # left of the direction of travel: inwards
    outer = c - w / 2 * nl
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(outer, axis=0), axis=1))])
    K = int(round(s[-1] / 0.8))
    samples = np.linspace(0, s[-1], K + 1)
    idx = np.interp(samples, s, np.arange(len(th)))
    ths = np.interp(idx, np.arange(len(th)), th)
    rs = r0 + k * ths
    C = np.column_stack([rs * np.cos(ths), rs * np.sin(ths)])
    D = np.column_stack([k * np.cos(ths) - rs * np.sin(ths), k * np.sin(ths) + rs * np.cos(ths)])
    T = D / np.linalg.norm(D, axis=1, keepdims=True)
    NL = np.column_stack([-T[:, 1], T[:, 0]])
    O, I = C - w / 2 * NL, C + w / 2 * NL
    mcap = 48
    psi = np.linspace(0, np.pi, mcap + 1)[1:-1]
    end = C[-1] + w / 2 * (-np.cos(psi)[:, None] * NL[-1] + np.sin(psi)[:, None] * T[-1])
    tip = C[0] + w / 2 * (np.cos(psi)[:, None] * NL[0] - np.sin(psi)[:, None] * T[0])
    boundary = np.vstack([O, end, I[::-1], tip])
    nO, nE = K + 1, len(end)
    iO = np.arange(nO)
    iE = nO + np.arange(nE)
    iI = nO + nE + np.arange(nO)[::-1]  # iI[k] is the index of I_k
    iT = 2 * nO + nE + np.arange(nE)
    m = len(boundary)
    iC = m + np.arange(nO)
    xy = np.vstack([boundary, C])
    tris = []
    for q in range(K):
        tris += [(iO[q], iO[q + 1], iC[q + 1]), (iO[q], iC[q + 1], iC[q])]
        tris += [(iC[q], iC[q + 1], iI[q + 1]), (iC[q], iI[q + 1], iI[q])]
    ring = [iO[K], *iE, iI[K]]
    tris += [(iC[K], ring[j], ring[j + 1]) for j in range(len(ring) - 1)]
    ring = [iI[0], *iT, iO[0]]
    tris += [(iC[0], ring[j], ring[j + 1]) for j in range(len(ring) - 1)]
    tris = np.array(tris, dtype=np.int64)
    v, f = extrude(xy, tris, np.zeros(len(xy)), xy, tris, -20.0, m)
    return v, f, boundary


def make_spiral() -> Solid:
    v, f, boundary = spiral_solid()
    start, normal = _rim_start(boundary)
    p = SPIRAL
    return Solid(
        "spiral", v, f, "edge",
        "origin at the centre of the TOP face: the top face is the plane z = 0 with outward normal +z, "
        "the bottom is z = -20 mm; the spiral's pole (centre) is at the origin",
        f"planar spiral: a {p['w']:g} mm wide arm along the Archimedean spiral r = {p['r0']:g} + "
        f"{p['k']:g} theta mm for {p['turns']:g} turns, round end caps; a {2 * np.pi * p['k'] - p['w']:.1f} mm "
        f"channel between the turns winds in to the inner tip (the cap at theta = 0, radius "
        f"{p['w'] / 2:g} mm); 20 mm thick",
        start, start_normal=normal, colour="0.92 0.80 0.60 1")


def make_lid(R=50.0, T=15.0, fil=5.0, m=360, n_fillet=8) -> Solid:
    """A revolved disk: flat top of radius R - fil, quarter-round fillet, vertical wall, flat bottom."""
    t = 2 * np.pi * np.arange(m) / m
    unit = np.column_stack([np.cos(t), np.sin(t)])
    top_xy, top_tris = polar_cap((R - fil) * unit, 12, 4.0)
    verts = [np.column_stack([top_xy, np.zeros(len(top_xy))])]
    faces = [top_tris]
    prev = np.arange(m)
    count = len(top_xy)
    params = np.arange(m) / m
    profile = [(R - fil + fil * math.sin(phi), -fil + fil * math.cos(phi))
               for phi in np.linspace(0, np.pi / 2, n_fillet + 1)[1:]] + [(R, -T)]
    for radius, z in profile:
        ring = np.arange(count, count + m)
        verts.append(np.column_stack([radius * unit, np.full(m, z)]))
        faces.append(np.array(zip_rings(prev, params, ring, params), dtype=np.int64))
        prev, count = ring, count + m
    bot_xy, bot_tris = polar_cap(R * unit, 10, 6.0)
    bottom = np.arange(count, count + len(bot_xy))
    bottom[:m] = prev  # the bottom cap's boundary is the foot of the wall
    new = np.arange(m, len(bot_xy))
    bottom[m:] = count + np.arange(len(new))
    verts.append(np.column_stack([bot_xy[m:], np.full(len(new), -T)]))
    faces.append(bottom[bot_tris[:, ::-1]])
    v, f = np.vstack(verts), np.vstack(faces)
    return Solid(
        "lid", v, f, "edge",
        "origin at the centre of the flat TOP face: the top is the plane z = 0 (flat out to r = 45 mm) "
        "with outward normal +z, the bottom is z = -15 mm",
        f"container lid: a {2 * R:g} mm diameter, {T:g} mm thick disk whose top edge is a blunt rounded "
        f"edge (quarter-round fillet of radius {fil:g} mm, top flat to r = {R - fil:g} mm, vertical wall "
        f"below z = -{fil:g} mm)",
        (R, 0.0, 0.0), start_normal=(1.0, 0.0, 0.0), density=900.0, colour="0.30 0.45 0.75 1")


def make_saddle_edge() -> Solid:
    a = 15.0 / EDGE_R ** 2
    h = lambda x, y: a * (x ** 2 - y ** 2)  # noqa: E731
    t = 2 * np.pi * np.arange(528) / 528
    boundary = EDGE_R * np.column_stack([np.cos(t), np.sin(t)])
    v, f = height_field_solid(boundary, 28, h, -30.0, decimate=3.0)
    return Solid(
        "saddle_edge", v, f, "3D edge",
        "origin at the centre of the circular footprint, at the height of the top surface there (the "
        "saddle point); top z = (x^2 - y^2) * 15/70^2 mm, flat bottom at z = -30 mm",
        f"3D saddle edge: a {2 * EDGE_R:g} mm diameter slab with vertical side walls and the saddle "
        f"z = a (x^2 - y^2) as its top (a = 15/70^2 per mm), so the rim goes up and down twice: "
        f"z = 15 cos(2 theta) mm on the rim; the wall is 15..45 mm tall",
        (EDGE_R, 0.0, 15.0), start_normal=(1.0, 0.0, 0.0))


def make_wave_edge() -> Solid:
    A, L = WAVE["A"], WAVE["L"]
    k = 2 * np.pi / L
    h = lambda x, y: A * np.cos(k * x) * np.cos(k * y) - A  # noqa: E731
    t = 2 * np.pi * np.arange(528) / 528
    boundary = EDGE_R * np.column_stack([np.cos(t), np.sin(t)])
    v, f = height_field_solid(boundary, 28, h, -31.0, decimate=3.0)
    rim = float(h(EDGE_R, 0.0))
    return Solid(
        "wave_edge", v, f, "3D edge",
        f"origin at the centre of the circular footprint, at the height of the top surface there (a "
        f"crest); top z = {A:g} (cos(2 pi x/{L:g}) cos(2 pi y/{L:g}) - 1) mm, flat bottom at z = -31 mm",
        f"3D wave edge: a {2 * EDGE_R:g} mm diameter slab with vertical side walls and the wave surface "
        f"(the 'wave' object's function) as its top, so the rim goes up and down (z from -16 to 0 mm); "
        f"the wall is 15..31 mm tall",
        (EDGE_R, 0.0, rim), start_normal=(1.0, 0.0, 0.0))


BUILDERS = [make_saddle, make_wave, make_head, make_brain, make_volute, make_teardrop, make_clover,
            make_spiral, make_lid, make_saddle_edge, make_wave_edge]


# ----------------------------------------------------------------------------------- properties


def clean(a: np.ndarray, decimals: int) -> np.ndarray:
    return np.round(a, decimals) + 0.0  # + 0.0 turns -0.0 into 0.0


def face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def corner_normals(v: np.ndarray, f: np.ndarray, crease_deg: float = CREASE_DEG) -> np.ndarray:
    """(m, 3, 3): for each face corner, the area-weighted mean normal of the faces around that
    vertex that meet this face at less than ``crease_deg`` (so creases stay sharp)."""
    fn = face_normals(v, f)
    area = np.linalg.norm(fn, axis=1)
    if np.any(area <= 0):
        raise ValueError("degenerate triangle")
    fu = fn / area[:, None]
    corner_v = f.ravel()
    corner_f = np.repeat(np.arange(len(f)), 3)
    order = np.argsort(corner_v, kind="stable")
    sv, sf = corner_v[order], corner_f[order]
    starts = np.searchsorted(sv, np.arange(len(v)))
    counts = np.diff(np.append(starts, len(sv)))
    out = np.zeros((len(corner_v), 3))
    cos_crease = math.cos(math.radians(crease_deg))
    for d in np.unique(counts):
        if d == 0:
            continue
        verts = np.flatnonzero(counts == d)
        pos = starts[verts][:, None] + np.arange(d)  # (nv, d) positions in the sorted corners
        faces = sf[pos]
        mask = np.einsum("vik,vjk->vij", fu[faces], fu[faces]) > cos_crease
        sums = np.einsum("vij,vjk->vik", mask.astype(float), fn[faces])
        sums /= np.linalg.norm(sums, axis=2, keepdims=True)
        out[order[pos].ravel()] = sums.reshape(-1, 3)
    return out.reshape(len(f), 3, 3)


def mass_properties(v_m: np.ndarray, f: np.ndarray, density: float):
    """Volume (m^3), mass, centre of mass and inertia about it, from the closed mesh (metres)."""
    a, b, c = v_m[f[:, 0]], v_m[f[:, 1]], v_m[f[:, 2]]
    vol6 = np.einsum("ij,ij->i", a, np.cross(b, c))
    volume = vol6.sum() / 6
    com = ((a + b + c) * vol6[:, None]).sum(axis=0) / (24 * volume)
    # second moments about the origin: for each tetrahedron (0, a, b, c)
    s = a + b + c
    second = (np.einsum("i,ij,ik->jk", vol6, a, a) + np.einsum("i,ij,ik->jk", vol6, b, b)
              + np.einsum("i,ij,ik->jk", vol6, c, c) + np.einsum("i,ij,ik->jk", vol6, s, s)) / 120
    mass = density * volume
    S = density * second - mass * np.outer(com, com)  # about the centre of mass
    inertia = np.trace(S) * np.eye(3) - S
    return volume, mass, com, inertia


def closed_and_outward(f: np.ndarray) -> bool:
    edges = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    directed = {tuple(e) for e in edges.tolist()}
    if len(directed) != len(edges):
        return False
    return all((b, a) in directed for a, b in directed)


# --------------------------------------------------------------------------------------- writing


def obj_text(solid: Solid) -> tuple[str, np.ndarray]:
    v_m = clean(solid.vertices * 1e-3, 7)
    f = solid.faces
    normals = clean(corner_normals(v_m, f), 6)
    lines = [f"# {solid.name}: generated by scripts/make_objects.py (edit the script, not this file)",
             f"# {len(v_m)} vertices, {len(f)} triangles, metres; closed and outward-oriented"]
    lines += [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in v_m]
    index: dict[str, int] = {}
    corner_index = np.zeros(normals.shape[:2], dtype=np.int64)
    normal_lines = []
    for i in range(len(f)):
        for j in range(3):
            key = "vn {:.6f} {:.6f} {:.6f}".format(*normals[i, j])
            if key not in index:
                index[key] = len(index) + 1
                normal_lines.append(key)
            corner_index[i, j] = index[key]
    lines += normal_lines
    lines += [f"f {a + 1}//{na} {b + 1}//{nb} {c + 1}//{nc}"
              for (a, b, c), (na, nb, nc) in zip(f.tolist(), corner_index.tolist())]
    return "\n".join(lines) + "\n", v_m


def sdf_text(solid: Solid, v_m: np.ndarray) -> str:
    _, mass, com, inertia = mass_properties(v_m, solid.faces, solid.density)
    com = clean(com, 6)
    inertia = np.where(np.abs(inertia) < 1e-6 * np.abs(inertia).max(), 0.0, inertia) + 0.0
    lo, hi = v_m.min(axis=0) * 1e3, v_m.max(axis=0) * 1e3
    size = " x ".join(f"{s:.1f}" for s in hi - lo)
    extent = ", ".join(f"{axis} {a:.1f}..{b:.1f}" for axis, a, b in zip("xyz", lo, hi))
    start = ", ".join(f"{round(c, 2) + 0.0:.2f}" for c in solid.start_mm)
    normal = ", ".join(f"{round(c, 4) + 0.0:.4f}" for c in solid.start_normal)
    if solid.compliant:
        props = ("          <drake:compliant_hydroelastic/>\n"
                 "          <drake:hydroelastic_modulus>5e4</drake:hydroelastic_modulus>\n")
        kind = "COMPLIANT (soft) hydroelastic: it yields under the sensor"
    else:
        props = "          <drake:rigid_hydroelastic/>\n"
        kind = "Rigid hydroelastic"
    what = "surface normal" if solid.feature == "surface" else "outward edge normal"
    comment = "\n  ".join(_wrap(
        f"Test object '{solid.name}' ({solid.feature} feature), generated by scripts/make_objects.py "
        f"(edit the script, not this file). {solid.description}. Size {size} mm ({extent} mm in the model "
        f"frame). Model frame: {solid.frame}. Start point (model frame, mm): ({start}), {what} "
        f"({normal}). Mesh {solid.name}.obj: {len(solid.faces)} triangles, closed, outward normals, "
        f"metres. {kind}; mass {mass:.3f} kg at {solid.density:g} kg/m^3. The code welds it to the world."))
    i = inertia
    return f"""<?xml version="1.0"?>
<!--
  {comment}
-->
<sdf version="1.9">
  <model name="{solid.name}">
    <link name="{solid.name}">
      <inertial>
        <pose>{com[0]:.6f} {com[1]:.6f} {com[2]:.6f} 0 0 0</pose>
        <mass>{mass:.6f}</mass>
        <inertia>
          <ixx>{i[0, 0]:.4e}</ixx><iyy>{i[1, 1]:.4e}</iyy><izz>{i[2, 2]:.4e}</izz>
          <ixy>{i[0, 1]:.3e}</ixy><ixz>{i[0, 2]:.3e}</ixz><iyz>{i[1, 2]:.3e}</iyz>
        </inertia>
      </inertial>
      <visual name="{solid.name}">
        <geometry><mesh><uri>{solid.name}.obj</uri></mesh></geometry>
        <material><diffuse>{solid.colour}</diffuse></material>
      </visual>
      <collision name="{solid.name}">
        <geometry><mesh><uri>{solid.name}.obj</uri></mesh></geometry>
        <drake:proximity_properties>
{props}          <drake:mesh_resolution_hint>0.005</drake:mesh_resolution_hint>
          <drake:mu_dynamic>0.5</drake:mu_dynamic>
          <drake:mu_static>0.6</drake:mu_static>
        </drake:proximity_properties>
      </collision>
    </link>
  </model>
</sdf>
"""


def _wrap(text: str, width: int = 96) -> list[str]:
    words, lines, line = text.replace("--", "- -").split(), [], ""
    for word in words:
        if line and len(line) + 1 + len(word) > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}" if line else word
    return lines + [line]


def write_all(out: Path, quiet: bool = False) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    report = []
    for build in BUILDERS:
        solid = build()
        if not closed_and_outward(solid.faces):
            raise RuntimeError(f"{solid.name}: the mesh is not closed and consistently oriented")
        text, v_m = obj_text(solid)
        volume = mass_properties(v_m, solid.faces, 1.0)[0]
        if not volume > 0:
            raise RuntimeError(f"{solid.name}: the mesh is inside out")
        (out / f"{solid.name}.obj").write_text(text)
        (out / f"{solid.name}.sdf").write_text(sdf_text(solid, v_m))
        lo, hi = v_m.min(axis=0) * 1e3, v_m.max(axis=0) * 1e3
        row = dict(name=solid.name, triangles=len(solid.faces), size_mm=tuple(np.round(hi - lo, 1)),
                   start_mm=solid.start_mm, start_normal=solid.start_normal)
        report.append(row)
        if not quiet:
            print(f"{solid.name:12s} {len(solid.faces):6d} triangles  size "
                  f"{' x '.join(f'{s:.1f}' for s in hi - lo)} mm  start "
                  f"({', '.join(f'{round(c, 2) + 0.0:.2f}' for c in solid.start_mm)}) normal "
                  f"({', '.join(f'{round(c, 4) + 0.0:.4f}' for c in solid.start_normal)})")
    return report


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    parser.add_argument("--quiet", action="store_true", help="print nothing")
    args = parser.parse_args(argv)
    write_all(args.out, args.quiet)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
