"""The package's import graph: no module imports another that (directly or not) imports it back,
no layer imports one above it, and nothing but the command line (the package
``bidastereo/apps/cli/``) imports argparse.

Every ``import`` statement counts, also those inside functions (a lazy import hides a cycle
without removing it); only ``if TYPE_CHECKING:`` blocks are left out, since they never run.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "bidastereo"


def module_files() -> dict[str, Path]:
    files = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        files[".".join(parts)] = path
    return files


def imported_modules(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package's modules that ``name`` imports (``from .io import x``: ``bidastereo.io.x`` if
    it is a module, else ``bidastereo.io``); external imports are left out."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    never_run = {
        id(node)
        for block in ast.walk(tree)
        if isinstance(block, ast.If) and "TYPE_CHECKING" in ast.unparse(block.test)
        for node in ast.walk(block)
    }
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = set()
    for node in ast.walk(tree):
        if id(node) in never_run:
            continue
        targets = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = ".".join(package[: len(package) - node.level + 1] + [node.module or ""]).strip(".") if node.level else node.module or ""
            targets = [f"{base}.{alias.name}" for alias in node.names] + [base]
        for target in targets:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def import_graph() -> dict[str, set[str]]:
    modules = module_files()
    return {name: imported_modules(name, path, modules) for name, path in modules.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for successor in sorted(graph[node]):
            if successor not in index:
                visit(successor)
                low[node] = min(low[node], low[successor])
            elif successor in stack:
                low[node] = min(low[node], index[successor])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def test_the_checker_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_package_has_no_import_cycle():
    graph = import_graph()
    assert "bidastereo.apps.jobs" in graph and "bidastereo.apps.cli" in graph["bidastereo.__main__"]
    assert {"bidastereo.apps.jobs"} <= graph["bidastereo.apps.cli.prediction"] and {"bidastereo.apps.jobs"} <= graph["bidastereo.apps.distributed"]
    assert cycles(graph) == []


#: The layers (a folder, or a module at the package's root) that a layer never imports, as the
#: folders' docstrings say: the network at the bottom, then the inference engine, the model and the
#: layers that build on it. The export layer implements the inference layer's window-engine
#: protocol and registers itself there; the model knows it by name only.
NEVER_IMPORTED = {
    "network": {"inference", "model", "export", "geometry", "io", "training", "adaptation", "apps"},
    "inference": {"model", "export", "geometry", "io", "training", "adaptation", "apps"},
    "geometry": {"io", "inference", "model", "export", "training", "adaptation", "apps"},
    "io": {"inference", "model", "export", "training", "adaptation", "apps"},
    "export": {"model", "geometry", "io", "training", "adaptation", "apps"},
    "model": {"export", "apps"},
    "training": {"model", "export", "apps"},
}


def layer(module: str) -> str:
    """``bidastereo.inference.plan`` and ``bidastereo.inference``: ``inference``; ``bidastereo``: ``bidastereo``."""
    return module.split(".")[1] if "." in module else module


def test_no_layer_imports_one_above_it():
    upward = sorted(
        f"{name} -> {target}"
        for name, targets in import_graph().items()
        for target in targets
        if layer(target) in NEVER_IMPORTED.get(layer(name), ())
    )
    assert upward == []
    assert layer("bidastereo.inference.plan") == "inference" and layer("bidastereo.model") == "model"


def test_only_the_command_line_imports_argparse():
    users = []
    for name, path in module_files().items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import) and any(alias.name.split(".")[0] == "argparse" for alias in node.names):
                users.append(name)
            elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "argparse" and not node.level:
                users.append(name)
    assert "bidastereo.apps.cli" in users, sorted(set(users))
    assert all(name == "bidastereo.apps.cli" or name.startswith("bidastereo.apps.cli.") for name in users), sorted(set(users))
