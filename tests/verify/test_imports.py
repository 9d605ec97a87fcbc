"""The import graph of ``verify/`` has no cycles (docs/design.md section 2).

Every import is read with :mod:`ast`, those inside functions and under ``TYPE_CHECKING`` too (a
lazy import is still a dependency). A node is one of verify's subpackages (``verify.checks``,
``verify.report``, ...) or one of its top-level modules (``verify._certify``, ...); the package
``verify`` itself is the public facade, which imports them all and is imported by none of them.
A package's ``__main__`` is an entry point (``python -m``) that nothing imports: its own node.
Between single modules (a package's ``__init__`` being the package) there is no cycle either.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

VERIFY = Path(__file__).resolve().parents[2] / "verify"


def module_name(path: Path) -> str:
    parts = path.relative_to(VERIFY.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def node(module: str) -> str:
    """The node of ``module``: ``verify``, ``verify.X`` (a subpackage or a top-level module), or a
    package's ``__main__``."""
    parts = module.split(".")
    return ".".join(parts) if parts[-1] == "__main__" else ".".join(parts[:2])


def imported(path: Path) -> set[str]:
    """The verify modules that the module at ``path`` imports (anywhere in it)."""
    names = set()
    for statement in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(statement, ast.Import):
            names.update(alias.name for alias in statement.names)
        elif isinstance(statement, ast.ImportFrom) and statement.module and statement.level == 0:
            folder = VERIFY.parent / statement.module.replace(".", "/")
            for alias in statement.names:  # ``from verify import checks`` imports the module verify.checks
                submodule = (folder / alias.name).is_dir() or (folder / f"{alias.name}.py").is_file()
                names.add(f"{statement.module}.{alias.name}" if submodule else statement.module)
    return {name for name in names if name == "verify" or name.startswith("verify.")}


def graph() -> dict[str, set[str]]:
    """Node -> the nodes it imports (itself left out)."""
    edges: dict[str, set[str]] = {}
    for path in sorted(VERIFY.rglob("*.py")):
        source = node(module_name(path))
        targets = {node(name) for name in imported(path)} - {source}
        if source == "verify":  # the facade imports everything; nothing may import it
            targets = set()
        edges.setdefault(source, set()).update(targets)
    return edges


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each sorted."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(found)


def test_the_graph_is_read():
    edges = graph()
    assert {"verify.checks", "verify.certificate", "verify.report", "verify.bounds", "verify.arithmetic",
            "verify.commands", "verify._certify", "verify._cluster"} <= set(edges)
    assert "verify.certificate" in edges["verify.checks"] and "verify.bounds" in edges["verify.checks"]


def test_no_import_cycles_in_verify():
    assert cycles(graph()) == []


def test_no_import_cycles_between_modules():
    modules = {module_name(path): imported(path) - {module_name(path)} for path in VERIFY.rglob("*.py")}
    assert cycles(modules) == []


def test_nothing_imports_the_facade():
    assert not [source for source, targets in graph().items() if "verify" in targets]


@pytest.mark.parametrize("edges, expected", [
    ({"a": {"b"}, "b": {"c"}, "c": set()}, []),
    ({"a": {"b"}, "b": {"a"}, "c": {"a"}}, [["a", "b"]]),
    ({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"d"}}, [["a", "b", "c"]]),
])
def test_cycles_are_found(edges, expected):
    assert cycles(edges) == expected


def test_coils_verify_starts_without_the_report_or_scipy_stats():
    """matplotlib (the report) and scipy.stats (Sobol points) cost about a second each at every
    start: coils-verify imports them only when a report is asked for or a check samples."""
    import subprocess
    import sys

    code = ("import sys, verify.commands._verify, verify; "
            "print(sorted(m for m in ('matplotlib', 'scipy.stats') if m in sys.modules)); "
            "verify.render_html; print('matplotlib' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[2])
    assert done.stdout.split("\n")[:2] == ["[]", "True"], done.stderr
