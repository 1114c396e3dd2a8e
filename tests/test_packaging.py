"""The wheel ships the models, the scenarios and the ``pbts`` entry point, and works installed."""

import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

SHIPPED = [
    "pbts_drake/sdf/package.xml",
    "pbts_drake/sdf/irb120/irb120.sdf",
    "pbts_drake/sdf/tactip/tactip.sdf",
    "pbts_drake/sdf/objects/sphere.sdf",
    "pbts_drake/sdf/objects/disk.sdf",
    "pbts_drake/scenarios/paper.yaml",
    "pbts_drake/cli.py",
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
    assert "pbts=pbts_drake.cli:main" in lines


CHECK_INSTALLED = textwrap.dedent("""\
    import sys
    from pathlib import Path
    import pbts_drake, pbts_drake.paths as paths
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
    from pbts_drake.paths import scenarios_file
    assert scenarios_file().resolve().is_relative_to(site)
    from pbts_drake.scenario import LoadScenario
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
