"""Building the FMUs with pythonfmu and the HLTST system package (SSP).

Each FMU carries, in its resources, its slave module, the adapter ``hltst_fmu_base_<model>`` and a numpy-only
copy of the model core as the package ``hltst_core_<model>`` (module names unique per FMU: see
``stage_fmu_sources``), so it runs where this project is not installed. Its linux64 binary is our native loader
(``native.py``), which starts a Python runtime with numpy in any FMI host.

Builds are atomic and serialised: everything is built into a temporary folder beside the target and renamed
into place, under an exclusive lock (``flock`` on ``<out>/.build.lock``), so concurrent builds into one folder
neither fail nor leave a half-written FMU.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import sys
import tempfile
from pathlib import Path

from ..log.atomic import move_durably
from .common import CORE, CORE_MODULES, FMU_SRC, FMUS, FmuSpec, naming, report_build, run_build_process
from .native import compile_loader, compile_win64_loader, install_loader
from .reproducible import repack_fmu

_BUILD_MODULES = ("hltst_core", "hltst_fmu_base")


def _rename(text: str, suffix: str) -> str:
    return text.replace("hltst_core", f"hltst_core_{suffix}").replace("hltst_fmu_base", f"hltst_fmu_base_{suffix}")


def stage_fmu_sources(tmp: Path, spec: FmuSpec) -> tuple[Path, list[Path]]:
    """Copy one FMU's Python sources into ``tmp/<model>/`` with module names unique to that FMU.

    All pythonfmu FMUs of a host share one interpreter; if two FMUs shared a helper module name, the first FMU's
    copy would serve the second, and a host that unloads the first FMU (deleting its folder, as fmpy's
    ``simulate_fmu`` does) would break the second's imports. So each FMU carries ``hltst_fmu_base_<model>`` and
    ``hltst_core_<model>``. Returns (staged slave script, project files).
    """
    suffix = spec.model.lower()
    d = tmp / spec.model
    d.mkdir()
    script = d / spec.script
    script.write_text(_rename((FMU_SRC / spec.script).read_text(encoding="utf-8"), suffix), encoding="utf-8")
    base = d / f"hltst_fmu_base_{suffix}.py"
    base.write_text(_rename((FMU_SRC / "hltst_fmu_base.py").read_text(encoding="utf-8"), suffix), encoding="utf-8")
    pkg = d / f"hltst_core_{suffix}"
    pkg.mkdir()
    for name in CORE_MODULES:
        shutil.copy2(CORE / name, pkg / name)
    return script, [base, pkg]


def _forget_build_modules(specs) -> None:
    """The builder imports the slaves into this process; drop them so a later FMU load imports its own."""
    names = {Path(s.script).stem for s in specs}
    for mod in list(sys.modules):
        top = mod.split(".")[0]
        if top in names or top.startswith(_BUILD_MODULES):
            del sys.modules[mod]


LOCK_NAME = ".build.lock"


@contextlib.contextmanager
def build_lock(out_dir: Path):
    """Hold the exclusive build lock of ``out_dir`` (created if needed); blocks while another build holds it."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(out_dir / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def build_fmus(out_dir: Path, notes: list[str] | None = None) -> dict[str, Path]:
    """Build SwingTable.fmu, Compensator.fmu and HydraulicCylinder.fmu into ``out_dir``; returns name → path.

    The build runs in a fresh Python process: pythonfmu's builder imports the slaves, and a process that has
    already run FMUs has the FMUs' own copy of pythonfmu (without binaries) and their slave modules imported.
    The repacked archives are byte-identical for identical sources. Not atomic by itself: see ``build_all``.
    An OSError of the build (full disk, read-only folder) is raised as such.
    """
    out_dir = Path(out_dir).resolve()
    run_build_process("twin.fmu.build", "build_here", out_dir, notes, "the FMUs")
    return {spec.model: out_dir / f"{spec.model}.fmu" for spec in FMUS}


def build_here(out_dir) -> None:
    """The build process's entry (``run_build_process``): build the FMI 2.0 FMUs into ``out_dir``."""
    report_build(_build_fmus_here, out_dir)


def _build_fmus_here(out_dir: Path) -> list[str]:
    from pythonfmu.builder import FmuBuilder

    out_dir.mkdir(parents=True, exist_ok=True)
    loader, note = compile_loader()
    win64, win64_note = compile_win64_loader()
    with tempfile.TemporaryDirectory(prefix="hltst_fmu_") as tmpd:
        tmp = Path(tmpd)
        old_path = list(sys.path)
        try:
            for spec in FMUS:
                script, project = stage_fmu_sources(tmp, spec)
                sys.path.insert(0, str(script.parent))
                target = out_dir / f"{spec.model}.fmu"
                with naming(target):
                    path = FmuBuilder.build_FMU(script, dest=target, project_files=project,
                                                canGetAndSetFMUstate=True, canSerializeFMUstate=True)
                    repack_fmu(Path(path), None if loader is None and win64 is None else
                               (lambda entries, model=spec.model: install_loader(entries, model, loader, win64)))
        finally:
            sys.path[:] = old_path
            _forget_build_modules(FMUS)
    return [note, win64_note]


def build_into(out_dir: Path, notes: list[str] | None = None, table=None, fmi: int = 2,
               system: bool = False) -> dict[str, Path]:
    """Build the three FMUs and ``HLTST.ssp`` in a temporary folder inside ``out_dir`` and rename each into
    place (same folder: each rename is atomic). The caller holds ``build_lock(out_dir)``. An error before the
    renames (a full disk, a failed build) leaves ``out_dir`` unchanged; the temporary folder is always removed.
    ``table``: a ``TableSpec`` whose parameter bindings go into the SSP (None: the default table); ``fmi``: 2
    (pythonfmu) or 3 (pythonfmu3, ``fmi3.py``). ``system``: also ``HLTST.fmu``, the system as one FMU
    (``system_fmu.py``, from the same bindings); when it cannot be built, the FMUs and the SSP are still put in
    place and then ``SystemFmuError`` is raised (``exc.paths``: what was written)."""
    from .ssp import parameter_bindings, write_ssp
    from ..log.atomic import write_failure
    from .system_fmu import SystemFmuError, build_system_fmu

    if fmi not in (2, 3):
        raise ValueError(f"FMI version must be 2 or 3, got {fmi!r}")
    out_dir = Path(out_dir).resolve()
    tmp = Path(tempfile.mkdtemp(prefix=".build-", dir=out_dir))
    try:
        if fmi == 3:
            from .fmi3 import build_fmus3

            paths = build_fmus3(tmp, notes)
        else:
            paths = build_fmus(tmp, notes)
        with naming(tmp / "HLTST.ssp"):
            bindings = None if table is None else parameter_bindings(table=table)
            paths["HLTST"] = write_ssp(tmp / "HLTST.ssp", paths, bindings)
        failed = None
        if system:
            with naming(tmp / "HLTST.fmu"):
                try:
                    note = build_system_fmu(tmp / "HLTST.fmu", paths, fmi, bindings)
                    paths["HLTST.fmu"] = tmp / "HLTST.fmu"
                    if notes is not None:
                        notes.append(note)
                except SystemFmuError as exc:
                    failed = exc
                except OSError as exc:   # a full disk or read-only folder while writing HLTST.fmu alone
                    where = exc.filename   # the system's temporary folder (the container's work), or ours
                    if where is None or str(where).startswith(str(tmp) + os.sep):
                        where = out_dir / "HLTST.fmu"
                    exc.filename = str(where)
                    failed = SystemFmuError(write_failure(exc))
        final = {name: out_dir / path.name for name, path in paths.items()}
        move_durably([(path, final[name]) for name, path in paths.items()])
        if failed is not None:
            failed.paths = final
            raise failed
        return final
    except OSError as exc:  # name the file the user asked for, not its temporary twin
        if exc.filename is not None and str(exc.filename).startswith(str(tmp) + os.sep):
            exc.filename = str(out_dir / Path(exc.filename).relative_to(tmp))
        raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def build_all(out_dir: Path, notes: list[str] | None = None, table=None, fmi: int = 2,
              system: bool = False) -> dict[str, Path]:
    """Build the three FMUs and ``HLTST.ssp`` (with the parameter bindings of ``table``, a ``TableSpec``; None:
    the default table) into ``out_dir``, atomically and under the folder's build lock; ``notes`` (if given)
    receives what the build says about its binaries. ``fmi``: 2 or 3 (the FMI version of the FMUs). ``system``:
    also HLTST.fmu (see ``build_into``)."""
    with build_lock(out_dir):
        return build_into(out_dir, notes, table, fmi, system)
