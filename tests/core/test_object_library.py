"""The paper's object library: scripts/make_objects.py -> sdf/objects/, pbts_drake/scenarios/objects.yaml."""

import importlib.util
import re
import subprocess
import sys
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest
import yaml
from pydrake.geometry import MakeRenderEngineVtk, RenderEngineVtkParams, Role
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder
from scipy.spatial import ConvexHull

from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.paths import add_package
from pbts_drake.servo.run import RunServo
from pbts_drake.servo.scenario import LoadScenario

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "make_objects.py"
COMMITTED = REPO / "sdf" / "objects"
OBJECTS_YAML = Path(str(files("pbts_drake.scenarios"))) / "objects.yaml"
LIBRARY = ["saddle", "wave", "head", "brain", "volute", "teardrop", "clover", "spiral", "lid",
           "saddle_edge", "wave_edge"]
SURFACES = {"saddle", "wave", "head", "brain"}
NO_GROUND_TRUTH_YET: set = set()  # (the 3D edges, saddle_edge and wave_edge, have ground truth too)
SCENARIOS = yaml.safe_load(OBJECTS_YAML.read_text())
SERVO_STEPS = 40
SETTLE = 10

_KEEP_ALIVE = []  # a QueryObject is valid only while its diagram and context live


def _generator():
    spec = importlib.util.spec_from_file_location("make_objects", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("make_objects", module)  # (its dataclasses look their module up)
    spec.loader.exec_module(module)
    return module


def read_obj(path: Path):
    """(vertices (n, 3), normals (k, 3), faces (m, 3), face normal indices (m, 3)), 0-based."""
    v, vn, f, fn = [], [], [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if parts[0] == "v":
            v.append([float(c) for c in parts[1:4]])
        elif parts[0] == "vn":
            vn.append([float(c) for c in parts[1:4]])
        elif parts[0] == "f":
            assert len(parts) == 4, f"{path.name}: not a triangle: {line}"
            corners = [c.split("/") for c in parts[1:]]
            assert all(len(c) == 3 and c[1] == "" and c[2] for c in corners), f"{path.name}: {line}"
            f.append([int(c[0]) - 1 for c in corners])
            fn.append([int(c[2]) - 1 for c in corners])
    return np.array(v), np.array(vn), np.array(f), np.array(fn)


def _scene(url, with_renderer=False, X_WO=None):
    """The one model of ``url`` (a package:// URI or a file) welded at ``X_WO``; returns the plant,
    scene graph, a live QueryObject and the model's collision geometries."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    if with_renderer:  # visuals get a perception role: the VTK engine loads (and checks) each mesh
        scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    parser = Parser(plant)
    parser.SetStrictParsing()
    add_package(parser.package_map())
    models = parser.AddModels(url=url) if "://" in url else parser.AddModels(file_name=url)
    assert len(models) == 1
    (model,) = models
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("__model__", model), X_WO or RigidTransform())
    plant.Finalize()
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    _KEEP_ALIVE.append((diagram, context))
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    ids = [g for b in plant.GetBodyIndices(model) for g in plant.GetCollisionGeometriesForBody(plant.get_body(b))]
    return plant, scene_graph, query, ids


def test_library_is_complete():
    on_disk = {p.stem for p in COMMITTED.glob("*.obj")}
    assert on_disk == set(LIBRARY)
    for name in LIBRARY:
        assert (COMMITTED / f"{name}.sdf").is_file()
    assert set(SCENARIOS) == set(LIBRARY)
    assert "objects" in (COMMITTED / "README.md").read_text()


@pytest.mark.parametrize("name", sorted(p.stem for p in COMMITTED.glob("*.sdf")))
def test_every_object_loads(name):
    plant, scene_graph, query, ids = _scene(f"package://pbts_drake/objects/{name}.sdf", with_renderer=True)
    assert len(ids) == 1
    inspector = scene_graph.model_inspector()
    props = inspector.GetProximityProperties(ids[0])
    assert props.HasProperty("hydroelastic", "compliance_type")
    friction = props.GetProperty("material", "coulomb_friction")
    assert (friction.static_friction(), friction.dynamic_friction()) == pytest.approx((0.6, 0.5))
    assert props.GetProperty("hydroelastic", "resolution_hint") == pytest.approx(0.005)
    compliant = props.HasProperty("hydroelastic", "hydroelastic_modulus")
    assert compliant == (name == "brain")
    if compliant:
        assert props.GetProperty("hydroelastic", "hydroelastic_modulus") == pytest.approx(5e4)
    (body_index,) = plant.GetBodyIndices(plant.GetModelInstanceByName(name))
    assert plant.get_body(body_index).default_mass() > 0
    frame_id = plant.GetBodyFrameIdOrThrow(body_index)
    assert len(inspector.GetGeometries(frame_id, Role.kPerception)) == 1  # registered with VTK
    if name in LIBRARY:  # one visual and one collision, of the same mesh; a comment saying what it is
        text = (COMMITTED / f"{name}.sdf").read_text()
        found = re.findall(r"<(visual|collision) name=\"[^\"]*\">\s*<geometry><mesh><uri>([^<]*)</uri>", text)
        assert found == [("visual", f"{name}.obj"), ("collision", f"{name}.obj")]
        assert '<sdf version="1.9">' in text and re.search(r"<!--.*Size\s.*mm.*Model\s+frame:.*-->", text, re.S)


@pytest.mark.parametrize("name", LIBRARY)
def test_meshes_are_closed_outward_and_have_normals(name):
    v, vn, f, fn = read_obj(COMMITTED / f"{name}.obj")
    assert 2000 <= len(f) <= 20000
    assert set(np.unique(f)) == set(range(len(v)))  # no stray vertices
    assert fn.min() >= 0 and fn.max() < len(vn)
    np.testing.assert_allclose(np.linalg.norm(vn, axis=1), 1, atol=1e-5)
    # Closed and consistently oriented: every directed edge once, and its reverse once.
    edges = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    directed = {tuple(e) for e in edges.tolist()}
    assert len(directed) == len(edges)
    assert all((b, a) in directed for a, b in directed)
    # Outward: positive enclosed volume; corner normals agree with their faces.
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    assert np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6 > 0
    face_n = np.cross(b - a, c - a)
    face_n /= np.linalg.norm(face_n, axis=1, keepdims=True)
    assert np.all(np.einsum("ijk,ik->ij", vn[fn], face_n) > 0.5)
    # A desktop 3D print: within ~160 x 160 x 80 mm.
    size = (v.max(axis=0) - v.min(axis=0)) * 1e3
    assert np.all(size <= [165, 165, 80])


def test_generator_is_reproducible(tmp_path):
    outputs = []
    for run in ("a", "b"):
        subprocess.run([sys.executable, str(SCRIPT), "--out", str(tmp_path / run), "--quiet"], check=True)
        outputs.append({p.name: p.read_bytes() for p in sorted((tmp_path / run).iterdir())})
    assert outputs[0] == outputs[1]
    assert set(outputs[0]) == {f"{n}.{ext}" for n in LIBRARY for ext in ("obj", "sdf")}
    for filename, content in outputs[0].items():
        assert (COMMITTED / filename).read_bytes() == content, f"sdf/objects/{filename} is not what the script writes"


def test_head_is_not_convex():
    """A point just above an eye socket's floor is on the true mesh's surface but deep inside its hull."""
    v, _, _, _ = read_obj(COMMITTED / "head.obj")
    ex, ey = (c * 1e-3 for c in _generator().HEAD["eye"])
    near = v[np.linalg.norm(v[:, :2] - [ex, ey], axis=1) < 1.5e-3]
    p = near[np.argmax(near[:, 2])] + [0, 0, 0.0005]  # 0.5 mm above the socket floor
    _, _, query, ids = _scene("package://pbts_drake/objects/head.sdf")
    (result,) = [r for r in query.ComputeSignedDistanceToPoint(p) if r.id_G in ids]
    hull = ConvexHull(v)
    d_hull = np.max(hull.equations[:, :3] @ p + hull.equations[:, 3])  # < 0: inside the hull
    assert 0 < result.distance < 0.001
    assert d_hull < -0.002
    assert abs(result.distance) < abs(d_hull)


def _scenario_names():
    return [n for n in SCENARIOS if n not in NO_GROUND_TRUTH_YET]


@pytest.mark.slow
@pytest.mark.parametrize("name", _scenario_names())
def test_oracle_servo_on_each_object(tmp_path, name):
    scenario = LoadScenario(filename=OBJECTS_YAML, scenario_name=name)
    assert scenario.station.objects[0].file == f"package://pbts_drake/objects/{name}.sdf"
    assert scenario.experiment.feature.name == ("surface" if name in SURFACES else "edge")
    assert 360 <= scenario.station.start_pose[0] <= 380 and 190 <= scenario.station.start_pose[2] <= 210
    scenario.experiment.steps = SERVO_STEPS
    summary = RunServo(scenario, tmp_path)
    assert summary["completed"], summary["error"]
    data = ReadTrajectory(tmp_path / "trajectory.csv")
    three_d_edge = name in ("saddle_edge", "wave_edge")  # the rim rises and falls: looser bounds
    # The start pose is 3 mm into the surface / below the rim (a 3D edge's rim is not level).
    assert abs(data["true_z_mm"][0] + 3) < (0.5 if three_d_edge else 0.05)
    tolerance = 0.15 if three_d_edge else 0.1
    assert summary["max_abs_depth_error_after_settling_mm"] <= tolerance
    assert np.max(np.abs(data["true_z_mm"][SETTLE:] + 3)) <= tolerance
    assert summary["contact_path_length_mm"] >= 0.9 * (SERVO_STEPS - 1)
