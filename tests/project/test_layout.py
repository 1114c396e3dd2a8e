"""The package's layout by role: every module imports only from its own package or from one below
it (docs/architecture.md states the rule and shows the tree)."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "pbts_drake"

#: Each package's level: a module may import its own package and those of a lower level;
#: packages of one level do not import each other.
LEVELS = {"core": 0, "tactip": 1, "abb": 1, "posenet": 2, "station": 3, "servo": 4, "apps": 5}
#: The packages that must not import Drake (so that PoseNet trains on a machine without it).
DRAKE_FREE = ("posenet",)


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        yield path.relative_to(PACKAGE), ast.parse(path.read_text(), filename=str(path))


def _imported(tree: ast.AST):
    """(line, dotted module) of every import in ``tree``, function-level ones included."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module
            if node.module == "pbts_drake":
                for alias in node.names:
                    yield node.lineno, f"pbts_drake.{alias.name}"


def _package_of(relative: Path) -> str:
    return relative.parts[0] if len(relative.parts) > 1 else ""


def test_every_module_lives_in_a_package_of_the_layout():
    top_level = [str(relative) for relative, _ in _modules() if len(relative.parts) == 1]
    assert top_level == ["__init__.py"]
    packages = {relative.parts[0] for relative, _ in _modules()} - {"__init__.py", "scenarios"}
    assert packages == set(LEVELS)


def test_imports_flow_down_the_layout():
    upward = []
    for relative, tree in _modules():
        here = _package_of(relative)
        if here not in LEVELS:
            continue
        for line, module in _imported(tree):
            parts = module.split(".")
            if parts[0] != "pbts_drake" or len(parts) < 2 or parts[1] not in LEVELS or parts[1] == here:
                continue
            if LEVELS[parts[1]] >= LEVELS[here]:
                upward.append(f"{relative}:{line} imports {module}")
    assert upward == []


@pytest.mark.parametrize("package", DRAKE_FREE)
def test_the_learning_package_needs_no_drake(package):
    found = [f"{relative}:{line} imports {module}" for relative, tree in _modules()
             if _package_of(relative) == package for line, module in _imported(tree)
             if module.split(".")[0] == "pydrake"]
    assert found == []


def test_the_check_sees_an_upward_import(tmp_path):
    tree = ast.parse("def f():\n    from pbts_drake.servo.run import RunServo\n")
    (line, module), = list(_imported(tree))
    assert (line, module) == (2, "pbts_drake.servo.run")
    assert LEVELS[module.split(".")[1]] > LEVELS["station"]
