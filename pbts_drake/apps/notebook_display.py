"""What the notebooks show beside their code: a diagram drawn inline, and a Meshcat scene.

``ShowDiagram(diagram)`` draws Drake's Graphviz picture of a diagram as inline SVG (Graphviz's
``dot``, as Drake's tutorials' ``plot_system_graphviz`` draws it). ``StartMeshcat()`` starts
Meshcat on the loopback interface and shows its address; ``ShowMeshcatRecording(meshcat)``
embeds the scene and its recorded animation as a static page (``Meshcat.StaticHtml``), so that a
notebook exported to HTML shows it without a server.
"""

from __future__ import annotations

import html
import shutil
import subprocess

from pydrake.geometry import Meshcat
from pydrake.systems.framework import Diagram

from pbts_drake.station.make_station import MESHCAT_HOST, MakeMeshcat


def DiagramSvg(diagram: Diagram, max_depth: int = 1) -> str:
    """The SVG of ``diagram``'s Graphviz picture, its subsystems drawn ``max_depth`` levels down."""
    dot = shutil.which("dot")
    if dot is None:
        raise RuntimeError("Graphviz's dot is not installed (make sysdeps installs it): it draws the diagram")
    result = subprocess.run([dot, "-Tsvg"], input=diagram.GetGraphvizString(max_depth=max_depth).encode(),
                            capture_output=True, check=True)
    return result.stdout.decode()


def ShowDiagram(diagram: Diagram, max_depth: int = 1) -> None:
    """Draws ``diagram`` in the notebook, as inline SVG (which a page exported to HTML keeps as it is)."""
    from IPython.display import HTML, display

    display(HTML(DiagramSvg(diagram, max_depth)))


def StartMeshcat() -> Meshcat:
    """A Meshcat server on the loopback interface (it has no authentication), its address shown."""
    from IPython.display import Markdown, display

    meshcat = MakeMeshcat(MESHCAT_HOST)
    display(Markdown(f"Meshcat is at [{meshcat.web_url()}]({meshcat.web_url()}) (open it beside the notebook)."))
    return meshcat


def ShowMeshcatRecording(meshcat: Meshcat, height_px: int = 480) -> None:
    """Embeds ``meshcat``'s scene, with its published recording, as a static page in the notebook."""
    from IPython.display import HTML, display

    page = html.escape(meshcat.StaticHtml(), quote=True)
    display(HTML(f'<div><iframe srcdoc="{page}" style="width: 100%; height: {height_px}px; border: none"></iframe></div>'))
