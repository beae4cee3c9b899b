"""The package's shape (issue 15): no import cycle, lazy imports only where they are meant,
no module over 600 lines nor function over 120, every subpackage saying what it owns.

The imports are read from the source with :mod:`ast`, so that the test sees the import an
``if`` or a function hides as well as the one at the top.
"""

from __future__ import annotations

import ast
from pathlib import Path

import navlearn

ROOT = Path(navlearn.__file__).parent
MAX_LINES = 600
MAX_FUNCTION_LINES = 120  # from its ``def`` (or first decorator) to its last line
# heavy or optional third-party modules that a function may import when it needs them
LAZY_ALLOWED = {
    "rerun",  # the viewer's SDK: a second of import time
    "matplotlib",  # the figures only
    "ray",  # optional, the cluster runner
    "pyarrow",  # the Parquet export only
    "minari",  # optional, navlearn dataset only
    "fcntl",  # POSIX-only file locks
    "zstandard",  # optional chunk compression
    "lz4",  # optional chunk compression
    "foxglove_schemas_protobuf",  # each of its modules builds every Foxglove schema
    "gymnasium",  # navlearn/__init__.py registers the env once Gymnasium is imported
}
# modules of navlearn that are heavy because of what they import
# (pyarrow; and the command line, which the console script imports after its signal handlers)
LAZY_NAVLEARN = {"navlearn.replay.tables", "navlearn.cli.app"}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(module: str, node: Import, is_package: bool) -> list[str]:
    """The absolute names ``node`` imports (for ``from x import y``: ``x.y`` if that is a
    module of navlearn, else ``x``)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        pkg = module.split(".") if is_package else module.split(".")[:-1]
        pkg = pkg[: len(pkg) - (node.level - 1)]
        base = ".".join([*pkg, base] if base else pkg)
    names = []
    for a in node.names:
        full = f"{base}.{a.name}"
        names.append(full if full in MODULES else base)
    return names


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


Import = ast.Import | ast.ImportFrom
Function = ast.FunctionDef | ast.AsyncFunctionDef


def _imports(tree: ast.Module) -> tuple[list[Import], list[tuple[Import, Function]]]:
    """(module-level imports, (import, its function) inside functions); ``TYPE_CHECKING``
    blocks are left out, since they never run."""
    top: list[Import] = []
    inner: list[tuple[Import, Function]] = []

    def walk(node: ast.AST, function: Function | None) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                continue
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                if function is None:
                    top.append(child)
                else:
                    inner.append((child, function))
            walk(child, child if isinstance(child, Function) else function)

    walk(tree, None)
    return top, inner


FILES = sorted(ROOT.rglob("*.py"))
MODULES = {_module_name(p) for p in FILES}
TREES = {_module_name(p): (p, ast.parse(p.read_text(), str(p))) for p in FILES}


def _graph() -> dict[str, set[str]]:
    """Module -> the navlearn modules its module-level imports load."""
    graph: dict[str, set[str]] = {}
    for mod, (path, tree) in TREES.items():
        top, _ = _imports(tree)
        deps: set[str] = set()
        for node in top:
            for name in _resolve(mod, node, path.name == "__init__.py"):
                if name.split(".")[0] == "navlearn" and name != mod:
                    # importing a.b.c runs a and a.b first
                    parts = name.split(".")
                    deps.update(".".join(parts[:i]) for i in range(2, len(parts) + 1))
        graph[mod] = {d for d in deps if d in MODULES and d != mod}
    return graph


def test_the_import_walk_sees_imports() -> None:
    """The graph is not empty by a mistake of the walk: known edges are in it."""
    g = _graph()
    assert "navlearn.sim.world" in g["navlearn.sim.env"]
    assert "navlearn.learn.qlearning" in g["navlearn.learn.learner"]


def _find_cycle(g: dict[str, set[str]]) -> list[str] | None:
    """A cycle of ``g`` (a package's ``__init__`` importing its own modules aside), or None."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(g[m]):
            if d.startswith(m + "."):
                continue
            if state.get(d) == 1:
                return stack[stack.index(d) :] + [d]
            if d not in state and (found := visit(d)):
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(g):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_the_cycle_finder_finds_cycles() -> None:
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b", "a.x"}, "b": set(), "a.x": {"b"}}) is None


def test_no_import_cycle() -> None:
    cycle = _find_cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_function_level_imports_are_the_lazy_heavy_ones() -> None:
    """No function imports a module of navlearn or a light library; a function that
    imports a heavy or optional one says so ("lazy", "lazily") before the import."""
    bad = []
    for mod, (path, tree) in TREES.items():
        lines = path.read_text().splitlines()
        _, inner = _imports(tree)
        for node, function in inner:
            said = "\n".join(lines[function.lineno - 1 : node.lineno]).lower()
            for name in _resolve(mod, node, path.name == "__init__.py"):
                where = f"{path.relative_to(ROOT.parent)}:{node.lineno} imports {name}"
                if name.split(".")[0] not in LAZY_ALLOWED and name not in LAZY_NAVLEARN:
                    bad.append(where)
                elif "lazy" not in said and "lazily" not in said:
                    bad.append(where + ", not saying that it is lazy and why")
    assert not bad, "\n".join(bad)


def test_no_cycle_through_the_lazy_imports_either() -> None:
    """A lazily imported module of navlearn does not import its importer back."""
    g = _graph()
    for mod, (path, tree) in TREES.items():
        for node, _ in _imports(tree)[1]:
            for name in _resolve(mod, node, path.name == "__init__.py"):
                if name in MODULES:
                    assert mod not in _reach(g, name), f"{name} imports {mod} back"


def _reach(g: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for d in g[todo.pop()] - seen:
            seen.add(d)
            todo.append(d)
    return seen


def test_no_module_over_600_lines() -> None:
    long = {
        str(p.relative_to(ROOT.parent)): n
        for p in FILES
        if (n := len(p.read_text().splitlines())) > MAX_LINES
    }
    assert not long, long


def test_no_function_over_120_lines() -> None:
    """Every function and method, nested ones too: a longer one is split into helpers
    that say what each part does."""
    long = []
    for path, tree in TREES.values():
        for node in ast.walk(tree):
            if isinstance(node, Function):
                first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                n = (node.end_lineno or node.lineno) - first + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT.parent)}:{node.lineno} {node.name} ({n})")
    assert not long, "functions over 120 lines:\n" + "\n".join(long)


def test_every_subpackage_says_what_it_owns() -> None:
    for init in ROOT.glob("*/__init__.py"):
        doc = ast.get_docstring(ast.parse(init.read_text()))
        assert doc and len(doc.split()) >= 8, f"{init.relative_to(ROOT.parent)} has no docstring"


def test_errors_is_a_leaf() -> None:
    assert not _graph()["navlearn.errors"]
