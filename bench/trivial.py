"""Trivial twins of the three FMUs: the same variables (so the same FMI calls and value counts), a do-nothing
step. Driven by a minimal ctypes loop they give the FMI-call floor of the HLTST topology."""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

from twin.fmu.build import stage_fmu_sources
from twin.fmu.common import FMUS, ROOT
from twin.fmu.reproducible import repack_fmu
from twin.fmu.ssp import write_ssp

VARIANTS = {"SwingTable": "swing_table_slave", "Compensator": "compensator_slave",
            "HydraulicCylinder": "hydraulic_cylinder_slave"}


def _build_here(out_dir: str) -> None:
    from pythonfmu.builder import FmuBuilder

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        for spec in FMUS:
            model, module = spec.model, VARIANTS[spec.model]
            script, project = stage_fmu_sources(tmp, spec)
            src = script.parent / f"trivial_{module}.py"
            src.write_text(f"from {module} import {model}\n\n\nclass Trivial{model}({model}):\n"
                           f"    def step(self, t, dt):\n        pass\n")
            sys.path.insert(0, str(script.parent))
            path = FmuBuilder.build_FMU(src, dest=out / f"{model}.fmu", project_files=[script, *project])
            repack_fmu(Path(path))


def build_trivial(out_dir: Path) -> dict:
    """Build the trivial FMUs and their HLTST.ssp (same structure as the real one) into ``out_dir``."""
    out_dir = Path(out_dir).resolve()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    code = "import sys; from bench.trivial import _build_here; _build_here(sys.argv[1])"
    proc = subprocess.run([sys.executable, "-c", code, str(out_dir)], capture_output=True, text=True, env=env,
                          cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-3000:])
    paths = {m: out_dir / f"{m}.fmu" for m in VARIANTS}
    paths["HLTST"] = write_ssp(out_dir / "HLTST.ssp", paths)
    return paths
