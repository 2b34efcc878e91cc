"""FMI 3.0 co-simulation FMUs of the same three models, built with pythonfmu3 (``twin fmu build --fmi 3``).

No second copy of a model: each FMI 3.0 FMU carries the *same* slave module as its FMI 2.0 twin, staged with
three mechanical edits (``fmi3_source``): its ``hltst_fmu_base`` import points at the FMI 3.0 adapter
``hltst_fmu3_base`` (same interface on pythonfmu3's ``Fmi3Slave``), its ``pythonfmu`` imports at pythonfmu3
(``Fmi2X`` names bound to ``Fmi3X``), and its slave class names ``Fmi3Slave`` among its bases (pythonfmu3 finds
the class by that). Beside it: the FMI 3.0 adapter, the FMI 2.0 adapter (whose version-neutral code the FMI 3.0
adapter reuses), the pure-Python part of pythonfmu that adapter imports, and the numpy-only model core.

Module names carry ``<model>_fmi3`` (``swing_table_slave_fmi3``, ``hltst_core_swingtable_fmi3`` ...): one
interpreter serves every FMU of a host process, so FMI 2.0 and FMI 3.0 FMUs of one model can run side by side.

The linux binary (``binaries/x86_64-linux/<model>.so``) is the native loader's FMI 3.0 variant
(``native/fmu_loader3.c``); pythonfmu3's binary moves beside it as ``<model>.pythonfmu.so``. The same variant,
cross-compiled with MinGW-w64 (as for FMI 2.0), is ``binaries/x86_64-windows/<model>.dll``, pythonfmu3's DLL
beside it as ``<model>.pythonfmu.dll`` (without the cross compiler pythonfmu3's DLL stays; the notes say so).
The archives are repacked reproducibly (``reproducible.py``: the instantiation token is derived from the content).
"""
from __future__ import annotations

import re
import shutil
import sys
import tempfile
from pathlib import Path

from .common import CORE, CORE_MODULES, FMU_SRC, FMUS, FmuSpec, naming, report_build, run_build_process
from .native import PYTHON_RECORD, compile_loader, compile_win64_loader, python_record
from .reproducible import repack_fmu

#: ``twin fmu build --fmi 3`` writes here by default
DEFAULT_OUT3 = "build/fmu3"
PLATFORM = "x86_64-linux"
WIN_PLATFORM = "x86_64-windows"
_SUFFIX = "_fmi3"


def module_suffix(spec: FmuSpec) -> str:
    return spec.model.lower() + _SUFFIX


_IMPORT = re.compile(r"^from pythonfmu((?:\.\w+)*) import ([\w, ]+)$", re.M)
_CLASS = re.compile(r"^class (\w+)\(HltstSlave\):", re.M)


def fmi3_source(text: str, suffix: str) -> str:
    """The FMI 3.0 build of a slave module's source (see the module docstring); raises ValueError for a slave
    this staging cannot adapt (an import form or a class declaration it does not know), never guesses."""

    def imports(m):
        names = []
        for name in (n.strip() for n in m.group(2).split(",")):
            names.append(f"Fmi3{name[4:]} as {name}" if name.startswith("Fmi2") else name)
        return f"from pythonfmu3{m.group(1)} import {', '.join(names)}"

    out = _IMPORT.sub(imports, text)
    if re.search(r"\bpythonfmu\b", out):
        raise ValueError("slave module imports pythonfmu in a form the FMI 3.0 staging does not adapt "
                         "(use one-line `from pythonfmu.x import A, B`)")
    out, n = _CLASS.subn(r"from pythonfmu3 import Fmi3Slave  # pythonfmu3 finds the slave class by this base\n"
                         r"class \1(HltstSlave, Fmi3Slave):", out)
    if n != 1:
        raise ValueError(f"slave module must declare exactly one `class X(HltstSlave):`, found {n}")
    out = re.sub(r"\bhltst_fmu_base\b", "hltst_fmu3_base", out)
    return _rename3(out, suffix)


def _rename3(text: str, suffix: str) -> str:
    text = re.sub(r"\bhltst_core\b", f"hltst_core_{suffix}", text)
    return re.sub(r"\bhltst_fmu(3?)_base\b", lambda m: f"hltst_fmu{m.group(1)}_base_{suffix}", text)


def stage_fmu3_sources(tmp: Path, spec: FmuSpec) -> tuple[Path, list[Path]]:
    """Copy one FMI 3.0 FMU's Python sources into ``tmp/<model>/``; returns (staged slave script, project files)."""
    import pythonfmu

    suffix = module_suffix(spec)
    d = tmp / spec.model
    d.mkdir()
    script = d / f"{Path(spec.script).stem}{_SUFFIX}.py"
    script.write_text(fmi3_source((FMU_SRC / spec.script).read_text(), suffix))
    base3 = d / f"hltst_fmu3_base_{suffix}.py"
    base3.write_text(_rename3((FMU_SRC / "hltst_fmu3_base.py").read_text(), suffix))
    base2 = d / f"hltst_fmu_base_{suffix}.py"
    base2.write_text(_rename3((FMU_SRC / "hltst_fmu_base.py").read_text(), suffix))
    pkg = d / f"hltst_core_{suffix}"
    pkg.mkdir()
    for name in CORE_MODULES:
        shutil.copy2(CORE / name, pkg / name)
    pf2 = d / "pythonfmu"   # the FMI 2.0 adapter's import (pure Python; pythonfmu's binaries stay out)
    pf2.mkdir()
    for f in sorted(Path(pythonfmu.__file__).parent.glob("*.py")):
        shutil.copy2(f, pf2 / f.name)
    return script, [base3, base2, pkg, pf2]


def install_loader3(entries: dict[str, bytes], model: str, loader: bytes | None, win64: bytes | None = None) -> None:
    """Put the FMI 3.0 loader in place of pythonfmu3's linux binary (moved to ``<model>.pythonfmu.so``) and
    ``win64`` in place of its Windows DLL (moved to ``<model>.pythonfmu.dll``; a None keeps that platform's
    pythonfmu3 binary), record the building interpreter, and drop pythonfmu3's C++ ``sources/`` (no
    buildDescription.xml: not buildable)."""
    for name in [n for n in entries if n.startswith("sources/")]:
        del entries[name]
    for platform, binary, ext in ((PLATFORM, loader, "so"), (WIN_PLATFORM, win64, "dll")):
        name = f"binaries/{platform}/{model}.{ext}"
        if binary is None or name not in entries:
            continue
        entries[f"binaries/{platform}/{model}.pythonfmu.{ext}"] = entries.pop(name)
        entries[name] = binary
    if loader is not None or win64 is not None:
        entries[PYTHON_RECORD] = python_record()


def build_fmus3(out_dir: Path, notes: list[str] | None = None) -> dict[str, Path]:
    """Build the three FMI 3.0 FMUs into ``out_dir`` in a fresh Python process (as ``build.build_fmus``)."""
    out_dir = Path(out_dir).resolve()
    run_build_process("twin.fmu.fmi3", "build3_here", out_dir, notes, "the FMI 3.0 FMUs")
    return {spec.model: out_dir / f"{spec.model}.fmu" for spec in FMUS}


def build3_here(out_dir) -> None:
    """The build process's entry (``run_build_process``): build the FMI 3.0 FMUs into ``out_dir``."""
    report_build(_build_fmus3_here, out_dir)


def _build_fmus3_here(out_dir: Path) -> list[str]:
    from pythonfmu3.builder import FmuBuilder

    out_dir.mkdir(parents=True, exist_ok=True)
    loader, note = compile_loader(source="fmu_loader3.c", include="fmi3", label=PLATFORM, pythonfmu="pythonfmu3")
    win64, win64_note = compile_win64_loader(source="fmu_loader3.c", include="fmi3", label=WIN_PLATFORM,
                                             pythonfmu="pythonfmu3")
    with tempfile.TemporaryDirectory(prefix="hltst_fmu3_") as tmpd:
        tmp = Path(tmpd)
        for spec in FMUS:
            script, project = stage_fmu3_sources(tmp, spec)
            target = out_dir / f"{spec.model}.fmu"
            old_path = list(sys.path)
            sys.path.insert(0, str(script.parent))
            try:
                with naming(target):
                    built = FmuBuilder.build_FMU(script, dest=out_dir, project_files=project,
                                                 canGetAndSetFMUState=True, canSerializeFMUState=True,
                                                 canHandleVariableCommunicationStepSize=True)
                    if Path(built) != target:
                        raise RuntimeError(f"pythonfmu3 built {built}, expected {target}")
                    repack_fmu(target, lambda entries, model=spec.model: install_loader3(entries, model, loader, win64))
            finally:
                sys.path[:] = old_path
                for mod in list(sys.modules):   # the staged modules: the next FMU imports its own copies
                    top = mod.split(".")[0]
                    if top == script.stem or top.startswith(("hltst_core", "hltst_fmu")) or top == "pythonfmu":
                        del sys.modules[mod]
    return [note, win64_note]
