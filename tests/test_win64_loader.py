"""The win64 loader (issue 23, part 3): ``binaries/win64/<model>.dll`` of each FMU is the project's loader,
cross-compiled with MinGW-w64, with pythonfmu's DLL beside it. Read from the PE tables with the cross toolchain's
objdump: it exports every FMI 2.0 co-simulation function, imports nothing but KERNEL32 and msvcrt (no Python
DLL: it loads in a host without Python on its PATH), and the cross-compile is byte-reproducible. Not run on
Windows here."""
import re
import shutil
import subprocess
import zipfile

import pytest

from twin.fmu.native import compile_win64_loader, mingw_compiler

MODELS = ("SwingTable", "Compensator", "HydraulicCylinder")
#: the FMI 2.0 standard's functions of a co-simulation FMU (common and co-simulation parts)
FMI2_CS = (
    "fmi2GetTypesPlatform", "fmi2GetVersion", "fmi2SetDebugLogging", "fmi2Instantiate", "fmi2FreeInstance",
    "fmi2SetupExperiment", "fmi2EnterInitializationMode", "fmi2ExitInitializationMode", "fmi2Terminate",
    "fmi2Reset", "fmi2GetReal", "fmi2GetInteger", "fmi2GetBoolean", "fmi2GetString", "fmi2SetReal",
    "fmi2SetInteger", "fmi2SetBoolean", "fmi2SetString", "fmi2GetFMUstate", "fmi2SetFMUstate", "fmi2FreeFMUstate",
    "fmi2SerializedFMUstateSize", "fmi2SerializeFMUstate", "fmi2DeSerializeFMUstate",
    "fmi2GetDirectionalDerivative", "fmi2SetRealInputDerivatives", "fmi2GetRealOutputDerivatives", "fmi2DoStep",
    "fmi2CancelStep", "fmi2GetStatus", "fmi2GetRealStatus", "fmi2GetIntegerStatus", "fmi2GetBooleanStatus",
    "fmi2GetStringStatus",
)
OBJDUMP = shutil.which("x86_64-w64-mingw32-objdump")

pytestmark = pytest.mark.skipif(mingw_compiler() is None or OBJDUMP is None,
                                reason="no MinGW-w64 cross toolchain (Debian: gcc-mingw-w64-x86-64, installed by "
                                       "scripts/install.sh where apt-get is usable): the FMUs keep pythonfmu's DLL")


def pe_tables(path):
    """(file format, exported names, imported DLL names) of a PE file, from ``objdump -p``."""
    fmt = subprocess.run([OBJDUMP, "-f", str(path)], capture_output=True, text=True, check=True).stdout
    text = subprocess.run([OBJDUMP, "-p", str(path)], capture_output=True, text=True, check=True).stdout
    exports = text.split("[Ordinal/Name Pointer] Table", 1)[1] if "[Ordinal/Name Pointer] Table" in text else ""
    names = set(re.findall(r"^\s+\[\s*\d+\]\s+(\w+)\s*$", exports, re.M))
    dlls = set(re.findall(r"DLL Name: (\S+)", text))
    return re.search(r"file format (\S+)", fmt).group(1), names, dlls


@pytest.mark.parametrize("name", MODELS)
def test_win64_dll_is_the_loader_exporting_every_fmi2_cs_function(fmus, tmp_path, name):
    with zipfile.ZipFile(fmus[name]) as z:
        files = set(z.namelist())
        assert {f"binaries/win64/{name}.dll", f"binaries/win64/{name}.pythonfmu.dll"} <= files
        z.extract(f"binaries/win64/{name}.dll", tmp_path)
        z.extract(f"binaries/win64/{name}.pythonfmu.dll", tmp_path)
    fmt, exports, imports = pe_tables(tmp_path / "binaries" / "win64" / f"{name}.dll")
    assert fmt == "pei-x86-64"
    assert set(FMI2_CS) <= exports, sorted(set(FMI2_CS) - exports)
    assert {d.lower() for d in imports} == {"kernel32.dll", "msvcrt.dll"}   # no Python DLL, no MinGW runtime DLL
    # pythonfmu's DLL, kept beside it, is what it forwards to: the same functions, the Python API from python3.dll
    fmt, exports, imports = pe_tables(tmp_path / "binaries" / "win64" / f"{name}.pythonfmu.dll")
    assert fmt == "pei-x86-64" and set(FMI2_CS) <= exports and "python3.dll" in {d.lower() for d in imports}


def test_win64_cross_compile_is_reproducible_and_names_what_it_built():
    first, note = compile_win64_loader()
    second, _ = compile_win64_loader()
    assert first is not None and first == second
    assert note.startswith("win64: binaries/win64/<model>.dll is the native loader") and "not run" in note
    assert first[:2] == b"MZ"
