"""Where the shipped models live, in a source checkout and in an installed package alike.

The top-level ``sdf/`` and ``models/`` folders are installed as the sub-packages
``pbts_drake.sdf`` and ``pbts_drake.models`` (see pyproject.toml).
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from pydrake.multibody.parsing import PackageMap, Parser
from pydrake.multibody.tree import ModelInstanceIndex


def sdf_dir() -> Path:
    """The folder holding ``package.xml`` of the ``pbts_drake`` model package."""
    return Path(str(files("pbts_drake.sdf")))


def models_dir() -> Path:
    """The folder of shipped trained networks."""
    return Path(str(files("pbts_drake.models")))


def add_package(package_map: PackageMap) -> None:
    """Registers ``package://pbts_drake/...`` with a parser's package map (idempotent)."""
    if not package_map.Contains("pbts_drake"):
        package_map.Add("pbts_drake", str(sdf_dir()))


def scenarios_file() -> Path:
    """The shipped file of the paper's named scenarios."""
    return Path(str(files("pbts_drake.scenarios") / "paper.yaml"))


def AddModelsFrom(parser: Parser, file: str, what: str) -> list[ModelInstanceIndex]:
    """Loads the models of an SDF file or ``package://`` URI; a failure names ``what`` and the file."""
    add_package(parser.package_map())
    try:
        if "://" in file:
            return parser.AddModels(url=file)
        return parser.AddModels(file_name=file)
    except RuntimeError as e:
        raise ValueError(f"cannot load the {what} model {file!r}: {e}") from None
