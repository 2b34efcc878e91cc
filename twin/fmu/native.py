"""The FMUs' native loader (``native/fmu_loader.c``): compiled at build time, put in place of pythonfmu's binary.

pythonfmu's linux64 binary leaves the Python C API undefined, so only a Python process can load it. Each FMU's
``binaries/linux64/<model>.so`` becomes our loader (it finds a Python runtime, starts it and forwards every FMI
2.0 call), and pythonfmu's binary moves beside it as ``<model>.pythonfmu.so``. The interpreter that builds the
FMU is recorded in ``resources/hltst_python.txt``. The compile is deterministic (fixed flags, stripped, no paths
embedded), so the archives stay byte-reproducible.

win64: the same loader (``native/fmu_loader_win32.c`` holds its Windows half) is cross-compiled with MinGW-w64
(``x86_64-w64-mingw32-gcc``, or $HLTST_MINGW_CC) into ``binaries/win64/<model>.dll``, and pythonfmu's DLL moves
beside it as ``<model>.pythonfmu.dll``. Without the cross compiler the FMU keeps pythonfmu's DLL, which runs only
inside a Python host; the build's notes say which of the two each platform got.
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
WIN32_SOURCE = NATIVE / "fmu_loader_win32.c"
#: every file the compiled loader depends on (part of the build's source hash)
NATIVE_SOURCES = (LOADER_SOURCE, WIN32_SOURCE, *sorted((NATIVE / "fmi2").glob("*.h")),
                  NATIVE / "fmu_loader3.c", NATIVE / "fmu_loader_fmi3.h",   # the FMI 3.0 variant (fmi3.py)
                  *sorted((NATIVE / "fmi3").glob("*.h")))
PYTHON_RECORD = "resources/hltst_python.txt"
MINGW_CC = "x86_64-w64-mingw32-gcc"
WIN64_NOTE = "win64: pythonfmu's DLL kept (no native loader is built for Windows): it runs only inside a Python host"


def compiler() -> str | None:
    """The C compiler: $CC if set, else ``cc`` on PATH (None when there is none)."""
    cc = os.environ.get("CC") or "cc"
    return shutil.which(cc)


def compile_loader(source: str = "fmu_loader.c", include: str = "fmi2",
                   label: str = "linux64", pythonfmu: str = "pythonfmu") -> tuple[bytes | None, str]:
    """Compile the loader against this interpreter's Python headers; returns (shared-library bytes, note).
    ``source`` and ``include`` (the FMI headers' folder) pick the FMI version's variant (FMI 3.0: fmi3.py);
    ``label`` names the binaries folder and ``pythonfmu`` the binding whose binary is kept, in the notes.

    bytes is None (and the note says why) when there is no C compiler or no Python.h; the FMU then keeps
    pythonfmu's binary, which runs only inside a Python host.
    """
    cc = compiler()
    if cc is None:
        return None, (f"{label}: no C compiler ({os.environ.get('CC') or 'cc'}) found: {pythonfmu}'s binary kept; "
                      "it runs only inside a Python host")
    include_py = sysconfig.get_paths()["include"]
    if not (Path(include_py) / "Python.h").exists():
        return None, (f"{label}: no Python.h in {include_py} (install the Python development headers): "
                      f"{pythonfmu}'s binary kept; it runs only inside a Python host")
    with tempfile.TemporaryDirectory(prefix="hltst_loader_") as tmpd:
        out = Path(tmpd) / "loader.so"
        cmd = [cc, "-std=gnu11", "-O2", "-Wall", "-Wno-format-truncation", "-shared", "-fPIC",
               "-fvisibility=hidden", "-s", f"-ffile-prefix-map={NATIVE}=.", "-I", include_py, "-I", include,
               source, "-o", str(out), "-ldl", "-lpthread"]
        env = {**os.environ, "LC_ALL": "C", "SOURCE_DATE_EPOCH": "0"}
        proc = subprocess.run(cmd, cwd=NATIVE, capture_output=True, text=True, env=env, encoding="utf-8",
                              errors="replace")
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the FMU loader failed ({' '.join(cmd)}):\n{proc.stderr[-4000:]}")
        return out.read_bytes(), (f"{label}: binaries/{label}/<model>.so is the native loader, compiled with "
                                  f"{Path(cc).name} for Python {sys.version_info[0]}.{sys.version_info[1]}; "
                                  f"{pythonfmu}'s binary beside it as <model>.pythonfmu.so")


def mingw_compiler() -> str | None:
    """The MinGW-w64 cross compiler for win64: $HLTST_MINGW_CC if set, else x86_64-w64-mingw32-gcc on PATH."""
    return shutil.which(os.environ.get("HLTST_MINGW_CC") or MINGW_CC)


def compile_win64_loader(source: str = "fmu_loader.c", include: str = "fmi2", label: str = "win64",
                         pythonfmu: str = "pythonfmu") -> tuple[bytes | None, str]:
    """Cross-compile the loader for win64; returns (DLL bytes, note), bytes None (the note says why) when there is
    no MinGW-w64 compiler: the FMU then keeps pythonfmu's DLL. Deterministic: no timestamp, fixed image base, the
    same output name (the export table names it), stripped, static libgcc (the DLL imports KERNEL32 and msvcrt
    only). ``source``/``include`` pick the FMI version's variant (FMI 3.0: fmi3.py), ``label`` names the binaries
    folder and ``pythonfmu`` the binding whose DLL is kept beside it, in the notes."""
    cc = mingw_compiler()
    if cc is None:
        return None, (f"{label}: no MinGW-w64 cross compiler ({os.environ.get('HLTST_MINGW_CC') or MINGW_CC}; "
                      f"Debian: gcc-mingw-w64-x86-64) found: {pythonfmu}'s DLL kept (no native loader is built for "
                      "Windows): it runs only inside a Python host")
    v = sys.version_info
    with tempfile.TemporaryDirectory(prefix="hltst_loader_w64_") as tmpd:
        out = Path(tmpd) / "loader.dll"
        cmd = [cc, "-std=gnu11", "-O2", "-Wall", "-Wno-format-truncation", "-shared", "-s", "-static-libgcc",
               f"-DHLTST_PY_MAJOR={v[0]}", f"-DHLTST_PY_MINOR={v[1]}", f"-ffile-prefix-map={NATIVE}=.", "-I", include,
               source, "-o", str(out), "-Wl,--no-insert-timestamp", "-Wl,--disable-auto-image-base"]
        env = {**os.environ, "LC_ALL": "C", "SOURCE_DATE_EPOCH": "0"}
        proc = subprocess.run(cmd, cwd=NATIVE, capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            raise RuntimeError(f"cross-compiling the win64 FMU loader failed ({' '.join(cmd)}):\n{proc.stderr[-4000:]}")
        return out.read_bytes(), (f"{label}: binaries/{label}/<model>.dll is the native loader, cross-compiled with "
                                  f"{Path(cc).name} for Python {v[0]}.{v[1]} (python{v[0]}{v[1]}.dll); {pythonfmu}'s "
                                  "DLL beside it as <model>.pythonfmu.dll (built here, not run: no Windows)")


def python_record() -> bytes:
    """resources/hltst_python.txt: the interpreter that built the FMU (the loader's second choice)."""
    v = sys.version_info
    return f"executable {sys.executable}\nversion {v[0]}.{v[1]}\n".encode()


def install_loader(entries: dict[str, bytes], model: str, loader: bytes | None, win64: bytes | None = None) -> None:
    """Put ``loader`` in place of pythonfmu's linux64 binary (moved to ``<model>.pythonfmu.so``) and ``win64`` in
    place of its win64 DLL (moved to ``<model>.pythonfmu.dll``); a None keeps pythonfmu's binary of that platform."""
    for platform, binary, ext in (("linux64", loader, "so"), ("win64", win64, "dll")):
        name = f"binaries/{platform}/{model}.{ext}"
        if binary is None or name not in entries:
            continue
        entries[f"binaries/{platform}/{model}.pythonfmu.{ext}"] = entries.pop(name)
        entries[name] = binary
    if loader is not None or win64 is not None:
        entries[PYTHON_RECORD] = python_record()
