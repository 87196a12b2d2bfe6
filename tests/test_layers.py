"""The package's layering (docs/developing.md, "Layers"): a module imports only from its own
layer or the layers before it, and no modules import each other in a circle. Read from the
source with ``ast`` (imports inside functions count for the layering, not for circles: they run
after every module has loaded)."""
from __future__ import annotations

import ast

from conftest import ROOT

# docs/developing.md, in order: each layer may import from the ones before it
LAYERS = ("sim", "drivers", "realworld", "metrics", "csc", "envs", "rl", "viz", "experiments")


def _modules() -> dict[str, ast.Module]:
    out = {}
    for path in sorted((ROOT / "endurl").rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = ast.parse(path.read_text(), str(path))
    return out


def _imports(nodes) -> set[str]:
    found = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("endurl"):
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("endurl")}
    return found


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def test_every_layer_is_listed():
    packages = {p.name for p in (ROOT / "endurl").iterdir() if (p / "__init__.py").is_file()}
    assert packages == set(LAYERS)
    text = (ROOT / "docs" / "developing.md").read_text()
    assert all(f"\n{layer}/" in text for layer in LAYERS)


def test_no_module_imports_from_a_later_layer():
    upward = []
    for name, tree in _modules().items():
        own = _layer(name)
        for target in _imports(ast.walk(tree)):
            if own in LAYERS and _layer(target) in LAYERS and LAYERS.index(_layer(target)) > LAYERS.index(own):
                upward.append(f"{name} imports {target}")
    assert upward == []


def _top_level(tree: ast.Module):
    """The statements that run when the module is imported (``if TYPE_CHECKING`` blocks excluded)."""
    for node in tree.body:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            continue
        if isinstance(node, (ast.If, ast.Try)):
            yield from ast.walk(node)
        else:
            yield node


def test_no_import_circles():
    modules = _modules()
    graph = {name: {t for t in _imports(_top_level(tree)) if t in modules and t != name}
             for name, tree in modules.items()}
    done, path, circles = set(), [], []

    def visit(name: str) -> None:
        if name in path:
            circles.append(" → ".join(path[path.index(name):] + [name]))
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
    assert circles == []
