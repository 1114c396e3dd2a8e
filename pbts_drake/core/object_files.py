"""Checks of a model file and the meshes it names, made before Drake reads them.

A broken object file otherwise loads without a word and gives wrong physics (a NaN vertex, an
inside-out or open mesh) or a wrong picture (visual geometry that is not the collision geometry),
reads files outside its package, downloads from the internet (``package://drake_models``) or
loads for minutes (a huge mesh). :func:`CheckModelFile` refuses each with a one-line
:class:`ObjectFileError` naming the file and the problem. ``paths.AddModelsFrom`` calls it for
every model it loads; what an object file must satisfy is in ``sdf/objects/README.md``:

- every ``<uri>`` in the SDF (meshes, includes) passes ``paths.resolve_model_file`` (a relative
  one is resolved against the SDF's own ``package://`` URI, so ``..`` cannot leave the package);
- every mesh is a Wavefront ``.obj`` of at most ``MAX_MESH_BYTES`` bytes and
  ``MAX_MESH_TRIANGLES`` triangles whose vertices are all finite; a collision mesh (and, in an
  object, a visual one) is closed and outward-facing: each edge joins exactly two faces, in
  opposite directions, and the signed volume is positive;
- in an object, each link's visual geometry is its collision geometry: the bounding boxes, in the
  link frame, agree within ``SHAPE_TOLERANCE_M`` on every side and the volumes within
  ``VOLUME_RTOL`` (the same mesh file at the same pose passes exactly).

Drake's OBJ reader turns a ``nan`` coordinate into 0, so meshes are read here with numpy; the
result is cached per (file, modification time, size), a few ms per shipped mesh the first time.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import posixpath
import re
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Optional, Union

import numpy as np

from pbts_drake.core.paths import FILE_SCHEME, PACKAGE_SCHEME, resolve_model_file

if TYPE_CHECKING:
    from pydrake.multibody.parsing import PackageMap

logger = logging.getLogger(__name__)

#: A mesh file larger than this is refused before it is read (the shipped ones are below 0.8 MB;
#: an OBJ of 100 000 triangles with normals is about 7 MB).
MAX_MESH_BYTES = 16 * 1024 * 1024
#: A mesh of more triangles is refused: the shipped ones have at most 11 132 and a TacTip rig
#: builds in 0.35 s on 10 000 triangles, 9 s on 250 000 (Drake's hydroelastic representation).
MAX_MESH_TRIANGLES = 100_000
#: A mesh file over this size is logged (logging.info) as it starts loading: it takes seconds.
LARGE_MESH_BYTES = 2 * 1024 * 1024
#: Visual and collision bounding boxes (link frame) may differ by this much on each side (m).
SHAPE_TOLERANCE_M = 1e-3
#: ... and their volumes by this fraction.
VOLUME_RTOL = 0.02
#: How deep ``<include>`` files are followed.
MAX_INCLUDE_DEPTH = 8

_PRIMITIVES = ("box", "capsule", "cylinder", "ellipsoid", "sphere")


class ObjectFileError(ValueError):
    """A model file or a mesh it names is refused (the message names the file and the problem)."""


@dataclass(frozen=True)
class MeshInfo:
    """What the checks need of one OBJ file: its welded vertices and triangles, and its defects."""

    vertices: np.ndarray  # (n, 3), m, unscaled; exact duplicates merged
    triangles: np.ndarray  # (m, 3) indices into vertices
    signed_volume: float  # m^3, unscaled; > 0 when the faces wind counter-clockwise seen from outside
    defect: Optional[str]  # why the mesh is not a closed, consistently oriented surface; None if it is


def _obj_error(path: Path, text: str) -> ObjectFileError:
    return ObjectFileError(f"mesh {path}: {text}")


class _Irregular(Exception):
    """The fast reader's way out: the line-by-line reader reads (and names the line of) the rest."""


def _read_obj_fast(lines: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, triangles) of an OBJ of ``v x y z`` lines and triangles of positive indices."""
    v_text = " ".join(line for line in lines if line[:2] in ("v ", "v\t"))
    f_text = re.sub(r"/\S*", "", " ".join(line for line in lines if line[:2] in ("f ", "f\t")))
    v_tokens, f_tokens = v_text.split(), f_text.split()
    if (len(v_tokens) % 4 or len(f_tokens) % 4 or not f_tokens or set(v_tokens[0::4]) != {"v"}
            or set(f_tokens[0::4]) != {"f"} or "-" in f_text):
        raise _Irregular
    with warnings.catch_warnings():  # (a token that is no number ends the parse, or raises)
        warnings.simplefilter("ignore", DeprecationWarning)
        try:
            vertices = np.fromstring(v_text.replace("v", " "), sep=" ")
            triangles = np.fromstring(f_text.replace("f", " "), dtype=np.int64, sep=" ") - 1
        except ValueError:
            raise _Irregular from None
    if vertices.size != 3 * (len(v_tokens) // 4) or triangles.size != 3 * (len(f_tokens) // 4):
        raise _Irregular
    vertices, triangles = vertices.reshape(-1, 3), triangles.reshape(-1, 3)
    if not np.isfinite(vertices).all() or triangles.min() < 0 or triangles.max() >= len(vertices):
        raise _Irregular
    return vertices, triangles


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, triangles) of an OBJ file, polygons fanned; refuses non-finite or bad entries."""
    with open(path, encoding="utf-8", errors="replace") as f:
        lines = f.read().splitlines()
    try:
        return _read_obj_fast(lines)
    except _Irregular:
        pass
    vertices: list[list[float]] = []
    triangles: list[tuple[int, int, int]] = []
    for number, line in enumerate(lines, start=1):
        head = line[:2]
        if head == "v " or head == "v\t":
            parts = line.split()
            try:
                xyz = [float(c) for c in parts[1:4]]
            except ValueError:
                raise _obj_error(path, f"line {number}: a vertex needs three numbers, got {line.strip()!r}") from None
            if len(xyz) != 3:
                raise _obj_error(path, f"line {number}: a vertex needs three numbers, got {line.strip()!r}")
            if not all(math.isfinite(c) for c in xyz):
                raise _obj_error(path, f"line {number}: vertex {len(vertices) + 1} is not finite "
                                       f"({' '.join(parts[1:4])})")
            vertices.append(xyz)
        elif head == "f " or head == "f\t":
            parts = line.split()[1:]
            n = len(vertices)
            try:
                corners = [int(p.split("/", 1)[0]) for p in parts]
            except ValueError:
                raise _obj_error(path, f"line {number}: a face lists vertex numbers, got {line.strip()!r}") from None
            corners = [c - 1 if c > 0 else n + c for c in corners]
            if len(corners) < 3 or any(not 0 <= c < n for c in corners):
                raise _obj_error(path, f"line {number}: a face needs three or more of the {n} vertices "
                                       f"above it, got {line.strip()!r}")
            triangles.extend((corners[0], corners[k], corners[k + 1]) for k in range(1, len(corners) - 1))
    if not triangles:
        raise _obj_error(path, "no faces")
    return np.asarray(vertices, dtype=float), np.asarray(triangles, dtype=np.int64)


def _surface_defect(triangles: np.ndarray, n_vertices: int) -> Optional[str]:
    """Why ``triangles`` is not closed and consistently oriented (each edge in exactly two faces, in
    opposite directions); None if it is."""
    if np.any((triangles[:, 0] == triangles[:, 1]) | (triangles[:, 1] == triangles[:, 2])
              | (triangles[:, 2] == triangles[:, 0])):
        return "a face repeats a vertex"
    a = triangles[:, [0, 1, 2]].reshape(-1)
    b = triangles[:, [1, 2, 0]].reshape(-1)
    undirected, counts = np.unique(np.minimum(a, b) * n_vertices + np.maximum(a, b), return_counts=True)
    open_edges, crowded = int(np.sum(counts == 1)), int(np.sum(counts > 2))
    if open_edges:
        return f"it is open: {open_edges} edges belong to one face only (each must join exactly two)"
    if crowded:
        return f"{crowded} edges are shared by more than two faces (each must join exactly two)"
    directed = a * n_vertices + b
    if len(np.unique(directed)) != len(directed):
        return "its faces are not consistently oriented (neighbouring faces wind in opposite senses)"
    return None


@functools.lru_cache(maxsize=128)
def _mesh_info(path: str, mtime_ns: int, size: int) -> MeshInfo:
    """The parsed, checked mesh (cached per file version; an error is not cached)."""
    if size > LARGE_MESH_BYTES:
        logger.info("loading the large mesh %s (%.1f MB): this takes a while", path, size / 1e6)
    vertices, triangles = _read_obj(Path(path))
    vertices, inverse = np.unique(vertices, axis=0, return_inverse=True)  # weld exact duplicates
    triangles = inverse.reshape(-1)[triangles]
    p, q, r = vertices[triangles[:, 0]], vertices[triangles[:, 1]], vertices[triangles[:, 2]]
    volume = float(np.einsum("ij,ij->", p, np.cross(q, r)) / 6.0)
    return MeshInfo(vertices, triangles, volume, _surface_defect(triangles, len(vertices)))


def ReadMesh(path: Union[str, Path]) -> MeshInfo:
    """The checked mesh of an OBJ file: refuses another format, a file over ``MAX_MESH_BYTES``,
    non-finite vertices, bad faces and more than ``MAX_MESH_TRIANGLES`` triangles."""
    path = Path(path)
    if path.suffix.lower() != ".obj":
        raise _obj_error(path, "only Wavefront .obj meshes can be checked, and so loaded")
    try:
        stat = path.stat()
    except OSError as e:
        raise _obj_error(path, f"cannot read it: {e.strerror}") from None
    if not path.is_file():
        raise _obj_error(path, "not a file")
    if stat.st_size > MAX_MESH_BYTES:
        raise _obj_error(path, f"{stat.st_size:,} bytes, more than the limit of {MAX_MESH_BYTES:,} bytes "
                               "(object_files.MAX_MESH_BYTES); simplify the mesh")
    info = _mesh_info(str(path.resolve()), stat.st_mtime_ns, stat.st_size)
    if len(info.triangles) > MAX_MESH_TRIANGLES:
        raise _obj_error(path, f"{len(info.triangles)} triangles, more than the limit of {MAX_MESH_TRIANGLES} "
                               "(object_files.MAX_MESH_TRIANGLES); simplify the mesh")
    return info


# --- SDF ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Base:
    """Where a relative URI in a model file is resolved: the file's ``package://`` folder, or its folder."""

    package_uri: Optional[str]  # "package://P/dir" when the file was named by a package URI
    folder: Path


def _local(tag: str) -> str:
    """An element's name without its namespace (``drake:capsule`` reads as ``capsule``)."""
    return tag.rsplit("}", 1)[-1]


def _parse_xml(path: Path, text: str) -> ET.Element:
    """The SDF's root element, read as leniently as Drake's parser: comments are dropped (they may
    hold ``--``) and the prefixes used undeclared (``drake:``, as SDFormat allows) declared."""
    text = re.sub(r"<!--.*?-->", lambda m: "\n" * m.group(0).count("\n"), text, flags=re.S)
    declared = set(re.findall(r"xmlns:([\w.-]+)\s*=", text))
    used = set(re.findall(r"</?([A-Za-z_][\w.-]*):[A-Za-z_]", text)) - declared - {"xml"}
    if used:  # wrapped in an element that declares them (the XML declaration dropped)
        declarations = "".join(f' xmlns:{p}="urn:pbts:{p}"' for p in sorted(used))
        body = re.sub(r"^\s*<[?]xml[^>]*[?]>", "", text)
        text = f"<pbts_declarations{declarations}>{body}</pbts_declarations>"
    try:
        return ET.fromstring(text)
    except ET.ParseError as e:
        raise ObjectFileError(f"{path}: not well-formed XML: {e}") from None


def _resolve_uri(uri: str, base: _Base, package_map: "PackageMap | None", where: str) -> tuple[Path, _Base]:
    """The file a ``<uri>`` names (via ``resolve_model_file``) and the base for URIs inside it."""
    uri = uri.strip()
    if uri.startswith("model://"):  # Drake reads model:// as package://
        uri = PACKAGE_SCHEME + uri[len("model://"):]
    if not uri.startswith((PACKAGE_SCHEME, FILE_SCHEME)) and "://" not in uri and not os.path.isabs(uri) \
            and base.package_uri is not None:
        uri = posixpath.join(base.package_uri, uri)  # inside the SDF's package: .. is checked
    try:
        path = resolve_model_file(uri, package_map)
    except ValueError as e:
        raise ObjectFileError(f"{where}: {e}") from None
    if "://" not in uri and not path.is_absolute():
        path = base.folder / path
    if uri.startswith(PACKAGE_SCHEME):
        package_uri = posixpath.dirname(uri)
    else:
        package_uri = None
    return path, _Base(package_uri, path.parent)


def _numbers(element: Optional[ET.Element], count: int, default: Optional[list[float]], what: str) -> list[float]:
    """The ``count`` numbers of ``element``'s text (``default`` when it is absent)."""
    if element is None or element.text is None or not element.text.strip():
        if default is None:
            raise ValueError(f"{what} is missing")
        return default
    try:
        values = [float(v) for v in element.text.split()]
    except ValueError:
        raise ValueError(f"{what} must be {count} numbers, got {element.text.strip()!r}") from None
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be {count} finite numbers, got {element.text.strip()!r}")
    return values


def _rotation(rpy: list[float]) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), SDFormat's (and Drake's) roll-pitch-yaw."""
    (sr, sp, sy), (cr, cp, cy) = np.sin(rpy), np.cos(rpy)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _pose(element: Optional[ET.Element]) -> tuple[Optional[str], np.ndarray, np.ndarray]:
    """(relative_to, R, p) of a ``<pose>`` (absent: identity in the link frame)."""
    if element is None:
        return None, np.eye(3), np.zeros(3)
    frame = element.get("relative_to") or None
    if element.get("rotation_format", "euler_rpy") == "quat_xyzw":
        x, y, z, qx, qy, qz, qw = _numbers(element, 7, None, "<pose>")
        q = np.array([qw, qx, qy, qz]) / np.linalg.norm([qw, qx, qy, qz])
        w, i, j, k = q
        R = np.array([[1 - 2 * (j * j + k * k), 2 * (i * j - k * w), 2 * (i * k + j * w)],
                      [2 * (i * j + k * w), 1 - 2 * (i * i + k * k), 2 * (j * k - i * w)],
                      [2 * (i * k - j * w), 2 * (j * k + i * w), 1 - 2 * (i * i + j * j)]])
        return frame, R, np.array([x, y, z])
    values = _numbers(element, 6, None, "<pose>")
    rpy = np.radians(values[3:]) if element.get("degrees", "false").strip().lower() in ("true", "1") else values[3:]
    return frame, _rotation(np.asarray(rpy, dtype=float)), np.array(values[:3])


def _child(element: ET.Element, name: str) -> Optional[ET.Element]:
    return next((c for c in element if _local(c.tag) == name), None)


def _shape(geometry: ET.Element, R: np.ndarray, p: np.ndarray, meshes: dict) -> tuple[np.ndarray, np.ndarray, float]:
    """(lower, upper) corners of the geometry's bounding box in its pose's frame, and its volume."""
    shape = next(iter(geometry), None)
    kind = _local(shape.tag) if shape is not None else "nothing"
    if kind == "mesh":
        info, scale = meshes[id(shape)]
        points = (info.vertices * scale) @ R.T + p
        return points.min(axis=0), points.max(axis=0), abs(info.signed_volume * float(np.prod(scale)))
    if kind not in _PRIMITIVES:
        raise ValueError(f"<{kind}> is not a shape whose visual and collision can be compared "
                         f"({', '.join(_PRIMITIVES)} or an .obj mesh)")
    if kind == "box":
        size = np.array(_numbers(_child(shape, "size"), 3, None, "<box><size>"))
        half, volume = np.abs(R) @ (size / 2), float(np.prod(size))
    elif kind == "sphere":
        r = _numbers(_child(shape, "radius"), 1, None, "<sphere><radius>")[0]
        half, volume = np.full(3, r), 4 / 3 * math.pi * r ** 3
    elif kind == "ellipsoid":
        radii = np.array(_numbers(_child(shape, "radii"), 3, None, "<ellipsoid><radii>"))
        half, volume = np.sqrt((R ** 2) @ (radii ** 2)), 4 / 3 * math.pi * float(np.prod(radii))
    else:  # cylinder or capsule, along its z axis
        r = _numbers(_child(shape, "radius"), 1, None, f"<{kind}><radius>")[0]
        length = _numbers(_child(shape, "length"), 1, None, f"<{kind}><length>")[0]
        axis = np.abs(R[:, 2])
        if kind == "cylinder":
            half, volume = axis * length / 2 + r * np.sqrt(np.clip(1 - axis ** 2, 0, None)), math.pi * r * r * length
        else:
            half, volume = axis * length / 2 + r, math.pi * r * r * length + 4 / 3 * math.pi * r ** 3
    return p - half, p + half, volume


def _compare_link(link: ET.Element, path: Path, meshes: dict) -> None:
    """Refuses a link whose visual geometry is not its collision geometry (bounding box, volume)."""
    name = link.get("name", "?")
    parts = {"visual": [], "collision": []}
    frames = set()
    for element in link:
        role = _local(element.tag)
        if role not in parts:
            continue
        geometry = _child(element, "geometry")
        if geometry is None:
            continue
        try:
            frame, R, p = _pose(_child(element, "pose"))
            parts[role].append(_shape(geometry, R, p, meshes))
        except ValueError as e:
            raise ObjectFileError(f"{path}: link {name!r}, {role} {element.get('name', '?')!r}: {e}") from None
        frames.add(name if frame in (None, name) else frame)
    if not parts["visual"] and not parts["collision"]:
        return
    if len(frames) > 1:
        raise ObjectFileError(f"{path}: link {name!r}: its visual and collision poses are relative to different "
                              f"frames ({', '.join(sorted(frames))}), so they cannot be checked to be the same shape")
    for role, other in (("visual", "collision"), ("collision", "visual")):
        if not parts[role]:
            raise ObjectFileError(f"{path}: link {name!r} has {other} geometry but no {role}: the simulated TacTip "
                                  "would sense what it does not touch (or the reverse); give both, the same shape")
    (v_lo, v_hi, v_vol), (c_lo, c_hi, c_vol) = (
        (np.min([s[0] for s in ss], axis=0), np.max([s[1] for s in ss], axis=0), sum(s[2] for s in ss))
        for ss in (parts["visual"], parts["collision"]))
    gap = max(np.max(np.abs(v_lo - c_lo)), np.max(np.abs(v_hi - c_hi)))
    if gap > SHAPE_TOLERANCE_M or abs(v_vol - c_vol) > VOLUME_RTOL * max(v_vol, c_vol):
        def box(lo, hi):
            return "[" + " .. ".join(" ".join(f"{v * 1e3:.1f}" for v in c) for c in (lo, hi)) + "] mm"
        raise ObjectFileError(
            f"{path}: link {name!r}: the visual geometry is not the collision geometry (bounding box "
            f"{box(v_lo, v_hi)}, {v_vol * 1e6:.4g} cm^3 against {box(c_lo, c_hi)}, {c_vol * 1e6:.4g} cm^3; they may "
            f"differ by {SHAPE_TOLERANCE_M * 1e3:g} mm and {VOLUME_RTOL:.0%}): use the same shape for both")


def _check_sdf(path: Path, base: _Base, package_map: "PackageMap | None", is_object: bool,
               seen: frozenset) -> None:
    """Checks one SDF file and, recursively, the SDF files it includes."""
    if len(seen) > MAX_INCLUDE_DEPTH:
        raise ObjectFileError(f"{path}: includes nest deeper than {MAX_INCLUDE_DEPTH} files")
    if path in seen:
        raise ObjectFileError(f"{path}: includes itself")
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise ObjectFileError(f"{path}: cannot read it: {e.strerror}") from None
    root = _parse_xml(path, text)
    parents = {child: parent for parent in root.iter() for child in parent}
    meshes: dict = {}
    for element in root.iter():
        if _local(element.tag) != "uri" or element.text is None or not element.text.strip():
            continue
        owner = parents.get(element)
        kind = _local(owner.tag) if owner is not None else ""
        target, inner = _resolve_uri(element.text, base, package_map, f"{path}: <uri>{element.text.strip()}</uri>")
        if kind == "mesh":
            if not target.is_file():
                raise ObjectFileError(f"{path}: <uri>{element.text.strip()}</uri>: no such file {target}")
            role = ""
            node = owner
            while node is not None and role not in ("visual", "collision"):
                node = parents.get(node)
                role = _local(node.tag) if node is not None else ""
            if role == "visual" and not is_object and target.suffix.lower() != ".obj":
                continue  # a robot's glTF or COLLADA visual: Drake and the renderer read it
            try:
                info = ReadMesh(target)
                scale = np.array(_numbers(_child(owner, "scale"), 3, [1.0, 1.0, 1.0], "<mesh><scale>"))
            except ValueError as e:
                raise ObjectFileError(f"{path}: {role} {e}") from None
            if role == "collision" or is_object:
                if info.defect is not None:
                    raise ObjectFileError(f"{path}: {role} mesh {target}: {info.defect}; it must be a closed, "
                                          "outward-facing surface")
                volume = info.signed_volume * float(np.prod(scale))
                if not volume > 0:
                    why = "its <scale> mirrors it" if info.signed_volume > 0 else "its faces are reversed"
                    raise ObjectFileError(f"{path}: {role} mesh {target}: inside out (signed volume "
                                          f"{volume * 1e6:.4g} cm^3, {why}); faces must wind counter-clockwise "
                                          "seen from outside")
            meshes[id(owner)] = (info, scale)
        elif kind == "include" and target.suffix.lower() == ".sdf" and target.is_file():
            _check_sdf(target, inner, package_map, is_object, seen | {path})
    if is_object:
        for link in root.iter():
            if _local(link.tag) == "link":
                _compare_link(link, path, meshes)


def CheckModelFile(file: str, package_map: "PackageMap | None" = None, *, is_object: bool = True) -> Path:
    """Checks the model file or URI ``file`` and the files it names (see the module docstring);
    returns its path. ``is_object``: also require closed visual meshes and each link's visual
    geometry to be its collision geometry (not asked of the arm and sensor models). Raises
    :class:`ObjectFileError` naming the file and the problem."""
    try:
        path = resolve_model_file(file, package_map)
    except ValueError as e:
        raise ObjectFileError(str(e)) from None
    if not path.is_file():
        raise ObjectFileError(f"{file!r}: no such file {path}")
    if path.suffix.lower() != ".sdf":
        if is_object:
            raise ObjectFileError(f"{path}: an object file is an SDFormat model (.sdf)")
        return path
    package_uri = posixpath.dirname(file) if file.startswith(PACKAGE_SCHEME) else None
    _check_sdf(path, _Base(package_uri, path.parent), package_map, is_object, frozenset())
    return path
