"""The layer contract of CONTRIBUTING.md ("Layers"), enforced: imports point downwards only.

Every ``import`` of a ``recat_rl`` module in ``src/`` (at module level or inside a function) is
read with :mod:`ast`; the importing package may import only the packages :data:`MAY_IMPORT`
lists for it. ``keys``, ``logs``, ``files`` and ``workers`` import nothing of the package and
every layer may use them.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "recat_rl"
LEAVES = {"keys", "logs", "files", "workers"}
CORE = {"ops", "nn", "modules"}
BELOW_TRAINING = CORE | {"baselines", "envs", "data"}
BELOW_TOP = BELOW_TRAINING | {"training", "evaluation"}
MAY_IMPORT: dict[str, set[str]] = {
    "ops": set(),
    "nn": {"ops"},
    "modules": {"nn", "ops"},
    "baselines": CORE,
    "envs": set(),
    "data": {"envs"},
    "training": BELOW_TRAINING,
    "evaluation": BELOW_TRAINING,
    "serving": BELOW_TRAINING | {"evaluation"},
    "study": BELOW_TOP,
    "demo": BELOW_TOP | {"study"},
    "bench": BELOW_TOP | {"study", "demo"},
    "cli": BELOW_TOP | {"study", "demo", "bench", "serving"},
}
"""What each package (or top-level module) of ``recat_rl`` may import, besides the leaves."""


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _imports(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` of every ``recat_rl`` module that ``path`` imports."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == "recat_rl":  # from recat_rl import keys
                found += [(node.lineno, f"recat_rl.{alias.name}") for alias in node.names]
            else:
                found.append((node.lineno, node.module))
    return [(line, name) for line, name in found if name.startswith("recat_rl.")]


def violations(package: Path = PACKAGE) -> list[str]:
    """Every import in ``package`` that the layer table does not allow, as
    ``"file:line: layer imports module"``."""
    bad = []
    for path in sorted(package.rglob("*.py")):
        rel = path.relative_to(package.parent)
        source = _layer(".".join(rel.with_suffix("").parts))
        if source in ("", "__init__"):
            continue
        for line, module in _imports(path):
            target = _layer(module)
            allowed = target == source or target in LEAVES
            if not allowed and target not in MAY_IMPORT.get(source, set()):
                bad.append(f"{rel}:{line}: {source} imports {module}")
    return bad


def test_every_package_is_in_the_layer_table():
    found = {p.stem if p.is_file() else p.name for p in PACKAGE.iterdir()}
    found = {n for n in found if not n.startswith("__")}
    assert found - LEAVES == set(MAY_IMPORT), "add the new package to MAY_IMPORT and CONTRIBUTING"


def test_imports_point_downwards_only():
    assert violations() == []


def test_the_leaves_import_nothing_of_the_package():
    for name in LEAVES:
        path = PACKAGE / f"{name}.py"
        if path.exists():
            assert _imports(path) == [], name


def test_contributing_lists_every_layer():
    text = (SRC.parent / "CONTRIBUTING.md").read_text()
    table = text.split("## Layers", 1)[1].split("\n## ", 1)[0]
    for name in MAY_IMPORT:
        assert f"recat_rl/{name}" in table, name


@pytest.mark.parametrize(
    ("layer", "module"),
    [
        ("nn", "recat_rl.modules.policy"),
        ("modules", "recat_rl.baselines"),
        ("envs", "recat_rl.data"),
    ],
)
def test_an_upward_import_is_caught(tmp_path, layer, module):
    """The checker is not vacuous: an upward import written into a copy of a layer is found."""
    package = tmp_path / "recat_rl"
    (package / layer).mkdir(parents=True)
    (package / layer / "bad.py").write_text(f"def f():\n    import {module}\n")
    assert violations(package) == [f"recat_rl/{layer}/bad.py:2: {layer} imports {module}"]
