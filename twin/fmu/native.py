"""The FMUs' native loader (``native/fmu_loader.c``): compiled at build time, put in place of pythonfmu's binary.

pythonfmu's linux64 binary leaves the Python C API undefined, so only a Python process can load it. Each FMU's
``binaries/linux64/<model>.so`` becomes our loader (it finds a Python runtime, starts it and forwards every FMI
2.0 call), and pythonfmu's binary moves beside it as ``<model>.pythonfmu.so``. The interpreter that builds the
FMU is recorded in ``resources/hltst_python.txt``. The compile is deterministic (fixed flags, stripped, no paths
embedded), so the archives stay byte-reproducible.

win64: no loader is built (that would need a MinGW cross compiler and could not be run here); the FMU keeps
pythonfmu's DLL, which runs only inside a Python host.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

NATIVE = Path(__file__).resolve().parent / "native"
LOADER_SOURCE = NATIVE / "fmu_loader.c"
#: every file the compiled loader depends on (part of the build's source hash)
NATIVE_SOURCES = (LOADER_SOURCE, *sorted((NATIVE / "fmi2").glob("*.h")))
PYTHON_RECORD = "resources/hltst_python.txt"
WIN64_NOTE = "win64: pythonfmu's DLL kept (no native loader is built for Windows): it runs only inside a Python host"


def compiler() -> str | None:
    """The C compiler: $CC if set, else ``cc`` on PATH (None when there is none)."""
    cc = os.environ.get("CC") or "cc"
    return shutil.which(cc)


def compile_loader() -> tuple[bytes | None, str]:
    """Compile the loader against this interpreter's Python headers; returns (shared-library bytes, note).

    bytes is None (and the note says why) when there is no C compiler or no Python.h; the FMU then keeps
    pythonfmu's binary, which runs only inside a Python host.
    """
    cc = compiler()
    if cc is None:
        return None, (f"linux64: no C compiler ({os.environ.get('CC') or 'cc'}) found: pythonfmu's binary kept; it "
                      "runs only inside a Python host")
    include = sysconfig.get_paths()["include"]
    if not (Path(include) / "Python.h").exists():
        return None, (f"linux64: no Python.h in {include} (install the Python development headers): pythonfmu's "
                      "binary kept; it runs only inside a Python host")
    with tempfile.TemporaryDirectory(prefix="hltst_loader_") as tmpd:
        out = Path(tmpd) / "loader.so"
        cmd = [cc, "-std=gnu11", "-O2", "-Wall", "-Wno-format-truncation", "-shared", "-fPIC",
               "-fvisibility=hidden", "-s", f"-ffile-prefix-map={NATIVE}=.", "-I", include, "-I", "fmi2",
               "fmu_loader.c", "-o", str(out), "-ldl", "-lpthread"]
        env = {**os.environ, "LC_ALL": "C", "SOURCE_DATE_EPOCH": "0"}
        proc = subprocess.run(cmd, cwd=NATIVE, capture_output=True, text=True, env=env, encoding="utf-8",
                              errors="replace")
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the FMU loader failed ({' '.join(cmd)}):\n{proc.stderr[-4000:]}")
        return out.read_bytes(), f"linux64: native loader compiled with {Path(cc).name} for Python " \
                                 f"{sys.version_info[0]}.{sys.version_info[1]}"


def python_record() -> bytes:
    """resources/hltst_python.txt: the interpreter that built the FMU (the loader's second choice)."""
    v = sys.version_info
    return f"executable {sys.executable}\nversion {v[0]}.{v[1]}\n".encode()


def install_loader(entries: dict[str, bytes], model: str, loader: bytes) -> None:
    """Put ``loader`` in place of pythonfmu's linux64 binary (moved to ``<model>.pythonfmu.so``)."""
    name = f"binaries/linux64/{model}.so"
    entries[f"binaries/linux64/{model}.pythonfmu.so"] = entries.pop(name)
    entries[name] = loader
    entries[PYTHON_RECORD] = python_record()
