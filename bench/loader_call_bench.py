"""What one FMI call through our native loader into pythonfmu costs, one value or many (``twin bench``, reported).

``bench/call_cost.c``, compiled with ``cc`` and run from an almost empty environment (``PATH`` only, as a native
host would be), instantiates the HydraulicCylinder FMU (its 6 outputs) and times, in the thread's CPU time per
call (fastest of 3 repeats): a one-value ``fmi2GetReal``, all 6 outputs in one, a one-value ``fmi2SetReal``, a
``fmi2DoStep`` (the cylinder at rest: its step is little more than the call), and a DoStep followed by the 6
outputs one per call or in one call. Each with the loader's value cache off (``HLTST_FMU_VALUE_CACHE=0``: every
call reaches Python, as before the cache) and on (the default), in turn, 3 rounds, fastest.

Keys ``loader_<figure>_us_cache_off`` / ``_cache_on`` and ``loader_per_value_reads_over_batched_ratio_cache_off``
/ ``_on`` (DoStep + 6 one-value reads ÷ DoStep + one 6-value read). Skipped (no keys) without a C compiler or
without the native loader in the FMU.
"""
from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

from fmpy import extract, read_model_description

from twin.runner.session.twin_system import ensure_fmus

HERE = Path(__file__).resolve().parent
HEADERS = HERE.parent / "twin" / "fmu" / "native" / "fmi2"
FIGURES = ("get1", "get_all", "set1", "step", "step_get_1", "step_get_n")


def _run(exe: Path, d: Path, md, n: int, cache: bool) -> dict[str, float]:
    outputs = [str(v.valueReference) for v in md.modelVariables if v.causality == "output"]
    vr_in = next(v.valueReference for v in md.modelVariables if v.name == "load_N")
    env = {"PATH": "/usr/bin:/bin", "HLTST_FMU_VALUE_CACHE": "1" if cache else "0"}
    proc = subprocess.run([str(exe), str(d), md.coSimulation.modelIdentifier, md.guid, str(n), str(vr_in),
                           *outputs], capture_output=True, text=True, env=env, timeout=600)
    if proc.returncode != 0 or "done" not in proc.stdout:
        raise RuntimeError(f"bench/call_cost.c failed ({proc.returncode}): {proc.stdout[-1000:]}{proc.stderr[-1000:]}")
    return {w[0]: float(w[1]) for w in (line.split() for line in proc.stdout.splitlines()) if w[0] in FIGURES}


def bench_loader_calls(quick: bool = False, rounds: int = 3) -> dict:
    cc = shutil.which("cc")
    if cc is None:
        return {}
    fmu = ensure_fmus()["HydraulicCylinder"]
    md = read_model_description(str(fmu))
    n = 5000 if quick else 20000
    with tempfile.TemporaryDirectory(prefix="twin-callcost-") as tmp:
        d = Path(tmp) / "fmu"
        extract(str(fmu), str(d))
        if not (d / "binaries" / "linux64" / f"{md.coSimulation.modelIdentifier}.pythonfmu.so").exists():
            return {}
        exe = Path(tmp) / "call_cost"
        subprocess.run([cc, "-O2", "-I", str(HEADERS), "-o", str(exe), str(HERE / "call_cost.c"), "-ldl"],
                       check=True, capture_output=True, text=True)
        best: dict[tuple[str, bool], float] = {}
        for _ in range(rounds):
            for cache in (False, True):
                for key, us in _run(exe, d, md, n, cache).items():
                    best[key, cache] = min(us, best.get((key, cache), us))
    out = {f"loader_{key}_us_cache_{'on' if cache else 'off'}": us for (key, cache), us in best.items()}
    for cache in ("off", "on"):
        out[f"loader_per_value_reads_over_batched_ratio_cache_{cache}"] = (
            out[f"loader_step_get_1_us_cache_{cache}"] / out[f"loader_step_get_n_us_cache_{cache}"])
    out["loader_outputs_read"] = sum(1 for v in md.modelVariables if v.causality == "output")
    return out
