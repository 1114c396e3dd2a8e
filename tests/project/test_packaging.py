"""The wheel ships the models, the scenarios and the ``pbts`` entry point, and works installed."""

import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

SHIPPED = [
    "pbts_drake/sdf/package.xml",
    "pbts_drake/sdf/irb120/irb120.sdf",
    "pbts_drake/sdf/tactip/tactip.sdf",
    "pbts_drake/sdf/objects/sphere.sdf",
    "pbts_drake/sdf/objects/disk.sdf",
    "pbts_drake/scenarios/paper.yaml",
    "pbts_drake/apps/cli.py",
]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """``pip wheel --no-deps --no-build-isolation .`` of the repository (offline: no build isolation)."""
    out = tmp_path_factory.mktemp("wheel")
    build_dir = REPO / "build"
    had_build_dir = build_dir.exists()
    result = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
         "-w", str(out), "."], cwd=REPO, capture_output=True, text=True, timeout=300)
    if not had_build_dir:  # setuptools builds in the tree: leave the checkout as it was
        shutil.rmtree(build_dir, ignore_errors=True)
    assert result.returncode == 0, f"pip wheel failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    wheels = list(out.glob("pbts_drake-*.whl"))
    assert len(wheels) == 1, list(out.iterdir())
    return wheels[0]


def test_wheel_contents(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        for name in SHIPPED:
            assert name in names, name
        (entry_points,) = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
        text = z.read(entry_points).decode()
        # The shipped files are the checkout's files, byte for byte.
        for name in SHIPPED:
            source = REPO / ("sdf/" + name[len("pbts_drake/sdf/"):] if name.startswith("pbts_drake/sdf/") else name)
            assert z.read(name) == source.read_bytes(), name
    lines = [line.replace(" ", "") for line in text.splitlines()]
    assert "[console_scripts]" in lines
    # Every module of the package ships (a sub-package missing from pyproject.toml would not).
    for source in (REPO / "pbts_drake").rglob("*.py"):
        assert source.relative_to(REPO).as_posix() in names, source
    assert "pbts=pbts_drake.apps.cli:main" in lines


CHECK_INSTALLED = textwrap.dedent("""\
    import sys
    from pathlib import Path
    import pbts_drake, pbts_drake.core.paths as paths
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant

    site = Path(sys.argv[1]).resolve()
    assert Path(pbts_drake.__file__).resolve().is_relative_to(site), pbts_drake.__file__
    sdf = paths.sdf_dir().resolve()
    assert sdf.is_relative_to(site), sdf
    assert (sdf / "package.xml").is_file()
    plant = MultibodyPlant(0.0)
    parser = Parser(plant)
    paths.add_package(parser.package_map())
    assert Path(parser.package_map().GetPath("pbts_drake")).resolve() == sdf
    (arm,) = parser.AddModels(url="package://pbts_drake/irb120/irb120.sdf")
    (tactip,) = parser.AddModels(url="package://pbts_drake/tactip/tactip.sdf")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("base_link", arm))
    plant.Finalize()
    assert plant.num_positions(arm) == 6, plant.num_positions(arm)  # the six revolute joints
    assert plant.HasBodyNamed("tactip_body", tactip)
    from pbts_drake.core.paths import scenarios_file
    assert scenarios_file().resolve().is_relative_to(site)
    from pbts_drake.servo.scenario import LoadScenario
    LoadScenario(filename=scenarios_file(), scenario_name="disk")
    print("OK", sdf)
""")


def test_installed_wheel_finds_its_models(wheel, tmp_path):
    site = tmp_path / "site"
    result = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "-q", "--target", str(site), str(wheel)],
        capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (site / "pbts_drake" / "sdf" / "irb120" / "irb120.sdf").is_file()
    script = tmp_path / "check_installed.py"
    script.write_text(CHECK_INSTALLED)
    env = dict(os.environ, PYTHONPATH=str(site))
    result = subprocess.run([sys.executable, str(script), str(site)], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.startswith("OK ")


# ----------------------------------------------------------------------------------------------
# Dependencies: what pyproject.toml declares against what the package and the tests import
# ----------------------------------------------------------------------------------------------

import ast  # noqa: E402
import re  # noqa: E402
import tomllib  # noqa: E402

PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())

#: The distribution of each third-party module the package imports (a new import must be added
#: here, and declared).
DISTRIBUTION = {
    "pydrake": "drake", "drake": "drake", "torch": "torch", "cv2": "opencv-python-headless", "numpy": "numpy",
    "tqdm": "tqdm", "matplotlib": "matplotlib", "yaml": "pyyaml", "optuna": "optuna", "sqlalchemy": "sqlalchemy",
    "google": "protobuf", "lcm": "lcm",
    # The tests'.
    "pytest": "pytest", "hypothesis": "hypothesis", "scipy": "scipy", "nbformat": "nbformat", "nbclient": "nbclient",
    "psycopg2": "psycopg2-binary", "ray": "ray", "psutil": "psutil", "nbconvert": "nbconvert",
}
#: Imports of the package that need no run-time dependency: each in a function only, where it is
#: used (the extra that brings it, or why none does).
OPTIONAL_IMPORTS = {
    "ray": "the scale extra (pbts collect --ray)",
    "gym": "tactile_gym's environment, timed beside ours by pbts bench where it is installed (not on PyPI)",
    "tactile_gym": "as gym",
    "IPython": "the notebooks extra (apps/notebook_display.py shows diagrams and Meshcat in a notebook)",
}
#: The scale-out's distributions: in the scale extra only (nothing else needs them).
SCALE = {"ray", "psycopg2-binary"}


def _name(requirement: str) -> str:
    """A requirement's distribution name, normalised (PEP 503)."""
    return re.sub(r"[-_.]+", "-", re.match(r"[A-Za-z0-9._-]+", requirement).group(0)).lower()


def _declared(group: str | None = None) -> set[str]:
    """The names in ``dependencies`` (group None) or in the extra ``group``."""
    project = PYPROJECT["project"]
    requirements = project["dependencies"] if group is None else project["optional-dependencies"][group]
    return {_name(r) for r in requirements}


def _imports(folder: Path) -> dict[str, list[tuple[Path, bool]]]:
    """The top-level modules imported under ``folder`` (absolute imports, third-party only), each
    with where and whether at a module's top level; ``pytest.importorskip("X")`` counts as an import."""
    local = {p.stem for p in folder.rglob("*.py")}  # (the tests import each other's helpers by name)
    found: dict[str, list[tuple[Path, bool]]] = {}
    for path in sorted(folder.rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        top_level = {id(node) for node in tree.body}
        for node in ast.walk(tree):
            modules = []
            if isinstance(node, ast.Import):
                modules = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules = [node.module]
            elif (isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "importorskip" and node.args
                  and isinstance(node.args[0], ast.Constant)):
                modules = [node.args[0].value]
            for module in modules:
                name = module.split(".")[0]
                if name in sys.stdlib_module_names or name in local or name in ("pbts_drake", "__future__"):
                    continue
                found.setdefault(name, []).append((path.relative_to(REPO), id(node) in top_level))
    return found


def test_the_package_imports_only_what_it_declares():
    declared = _declared()
    for module, places in _imports(REPO / "pbts_drake").items():
        if module in OPTIONAL_IMPORTS:
            at_top = [str(path) for path, top in places if top]
            assert not at_top, f"{module} ({OPTIONAL_IMPORTS[module]}) is imported at the top of {at_top}"
            continue
        assert module in DISTRIBUTION, f"{module}, imported by {places[0][0]}: add its distribution to DISTRIBUTION"
        assert DISTRIBUTION[module] in declared, (
            f"{module} (imported by {places[0][0]}) needs {DISTRIBUTION[module]} in pyproject's dependencies")


def test_every_run_time_dependency_is_imported_by_the_package():
    imported = {DISTRIBUTION[m] for m in _imports(REPO / "pbts_drake") if m in DISTRIBUTION}
    unused = _declared() - imported
    assert not unused, f"run-time dependencies the package never imports (an extra's, if the tests need them): {unused}"


def test_the_distribution_table_names_what_is_installed():
    """Where a module of DISTRIBUTION is installed, it comes from the distribution named (a typo
    or a renamed package shows here)."""
    import importlib.metadata

    installed = importlib.metadata.packages_distributions()
    for module, distribution in DISTRIBUTION.items():
        if module in installed:
            assert distribution in {_name(d) for d in installed[module]}, (module, installed[module])


def test_the_extras_split():
    extras = PYPROJECT["project"]["optional-dependencies"]
    assert _declared("scale") == SCALE
    assert _declared("ray") | _declared("search") == SCALE  # the earlier names: each half of scale
    assert not SCALE & (_declared() | _declared("dev")), "Ray and psycopg2 are for the scale-out only"
    assert "scipy" in _declared("dev") and "scipy" not in _declared()  # only the tests use it
    assert {"pytest", "pytest-timeout", "hypothesis", "nbformat", "nbclient", "ipykernel"} <= _declared("dev")
    assert set(extras) == {"dev", "scale", "ray", "search", "notebooks"}
    assert {"jupyterlab", "nbconvert"} <= _declared("notebooks")


def test_the_tests_import_what_make_test_installs():
    installed_for_tests = _declared() | _declared("dev") | _declared("scale") | _declared("notebooks")
    for module, places in _imports(REPO / "tests").items():
        assert module in DISTRIBUTION, f"{module}, imported by {places[0][0]}: add its distribution to DISTRIBUTION"
        assert DISTRIBUTION[module] in installed_for_tests, (
            f"{module} (imported by {places[0][0]}) needs {DISTRIBUTION[module]} in the dev extra")


def _recipe(makefile: str, target: str) -> tuple[str, str]:
    """A Makefile rule's prerequisites and recipe (its tab-indented lines)."""
    match = re.search(rf"^{re.escape(target)}:([^\n]*)\n((?:\t[^\n]*\n)*)", makefile, re.MULTILINE)
    assert match, f"no rule for {target}"
    return match.group(1), match.group(2)


def test_the_makefile_installs_for_the_demo_and_for_the_tests():
    makefile = (REPO / "Makefile").read_text()
    variables = dict(re.findall(r"^([A-Z_]+) [?:]?= *(.*)$", makefile, re.MULTILINE))
    demo_needs, _ = _recipe(makefile, "demo")
    test_needs, test_recipe = _recipe(makefile, "test")
    assert "$(STAMP)" in demo_needs.split() and "$(TEST_STAMP)" in test_needs.split()
    _, base = _recipe(makefile, "$(STAMP)")
    _, tests = _recipe(makefile, "$(TEST_STAMP)")
    assert re.search(r"pip install .*-e \.$", base, re.MULTILINE), base  # the package alone: no extra
    assert '-e ".[dev,scale,notebooks]"' in tests, tests
    # PyTorch's CPU build by name, from PyTorch's CPU index given on the command line.
    assert variables["TORCH_INDEX"] == "https://download.pytorch.org/whl/cpu"
    torch_line = next(line for line in base.splitlines() if "torch==" in line)
    assert '"torch==$(TORCH_VERSION)+cpu"' in torch_line and "--extra-index-url $(TORCH_INDEX)" in torch_line
    assert _name("torch") in _declared()
    assert re.fullmatch(r"\d+\.\d+\.\d+", variables["TORCH_VERSION"])
    if re.search(r"pytest .*-n ", test_recipe):  # pytest-xdist's workers
        assert "pytest-xdist" in _declared("dev")
