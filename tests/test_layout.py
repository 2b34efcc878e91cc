"""The import rule of the README's Layout, enforced: imports inside twin/ point one way.

    core  <-  fmu  <-  runner  <-  cli          (fmu/slaves use only the core, through its FMU-local copy)
    log   <-  fmu                               (the atomic writer: every file twin writes goes through log.atomic)
    cosim, log: import nothing of core, fmu, runner or cli (they know FMI and MCAP, not the table)

A module may import its own package and any package to its left; nothing imports cli (cli imports cli_opcua, the
OPC UA commands, and hands them itself).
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
    "cli": {"core", "cosim", "log", "fmu", "runner", "cli_opcua"},
    "cli_opcua": {"core", "cosim", "log", "fmu", "runner"},   # the OPC UA commands, which cli adds
    "__main__": {"cli"},
    "__init__": set(),
}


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
            if target != pkg and target not in allowed and target not in ("__init__", "__version__"):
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
