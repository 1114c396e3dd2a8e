"""Where the shipped models live, in a source checkout and in an installed package alike.

The top-level ``sdf/`` and ``models/`` folders are installed as the sub-packages
``pbts_drake.sdf`` and ``pbts_drake.models`` (see pyproject.toml).
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from pydrake.multibody.parsing import PackageMap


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
