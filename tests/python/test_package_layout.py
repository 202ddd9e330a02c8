"""The Python package's modules import each other without cycles (docs: README, Layout)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[2] / "clients" / "python" / "fowm"


def _imports() -> dict[str, set[str]]:
    """Each module of the package and the package modules it imports."""
    modules = {}
    for file in PACKAGE.rglob("*.py"):
        name = ".".join(("fowm", *file.relative_to(PACKAGE).with_suffix("").parts)).removesuffix(".__init__")
        modules[name] = file
    edges: dict[str, set[str]] = {name: set() for name in modules}
    for name, file in modules.items():
        package = name if file.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(file.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*parts, *([base] if base else [])])
                for alias in node.names:
                    target = next((c for c in (f"{base}.{alias.name}", base) if c in modules and c != name), None)
                    if target:
                        edges[name].add(target)
            elif isinstance(node, ast.Import):
                edges[name].update(a.name for a in node.names if a.name in modules and a.name != name)
    return edges


def test_the_package_has_no_import_cycles():
    edges = _imports()
    assert "fowm.dataset.lerobot" in edges and "fowm.dataset.cli" in edges
    done: set[str] = set()

    def visit(module: str, path: list[str]) -> None:
        if module in path:
            raise AssertionError("import cycle: " + " -> ".join([*path[path.index(module):], module]))
        if module in done:
            return
        for target in sorted(edges[module]):
            visit(target, [*path, module])
        done.add(module)

    for module in sorted(edges):
        visit(module, [])
