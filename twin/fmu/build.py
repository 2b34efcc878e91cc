"""Building the FMUs with pythonfmu and the HLTST system package (SSP).

Each FMU carries, in its resources, its slave module (unique name per FMU), the shared adapter
``hltst_fmu_base`` and a numpy-only copy of the model core as the package ``hltst_core``, so it runs where this
project is not installed. The host must provide a Python interpreter with numpy (SPEC §12).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from .reproducible import repack_fmu

ROOT = Path(__file__).resolve().parents[2]
FMU_SRC = ROOT / "fmu_src"
CORE = ROOT / "twin" / "core"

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

_BUILD_MODULES = ("hltst_core", "hltst_fmu_base", "pythonfmu_slave")


def _stage_core(tmp: Path) -> Path:
    pkg = tmp / "hltst_core"
    pkg.mkdir()
    for name in CORE_MODULES:
        shutil.copy2(CORE / name, pkg / name)
    return pkg


def _forget_build_modules(specs) -> None:
    """The builder imports the slaves into this process; drop them so a later FMU load imports its own."""
    names = {Path(s.script).stem for s in specs} | set(_BUILD_MODULES)
    for mod in list(sys.modules):
        if mod.split(".")[0] in names:
            del sys.modules[mod]


def build_fmus(out_dir: Path) -> dict[str, Path]:
    """Build SwingTable.fmu, Compensator.fmu and HydraulicCylinder.fmu into ``out_dir``; returns name → path.

    The build runs in a fresh Python process: pythonfmu's builder imports the slaves, and a process that has
    already run FMUs has the FMUs' own copy of pythonfmu (without binaries) and their slave modules imported.
    The repacked archives are byte-identical for identical sources.
    """
    out_dir = Path(out_dir).resolve()
    code = "import sys; from twin.fmu.build import _build_here; _build_here(sys.argv[1])"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", code, str(out_dir)], capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"building the FMUs failed:\n{proc.stderr[-4000:]}")
    return {spec.model: out_dir / f"{spec.model}.fmu" for spec in FMUS}


def _build_here(out_dir) -> None:
    from pythonfmu.builder import FmuBuilder

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="hltst_fmu_") as tmpd:
        tmp = Path(tmpd)
        core = _stage_core(tmp)
        old_path = list(sys.path)
        sys.path.insert(0, str(tmp))
        sys.path.insert(0, str(FMU_SRC))
        try:
            for spec in FMUS:
                path = FmuBuilder.build_FMU(FMU_SRC / spec.script, dest=out_dir / f"{spec.model}.fmu",
                                            project_files=[FMU_SRC / "hltst_fmu_base.py", core],
                                            canGetAndSetFMUstate=True, canSerializeFMUstate=True)
                repack_fmu(Path(path))
        finally:
            sys.path[:] = old_path
            _forget_build_modules(FMUS)


def build_all(out_dir: Path) -> dict[str, Path]:
    """Build the three FMUs and ``HLTST.ssp`` (with the default parameter bindings) into ``out_dir``."""
    from .ssp import write_ssp

    paths = build_fmus(out_dir)
    paths["HLTST"] = write_ssp(Path(out_dir) / "HLTST.ssp", paths)
    return paths
