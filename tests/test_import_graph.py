"""The import graph between the top-level packages is one-way (DESIGN.md, "Parts").

Every module's imports are parsed (``ast``: top-level, inside functions and under
``TYPE_CHECKING`` alike, relative imports resolved) and each edge from one ``bucketfill`` part to
another is checked against the allowed table: ``core`` imports nothing of ours; ``models`` only
``core``; ``service`` ``core`` and ``models``; ``client`` only ``core`` (it reaches the service
over HTTP and the simulator's devices by backend name); ``sim`` only ``core``; ``experiments``
and ``cli`` compose everything.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: part -> the other parts it may import (itself is always allowed).
ALLOWED: dict[str, frozenset[str]] = {
    "core": frozenset(),
    "models": frozenset({"core"}),
    "service": frozenset({"core", "models"}),
    "client": frozenset({"core"}),
    "sim": frozenset({"core"}),
    "experiments": frozenset({"core", "models", "service", "client", "sim", "cli"}),
    "cli": frozenset({"core", "models", "service", "client", "sim", "experiments"}),
}
PARTS = tuple(ALLOWED)

#: Modules the edge client must not load (the edge installs without them).
HEAVY = ("torch", "gpytorch", "fastapi", "matplotlib")


def _module_name(path: Path) -> str:
    """``client/backends/ur10e.py`` -> ``bucketfill.client.backends.ur10e``."""
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(["bucketfill", *parts])


def _imported(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import statement in the file at ``path``."""
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module or ""
            # ``from bucketfill import sim`` names the part in the alias
            if name == "bucketfill":
                found.extend((node.lineno, f"bucketfill.{a.name}") for a in node.names)
            else:
                found.append((node.lineno, name))
    return found


def _part(module: str) -> str | None:
    """The top-level part of a ``bucketfill`` module name, or None for anything else."""
    parts = module.split(".")
    if len(parts) < 2 or parts[0] != "bucketfill":
        return None
    return parts[1]


def forbidden_edges() -> list[str]:
    """Every import of one part from another that :data:`ALLOWED` does not allow, as
    ``file:line: part -> module``."""
    bad: list[str] = []
    for part in PARTS:
        for path in sorted((ROOT / part).rglob("*.py")):
            for line, name in _imported(path):
                target = _part(name)
                if target is None or target == part:
                    continue
                if target not in ALLOWED[part]:
                    bad.append(f"{path.relative_to(ROOT)}:{line}: {part} -> {name}")
    return bad


def test_every_part_exists_and_has_modules() -> None:
    for part in PARTS:
        assert (ROOT / part / "__init__.py").is_file(), part


def test_relative_and_aliased_imports_are_resolved(tmp_path: Path) -> None:
    assert _part("bucketfill.sim.devices") == "sim"
    assert _part("bucketfillx.sim") is None and _part("numpy") is None
    assert _module_name(ROOT / "client" / "backends" / "__init__.py") == \
        "bucketfill.client.backends"
    assert _module_name(ROOT / "client" / "loop.py") == "bucketfill.client.loop"


def test_no_part_imports_a_part_it_may_not() -> None:
    assert forbidden_edges() == []


@pytest.mark.parametrize("module", [
    "bucketfill.client.cli",
    "bucketfill.client.loop",
    "bucketfill.client.service_client",
    "bucketfill.client.store",
    "bucketfill.core.devices",
    "bucketfill.core.heuristic",
])
def test_edge_modules_load_no_torch_gpytorch_fastapi_or_matplotlib(module: str) -> None:
    code = (
        "import sys\n"
        f"import {module}\n"
        f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"


def test_the_sim_backends_load_no_model_code() -> None:
    code = (
        "import sys\n"
        "from bucketfill.core.devices import make_camera, make_robot\n"
        "robot = make_robot('sim', seed=1)\n"
        "camera = make_camera('sim', rig=robot.rig)\n"
        "print(sorted(m for m in sys.modules if m.startswith(('bucketfill.models', "
        "'bucketfill.client', 'bucketfill.service')) or m in "
        f"{HEAVY!r}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"
