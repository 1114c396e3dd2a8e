"""Object files are checked before Drake reads them: broken meshes, shapes and URIs are refused by name."""

import logging
from pathlib import Path

import numpy as np
import pytest
from pydrake.multibody.parsing import PackageMap, Parser
from pydrake.multibody.plant import MultibodyPlant
from unshipped_objects import write_trefoil

from pbts_drake.apps.cli import main
from pbts_drake.core import object_files
from pbts_drake.core.object_files import CheckModelFile, ObjectFileError, ReadMesh
from pbts_drake.core.paths import AddModelsFrom, resolve_model_file, sdf_dir
from pbts_drake.servo.scenario import LoadScenario

SHIPPED = sorted(p.name for p in (sdf_dir() / "objects").glob("*.sdf"))
# A 40 mm cube centred on its origin: 8 corners, 12 outward triangles.
CORNERS = np.array([[x, y, z] for x in (-0.02, 0.02) for y in (-0.02, 0.02) for z in (-0.02, 0.02)])
QUADS = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
CUBE_FACES = [(a, b, c) for q in QUADS for (a, b, c) in ((q[0], q[1], q[2]), (q[0], q[2], q[3]))]
BOX = "<box><size>0.04 0.04 0.04</size></box>"


def write_obj(path: Path, vertices=CORNERS, faces=CUBE_FACES, vertex_text=None) -> Path:
    """An OBJ of ``vertices`` (or the literal ``vertex_text`` lines) and 0-based ``faces``."""
    lines = vertex_text or [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices]
    lines += ["f " + " ".join(str(i + 1) for i in face) for face in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_sdf(path: Path, visual: str, collision: str) -> Path:
    """A one-link object model of the given visual and collision <geometry> contents."""
    path.write_text(f"""<?xml version="1.0"?>
<!-- a test object -- written by tests/core/test_object_files.py -->
<sdf version="1.9">
  <model name="{path.stem}">
    <link name="{path.stem}">
      <visual name="visual"><geometry>{visual}</geometry></visual>
      <collision name="collision"><geometry>{collision}</geometry>
        <drake:proximity_properties><drake:rigid_hydroelastic/></drake:proximity_properties>
      </collision>
    </link>
  </model>
</sdf>
""")
    return path


def mesh(uri: str) -> str:
    return f"<mesh><uri>{uri}</uri></mesh>"


def object_with_mesh(folder: Path, name: str, **obj) -> Path:
    """``folder/name.sdf`` whose visual and collision are ``name.obj`` (written by write_obj)."""
    write_obj(folder / f"{name}.obj", **obj)
    return write_sdf(folder / f"{name}.sdf", mesh(f"{name}.obj"), mesh(f"{name}.obj"))


def refused(file, *fragments, **kwargs) -> str:
    """The message of CheckModelFile(file), which must be refused naming each fragment, on one line."""
    with pytest.raises(ObjectFileError) as info:
        CheckModelFile(str(file), **kwargs)
    message = str(info.value)
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, message
    return message


# --- the good ones -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_object_passes(name):
    uri = f"package://pbts_drake/objects/{name}"
    assert CheckModelFile(uri) == sdf_dir().resolve() / "objects" / name
    plant = MultibodyPlant(0.0)  # (kept alive: the parser does not own it)
    (model,) = AddModelsFrom(Parser(plant), uri, "object 0")
    assert plant.GetModelInstanceName(model) == name[:-len(".sdf")]


def test_robot_models_pass_without_the_object_rules():
    """The sensor's visual casing is not its collision dome: that is an object rule only."""
    for uri in ("package://pbts_drake/tactip/tactip.sdf", "package://pbts_drake/irb120/irb120.sdf"):
        CheckModelFile(uri, is_object=False)
    refused("package://pbts_drake/tactip/tactip.sdf", "tactip.sdf", "the visual geometry is not the collision")


def test_a_good_mesh_passes_and_duplicated_corners_are_welded(tmp_path):
    CheckModelFile(str(object_with_mesh(tmp_path, "cube")))
    CheckModelFile(str(write_trefoil(tmp_path / "trefoil")))
    # Each triangle with its own copies of its corners (as an STL export writes them): still closed.
    vertices = CORNERS[np.array(CUBE_FACES).reshape(-1)]
    faces = np.arange(len(vertices)).reshape(-1, 3).tolist()
    info = ReadMesh(write_obj(tmp_path / "soup.obj", vertices, faces))
    assert info.defect is None and len(info.vertices) == 8
    assert info.signed_volume == pytest.approx(0.04 ** 3)
    # A primitive visual of the mesh's shape is the same shape.
    write_obj(tmp_path / "cube.obj")
    CheckModelFile(str(write_sdf(tmp_path / "mixed.sdf", BOX, mesh("cube.obj"))))


# --- broken meshes ---------------------------------------------------------------------------------


@pytest.mark.parametrize("value", ["nan", "inf", "-1e400"])
def test_a_non_finite_vertex_is_refused(tmp_path, value):
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in CORNERS]
    lines[5] = f"v 0.02 -0.02 {value}"
    sdf = object_with_mesh(tmp_path, "nan_cube", vertex_text=lines)
    refused(sdf, str(tmp_path / "nan_cube.obj"), "line 6: vertex 6 is not finite", value)


def test_an_inside_out_mesh_is_refused(tmp_path):
    sdf = object_with_mesh(tmp_path, "inverted", faces=[(a, c, b) for a, b, c in CUBE_FACES])
    refused(sdf, str(tmp_path / "inverted.obj"), "inside out", "faces are reversed")
    # A mirroring <scale> turns a good mesh inside out too.
    write_obj(tmp_path / "cube.obj")
    mirrored = "<mesh><uri>cube.obj</uri><scale>1 1 -1</scale></mesh>"
    refused(write_sdf(tmp_path / "mirrored.sdf", mirrored, mirrored), "inside out", "<scale> mirrors it")


def test_an_open_mesh_is_refused(tmp_path):
    sdf = object_with_mesh(tmp_path, "open", faces=CUBE_FACES[:-1])
    refused(sdf, str(tmp_path / "open.obj"), "it is open: 3 edges belong to one face only", "closed")


def test_inconsistently_oriented_and_non_manifold_meshes_are_refused(tmp_path):
    flipped = CUBE_FACES[:-1] + [tuple(reversed(CUBE_FACES[-1]))]
    refused(object_with_mesh(tmp_path, "flipped", faces=flipped), "not consistently oriented")
    fin = np.vstack([CORNERS, [[0.0, 0.0, 0.05]]])
    faces = CUBE_FACES + [(1, 3, 8), (3, 1, 8)]  # a doubled fin on the edge 1-3
    refused(object_with_mesh(tmp_path, "fin", vertices=fin, faces=faces), "shared by more than two faces")


def test_a_mesh_of_another_format_or_with_bad_faces_is_refused(tmp_path):
    (tmp_path / "cube.stl").write_text("solid cube\nendsolid cube\n")
    refused(write_sdf(tmp_path / "stl.sdf", mesh("cube.stl"), mesh("cube.stl")), "cube.stl", "only Wavefront .obj")
    bad = object_with_mesh(tmp_path, "bad_face", faces=CUBE_FACES + [(0, 1, 9)])
    refused(bad, "bad_face.obj", "line 21: a face needs three or more of the 8 vertices")
    refused(write_sdf(tmp_path / "missing.sdf", mesh("nowhere.obj"), mesh("nowhere.obj")),
            "missing.sdf", "no such file", "nowhere.obj")


# --- size limits -----------------------------------------------------------------------------------


def test_a_mesh_over_the_triangle_limit_is_refused(tmp_path, monkeypatch):
    sdf = object_with_mesh(tmp_path, "big")
    CheckModelFile(str(sdf))  # 12 triangles: within the shipped limit (and now cached)
    monkeypatch.setattr(object_files, "MAX_MESH_TRIANGLES", 11)
    refused(sdf, "big.obj", "12 triangles, more than the limit of 11", "MAX_MESH_TRIANGLES")


def test_a_mesh_file_over_the_byte_limit_is_refused_before_it_is_read(tmp_path, monkeypatch):
    sdf = object_with_mesh(tmp_path, "heavy")
    size = (tmp_path / "heavy.obj").stat().st_size
    monkeypatch.setattr(object_files, "MAX_MESH_BYTES", size - 1)
    monkeypatch.setattr(object_files, "_read_obj", lambda path: pytest.fail("read a file over the limit"))
    refused(sdf, "heavy.obj", "more than the limit of", "MAX_MESH_BYTES")


def test_a_large_mesh_is_logged_as_it_starts_loading(tmp_path, monkeypatch, caplog):
    sdf = object_with_mesh(tmp_path, "large")
    monkeypatch.setattr(object_files, "LARGE_MESH_BYTES", 10)
    with caplog.at_level(logging.INFO, logger="pbts_drake.core.object_files"):
        CheckModelFile(str(sdf))
    assert any("large mesh" in r.getMessage() and "large.obj" in r.getMessage() and r.levelno == logging.INFO
               for r in caplog.records)


def test_the_limits_hold_the_shipped_meshes_with_room():
    meshes = list((sdf_dir() / "objects").glob("*.obj"))
    assert max(p.stat().st_size for p in meshes) * 2 < object_files.LARGE_MESH_BYTES
    assert object_files.LARGE_MESH_BYTES * 4 < object_files.MAX_MESH_BYTES
    assert max(len(ReadMesh(p).triangles) for p in meshes) * 5 < object_files.MAX_MESH_TRIANGLES


# --- visual and collision --------------------------------------------------------------------------


def test_visual_geometry_unlike_the_collision_is_refused(tmp_path):
    refused(write_sdf(tmp_path / "ball.sdf", "<sphere><radius>0.02</radius></sphere>", BOX),
            "ball.sdf", "link 'ball'", "the visual geometry is not the collision geometry")
    write_obj(tmp_path / "cube.obj")
    big = "<mesh><uri>cube.obj</uri><scale>1.5 1.5 1.5</scale></mesh>"
    refused(write_sdf(tmp_path / "scaled.sdf", big, mesh("cube.obj")), "not the collision geometry")
    shifted = tmp_path / "shifted.sdf"
    shifted.write_text(write_sdf(shifted, mesh("cube.obj"), mesh("cube.obj")).read_text().replace(
        '<visual name="visual">', '<visual name="visual"><pose>0 0 0.005 0 0 0</pose>'))
    refused(shifted, "not the collision geometry")
    # Within the tolerance: a box turned 90 deg (degrees="true") about z is the same box.
    turned = tmp_path / "turned.sdf"
    turned.write_text(write_sdf(turned, BOX, BOX).read_text().replace(
        '<visual name="visual">', '<visual name="visual"><pose degrees="true">0 0 0.0002 0 0 90</pose>'))
    CheckModelFile(str(turned))


def test_a_link_with_collision_but_no_visual_is_refused(tmp_path):
    sdf = tmp_path / "ghost.sdf"
    sdf.write_text(write_sdf(sdf, BOX, BOX).read_text().replace(
        f'<visual name="visual"><geometry>{BOX}</geometry></visual>', ""))
    refused(sdf, "link 'ghost' has collision geometry but no visual")


# --- URIs ------------------------------------------------------------------------------------------


def test_a_mesh_uri_leaving_its_package_is_refused(tmp_path):
    uri = "package://pbts_drake/../../x.obj"
    refused(write_sdf(tmp_path / "escape.sdf", mesh(uri), mesh(uri)), "escape.sdf", uri, "outside the package")
    # A relative URI in a packaged SDF may not climb out of the package either.
    (tmp_path / "pkg" / "objects").mkdir(parents=True)
    write_obj(tmp_path / "outside.obj")
    write_sdf(tmp_path / "pkg" / "objects" / "climb.sdf", mesh("../../outside.obj"), mesh("../../outside.obj"))
    package_map = PackageMap.MakeEmpty()
    package_map.Add("mine", str(tmp_path / "pkg"))
    assert (tmp_path / "pkg" / "objects" / "../../outside.obj").resolve().is_file()
    refused("package://mine/objects/climb.sdf", "climb.sdf", "outside the package 'mine'", package_map=package_map)
    plant = MultibodyPlant(0.0)
    with pytest.raises(ObjectFileError, match="cannot load the object 0 model .*outside the package 'mine'"):
        parser = Parser(plant)
        parser.package_map().AddMap(package_map)
        AddModelsFrom(parser, "package://mine/objects/climb.sdf", "object 0")


def test_drake_models_is_refused_before_drake_fetches_it(tmp_path):
    uri = "package://drake_models/ycb/meshes/003_cracker_box_textured.obj"
    refused(write_sdf(tmp_path / "remote.sdf", mesh(uri), mesh(uri)), "remote.sdf", uri, "remote package",
            "download")
    with pytest.raises(ValueError, match="remote package 'drake_models'"):
        resolve_model_file("package://drake_models/ycb/003_cracker_box.sdf")
    with pytest.raises(ValueError, match="remote package"):
        LoadScenario(data="station: {objects: [{file: package://drake_models/ycb/003_cracker_box.sdf}]}")


def test_an_included_file_is_checked_too(tmp_path):
    inner = object_with_mesh(tmp_path, "inner", faces=CUBE_FACES[:-1])
    outer = tmp_path / "outer.sdf"
    outer.write_text(f'<?xml version="1.0"?>\n<sdf version="1.9"><model name="outer">'
                     f'<include><uri>{inner.name}</uri></include></model></sdf>\n')
    refused(outer, "inner.obj", "it is open")


# --- where objects are loaded ----------------------------------------------------------------------


def test_add_models_from_refuses_before_drake_parses(tmp_path):
    sdf = object_with_mesh(tmp_path, "open", faces=CUBE_FACES[:-1])
    plant = MultibodyPlant(0.0)
    with pytest.raises(ObjectFileError, match=r"cannot load the object 3 model .*open\.sdf.*it is open"):
        AddModelsFrom(Parser(plant), str(sdf), "object 3")
    assert plant.num_model_instances() == 2  # world and default: nothing was added


def test_servo_on_a_broken_object_exits_2_with_the_message(tmp_path, capsys):
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in CORNERS]
    lines[0] = "v nan -0.02 -0.02"
    sdf = object_with_mesh(tmp_path, "broken", vertex_text=lines)
    rc = main(["servo", "--object", str(sdf), "--steps", "2", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "broken.obj" in err and "vertex 1 is not finite (nan -0.02 -0.02)" in err
    assert "Traceback" not in err
    assert not (tmp_path / "run" / "trajectory.csv").exists()
