"""The package's modules form an acyclic import graph: no module imports one that imports it back, at
module level or inside a function (imports under `if TYPE_CHECKING:` are not run and do not count)."""

import ast
from pathlib import Path

import egopose_pl

PACKAGE = Path(egopose_pl.__file__).parent


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, modules: set[str]) -> set[str]:
    """Package modules that `path` imports (a `from x import name` of a submodule counts as that submodule)."""
    tree = ast.parse(path.read_text())
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    skipped = {id(n) for node in ast.walk(tree)
               if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
               for n in ast.walk(node)}
    found = set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1]
                                + ([base] if base else []))
            found |= {base} | {f"{base}.{a.name}" for a in node.names}
    return {m for m in found if m in modules and m != name}


def test_no_import_cycles():
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {m: _imports(p, set(files)) for m, p in files.items()}
    # a package's __init__ is imported by its submodules implicitly: drop edges submodule -> own parent package
    graph = {m: {d for d in deps if not m.startswith(d + ".")} for m, deps in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert len(graph) > 30  # the walk saw the whole package


def test_top_level_modules_are_entry_points_and_small_shared_ones():
    """Each concern lives in its package (cli/, training/, evaluation/, inference/, data/, ...); the top level
    holds the entry points, the callbacks' class-path face and small shared modules only (docs/design.md)."""
    allowed = {"__init__", "__main__", "callbacks", "actions", "camera", "configs", "constants", "errors", "images",
               "processes", "safe_pickle", "skeleton"}
    assert {p.stem for p in PACKAGE.glob("*.py")} == allowed
