"""Objects that ship nowhere in the repo, written on the fly: nothing may be tuned to the shipped ones."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_extruded_mesh(folder: Path, name: str, radius_mm, height_mm: float, n: int = 240) -> Path:
    """An SDF + OBJ of a prism over the polar curve r(theta) (mm); top face at the model origin."""
    folder.mkdir(parents=True, exist_ok=True)
    theta = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = np.array([radius_mm(t) for t in theta]) * 1e-3
    xy = np.column_stack([r * np.cos(theta), r * np.sin(theta)])
    h = height_mm * 1e-3
    lines = [f"v {x:.7f} {y:.7f} 0" for x, y in xy] + [f"v {x:.7f} {y:.7f} {-h:.7f}" for x, y in xy]
    lines += ["v 0 0 0", f"v 0 0 {-h:.7f}"]
    vertices = np.array([[float(c) for c in line.split()[1:]] for line in lines])
    top_c, bot_c = 2 * n + 1, 2 * n + 2
    faces = []
    for i in range(n):
        j = (i + 1) % n
        a, b, c, d = i + 1, j + 1, n + j + 1, n + i + 1
        faces += [(a, d, c), (a, c, b)]  # side wall, outward
        faces += [(top_c, a, b), (bot_c, c, d)]  # caps
    for k, face in enumerate(faces, start=1):  # one flat normal per face (VTK needs normals)
        p0, p1, p2 = (vertices[i - 1] for i in face)
        normal = np.cross(p1 - p0, p2 - p0)
        normal /= np.linalg.norm(normal)
        lines.append(f"vn {normal[0]:.6f} {normal[1]:.6f} {normal[2]:.6f}")
    lines += [f"f {a}//{k} {b}//{k} {c}//{k}" for k, (a, b, c) in enumerate(faces, start=1)]
    obj = folder / f"{name}.obj"
    obj.write_text("\n".join(lines) + "\n")
    sdf = folder / f"{name}.sdf"
    sdf.write_text(f"""<?xml version="1.0"?>
<sdf version="1.9">
  <model name="{name}">
    <link name="{name}">
      <visual name="visual"><geometry><mesh><uri>{obj.name}</uri></mesh></geometry></visual>
      <collision name="collision"><geometry><mesh><uri>{obj.name}</uri></mesh></geometry></collision>
    </link>
  </model>
</sdf>
""")
    return sdf


def write_trefoil(folder: Path) -> Path:
    """A non-convex flat-topped trefoil: r = 50 + 8 cos(3 theta) mm, 30 mm thick."""
    return write_extruded_mesh(folder, "trefoil", lambda t: 50 + 8 * np.cos(3 * t), 30.0)


def write_ellipsoid(folder: Path, radii_mm=(95.0, 75.0, 60.0)) -> Path:
    """An ellipsoid primitive (surface feature), centred at the model origin."""
    folder.mkdir(parents=True, exist_ok=True)
    a, b, c = (r * 1e-3 for r in radii_mm)
    sdf = folder / "ellipsoid.sdf"
    sdf.write_text(f"""<?xml version="1.0"?>
<sdf version="1.9">
  <model name="egg">
    <link name="egg">
      <visual name="visual"><geometry><ellipsoid><radii>{a} {b} {c}</radii></ellipsoid></geometry></visual>
      <collision name="collision"><geometry><ellipsoid><radii>{a} {b} {c}</radii></ellipsoid></geometry></collision>
    </link>
  </model>
</sdf>
""")
    return sdf
