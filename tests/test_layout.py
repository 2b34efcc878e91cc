"""The import rule of the README's Layout, enforced: imports inside twin/ point one way.

    core  <-  fmu  <-  runner  <-  cli          (fmu/slaves use only the core, through its FMU-local copy)
    log   <-  fmu                               (the atomic writer: every file twin writes goes through log.atomic)
    cosim, log: import nothing of core, fmu, runner or cli (they know FMI and MCAP, not the table)

A module may import its own package and any package to its left; nothing imports cli (the package twin/cli/:
the parser and one module per command group, each at most 400 lines). Every package may import twin/errors.py
(the exception classes), which imports nothing. Inside runner/, the subpackages point one way too (``RUNNER_ALLOWED``).

And the house rules of issue 31: a folder of twin/ holds at most 12 modules; no module imports or reads another
module's ``_private`` name; the modules of twin/ import each other without a circle.
"""
import ast
from pathlib import Path

from conftest import ROOT

PKG = ROOT / "twin"
#: what each top-level package of twin/ may import from twin/ (itself always)
ALLOWED = {
    "core": set(),
    "cosim": set(),
    "log": set(),
    "fmu": {"core", "log"},   # log: its atomic writer and write-failure sentence (log imports nothing back)
    "runner": {"core", "cosim", "log", "fmu"},
    "cli": {"core", "cosim", "log", "fmu", "runner"},
    "__main__": {"cli"},
    "__init__": set(),
    "errors": set(),   # the exception classes (twin/errors.py): imports nothing, so every package may import it
}
#: what every package may import besides ALLOWED: the package's own ``__init__``, the version, the exceptions
EVERYONE_MAY_IMPORT = ("__init__", "__version__", "errors")


def _package_of(path: Path) -> str:
    rel = path.relative_to(PKG)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imported_twin_packages(path: Path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    rel = path.relative_to(PKG.parent).with_suffix("")
    here = list(rel.parts[:-1]) if rel.name != "__init__" else list(rel.parts[:-1])
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == "twin" and len(parts) > 1:
                    yield node.lineno, parts[1]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - node.level + 1] if node.level > 1 else here
                parts = base + (node.module.split(".") if node.module else [])
                if len(parts) == 1:  # `from . import x` at the top of twin/
                    for alias in node.names:
                        yield node.lineno, alias.name
                    continue
            else:
                parts = (node.module or "").split(".")
            if parts and parts[0] == "twin" and len(parts) > 1:
                yield node.lineno, parts[1]


def test_imports_inside_twin_point_one_way():
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        if "slaves" in path.parts:
            continue
        pkg = _package_of(path)
        allowed = ALLOWED.get(pkg)
        assert allowed is not None, f"{path.relative_to(ROOT)}: a new top-level package; add it to ALLOWED"
        for line, target in _imported_twin_packages(path):
            if target != pkg and target not in allowed and target not in EVERYONE_MAY_IMPORT:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {pkg} imports twin.{target}")
    assert not bad, "\n".join(bad)


def test_fmu_slaves_import_only_the_core_copy_and_their_base():
    bad = []
    for path in sorted((PKG / "fmu" / "slaves").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            for name in names:
                if name.split(".")[0] in ("twin",):
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: imports {name} (an FMU carries hltst_core)")
    assert not bad, "\n".join(bad)


def test_the_exceptions_module_imports_nothing():
    """twin/errors.py is imported by cosim and log, which know nothing of the table: it imports nothing itself."""
    tree = ast.parse((PKG / "errors.py").read_text(encoding="utf-8"))
    assert not [n.lineno for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))]


#: the most lines one module of the CLI (twin/cli/) may hold: the parser and the dispatch, the work in the library
MAX_CLI_MODULE_LINES = 400


def test_every_cli_module_is_at_most_400_lines():
    long = [f"{p.relative_to(ROOT)}: {n} lines" for p in sorted((PKG / "cli").glob("*.py"))
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_CLI_MODULE_LINES]
    assert not long, f"CLI modules over {MAX_CLI_MODULE_LINES} lines (move the work into the library):\n" + \
        "\n".join(long)


#: inside twin/runner/: what each subpackage may import of the others (runner/__init__.py says why)
RUNNER_ALLOWED = {
    "inputs": set(),
    "session": {"inputs"},
    "outputs": {"inputs"},
    "experiments": {"inputs", "session", "outputs"},
    "logtools": {"experiments", "outputs", "session", "inputs"},
    "field": {"logtools", "experiments", "outputs", "session", "inputs"},
    "live": {"field", "logtools", "experiments", "outputs", "session", "inputs"},
    "opcua": {"field", "logtools", "experiments", "outputs", "session", "inputs"},
    "sweep": {"experiments", "outputs", "session", "inputs"},
}


def test_runner_subpackages_import_one_way():
    runner = PKG / "runner"
    found = {p.name for p in runner.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert found == set(RUNNER_ALLOWED), f"runner/ subpackages changed: {sorted(found)}; update RUNNER_ALLOWED"
    assert not [p.name for p in runner.glob("*.py") if p.name != "__init__.py"], "a module outside the subpackages"
    bad = []
    for path in sorted(runner.rglob("*.py")):
        sub = path.relative_to(runner).parts[0]
        if sub == "__init__.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level == 2 and node.module:
                target = node.module.split(".")[0]
            elif isinstance(node, ast.ImportFrom) and not node.level and (node.module or "").startswith("twin.runner."):
                target = node.module.split(".")[2]
            else:
                continue
            if target != sub and target not in RUNNER_ALLOWED[sub]:
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: runner.{sub} imports runner.{target}")
    assert not bad, "\n".join(bad)


#: the most modules (``__init__.py`` not counted) one folder of twin/ may hold
MAX_MODULES_PER_FOLDER = 12


def test_every_folder_holds_at_most_12_modules():
    crowded = []
    for folder in sorted({p.parent for p in PKG.rglob("*.py")}):
        n = sum(1 for p in folder.glob("*.py") if p.name != "__init__.py")
        if n > MAX_MODULES_PER_FOLDER:
            crowded.append(f"{folder.relative_to(ROOT)}: {n} modules")
    assert not crowded, f"more than {MAX_MODULES_PER_FOLDER} modules in a folder (split it by concern):\n" + \
        "\n".join(crowded)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


#: every module of twin/ (its dotted name -> its file); a package is the module of its __init__.py
MODULES = {_module_name(p): p for p in PKG.rglob("*.py")}


def _from_target(module: str, path: Path, node: ast.ImportFrom) -> str:
    """The dotted name an ``ImportFrom`` in ``module`` (file ``path``) imports from."""
    if not node.level:
        return node.module or ""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    base = package[:len(package) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def _twin_module(name: str) -> str | None:
    """The module of twin/ that the dotted ``name`` is (or lies in: a name inside a module), else None."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_uses(module: str, path: Path, tree: ast.AST) -> list[str]:
    """Where ``module`` uses another twin module's ``_private`` name: ``from M import _x`` or ``m._x`` with ``m``
    bound to a module of twin/ (``import twin.a.b as m``, ``from . import m``, or spelled ``twin.a.b._x``)."""
    found, bound = [], {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            target = _from_target(module, path, node)
            if not target.startswith("twin"):
                continue
            for alias in node.names:
                if f"{target}.{alias.name}" in MODULES:
                    bound[alias.asname or alias.name] = f"{target}.{alias.name}"
                elif _is_private(alias.name) and _twin_module(target) != module:
                    found.append(f"{node.lineno}: from {target} import {alias.name}")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("twin."):
                    bound[alias.asname or "twin"] = alias.name if alias.asname else "twin"
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _is_private(node.attr):
            chain, root = [node.attr], node.value
            while isinstance(root, ast.Attribute):
                chain.append(root.attr)
                root = root.value
            if isinstance(root, ast.Name) and root.id in bound:
                owner = _twin_module(".".join([bound[root.id], *reversed(chain[1:])]))
                if owner != module:
                    found.append(f"{node.lineno}: {root.id}.{'.'.join(reversed(chain))}")
    return found


def test_no_module_uses_another_modules_private_names():
    """A name another module needs is public and documented: nothing of twin/ imports or reads ``_x`` of another
    module (its own names, and dunders such as ``__version__``, excepted)."""
    bad = [f"{path.relative_to(ROOT)}:{where}" for module, path in sorted(MODULES.items())
           for where in private_uses(module, path, ast.parse(path.read_text(encoding="utf-8")))]
    assert not bad, "private names used across modules:\n" + "\n".join(bad)


def import_graph() -> dict[str, dict[str, int]]:
    """module -> {module it imports: line}, over every import statement of twin/ (top-level, in a function, under
    ``if TYPE_CHECKING``: all count). ``from P import x`` counts as importing ``P.x`` when that is a module, else
    ``P``; an import of ``a.b.c`` counts as importing ``a.b.c`` only (the packages ``a``, ``a.b`` that Python runs
    first are not counted: their ``__init__`` files are docstrings, or their own imports are counted there)."""
    graph = {}
    for module, path in MODULES.items():
        edges = graph.setdefault(module, {})
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets = [_twin_module(a.name) for a in node.names if a.name.startswith("twin.")]
            elif isinstance(node, ast.ImportFrom):
                base = _from_target(module, path, node)
                if not base.startswith("twin"):
                    continue
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else _twin_module(base)
                           for a in node.names]
            else:
                continue
            for target in targets:
                if target is not None and target != module:
                    edges.setdefault(target, node.lineno)
    return graph


def import_cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The circles of ``graph`` (its strongly connected components of more than one module, Tarjan's algorithm,
    iterative), each as one closed path ``a -> b -> ... -> a``."""
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                component = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    component.append(w)
                    if w == v:
                        break
                if len(component) > 1:
                    cycles.append(_closed_path(graph, set(component)))
    return cycles


def _closed_path(graph, component: set[str]) -> list[str]:
    """One circle through the smallest module of ``component`` (breadth first, inside the component)."""
    start = min(component)
    came = {start: None}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w in sorted(graph[v]):
            if w == start:
                path = [v]
                while came[path[-1]] is not None:
                    path.append(came[path[-1]])
                return [*reversed(path), start]
            if w in component and w not in came:
                came[w] = v
                queue.append(w)
    return sorted(component)


def test_twin_modules_import_each_other_without_a_circle():
    graph = import_graph()
    cycles = import_cycles(graph)
    shown = [" -> ".join(f"{a} (line {graph[a][b]})" for a, b in zip(c, c[1:])) + f" -> {c[-1]}" for c in cycles]
    assert not cycles, "import circles (move what both sides need into a module both import):\n" + "\n".join(shown)


def test_the_layout_checks_find_what_they_look_for():
    """Each check above on a made-up violation: a private import, a private attribute of an imported module, and
    a circle of three modules."""
    path = PKG / "runner" / "field" / "shadow.py"
    tree = ast.parse("from ..inputs.scenario import _parse_override, LIMITS\n"
                     "from ..inputs import table_file as tf\n"
                     "import twin.log.atomic\n"
                     "def f():\n    return tf._check(twin.log.atomic._named, self._own)\n")
    found = private_uses("twin.runner.field.shadow", path, tree)
    assert [f.split(": ", 1)[1] for f in found] == ["from twin.runner.inputs.scenario import _parse_override",
                                                     "tf._check", "twin.log.atomic._named"], found
    assert private_uses("twin.log.atomic", PKG / "log" / "atomic.py",
                        ast.parse("import twin.log.atomic\ntwin.log.atomic._named\n")) == []
    graph = {"a": {"b": 1}, "b": {"c": 2}, "c": {"a": 3, "d": 4}, "d": {}, "e": {"d": 5}}
    assert import_cycles(graph) == [["a", "b", "c", "a"]]
    assert import_cycles({"a": {"b": 1}, "b": {}}) == []
