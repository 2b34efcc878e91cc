"""What every FMU build of twin shares (``build`` for FMI 2.0, ``fmi3`` for FMI 3.0, ``ssp`` for the system
package): where the sources are (``PACKAGE``, ``FMU_SRC``, ``CORE`` and the ``CORE_MODULES`` an FMU carries), the
three FMUs (``FMUS``), the fresh build process (``run_build_process``, which the process answers through
``report_build``) and ``naming``, which makes an OSError name the file being written. Imports no other build
module, so each of them can import it.
"""
from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

#: The installed package (``twin/``) and the folder that holds it: the source checkout, or site-packages. What
#: twin reads at run time is package data under PACKAGE; ROOT only goes on the build process's import path
#: (outputs default under the current folder, never beside the package).
PACKAGE = Path(__file__).resolve().parents[1]
ROOT = PACKAGE.parent
#: The FMU slave modules and their adapter, shipped as package data (``twin/fmu/slaves/``).
FMU_SRC = Path(__file__).resolve().parent / "slaves"
CORE = PACKAGE / "core"

#: The model-core modules an FMU needs (numpy only; analysis/identify/design need scipy and stay out).
CORE_MODULES = ("__init__.py", "geometry.py", "kinematics.py", "errors.py", "plant.py", "hydraulics.py")


@dataclass(frozen=True)
class FmuSpec:
    model: str
    script: str


FMUS = (
    FmuSpec("SwingTable", "swing_table_slave.py"),
    FmuSpec("Compensator", "compensator_slave.py"),
    FmuSpec("HydraulicCylinder", "hydraulic_cylinder_slave.py"),
)

#: the name of twin's folder in the user's cache (``user_cache_folder``)
CACHE_APP = "hltst-twin"


def user_cache_folder() -> Path | None:
    """The user's cache folder of twin: ``$XDG_CACHE_HOME/hltst-twin`` when XDG_CACHE_HOME is an absolute path
    (a relative one is ignored, as the XDG base directory specification says), else ``~/.cache/hltst-twin``
    (HOME, else the user's home folder from the password database); None when there is no home folder. What
    twin keeps there it can make again: the FMUs runs build on demand (``twin.runner.session.fmu_cache``) and
    the compiled FMU loaders (``native``)."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    if os.path.isabs(xdg):
        return Path(xdg) / CACHE_APP
    home = os.environ.get("HOME", "")
    if not os.path.isabs(home):
        try:
            import pwd

            home = pwd.getpwuid(os.getuid()).pw_dir
        except (ImportError, KeyError):
            return None
    return Path(home) / ".cache" / CACHE_APP


_OSERROR = "HLTST_BUILD_OSERROR "
#: the build process could not import a module: [class name, module name, message, the process's interpreter]
_IMPORT_ERROR = "HLTST_BUILD_IMPORTERROR "


@contextlib.contextmanager
def naming(path: Path):
    """A context in which an OSError without a file name (zipfile's writes) gets ``path``, the file being
    written, so that the message names it."""
    try:
        yield
    except OSError as exc:
        if exc.filename is None:
            exc.filename = str(path)
        raise


def run_build_process(module: str, function: str, out_dir: Path, notes: list[str] | None, what: str) -> None:
    """Run ``module.function(out_dir)`` (which reports through ``report_build``) in a fresh Python process: its
    OSError is raised here as such; a module it could not import as that ImportError (ModuleNotFoundError), with
    ``interpreter`` (the child's Python) and ``needed_by`` ("building <what>") set, so the caller can say which
    package that Python lacks; another failure as RuntimeError naming ``what``; its notes go to ``notes``."""
    code = ("import json, sys\n"
            "try:\n"
            f"    from {module} import {function}\n"
            "except ImportError as exc:\n"
            f"    print({_IMPORT_ERROR!r} + json.dumps([type(exc).__name__, exc.name, str(exc), sys.executable]))\n"
            "    sys.exit(3)\n"
            f"{function}(sys.argv[1])\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", code, str(out_dir)], capture_output=True, text=True, env=env,
                          encoding="utf-8", errors="replace")
    lines = proc.stdout.splitlines()
    for line in lines:
        if line.startswith(_OSERROR):
            err, strerror, filename = json.loads(line[len(_OSERROR):])
            raise OSError(err, strerror, filename)
        if line.startswith(_IMPORT_ERROR):
            kind, name, message, interpreter = json.loads(line[len(_IMPORT_ERROR):])
            exc = (ModuleNotFoundError if kind == "ModuleNotFoundError" else ImportError)(message, name=name)
            exc.interpreter, exc.needed_by = interpreter, f"building {what}"
            raise exc
    if proc.returncode != 0:
        raise RuntimeError(f"building {what} failed:\n{proc.stderr[-4000:]}")
    if notes is not None:
        notes.extend(line[6:] for line in lines if line.startswith("NOTE: "))


def report_build(build, out_dir) -> None:
    """In the build process: run ``build(out_dir)`` (returns notes), print its notes, an OSError or an
    ImportError (a module this Python lacks: pythonfmu, numpy, …) as one line."""
    try:
        for note in build(Path(out_dir)):
            print("NOTE: " + note)
    except OSError as exc:
        print(_OSERROR + json.dumps([exc.errno, exc.strerror, None if exc.filename is None else str(exc.filename)]))
        sys.exit(3)
    except ImportError as exc:
        print(_IMPORT_ERROR + json.dumps([type(exc).__name__, exc.name, str(exc), sys.executable]))
        sys.exit(3)
