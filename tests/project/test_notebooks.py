"""The notebooks run end to end (in their short mode), and their exported pages show the diagram and
the Meshcat scene (rendered in headless Chromium)."""

import html
import re
import shutil
import subprocess
from pathlib import Path

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).parents[2] / "notebooks").glob("*.ipynb"))
#: What a page's diagram names: the station, and an estimator and a controller of the loop.
DIAGRAM_NAMES = ("station", "estimator", "controller")
#: The notebooks without a servo loop: the sensor alone (01), a test of a loop written as a file (08).
WITHOUT_A_LOOP = {"01_tactip_sensor.ipynb", "08_system_test.ipynb"}


def execute(path: Path, folder: Path, edit=None) -> nbformat.NotebookNode:
    """The notebook at ``path`` executed short in ``folder`` (``edit`` changes its sources first)."""
    folder.mkdir(parents=True, exist_ok=True)
    notebook = nbformat.read(path, as_version=4)
    if edit is not None:
        for cell in notebook.cells:
            cell.source = edit(cell.source)
    NotebookClient(notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(folder)}}).execute()
    return notebook


def _outputs(notebook):
    return [o for c in notebook.cells if c.cell_type == "code" for o in c.get("outputs", [])]


def _text(notebook) -> str:
    return "".join(o.get("text", "") for o in _outputs(notebook) if o.get("output_type") == "stream")


def _chromium():
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("headless Chromium is not installed (make sysdeps installs it)")
    return chromium


def screenshot(page: Path, png: Path, size=(1000, 700)):
    """``page`` rendered by headless Chromium (WebGL by SwiftShader), as a BGR image."""
    import cv2

    profile = png.with_suffix(".profile")
    profile.mkdir()
    command = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
               "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
               f"--user-data-dir={profile}", f"--screenshot={png}", f"--window-size={size[0]},{size[1]}",
               "--virtual-time-budget=8000", page.resolve().as_uri()]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert png.is_file(), f"chromium wrote no screenshot (rc {result.returncode}): {result.stderr[-2000:]}"
    return cv2.imread(str(png))


#: How Drake's static Meshcat page delivers each scene command: fetched from a data: URL.
_FETCHED_COMMAND = re.compile(r'fetch\("data:application/octet-binary;base64,([A-Za-z0-9+/=]*)"\)\s*'
                              r'\.then\(res => res\.arrayBuffer\(\)\)\s*'
                              r'\.then\(buffer => viewer\.handle_command_bytearray\(new Uint8Array\(buffer\)\)\);')


def with_commands_inline(scene: str) -> str:
    """``scene`` (a static Meshcat page) with its commands decoded in place, not fetched.

    Hundreds of data: URL fetches at once now and then stall headless Chromium's virtual clock, and
    the render then hangs until it is killed; decoded in place, the same commands reach the same
    viewer, in the page's order."""
    inline, count = _FETCHED_COMMAND.subn(
        lambda m: f'viewer.handle_command_bytearray(Uint8Array.from(atob("{m.group(1)}"), c => c.charCodeAt(0)));', scene)
    assert count > 0 and 'fetch("data:application/octet-binary' not in inline, \
        "the Meshcat page no longer fetches its commands as this test expects"
    return inline


def non_blank_share(image: np.ndarray) -> float:
    """The share of pixels that differ from the image's most common colour (its background)."""
    pixels = image.reshape(-1, 3)
    colours, counts = np.unique(pixels, axis=0, return_counts=True)
    background = colours[np.argmax(counts)]
    return float(np.mean(np.any(np.abs(pixels.astype(int) - background) > 8, axis=1)))


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs_and_its_page_shows_the_diagram_and_the_scene(path, tmp_path, monkeypatch):
    from nbconvert import HTMLExporter

    monkeypatch.setenv("PBTS_SHORT", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    notebook = execute(path, tmp_path)
    assert not [o for o in _outputs(notebook) if o.output_type == "error"]
    assert _text(notebook)

    page, _ = HTMLExporter().from_notebook_node(notebook)
    # The page without its scenes (each is rendered below, alone): WebGL in SwiftShader is slow.
    (tmp_path / "page.html").write_text(re.sub(r'<iframe srcdoc=".*?"', '<iframe srcdoc=""', page, flags=re.S))
    assert non_blank_share(screenshot(tmp_path / "page.html", tmp_path / "page.png")) > 0.02

    diagrams = re.findall(r"<svg.*?</svg>", page, flags=re.S)
    assert diagrams, "the page draws no diagram"
    if path.name not in WITHOUT_A_LOOP:
        names = " ".join(diagrams).lower()
        assert all(name in names for name in DIAGRAM_NAMES), [n for n in DIAGRAM_NAMES if n not in names]

    scenes = re.findall(r'<iframe srcdoc="(.*?)"', page, flags=re.S)
    if path.name == "08_system_test.ipynb":
        return  # its loop runs in pytest, with no scene
    assert scenes, "the page embeds no Meshcat scene"
    scene = tmp_path / "scene.html"
    scene.write_text(with_commands_inline(html.unescape(scenes[0])))
    image = screenshot(scene, tmp_path / "scene.png", (800, 600))
    assert non_blank_share(image) > 0.05, "the Meshcat scene is a blank canvas"
    # The background and the grid are grey; saturated pixels come from the drawn models (the orange
    # arm, the triads): an empty scene has none.
    import cv2

    saturated = (cv2.cvtColor(image, cv2.COLOR_BGR2HSV)[..., 1] > 100).mean()
    assert saturated > 0.01, f"the Meshcat scene shows no model ({saturated:.2%} saturated pixels)"


@pytest.mark.slow
def test_the_system_test_of_notebook_08_fails_when_the_controller_is_broken(tmp_path, monkeypatch):
    """Notebook 08's own pytest test passes, and fails once its controller's gains are zeroed."""
    monkeypatch.setenv("PBTS_SHORT", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    path = next(p for p in NOTEBOOKS if p.name == "08_system_test.ipynb")

    def broken(source: str) -> str:
        lines = source.split("\n")
        at = [i for i, line in enumerate(lines) if "# the controller under test" in line]
        assert at, "notebook 08 marks no controller line"
        lines.insert(at[0], re.match(r"\s*", lines[at[0]]).group(0) + "feature = dataclasses.replace("
                     "feature, kp=np.zeros(6), ki=np.zeros(6))  # broken on purpose")
        return "\n".join(lines)

    assert "pytest exit code: 0" in _text(execute(path, tmp_path / "working"))
    failing = _text(execute(path, tmp_path / "broken", edit=lambda s: broken(s) if "# the controller under test" in s
                            else s))
    assert "pytest exit code: 1" in failing


def test_there_are_notebooks():
    assert {"01_tactip_sensor.ipynb", "02_hardware.ipynb", "08_system_test.ipynb"} <= {p.name for p in NOTEBOOKS}
