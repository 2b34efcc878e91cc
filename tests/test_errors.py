"""One root exception (twin/errors.py): every error class of twin/ is a ``TwinError``; the ones the CLI turns into
exit 2 are ``InputError``s, the failures ``RunError``s; ``twin.cli.main`` maps them to exit codes in one place."""
import ast
import contextlib
import importlib
import io

import pytest

from conftest import ROOT
from twin.errors import InputError, RunError, TwinError

PKG = ROOT / "twin"


def _error_classes():
    """(module, class name) of every class of twin/ named ``*Error`` (or one of the named exceptions below), the
    core excepted: it imports nothing of twin (an FMU carries a copy of it), and reports with ValueError."""
    named = {"DamagedLog", "ForeignEncoding", "FaultDetected", "LiveUnavailable", "BadInput", "Rewritten"}
    found = []
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        if rel.parts[1] == "core" or "slaves" in rel.parts:
            continue
        module = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, ast.ClassDef) and (node.name.endswith("Error") or node.name in named):
                found.append((module, node.name))
    return found


ERRORS = _error_classes()


def test_the_scan_finds_the_library_errors():
    names = {name for _, name in ERRORS}
    assert {"ScenarioError", "DataError", "SigningError", "CacheError", "FMIError", "BadInput"} <= names
    assert "TwinError" in names and len(names) >= 15


@pytest.mark.parametrize("module, name", ERRORS, ids=[n for _, n in ERRORS])
def test_every_error_class_of_twin_is_a_twin_error(module, name):
    cls = getattr(importlib.import_module(module), name)
    assert issubclass(cls, TwinError), f"{module}.{name} does not subclass twin.errors.TwinError"
    if cls is not TwinError:
        assert issubclass(cls, (InputError, RunError)), f"{module}.{name}: an InputError (exit 2) or a RunError (1)"


def _refusals_in_cli():
    """The names caught by an ``except`` of twin/cli/ whose handler raises ``BadInput`` (a translation to exit 2)."""
    caught = set()
    for path in sorted((PKG / "cli").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not isinstance(node, ast.ExceptHandler) or node.type is None:
                continue
            raises = [n for b in node.body for n in ast.walk(b) if isinstance(n, ast.Raise) and n.exc is not None]
            if any(isinstance(r.exc, ast.Call) and getattr(r.exc.func, "id", "") == "BadInput" for r in raises):
                types = node.type.elts if isinstance(node.type, ast.Tuple) else [node.type]
                caught |= {t.id for t in types if isinstance(t, ast.Name)}
    return caught


def test_what_the_cli_turns_into_exit_2_is_an_input_error():
    """A library class the CLI still catches to raise BadInput (to add an option's name or a path) is an
    InputError itself, so that reaching main() unchanged gives the same exit code; builtins are the rest."""
    classes = {name: getattr(importlib.import_module(module), name) for module, name in ERRORS}
    caught = _refusals_in_cli()
    assert caught, "the scan found no translation at all"
    ours = caught & set(classes)
    for name in ours:
        assert issubclass(classes[name], InputError), f"the CLI turns {name} into exit 2; make it an InputError"
    assert caught - ours <= {"ValueError", "RuntimeError", "OSError", "KeyError", "TypeError"}, caught - ours


@pytest.mark.parametrize("name, kind, compatible", [
    ("twin.runner.inputs.scenario.ScenarioError", InputError, ValueError),
    ("twin.runner.inputs.data.DataError", InputError, ValueError),
    ("twin.runner.field.identified.IdentifiedError", InputError, ValueError),
    ("twin.log.signing.SigningError", InputError, ValueError),
    ("twin.log.fastreader.DamagedLog", InputError, ValueError),
    ("twin.log.recover.RecoverError", InputError, Exception),
    ("twin.cosim.ssp.SspError", InputError, ValueError),
    ("twin.runner.session.cache.CacheError", RunError, Exception),
    ("twin.fmu.system_fmu.SystemFmuError", RunError, RuntimeError),
    ("twin.cosim.master.FMIError", RunError, RuntimeError),
])
def test_library_errors_keep_their_old_base(name, kind, compatible):
    module, _, cls = name.rpartition(".")
    c = getattr(importlib.import_module(module), cls)
    assert issubclass(c, kind) and issubclass(c, compatible)


def _main_raising(monkeypatch, exc):
    from twin.cli import experiments, main

    def command(args):
        raise exc

    monkeypatch.setattr(experiments, "cmd_design", command)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["design", "--runs", "5"])
    return code, err.getvalue()


def test_main_maps_input_errors_to_2_and_run_errors_to_1_in_one_line(monkeypatch):
    from twin.runner.inputs.scenario import ScenarioError
    from twin.runner.session.cache import CacheError

    monkeypatch.delenv("TWIN_DEBUG", raising=False)
    assert _main_raising(monkeypatch, InputError("x.toml:3: key: bad")) == (2, "twin: error: x.toml:3: key: bad\n")
    assert _main_raising(monkeypatch, RunError("the server did not start")) == \
        (1, "twin: error: the server did not start\n")
    assert _main_raising(monkeypatch, ScenarioError("s.toml", "run.t_end_s", 3, "must be > 0")) == \
        (2, "twin: error: s.toml:3: run.t_end_s: must be > 0\n")
    assert _main_raising(monkeypatch, CacheError("cache full")) == (1, "twin: error: cache full\n")
    code, err = _main_raising(monkeypatch, ValueError("not ours"))   # a plain ValueError escaping: a defect
    assert code == 1 and err.startswith("twin: internal error: ValueError: not ours")
