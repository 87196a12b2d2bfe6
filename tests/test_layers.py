"""The package's layering (docs/developing.md, "Layers"): a module imports only from its own
layer or the layers before it (inside ``experiments/``, from its own room or the rooms before
it), and no modules import each other in a circle. Read from the source with ``ast``; every
import counts, the ones inside functions too (they run later, but tie the two modules together
as much as a top-level one); ``if TYPE_CHECKING`` blocks never run and do not count."""
from __future__ import annotations

import ast
from pathlib import Path

from conftest import ROOT

# docs/developing.md, in order: each layer may import from the ones before it
LAYERS = ("sim", "drivers", "realworld", "metrics", "csc", "envs", "rl", "viz", "experiments")
# the rooms of experiments/ (docs/developing.md), in the same sense
ROOMS = ("tracking", "reports", "protocol", "training", "sweeps")


def parse_modules(root: Path) -> dict[str, ast.Module]:
    """Every module of the package under ``root`` by its dotted name."""
    out = {}
    for path in sorted((root / "endurl").rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = ast.parse(path.read_text(), str(path))
    return out


def _statements(node: ast.AST):
    """``node`` and everything under it but ``if TYPE_CHECKING`` blocks."""
    if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
        return
    yield node
    for child in ast.iter_child_nodes(node):
        yield from _statements(child)


def imports(tree: ast.Module, modules: dict) -> set[str]:
    """The package modules ``tree`` imports anywhere in it (``from pkg import mod``: ``pkg.mod``)."""
    found = set()
    for node in _statements(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("endurl"):
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                found.add(sub if sub in modules else node.module)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("endurl")}
    return found


def import_graph(modules: dict[str, ast.Module]) -> dict[str, set[str]]:
    return {name: {t for t in imports(tree, modules) if t in modules and t != name} for name, tree in modules.items()}


def circles(graph: dict[str, set[str]]) -> list[str]:
    """Every circle a depth-first walk of ``graph`` meets, as ``a → b → a``."""
    done, path, found = set(), [], []

    def visit(name: str) -> None:
        if name in path:
            found.append(" → ".join(path[path.index(name):] + [name]))
            return
        if name in done:
            return
        path.append(name)
        for target in sorted(graph[name]):
            visit(target)
        path.pop()
        done.add(name)

    for name in sorted(graph):
        visit(name)
    return found


def _rank(module: str) -> tuple[int, int] | None:
    """``(layer, room)`` of a module (room -1 outside experiments/ or at its top)."""
    parts = module.split(".")
    if len(parts) < 2 or parts[1] not in LAYERS:
        return None
    room = ROOMS.index(parts[2]) if parts[1] == "experiments" and len(parts) > 2 and parts[2] in ROOMS else -1
    return LAYERS.index(parts[1]), room


def upward(graph: dict[str, set[str]]) -> list[str]:
    """Imports from a later layer, or inside experiments/ from a later room."""
    out = []
    for name, targets in graph.items():
        own = _rank(name)
        for target in targets:
            theirs = _rank(target)
            if own is None or theirs is None:
                continue
            later_room = own[0] == theirs[0] and own[1] >= 0 and theirs[1] > own[1]
            if theirs[0] > own[0] or later_room:
                out.append(f"{name} imports {target}")
    return sorted(out)


def test_every_layer_and_room_is_listed():
    packages = {p.name for p in (ROOT / "endurl").iterdir() if (p / "__init__.py").is_file()}
    assert packages == set(LAYERS)
    rooms = {p.name for p in (ROOT / "endurl" / "experiments").iterdir() if (p / "__init__.py").is_file()}
    assert rooms == set(ROOMS)
    text = (ROOT / "docs" / "developing.md").read_text()
    assert all(f"\n{layer}/" in text for layer in LAYERS)
    assert all(f"\n  {room}/" in text for room in ROOMS)


def test_no_module_imports_from_a_later_layer_or_room():
    assert upward(import_graph(parse_modules(ROOT))) == []


def test_no_import_circles_counting_imports_inside_functions():
    assert circles(import_graph(parse_modules(ROOT))) == []


def _package(tmp_path: Path, files: dict[str, str]) -> dict[str, ast.Module]:
    for rel, text in files.items():
        path = tmp_path / "endurl" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return parse_modules(tmp_path)


def test_a_circle_made_by_an_import_inside_a_function_fails(tmp_path):
    modules = _package(tmp_path, {
        "__init__.py": "", "experiments/__init__.py": "", "experiments/sweeps/__init__.py": "",
        "experiments/sweeps/plan.py": "from endurl.experiments.sweeps.schema import Sweep\n",
        "experiments/sweeps/schema.py": "class Sweep:\n    def requests(self):\n"
                                        "        from endurl.experiments.sweeps import plan\n        return plan\n",
        "experiments/sweeps/guarded.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                         "    from endurl.experiments.sweeps.plan import Sweep\n",
    })
    assert circles(import_graph(modules)) == [
        "endurl.experiments.sweeps.plan → endurl.experiments.sweeps.schema → endurl.experiments.sweeps.plan"]


def test_an_upward_import_inside_a_function_fails(tmp_path):
    modules = _package(tmp_path, {
        "__init__.py": "", "rl/__init__.py": "", "experiments/__init__.py": "",
        "experiments/tracking/__init__.py": "", "experiments/sweeps/__init__.py": "",
        "experiments/sweeps/driver.py": "",
        "rl/train.py": "def log():\n    from endurl.experiments.tracking import runs\n",
        "experiments/tracking/runs.py": "def plan():\n    import endurl.experiments.sweeps.driver\n",
    })
    assert upward(import_graph(modules)) == ["endurl.experiments.tracking.runs imports endurl.experiments.sweeps.driver",
                                             "endurl.rl.train imports endurl.experiments.tracking.runs"]
