"""A dependency missing from the interpreter is the user's environment, not a defect of twin (issue 30): one
sentence naming the package, the interpreter that lacks it and the command that installs it; exit 1.

Real interpreters without the package: venvs that see the suite's interpreter's site folders less the hidden
distributions (``tests/venvs.py``), running the checkout's twin (PYTHONPATH). About 10 s (two venvs, four
commands, no FMU build completes).
"""
import subprocess

import pytest

from conftest import ROOT
from venvs import clean_env, make_venv

INSTALL = f"-m pip install -c {ROOT}/requirements/lock.txt -e {ROOT}"


@pytest.fixture(scope="module")
def without_pythonfmu(tmp_path_factory):
    return make_venv(tmp_path_factory.mktemp("no_pythonfmu") / "venv", hide=["pythonfmu", "pythonfmu3"])


def _twin(py, *args, cwd, cache):
    return subprocess.run([str(py), "-m", "twin.cli", *map(str, args)], capture_output=True, text=True, cwd=cwd,
                          env=clean_env(PYTHONPATH=str(ROOT), XDG_CACHE_HOME=str(cache)), timeout=300)


def _one_sentence(proc, expected):
    assert proc.returncode == 1, (proc.returncode, proc.stderr[-3000:])
    assert proc.stderr == f"twin: error: {expected}\n", proc.stderr[-3000:]
    assert "defect" not in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("fmi,package", [(2, "pythonfmu"), (3, "pythonfmu3")])
def test_fmu_build_without_pythonfmu_names_the_package_the_interpreter_and_the_install(without_pythonfmu, tmp_path,
                                                                                      fmi, package):
    """The build's child process lacks the package: its interpreter is named, nothing is left in the output."""
    py = without_pythonfmu
    out = tmp_path / "fmu"
    proc = _twin(py, "fmu", "build", "--fmi", fmi, "--out", out, cwd=tmp_path, cache=tmp_path / "cache")
    what = "the FMUs" if fmi == 2 else "the FMI 3.0 FMUs"
    _one_sentence(proc, f"building {what} needs the Python package {package}, which is not installed in {py}; "
                        f"install twin's dependencies there: {py} {INSTALL}")
    assert sorted(p.name for p in out.iterdir()) == [".build.lock"]


def test_a_campaign_without_pythonfmu_is_the_same_sentence(without_pythonfmu, tmp_path):
    """The newcomer's case of the issue: `twin campaign --no-log` builds the FMUs on demand."""
    py = without_pythonfmu
    work = tmp_path / "work"
    work.mkdir()
    proc = _twin(py, "campaign", "--no-log", cwd=work, cache=tmp_path / "cache")
    _one_sentence(proc, f"building the FMUs needs the Python package pythonfmu, which is not installed in {py}; "
                        f"install twin's dependencies there: {py} {INSTALL}")
    assert list(work.iterdir()) == []   # no run folder, no build: the cache is elsewhere


def test_without_numpy_even_the_argument_parser_says_so(tmp_path):
    """numpy is imported in-process before any command runs (the parser's defaults come from the table)."""
    py = make_venv(tmp_path / "venv", hide=["numpy"])
    for args in (["design"], ["--help"]):
        proc = _twin(py, *args, cwd=tmp_path, cache=tmp_path / "cache")
        _one_sentence(proc, f"twin needs the Python package numpy, which is not installed in {py}; install twin's "
                            f"dependencies there: {py} {INSTALL}")


def test_what_is_not_the_environment_stays_a_defect_and_a_broken_package_says_so():
    """Real ImportErrors: one of twin's own modules (a defect: no sentence), an import name the installed
    numpy does not have (its version named), a standard module."""
    import sys
    from importlib.metadata import version

    from twin.runner.session.dependencies import dependency_problem, pypi_name

    def error_of(code):
        try:
            exec(code, {})
        except ImportError as exc:
            return exc
        raise AssertionError(f"{code!r} imported")

    assert dependency_problem(error_of("import twin.no_such_module")) is None
    assert dependency_problem(ImportError("initialization failed")) is None    # names no module
    msg = dependency_problem(error_of("from numpy import no_such_name"))
    assert msg.startswith(f"twin cannot import numpy from the installed numpy {version('numpy')} in {sys.executable} "
                          f"(cannot import name 'no_such_name' from 'numpy'")
    assert msg.endswith(f"install the versions twin is tested with: {sys.executable} {INSTALL}")
    assert "standard module no_such_stdlib" not in dependency_problem(error_of("import no_such_stdlib"))
    std = ModuleNotFoundError("No module named '_lzma'", name="_lzma")   # as a Python built without liblzma says
    assert dependency_problem(std).startswith(f"twin needs the standard module _lzma, which this Python "
                                              f"({sys.executable}) lacks")
    # PyPI names where the import name differs, for installed and missing packages alike
    assert pypi_name("google.protobuf") == "protobuf" and pypi_name("rerun") == "rerun-sdk"
    assert pypi_name("mcap_protobuf.decoder") == "mcap-protobuf-support" and pypi_name("yaml") == "PyYAML"
