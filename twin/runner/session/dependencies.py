"""A dependency that cannot be imported is the user's environment, not a defect of twin.

``dependency_problem(exc)`` turns an ImportError of a third-party module (``exc.name``) into one sentence: the
package to install (its PyPI name where it differs from the module's), the interpreter that lacks it (the one
running twin, or the one named by ``exc.interpreter``: the FMU build's child process) and the command that
installs it there. From a source checkout that is the lock's set (``docs/install.md``); installed from a wheel,
the range twin's own metadata requires. An ImportError of twin's own modules, or one that names no module, is
not the environment's: it returns None (the caller reports a defect).
"""
from __future__ import annotations

import re
import shlex
import sys
from pathlib import Path

#: the package folder (``twin/``) and the folder that holds it: a checkout has requirements/lock.txt there
_PACKAGE = Path(__file__).resolve().parents[2]
_ROOT = _PACKAGE.parent

#: import name -> PyPI name, where they differ (twin's dependencies and theirs)
PYPI_NAMES = {
    "google": "protobuf", "rerun": "rerun-sdk", "rerun_bindings": "rerun-sdk",
    "foxglove_schemas_protobuf": "foxglove-schemas-protobuf", "mcap_protobuf": "mcap-protobuf-support",
    "fmpy": "FMPy", "yaml": "PyYAML", "PIL": "pillow", "dateutil": "python-dateutil", "_cffi_backend": "cffi",
    "fontTools": "fonttools", "attr": "attrs", "mpl_toolkits": "matplotlib", "jinja2": "Jinja2",
    "markupsafe": "MarkupSafe", "pygments": "Pygments",
}


def _ours(top: str) -> bool:
    """twin's own code, or the FMUs' copies of it (``hltst_core_<model>``, ``hltst_fmu_base_<model>``)."""
    return top == "twin" or top.startswith("hltst_")


def pypi_name(module: str) -> str:
    """The distribution that provides the top-level ``module``: the installed one when there is one (a package
    that is there but does not import), else PYPI_NAMES, else the module's own name."""
    from importlib.metadata import packages_distributions

    top = module.split(".")[0]
    try:
        found = packages_distributions().get(top)
    except Exception:  # a broken distribution's metadata: fall back to the table
        found = None
    return found[0] if found else PYPI_NAMES.get(top, top)


def _checkout() -> Path | None:
    """The source checkout twin runs from (it holds the lock), or None (installed from a wheel)."""
    return _ROOT if (_ROOT / "requirements" / "lock.txt").is_file() and (_ROOT / "pyproject.toml").is_file() else None


def _required(package: str) -> str:
    """twin's requirement on ``package`` as its metadata states it (``pythonfmu==0.7.0``), else the name."""
    from importlib.metadata import PackageNotFoundError, requires

    def canon(name: str) -> str:
        return re.sub(r"[-_.]+", "-", name).lower()

    try:
        reqs = requires("hltst-twin") or []
    except PackageNotFoundError:
        reqs = []
    for text in reqs:
        spec, _, marker = text.partition(";")
        m = re.match(r"\s*([A-Za-z0-9._-]+)", spec)
        if m and canon(m[1]) == canon(package) and "extra" not in marker:
            return spec.strip().replace(" ", "")
    return package


def install_command(interpreter: str, package: str) -> str:
    """The command that installs ``package`` (with every other dependency of twin) into ``interpreter``."""
    py = shlex.quote(str(interpreter))
    root = _checkout()
    if root is not None:
        return (f"{py} -m pip install -c {shlex.quote(str(root / 'requirements' / 'lock.txt'))} "
                f"-e {shlex.quote(str(root))}")
    return f"{py} -m pip install {shlex.quote(_required(package))}"


def dependency_problem(exc: BaseException, interpreter: str | None = None, needed_by: str | None = None) -> str | None:
    """One sentence for an ImportError of a module twin does not own (None for anything else): which package,
    which interpreter lacks it (``interpreter``, ``exc.interpreter`` or this one), how to install it.
    ``exc.needed_by`` (set by the FMU build), else ``needed_by``, names what needed it (default "twin")."""
    name = getattr(exc, "name", None) if isinstance(exc, ImportError) else None
    if not name:
        return None
    top = name.split(".")[0]
    if _ours(top):
        return None
    exe = str(interpreter or getattr(exc, "interpreter", None) or sys.executable)
    who = getattr(exc, "needed_by", None) or needed_by or "twin"
    if top in sys.stdlib_module_names:
        return (f"{who} needs the standard module {top}, which this Python ({exe}) lacks ({exc}); use a complete "
                f"CPython {sys.version_info[0]}.{sys.version_info[1]} build")
    package = pypi_name(top)
    how = install_command(exe, package)
    if isinstance(exc, ModuleNotFoundError):
        return (f"{who} needs the Python package {package}, which is not installed in {exe}; install twin's "
                f"dependencies there: {how}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        have = f"{package} {version(package)}"
    except (PackageNotFoundError, ValueError):
        have = package
    return (f"{who} cannot import {name} from the installed {have} in {exe} ({exc}); install the versions twin "
            f"is tested with: {how}")
