"""The layers import one way: core, then deployment, then the processes, then the command line."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.conftest import REPO

#: Layer by layer, lowest first: the module prefixes each holds.
LAYERS = (
    ("core", ("platoon.core", "platoon")),
    ("deployment", ("platoon.deploy",)),
    ("processes", ("vehicle_agent", "plant_sim", "platoon_logger")),
    ("cli", ("platoon.cli", "platoon.__main__")),
)
#: Third-party packages the numerical core must not import: it computes, it does not talk or record.
NOT_IN_CORE = ("zenoh", "mcap", "rerun")


def _place(module: str) -> tuple[int, str] | None:
    """(layer index, package or module prefix) of one of our modules, None for anything else."""
    best = None
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and (
                best is None or len(prefix) > len(best[1])
            ):
                best = (index, prefix)
    return best


def _imports(path: Path) -> set[str]:
    """Every absolute module a file imports, at any depth (imports inside functions count too)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
    return found


def layer_violations(root: Path) -> list[str]:
    """Each import under ``root`` that goes against the layers, as ``file: what``."""
    violations = []
    packages = {prefix.split(".")[0] for _, prefixes in LAYERS for prefix in prefixes}
    for path in sorted(p for package in packages for p in (root / package).rglob("*.py")):
        module = ".".join(path.relative_to(root).with_suffix("").parts).removesuffix(".__init__")
        own = _place(module)
        if own is None:
            continue
        for imported in sorted(_imports(path)):
            other = _place(imported)
            where = f"{path.relative_to(root)}: {LAYERS[own[0]][0]} imports"
            if other is not None and other[0] > own[0]:
                violations.append(f"{where} {imported} ({LAYERS[other[0]][0]})")
            elif other is not None and other[0] == own[0] == 2 and other[1] != own[1]:
                violations.append(f"{where} another process's package {imported}")
            elif own[0] == 0 and imported.split(".")[0] in NOT_IN_CORE:
                violations.append(f"{where} {imported}")
    return violations


def test_no_module_imports_a_higher_layer():
    assert layer_violations(REPO) == []


@pytest.mark.parametrize(
    ("path", "source", "expected"),
    [
        ("platoon/core/simulation.py", "from vehicle_agent.agent import VehicleAgent", "processes"),
        ("platoon/core/h2.py", "def f():\n    import platoon.deploy.wire", "deployment"),
        ("platoon/deploy/wire.py", "from platoon.cli import main", "cli"),
        ("vehicle_agent/agent.py", "import platoon_logger.report", "another process's package"),
        ("platoon/core/gainbook.py", "import zenoh", "core imports zenoh"),
    ],
)
def test_the_layer_check_catches_an_import_against_the_grain(tmp_path, path, source, expected):
    file = tmp_path / path
    file.parent.mkdir(parents=True)
    file.write_text(source + "\n")
    (violation,) = layer_violations(tmp_path)
    assert expected in violation and path in violation


def test_imports_down_the_layers_are_fine(tmp_path):
    file = tmp_path / "platoon_logger" / "report.py"
    file.parent.mkdir(parents=True)
    file.write_text("from platoon.core.simulation import simulate\nfrom platoon.deploy.wire import Keys\n")
    assert layer_violations(tmp_path) == []
