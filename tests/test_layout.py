"""The package's shape: imports go only down the layers and never in a cycle, sit at module
level unless a listed reason says otherwise, library functions stay short, and the shipped
skeleton is the generated one.

The import graph is read from the source (ast), so it sees every import statement: module level,
inside functions, under `if`/`try`, absolute and relative. It does not import the package.
"""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "gaitdrake"

# Bottom first. A module may import from its own layer or a lower one.
LAYERS = {
    "errors": 0, "resources": 0,
    "io": 1, "body": 2, "data": 3, "physics": 4, "viz": 5,
    "audit": 6, "track": 7, "vae": 8, "cli": 9,
}
MAX_FUNCTION_LINES = 80
# Where package imports may sit inside functions, with the reason: every module of a package
# in LAZY_PACKAGES, and the modules in LAZY_MODULES.
LAZY_PACKAGES = {
    "gaitdrake.cli": "each subcommand imports its library when it runs, so that parsing a "
                     "command line (and --help) does not load torch and Drake for every command",
}
LAZY_MODULES = {
    "gaitdrake.physics": "Physics is loaded on first use: worker processes import the package "
                         "(for gaitdrake.physics.pool) and must not import torch",
    "gaitdrake.physics.pool": "a worker imports the engine inside its error handling, so that a "
                              "broken pydrake is reported to the parent like any other failure",
}
# Library functions allowed above MAX_FUNCTION_LINES: "module:qualified.name" -> reason.
LONG_FUNCTION_EXCEPTIONS: dict[str, str] = {}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _resolve(name: str) -> str | None:
    """The package module an imported dotted name loads last: the longest known prefix."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        candidate = ".".join(parts[:k])
        if candidate in MODULES:
            return candidate
    return None


def _absolute(module: str, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    package = module if _is_package(module) else module.rpartition(".")[0]
    base = package.split(".")
    if node.level > 1:
        base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(module: str) -> list[tuple[str, int]]:
    """(imported package module, line) for every import statement in `module`."""
    tree = ast.parse(MODULES[module].read_text(), filename=str(MODULES[module]))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _resolve(alias.name)
                if target:
                    found.append((target, node.lineno))
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(module, node)
            for alias in node.names:
                # `from pkg import sub` loads pkg.sub when it is a module, else pkg itself
                target = _resolve(f"{base}.{alias.name}") or _resolve(base)
                if target:
                    found.append((target, node.lineno))
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant)):
            target = _resolve(str(node.args[0].value))
            if target:
                found.append((target, node.lineno))
    return sorted(set(found))


def _layer(module: str) -> int:
    parts = module.split(".")
    if len(parts) == 1:
        return 0  # the root package: its __init__ is checked like any rank-0 module
    if parts[1] not in LAYERS:
        raise AssertionError(f"{module}: subpackage {parts[1]!r} has no layer in tests/test_layout.py")
    return LAYERS[parts[1]]


GRAPH = {m: _imports(m) for m in MODULES}


def test_every_module_has_a_layer():
    for m in MODULES:
        _layer(m)


def test_resolution_of_import_forms():
    # the resolver the graph relies on, on forms the package uses and may use
    assert _resolve("gaitdrake.io.records") == "gaitdrake.io.records"
    assert _resolve("gaitdrake.io.records.Trial") == "gaitdrake.io.records"
    assert _resolve("gaitdrake.physics.Physics") == "gaitdrake.physics"
    assert _resolve("numpy") is None
    rel = ast.parse("from ..io import records").body[0]
    assert _absolute("gaitdrake.data.synth", rel) == "gaitdrake.io"
    rel = ast.parse("from . import synth_contact").body[0]
    assert _absolute("gaitdrake.data.synth", rel) == "gaitdrake.data"
    assert _absolute("gaitdrake.data", rel) == "gaitdrake.data"


def test_imports_only_downward():
    upward = [f"{m}:{line} imports {t} (layer {_layer(m)} -> {_layer(t)})"
              for m, edges in GRAPH.items() for t, line in edges if _layer(t) > _layer(m)]
    assert not upward, "upward imports:\n" + "\n".join(upward)


def test_no_module_imports_its_own_package_init():
    bad = []
    for m, edges in GRAPH.items():
        for t, line in edges:
            # t is a package __init__ that contains m (its own or an enclosing one)
            if t != m and _is_package(t) and m.startswith(t + ".") and t != "gaitdrake":
                bad.append(f"{m}:{line} imports its own package {t}")
    assert not bad, "\n".join(bad)


def _function_imports(module: str) -> list[int]:
    """Lines of package imports inside functions of `module`."""
    tree = ast.parse(MODULES[module].read_text())
    lines = set()
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, ast.ImportFrom):
                    if node.level or _resolve(node.module or ""):
                        lines.add(node.lineno)
                elif isinstance(node, ast.Import) and any(_resolve(a.name) for a in node.names):
                    lines.add(node.lineno)
    return sorted(lines)


def test_package_imports_at_module_level():
    def allowed(m):
        return m in LAZY_MODULES or any(m.startswith(k + ".") for k in LAZY_PACKAGES)

    bad = [f"{m}:{line}" for m in MODULES if not allowed(m) for line in _function_imports(m)]
    assert not bad, ("package imports inside functions (hoist them, or list the module with a "
                     "reason in LAZY_MODULES):\n" + "\n".join(bad))
    stale = sorted(m for m in LAZY_MODULES if m not in MODULES or not _function_imports(m))
    assert not stale, f"LAZY_MODULES entries no longer needed: {stale}"


def _cycles(graph) -> list[list[str]]:
    """Strongly connected components with more than one module, or a module importing itself."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w, _ in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or any(t == v for t, _ in graph[v]):
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    lines = []
    for comp in _cycles(GRAPH):
        lines.append("cycle: " + ", ".join(comp))
        lines += [f"  {m}:{line} imports {t}" for m in comp for t, line in GRAPH[m] if t in comp]
    assert not lines, "import cycles:\n" + "\n".join(lines)


def test_cycle_detector_finds_a_planted_cycle():
    # errors -> cli.main closes a loop, since cli.main imports errors
    planted = {m: list(e) for m, e in GRAPH.items()}
    planted["gaitdrake.errors"].append(("gaitdrake.cli.main", 1))
    assert any({"gaitdrake.errors", "gaitdrake.cli.main"} <= set(c) for c in _cycles(planted))


def _long_functions() -> dict[str, int]:
    out = {}
    for m, path in MODULES.items():
        tree = ast.parse(path.read_text())

        def walk(node, prefix):
            for child in ast.iter_child_nodes(node):
                if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    name = prefix + child.name
                    lines = child.end_lineno - child.lineno + 1
                    if lines > MAX_FUNCTION_LINES:
                        out[f"{m}:{name}"] = lines
                    walk(child, name + ".")
                elif isinstance(child, ast.ClassDef):
                    walk(child, prefix + child.name + ".")
                else:
                    walk(child, prefix)

        walk(tree, "")
    return out


def test_no_long_library_functions():
    found = _long_functions()
    unlisted = {k: v for k, v in found.items() if k not in LONG_FUNCTION_EXCEPTIONS}
    assert not unlisted, (f"functions over {MAX_FUNCTION_LINES} lines (split them, or list them "
                          "with a reason in LONG_FUNCTION_EXCEPTIONS):\n"
                          + "\n".join(f"{k}: {v} lines" for k, v in sorted(unlisted.items())))
    stale = sorted(set(LONG_FUNCTION_EXCEPTIONS) - set(found))
    assert not stale, f"exceptions no longer needed: {stale}"


def test_shipped_skeleton_is_the_design_card():
    # models/build_skeleton.py writes both; tests/test_skeleton.py checks it reproduces models/
    shipped = (PACKAGE / "resources" / "skeleton.sdf").read_bytes()
    assert shipped == (ROOT / "models" / "skeleton.sdf").read_bytes()


def test_readme_is_short_and_self_contained():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    assert "make demo" in text and "make test" in text
    assert "../" not in text, "README refers to a file outside the repository"
    for doc in ("docs/results.md", "docs/performance.md", "docs/drake-notes.md"):
        assert doc in text and (ROOT / doc).is_file(), doc
