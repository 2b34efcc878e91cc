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

Each compiled loader is kept in the user's cache folder (``<cache>/loader``, ``common.user_cache_folder``), under
a key of everything its bytes depend on: the compile command, the sources (``NATIVE_SOURCES``), the compiler
(its resolved path, size and modification time) and the Python headers (every header's size and modification
time). A build whose key is there takes those bytes (the same bytes the compiler makes: the compile is
deterministic) instead of compiling again: ``twin fmu build`` takes 1.2–1.5 s, not 3.4–3.6 s (bench/build_bench.py).
An entry is written atomically (``twin.log.atomic``) and named with the SHA-256 of its bytes, which is checked
when it is read (a damaged one is compiled again); a cache folder that cannot be written is used for nothing and
changes no result.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

from ..log.atomic import write_atomic
from .common import user_cache_folder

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


#: entries of the loader cache kept per platform label (the newest; older ones are removed)
LOADER_CACHE_KEEP = 6


def _loader_key(cmd: list[str], compiler: str, headers: str | None) -> str:
    """The cache key of a compile: ``cmd`` (without its output path), the sources, the compiler's identity and
    the Python headers' (sizes and modification times)."""
    h = hashlib.sha256(json.dumps(cmd).encode())
    for path in NATIVE_SOURCES:
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    for path in [Path(os.path.realpath(compiler))] + (sorted(Path(headers).rglob("*.h")) if headers else []):
        st = path.stat()
        h.update(f"{path}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:32]


def _cached_compile(label: str, cmd: list[str], out: Path, env: dict, headers: str | None) -> bytes:
    """The bytes the compile ``cmd`` writes to ``out``: from the loader cache when it holds them, else compiled
    (and kept there). Raises RuntimeError when the compile fails."""
    folder = user_cache_folder()
    key = None
    if folder is not None:
        folder = folder / "loader"
        key = f"{label}-{_loader_key([c for c in cmd if c != str(out)], cmd[0], headers)}"
        for entry in folder.glob(f"{key}-*.bin") if folder.is_dir() else ():
            try:
                data = entry.read_bytes()
            except OSError:
                continue
            if entry.stem.rsplit("-", 1)[1] == hashlib.sha256(data).hexdigest()[:16]:
                return data
    proc = subprocess.run(cmd, cwd=NATIVE, capture_output=True, text=True, env=env, encoding="utf-8",
                          errors="replace")
    if proc.returncode != 0:
        raise RuntimeError(f"compiling the {label} FMU loader failed ({' '.join(cmd)}):\n{proc.stderr[-4000:]}")
    data = out.read_bytes()
    if key is not None:
        _keep(folder, key, data, label)
    return data


def _keep(folder: Path, key: str, data: bytes, label: str) -> None:
    """Write the cache entry (``write_atomic``); the oldest entries of ``label`` beyond ``LOADER_CACHE_KEEP`` go.
    Any OSError (a read-only or full cache folder) leaves the cache as it was: it is only a cache."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        write_atomic(folder / f"{key}-{hashlib.sha256(data).hexdigest()[:16]}.bin", data)
        entries = sorted(folder.glob(f"{label}-*.bin"), key=lambda p: p.stat().st_mtime_ns, reverse=True)
        for old in entries[LOADER_CACHE_KEEP:]:
            old.unlink(missing_ok=True)
    except OSError:
        pass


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
        return _cached_compile(label, cmd, out, env, include_py), (
            f"{label}: binaries/{label}/<model>.so is the native loader, compiled with {Path(cc).name} for Python "
            f"{sys.version_info[0]}.{sys.version_info[1]}; {pythonfmu}'s binary beside it as <model>.pythonfmu.so")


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
        return _cached_compile(label, cmd, out, env, None), (
            f"{label}: binaries/{label}/<model>.dll is the native loader, cross-compiled with {Path(cc).name} for "
            f"Python {v[0]}.{v[1]} (python{v[0]}{v[1]}.dll); {pythonfmu}'s DLL beside it as <model>.pythonfmu.dll "
            "(built here, not run: no Windows)")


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
