"""The benchmarks behind ``twin bench``: every figure is a ratio of two things measured side by side in this
run on this machine (ours vs. a baseline), never a number compared with a constant.

Keys (ratios are ours ÷ theirs unless named otherwise): realtime_factor, master_overhead_ratio,
vs_libcosim_ratio, vs_ecos_ratio, analysis_speedup, heatmap_points_per_s, logging_overhead_ratio,
mcap_messages_per_s, mcap_writer_messages_per_s, campaign_s, sweep_speedup_2_workers.
"""
from __future__ import annotations

import json
import math
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from twin.core.analysis import independent_heat_map
from twin.core.geometry import PITCH
from twin.cosim.master import Master
from twin.cosim.ssp import read_ssp
from twin.fmu.build import ROOT
from twin.runner.logsetup import make_logger
from twin.runner.scenario import load_scenario
from twin.runner.twin_system import ORDER, ensure_fmus

TARGET = (math.radians(2.0), math.radians(-1.5))


def _master(ssp, logger_dir=None, scenario=None, paths=None):
    m = Master(read_ssp(ssp), order=ORDER)
    logger = None
    if logger_dir is not None:
        logger = make_logger("bench", logger_dir, paths, scenario)
        m.observers.append(logger)
    m.initialize()
    m.set_input("compensator", "target_pitch_rad", TARGET[0])
    m.set_input("compensator", "target_roll_rad", TARGET[1])
    return m, logger


def _time_steps(m: Master, n: int) -> float:
    t0 = time.perf_counter()
    m.run(n)
    return time.perf_counter() - t0


def bench_cosim(steps: int) -> dict:
    """Real-time factor with logging, logging overhead, and the logger's message rate."""
    paths = ensure_fmus()
    scenario = load_scenario(ROOT / "scenarios" / "trajectory_demo.toml")
    with tempfile.TemporaryDirectory() as d:
        bare, _ = _master(paths["HLTST"])
        bare.run(50)
        wall_bare = _time_steps(bare, steps)
        bare.terminate()
        logged, logger = _master(paths["HLTST"], d, scenario, paths)
        logged.run(50)
        n0 = logger.message_count
        wall_logged = _time_steps(logged, steps)
        msgs = logger.message_count - n0
        logged.terminate()
        logger.close()
    sim_s = steps * 1e-3
    return {"realtime_factor": sim_s / wall_logged, "realtime_factor_without_logging": sim_s / wall_bare,
            "step_us_with_logging": wall_logged / steps * 1e6, "step_us_without_logging": wall_bare / steps * 1e6,
            "logging_overhead_ratio": wall_logged / wall_bare,
            "mcap_messages_per_s": msgs / (wall_logged - wall_bare) if wall_logged > wall_bare else float("inf")}


def bench_writer(n: int) -> dict:
    """Raw MCAP writer rate: our FastWriter vs mcap's Writer, same messages, zstd + CRCs."""
    import io

    from mcap.writer import CompressionType, Writer

    from twin.log.fastwriter import FastWriter

    out = {}
    data = bytes(126)
    for name, cls in (("mcap", Writer), ("fast", FastWriter)):
        w = cls(io.BytesIO(), compression=CompressionType.ZSTD, enable_crcs=True, enable_data_crcs=True)
        w.start()
        cid = w.register_channel("/a", "protobuf", w.register_schema("x", "protobuf", b""))
        t0 = time.perf_counter()
        for i in range(n):
            w.add_message(cid, i * 1000, data, i * 1000, i)
        out[name] = n / (time.perf_counter() - t0)
        w.finish()
    return {"mcap_writer_messages_per_s": out["fast"], "mcap_library_writer_messages_per_s": out["mcap"],
            "writer_speedup": out["fast"] / out["mcap"]}


def bench_master_overhead(steps: int) -> dict:
    """Our master ÷ a minimal ctypes loop making the same FMI calls, both on trivial FMUs of the same topology."""
    from bench.trivial import build_trivial

    with tempfile.TemporaryDirectory() as d:
        paths = build_trivial(Path(d))
        m, _ = _master(paths["HLTST"])
        m.run(20)
        wall_master = _time_steps(m, steps)
        insts = m._ordered
        t, h = m.time_s, m.step_s
        t0 = time.perf_counter()
        for k in range(steps):
            for inst in insts:
                c = inst.slave.component
                inst._set(c, inst.in_vrs, inst.n_in, inst._in_ptr)
                inst._do(c, t, h, 1)
                inst._get(c, inst.rec_vrs, inst.n_rec, inst.rec_ptr)
            t += h
        wall_floor = time.perf_counter() - t0
        m.terminate()
    return {"master_overhead_ratio": wall_master / wall_floor, "master_step_us_trivial": wall_master / steps * 1e6,
            "fmi_floor_step_us": wall_floor / steps * 1e6}


def _other(which: str, ssp: Path, stop_s: float) -> float:
    code = (f"import json; from twin.cosim.others import run_{which}; "
            f"r = run_{which}({str(ssp)!r}, {{('compensator', 'target_pitch_rad'): {TARGET[0]!r}, "
            f"('compensator', 'target_roll_rad'): {TARGET[1]!r}}}, {stop_s!r}, 0.001, [('table', 'pitch_rad')]); "
            f"print('RESULT' + json.dumps(r['wall_s'] / r['steps']))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900, cwd=ROOT)
    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT")]
    if not line:
        raise RuntimeError(f"{which} failed: {proc.stderr[-2000:]}")
    return json.loads(line[0][6:])


def bench_vs_others(stop_s: float) -> dict:
    paths = ensure_fmus()
    m, _ = _master(paths["HLTST"])
    steps = int(round(stop_s / 1e-3))
    ours = _time_steps(m, steps) / steps
    m.terminate()
    lib = _other("libcosim", paths["HLTST"], stop_s)
    eco = _other("ecos", paths["HLTST"], stop_s)
    return {"vs_libcosim_ratio": ours / lib, "vs_ecos_ratio": ours / eco, "ours_step_us": ours * 1e6,
            "libcosim_step_us": lib * 1e6, "ecos_step_us": eco * 1e6}


def _loop_heat_map(strokes, deltas) -> list:
    """The baseline: a plain Python double loop over the same grid (math, no numpy)."""
    r, m, sm = PITCH.r_mm, PITCH.m_mm, PITCH.s_m_mm
    th = math.acos((r * r + m * m - sm * sm) / (2 * r * m))
    out = []
    for d in deltas:
        row = []
        for s in strokes:
            x = math.acos((r * r + m * m - s * s) / (2 * r * m)) - th
            rp = r + d
            xe = math.acos((rp * rp + m * m - s * s) / (2 * rp * m)) - th
            row.append((xe - x) / x * 100.0)
        out.append(row)
    return out


def bench_analysis(n: int) -> dict:
    strokes = np.linspace(PITCH.s_min_mm, PITCH.s_max_mm, n)
    strokes = strokes[np.abs(strokes - PITCH.s_m_mm) > 1e-3]
    deltas = np.linspace(-0.5, 0.5, n)
    t0 = time.perf_counter()
    hm = independent_heat_map(PITCH, strokes, deltas)
    t_vec = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = _loop_heat_map(strokes.tolist(), deltas.tolist())
    t_loop = time.perf_counter() - t0
    assert np.allclose(hm.values_percent, np.array(ref), rtol=1e-9, atol=1e-9)
    return {"analysis_speedup": t_loop / t_vec, "heatmap_points": int(hm.values_percent.size),
            "heatmap_s": t_vec, "heatmap_points_per_s": hm.values_percent.size / t_vec}


def bench_campaign(quick: bool) -> dict:
    args = [sys.executable, "-m", "twin.cli", "campaign", "--out", tempfile.mkdtemp(prefix="twin-bench-"), "--json"]
    if quick:
        args += ["--set", "experiment.step_deg=2.5", "--set", "experiment.runs=5"]
    t0 = time.perf_counter()
    proc = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=1800)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    return {"campaign_s": wall, "campaign_reduced": quick}


def bench_sweep(tasks: int) -> dict:
    """Dask sweep wall time with 1 and with 2 local worker processes, same tasks (speed-up = t1 / t2)."""
    from twin.runner.sweep import Sweep, run_sweep

    base = ROOT / "scenarios" / "campaign.toml"
    sweep = Sweep("bench", base, tasks, 0, 1.0, "uniform", (2500.0, 2500.0), [("pm0.03", 0.03)],
                  ['experiment.runs=3', 'experiment.step_deg=5.0', 'experiment.controllers=["linear", "compensated"]'],
                  "bench")
    walls = {}
    for n in (1, 2):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            res = run_sweep(sweep, Path(d), workers=n, progress=False)
            walls[n] = time.perf_counter() - t0
            assert res["completed"] == tasks, res["failures"]
    return {"sweep_speedup_2_workers": walls[1] / walls[2], "sweep_s_1_worker": walls[1],
            "sweep_s_2_workers": walls[2], "sweep_tasks": tasks}


def machine() -> dict:
    import os

    return {"machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
            "processor": platform.processor() or platform.machine()}


def run_all(quick: bool = False) -> dict:
    steps = 2000 if quick else 10000
    out = machine()
    out.update(bench_cosim(steps))
    out.update(bench_writer(50_000 if quick else 200_000))
    out.update(bench_master_overhead(steps))
    out.update(bench_vs_others(1.0 if quick else 3.0))
    out.update(bench_analysis(300 if quick else 1000))
    out.update(bench_campaign(quick))
    out.update(bench_sweep(2 if quick else 6))
    from bench.replay_bench import bench_replay  # replay at scale: bench/replay_bench.py
    out.update(bench_replay(quick))
    return out


TARGETS = [  # key, target text, check
    ("realtime_factor", "≥ 15", lambda v: v >= 15),
    ("master_overhead_ratio", "≤ 1.3", lambda v: v <= 1.3),
    ("vs_libcosim_ratio", "≤ 1.0", lambda v: v <= 1.0),
    ("vs_ecos_ratio", "≤ 1.0", lambda v: v <= 1.0),
    ("analysis_speedup", "≥ 100", lambda v: v >= 100),
    ("heatmap_s", "< 1 s for 10⁶ points", lambda v: v < 1.0),
    ("logging_overhead_ratio", "≤ 1.2", lambda v: v <= 1.2),
    ("mcap_messages_per_s", "≥ 250 000", lambda v: v >= 250_000),
    ("mcap_writer_messages_per_s", "≥ 250 000", lambda v: v >= 250_000),
    ("campaign_s", "< 300 s", lambda v: v < 300),
    ("sweep_speedup_2_workers", "near-linear (→ 2)", lambda v: v >= 1.6),
]


def table(results: dict) -> str:
    lines = [f"machine: {results['machine']}", "", f"{'figure':<28s} {'value':>14s}  {'target':<22s} met"]
    for key, target, ok in TARGETS:
        if key in results:
            v = results[key]
            lines.append(f"{key:<28s} {v:>14.3f}  {target:<22s} {'yes' if ok(v) else 'NO'}")
    lines += ["", "details: " + ", ".join(f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}"
                                        for k, v in results.items() if k not in dict((t[0], 0) for t in TARGETS))]
    return "\n".join(lines)
